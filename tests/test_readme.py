"""The README's command lines against the argument parsers, so that the two cannot drift.

* The synopsis block of "## Command line" (lines ``lidarcal COMMAND ...`` and their indented
  continuations) shows every option of every command, and no other; the options it shows without
  brackets are exactly the required ones.
* Every ``lidarcal ...`` command line anywhere in the README's code blocks uses only options its
  command has.
"""
from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

from lidarcal.cli import build_parser

README = Path(__file__).resolve().parents[1] / "README.md"
COMMON = {"-h", "--help", "-v", "--verbose", "--no-progress"}


def _parsers():
    """``{"calibrate": parser, "pipeline run": parser, ...}`` from the real CLI."""
    out = {}

    def walk(prefix, parser):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        out[prefix] = parser
        for s in subs:
            for name, p in s.choices.items():
                walk(f"{prefix} {name}".strip(), p)

    walk("", build_parser())
    del out[""]
    return out


PARSERS = _parsers()


def _options(parser):
    """(all option strings, required option strings); each option by its longest spelling."""
    every, required = set(), set()
    for a in parser._actions:
        if not a.option_strings or set(a.option_strings) & COMMON:
            continue
        name = max(a.option_strings, key=len)
        every.add(name)
        if a.required:
            required.add(name)
    return every, required


def _code_blocks(text):
    return re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S)


def _synopsis_block():
    text = README.read_text(encoding="utf-8")
    section = text.split("\n## Command line", 1)[1].split("\n## ", 1)[0]
    return _code_blocks(section)[0]


def _synopsis():
    """``{command: text}`` from the synopsis block, continuation lines joined."""
    entries = {}
    current = None
    for line in _synopsis_block().splitlines():
        if line.startswith("lidarcal "):
            words = line.split()
            cmd = words[1]
            if len(words) > 2 and f"{cmd} {words[2]}" in PARSERS:
                cmd = f"{cmd} {words[2]}"
            rest = line.split(None, len(cmd.split()) + 1)[len(cmd.split()) + 1:] or [""]
            current = cmd
            entries[cmd] = rest[0]
        elif line.startswith(" ") and current:
            entries[current] += " " + line.strip()
    return entries


def _shown(text):
    """(options shown, options shown outside brackets) of one synopsis entry."""
    shown, bare, depth = set(), set(), 0
    for tok in re.findall(r"\[|\]|--?[A-Za-z][\w-]*", text):
        if tok == "[":
            depth += 1
        elif tok == "]":
            depth -= 1
        else:
            shown.add(tok)
            if depth == 0:
                bare.add(tok)
    return shown, bare


def test_the_synopsis_has_every_command():
    leaves = {c for c, p in PARSERS.items()
              if not any(isinstance(a, argparse._SubParsersAction) for a in p._actions)}
    assert set(_synopsis()) == leaves


@pytest.mark.parametrize("command", sorted(_synopsis()))
def test_the_synopsis_matches_the_parser(command):
    every, required = _options(PARSERS[command])
    shown, bare = _shown(_synopsis()[command])
    shown -= COMMON
    assert not shown - every, f"README shows options `lidarcal {command}` lacks: {sorted(shown - every)}"
    assert not every - shown, f"README synopsis of `lidarcal {command}` lacks {sorted(every - shown)}"
    assert bare - COMMON == required, (f"`lidarcal {command}`: required options are {sorted(required)}, "
                                       f"the README shows {sorted(bare - COMMON)} without brackets")


def _command_lines():
    """Every ``lidarcal ...`` invocation in the README's code blocks (after ``;``, ``do`` too)."""
    out = []
    for block in _code_blocks(README.read_text(encoding="utf-8")):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.split("#", 1)[0]
            for m in re.finditer(r"(?:^|[;&|]\s*|\bdo\s+)lidarcal\s+(.*?)(?=;|&&|\|\||$)", line):
                out.append(m.group(1))
    return out


def test_every_readme_command_line_uses_existing_options():
    lines = _command_lines()
    assert len(lines) > 20
    bad = []
    for rest in lines:
        words = rest.split()
        if not words or words[0].startswith("-"):
            continue
        cmd = words[0]
        if len(words) > 1 and f"{cmd} {words[1]}" in PARSERS:
            cmd = f"{cmd} {words[1]}"
        if cmd.split()[0] not in PARSERS:
            bad.append(f"unknown command in `lidarcal {rest}`")
            continue
        if cmd == "pipeline":       # 'pipeline run | check | stages' alternatives of one line
            continue
        every, _ = _options(PARSERS[cmd])
        for tok in re.findall(r"(?<![\w-])--?[A-Za-z][\w-]*", rest):
            if tok not in every | COMMON:
                bad.append(f"`lidarcal {cmd}` has no option {tok}")
    assert not bad, bad


def test_the_option_parser_agrees_with_the_worked_example():
    """The worked example parses (argparse accepts every line as written)."""
    text = README.read_text(encoding="utf-8")
    example = text.split("### Worked example", 1)[1]
    block = _code_blocks(example)[0]
    parser = build_parser()
    n = 0
    for line in block.splitlines():
        line = line.split("  #", 1)[0]
        for m in re.finditer(r"(?:^|;\s*|\bdo\s+)lidarcal\s+(.*?)(?=;|$)", line):
            cmd = m.group(1).replace('$(basename "$s")', "strip1.laz").replace("$s", "m/strip1.laz")
            argv = shlex.split(cmd)
            parser.parse_args(argv)     # SystemExit (a failure) on a wrong option or a missing one
            n += 1
    assert n >= 7


def test_the_first_hour_puts_lidarcal_on_path_before_using_it():
    """The line that puts ``lidarcal`` on PATH comes before the first ``lidarcal`` command, the
    Makefile's ``setup`` prints it, and the first hour's commands parse."""
    text = README.read_text(encoding="utf-8")
    first_hour = _code_blocks(text.split("## The first hour", 1)[1])[0]
    lines = [ln.split("  #", 1)[0].strip() for ln in first_hour.splitlines()]
    activate = lines.index(". .venv/bin/activate")
    assert lines.index("make setup") < activate
    first_cli = min(i for i, ln in enumerate(lines) if ln.startswith("lidarcal "))
    assert activate < first_cli
    assert text.index(". .venv/bin/activate") < min(m.start() for m in re.finditer(r"^lidarcal ", text, re.M))
    makefile = (README.parent / "Makefile").read_text(encoding="utf-8")
    setup = makefile.split("\nsetup:", 1)[1].split("\n\n", 1)[0]
    assert "echo" in setup and ". $(VENV)/bin/activate" in setup
    parser = build_parser()
    for ln in lines[first_cli:]:
        if ln.startswith("lidarcal "):
            try:
                parser.parse_args(shlex.split(ln)[1:])
            except SystemExit as exc:       # --version prints and exits 0
                assert exc.code == 0, ln
