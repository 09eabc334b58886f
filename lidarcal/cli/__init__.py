"""The ``lidarcal`` command line: sub-commands are discovered from ``cmd_*.py`` modules.

Each module has ``register(subparsers)``, which adds its parsers and sets ``func`` to a
handler taking the parsed arguments and returning an exit code.

Every failure ends in one line ``lidarcal: error: ...`` on stderr and exit code 2, without a
traceback (``-v`` adds it): engine errors (:class:`lidarcal.errors.LidarcalError`), argument
errors (argparse's usage block is replaced by one line and a pointer to ``--help``), operating
system errors (permission, disk full, a folder where a file was expected) and, as a last
resort, any unexpected exception (docs/inputs-outputs.md, "Errors").
"""
from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

from .. import __version__
from ..errors import CancelledError, LidarcalError
from .common import add_common, setup_logging

log = logging.getLogger("lidarcal")


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line ``lidarcal: error: ...`` (exit 2)."""

    def error(self, message):  # noqa: D401 - argparse API
        where = f"{self.prog.split(' ', 1)[1]}: " if " " in self.prog else ""
        raise _UsageError(f"{where}{message} (see `{self.prog} --help`)")


class _UsageError(Exception):
    pass


def _os_message(exc: OSError) -> str:
    name = exc.filename if exc.filename is not None else ""
    reason = exc.strerror or str(exc)
    hints = {PermissionError: "check the permissions or choose another path",
             IsADirectoryError: "give a file, not a folder",
             NotADirectoryError: "a folder in the path is a file; check the path",
             FileNotFoundError: "check the path"}
    hint = next((h for t, h in hints.items() if isinstance(exc, t)), "")
    if getattr(exc, "errno", None) == 28:  # ENOSPC
        hint = "free some disk space or write elsewhere"
    where = f"{name}: " if name else ""
    return f"{where}{reason}" + (f"; {hint}" if hint else "")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="lidarcal",
        description="Geometric and radiometric calibration of airborne LiDAR (Habib et al. 2011; NGA.SIG.0004).")
    parser.add_argument("--version", action="version", version=f"lidarcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from . import __path__ as pkg_path

    for info in sorted(pkgutil.iter_modules(pkg_path), key=lambda m: m.name):
        if info.name.startswith("cmd_"):
            try:
                mod = importlib.import_module(f"{__name__}.{info.name}")
                mod.register(sub)
            except (ImportError, argparse.ArgumentError) as exc:
                # one broken or clashing command must not take the whole CLI down
                log.warning("command module %s not loaded: %s", info.name, exc)
    for p in sub.choices.values():
        if not any(a.dest == "verbose" for a in p._actions):
            add_common(p)
    return parser


def _error(message: str, verbose: int = 0) -> int:
    if verbose:
        import traceback

        traceback.print_exc(file=sys.stderr)
    message = " ".join(str(message).split())  # one line, whatever the exception said
    print(f"lidarcal: error: {message}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except _UsageError as exc:
        return _error(str(exc))
    except SystemExit as exc:  # --help, --version
        return int(exc.code or 0) if not isinstance(exc.code, str) else _error(exc.code)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    verbose = getattr(args, "verbose", 0)
    setup_logging(verbose)
    try:
        return int(args.func(args) or 0)
    except CancelledError as exc:
        print(f"lidarcal: cancelled: {exc}", file=sys.stderr)
        return 130
    except LidarcalError as exc:
        return _error(str(exc), verbose)
    except _UsageError as exc:
        return _error(str(exc), verbose)
    except KeyboardInterrupt:
        print("lidarcal: interrupted; nothing half-written was left", file=sys.stderr)
        return 130
    except ImportError as exc:
        name = getattr(exc, "name", None) or str(exc)
        return _error(f"a package this command needs is missing ({name}); install it (pip install "
                      f"lidarcal's dependencies, see the README) and run again", verbose)
    except MemoryError:
        return _error("out of memory; process fewer or smaller files at a time", verbose)
    except OSError as exc:
        return _error(_os_message(exc), verbose)
    except (ValueError, TypeError, KeyError, IndexError, ArithmeticError, RuntimeError,
            UnicodeError, AttributeError, AssertionError, LookupError) as exc:
        # an input the checks did not foresee: still one line, the traceback with -v
        return _error(f"{type(exc).__name__}: {exc} (an unexpected input; rerun with -v for "
                      "details and report it if the input looks valid)", verbose)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
