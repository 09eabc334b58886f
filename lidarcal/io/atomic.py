"""Atomic outputs: write under a temporary name in the target folder, rename when complete.

A failed or cancelled run leaves no half-written file, and an existing file of the same name
survives until the new one is complete. Inside :func:`output_transaction` (used by every
command through :mod:`lidarcal.io.outputs`) the completed temporary files are not renamed
at once but all together when the transaction ends, so a run that fails after writing its
first output leaves none of them (docs/inputs-outputs.md).
"""
from __future__ import annotations

import contextlib
import contextvars
import json
import os
import tempfile
from pathlib import Path
from typing import Iterator

from ..errors import InputError


class OutputTransaction:
    """The temporary files of one run, renamed to their final names together by :meth:`commit`.

    Staged with :func:`atomic_path` inside :func:`output_transaction`. Writes from worker
    threads started inside the block are not staged (context variables do not cross threads):
    they are renamed at once, as outside a transaction.
    """

    def __init__(self):
        self.staged: list = []   # (temporary path, final path)

    def stage(self, tmp: Path, final: Path) -> None:
        final = Path(final)
        for i, (old_tmp, old_final) in enumerate(self.staged):
            if os.path.abspath(old_final) == os.path.abspath(final):
                # the same output written twice in one run: the last one wins
                with contextlib.suppress(FileNotFoundError):
                    old_tmp.unlink()
                del self.staged[i]
                break
        self.staged.append((Path(tmp), final))

    def commit(self) -> list:
        done = []
        for tmp, final in self.staged:
            os.replace(tmp, final)
            done.append(final)
        self.staged = []
        return done

    def rollback(self) -> None:
        for tmp, _final in self.staged:
            with contextlib.suppress(OSError):
                tmp.unlink()
            for extra in tmp.parent.glob(tmp.name + ".*"):
                with contextlib.suppress(OSError):
                    extra.unlink()
        self.staged = []


_TRANSACTION: contextvars.ContextVar = contextvars.ContextVar("lidarcal_output_transaction", default=None)
# depth of nested atomic_path blocks: only the outermost one is staged (an inner one writes the
# outer one's temporary file, which the writer may read back before its block ends)
_DEPTH: contextvars.ContextVar = contextvars.ContextVar("lidarcal_atomic_depth", default=0)


@contextlib.contextmanager
def output_transaction() -> Iterator[OutputTransaction]:
    """Stage every :func:`atomic_path` output of the block; rename them all when it ends
    without an exception, remove them all when it raises. Nested blocks join the outer one."""
    outer = _TRANSACTION.get()
    if outer is not None:
        yield outer
        return
    tx = OutputTransaction()
    token = _TRANSACTION.set(tx)
    try:
        yield tx
    except BaseException:
        _TRANSACTION.reset(token)
        tx.rollback()
        raise
    _TRANSACTION.reset(token)
    try:
        tx.commit()
    except BaseException:
        tx.rollback()
        raise


def _suffix(path: Path) -> str:
    name = path.name
    for double in (".tar.gz",):
        if name.endswith(double):
            return double
    return path.suffix


@contextlib.contextmanager
def atomic_path(path, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same extension); rename it to ``path`` on success.

    The temporary file is removed if the block raises. The parent folder must exist. Inside
    :func:`output_transaction` the rename waits for the end of the transaction.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"output folder {parent} does not exist; create it or choose another output path")
    if path.exists() and not overwrite:
        raise InputError(f"{path} exists; remove it or choose another output path")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".part" + _suffix(path), dir=parent)
    os.close(fd)
    os.unlink(tmp)  # writers (laspy, GDAL) want to create the file themselves
    tmp_path = Path(tmp)
    depth = _DEPTH.get()
    token = _DEPTH.set(depth + 1)
    try:
        try:
            yield tmp_path
        finally:
            _DEPTH.reset(token)
        if not tmp_path.exists():
            raise InputError(f"nothing was written for {path}")
        tx = _TRANSACTION.get()
        if tx is not None and depth == 0:
            tx.stage(tmp_path, path)
        else:
            os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        # GDAL may leave side-cars (.aux.xml) next to the temporary name
        for extra in parent.glob(tmp_path.name + ".*"):
            with contextlib.suppress(OSError):
                extra.unlink()
        raise


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically and return the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding=encoding)
    return Path(path)


def _default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def atomic_write_json(path, obj, indent: int = 2) -> Path:
    """Write ``obj`` as JSON (numpy scalars and arrays allowed) to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, default=_default) + "\n")
