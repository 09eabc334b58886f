"""The shape of the engine a newcomer has to read: no import cycle, no module over about 800 lines,
no function over about 150, docstrings that cite the project's own docs.

Static checks (the source is parsed, nothing is imported), well under a second.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "lidarcal"

MAX_MODULE_LINES = 800
MAX_FUNCTION_LINES = 150          # body lines, the docstring not counted

#: modules allowed to be longer, and why
MODULE_EXCEPTIONS: dict = {}
#: functions allowed to be longer, and why
FUNCTION_EXCEPTIONS: dict = {}


def _modules():
    """``{dotted name: (path, is_package)}`` of every module of lidarcal/."""
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        out[".".join(parts)] = (p, is_pkg)
    return out


def _imports(mod, is_pkg, tree, modules):
    """Every lidarcal module ``mod`` imports, at the top or inside a function."""
    deps = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            deps |= {a.name for a in node.names if a.name.split(".")[0] == "lidarcal"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + (node.module.split(".") if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "lidarcal":
                continue
            for a in node.names:
                deps.add(f"{target}.{a.name}" if f"{target}.{a.name}" in modules else target)
    return {d for d in deps if d in modules and d != mod}


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_between_engine_modules():
    """Counting the imports inside functions too: a lazy import only hides a cycle."""
    modules = _modules()
    graph = {m: _imports(m, is_pkg, ast.parse(p.read_text(encoding="utf-8")), modules)
             for m, (p, is_pkg) in modules.items()}
    assert graph["lidarcal.csm.propagation"], "the import graph is empty: the parser is broken"
    assert _cycles(graph) == []


def test_no_module_over_800_lines():
    too_long = {}
    for p in PKG.rglob("*.py"):
        rel = p.relative_to(ROOT).as_posix()
        n = len(p.read_text(encoding="utf-8").splitlines())
        if n > MODULE_EXCEPTIONS.get(rel, MAX_MODULE_LINES):
            too_long[rel] = n
    assert not too_long, f"split these modules (at most {MAX_MODULE_LINES} lines): {too_long}"


def _body_lines(fn):
    body = fn.body
    first = body[0]
    if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
            and isinstance(first.value.value, str) and len(body) > 1):
        first = body[1]
    return fn.end_lineno - first.lineno + 1


def test_no_function_over_150_lines():
    too_long = {}
    for p in PKG.rglob("*.py"):
        rel = p.relative_to(ROOT).as_posix()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = _body_lines(node)
                if n > FUNCTION_EXCEPTIONS.get((rel, node.name), MAX_FUNCTION_LINES):
                    too_long[f"{rel}:{node.name}"] = n
    assert not too_long, f"split these functions (at most {MAX_FUNCTION_LINES} lines): {too_long}"


def test_docstrings_cite_the_projects_own_conventions():
    """``conventions Section N`` means docs/conventions.md, which exists and has that section."""
    doc = (ROOT / "docs" / "conventions.md").read_text(encoding="utf-8")
    sections = {int(m) for m in re.findall(r"^## (\d+)\.", doc, flags=re.M)}
    assert sections == set(range(1, 8))
    bad = []
    for p in list(PKG.rglob("*.py")) + list((ROOT / "pdal_filters").rglob("*.py")):
        text = p.read_text(encoding="utf-8")
        if "shared/spec" in text:
            bad.append(f"{p.relative_to(ROOT)} cites a file outside the repository")
        for m in re.finditer(r"(\S*)conventions(?:\.md)? (?:Section|§)\s*(\d)", text):
            if not m.group(1).endswith("docs/"):
                bad.append(f"{p.relative_to(ROOT)}: '{m.group(0)}' should cite docs/conventions.md")
            elif int(m.group(2)) not in sections:
                bad.append(f"{p.relative_to(ROOT)}: docs/conventions.md has no Section {m.group(2)}")
    assert not bad, bad
