"""The output guard: inputs are never lost, outputs are checked before any work.

One :class:`RunFiles` per run (a CLI command, a PDAL stage, a Processing algorithm) lists the
files it reads and the files and folders it writes. :meth:`RunFiles.check`, called before any
work, refuses

- an input that is missing, a folder, or given twice in one list (the same strip twice would be
  paired with itself; the same raster twice makes a singular covariance);
- an output that resolves to an input, or is a hard link of one (the same file under another
  name), or names the same file as another output (``--out x.json --report x.json``);
- an output that is an existing folder, whose folder does not exist or is a file, or whose folder
  is not writable (tested by creating and removing a file there, so it holds for any user);
- an output folder that is a file, or that cannot be created.

:func:`RunFiles.transaction` then stages every output written with
:func:`lidarcal.io.atomic.atomic_path` and renames them together at the end: a run that fails
half-way leaves no new file and every older output intact (docs/inputs-outputs.md).
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, List, Optional, Tuple

from ..errors import InputError
from .atomic import output_transaction


def _norm(path) -> Path:
    """Absolute path with symbolic links and ``..`` resolved (the file a name really means)."""
    return Path(os.path.realpath(os.path.expanduser(str(path))))


def _inode(path: Path) -> Optional[Tuple[int, int]]:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino)


def _nearest_existing(folder: Path) -> Path:
    p = folder
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_writable_folder(folder, what: str = "output") -> None:
    """Raise :class:`InputError` unless ``folder`` is an existing folder this process can create
    files in (tested by creating and removing a temporary file: right for root and for ACLs)."""
    folder = Path(folder) if str(folder) else Path(".")
    if not folder.exists():
        raise InputError(f"the folder {folder} of the {what} does not exist; create it or choose "
                         "another output path")
    if not folder.is_dir():
        raise InputError(f"{folder} is a file, not a folder; choose another output path for the {what}")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".lidarcal-write-test.", dir=folder)
    except OSError as exc:
        raise InputError(f"cannot write in the folder {folder} ({exc.strerror or exc}); choose a "
                         f"writable folder for the {what}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


@dataclass
class RunFiles:
    """The files one run reads and writes; :meth:`check` before any work.

    ``inputs``: (label, path) pairs; ``outputs``: (label, path) file outputs; ``folders``:
    (label, path) output folders (created when missing, by the run); ``groups``: lists of
    inputs in which a file may not appear twice (e.g. the strips of ``calibrate``).
    Labels name the option in messages (``--report``, ``strip``).
    """

    inputs: List[Tuple[str, str]] = field(default_factory=list)
    outputs: List[Tuple[str, str]] = field(default_factory=list)
    folders: List[Tuple[str, str]] = field(default_factory=list)
    groups: List[Tuple[str, List[str]]] = field(default_factory=list)

    # -- declaring ----------------------------------------------------------------------------
    def input(self, label: str, path) -> "RunFiles":
        if path not in (None, ""):
            self.inputs.append((label, str(path)))
        return self

    def input_list(self, label: str, paths: Iterable, unique: bool = True) -> "RunFiles":
        paths = [str(p) for p in (paths or []) if p not in (None, "")]
        for p in paths:
            self.inputs.append((label, p))
        if unique:
            self.groups.append((label, paths))
        return self

    def output(self, label: str, path) -> "RunFiles":
        if path is not None:
            self.outputs.append((label, str(path)))
        return self

    def folder(self, label: str, path) -> "RunFiles":
        if path is not None:
            self.folders.append((label, str(path)))
        return self

    # -- checking -----------------------------------------------------------------------------
    def check(self, inputs_exist: bool = True) -> "RunFiles":
        """Raise :class:`InputError` (one sentence: what is wrong, what to do) on the first problem."""
        if inputs_exist:
            for label, p in self.inputs:
                path = Path(p)
                if not path.exists():
                    raise InputError(f"{label} {p} does not exist; check the path")
                if path.is_dir():
                    raise InputError(f"{label} {p} is a folder; give a file")
        for label, paths in self.groups:
            seen = {}
            for p in paths:
                key = _inode(Path(p)) or _norm(p)
                if key in seen:
                    if _norm(p) == _norm(seen[key]):
                        raise InputError(f"{label} {p} is given twice; give each file once")
                    raise InputError(f"{label} {p} is the same file as {seen[key]} (a link or another "
                                     "name); give each file once")
                seen[key] = p
        in_paths = {_norm(p): (label, p) for label, p in self.inputs}
        in_nodes = {}
        for label, p in self.inputs:
            node = _inode(Path(p))
            if node is not None:
                in_nodes[node] = (label, p)
        out_seen = {}
        for label, p in self.outputs:
            if not p.strip():
                raise InputError(f"{label}: an empty output path was given; name a file")
            path = Path(p)
            real = _norm(p)
            if real in in_paths or (path.exists() and _inode(path) in in_nodes):
                il, ip = in_paths.get(real) or in_nodes[_inode(path)]
                how = "is" if real in in_paths else "is a hard link of"
                raise InputError(f"{label} {p} {how} the input file {ip} ({il}); inputs are never "
                                 "modified: choose another output path")
            key = _inode(path) if path.exists() else None
            for k in (real, key):
                if k is not None and k in out_seen:
                    raise InputError(f"{label} {p} and {out_seen[k][0]} {out_seen[k][1]} are the same "
                                     "file; give each output its own path")
            out_seen[real] = (label, p)
            if key is not None:
                out_seen[key] = (label, p)
            if path.is_dir():
                raise InputError(f"{label} {p} is a folder; give a file name (e.g. {p.rstrip('/')}/out"
                                 f"{path.suffix or ''})")
            check_writable_folder(path.parent if str(path.parent) else Path("."), f"{label} {p}")
        for label, p in self.folders:
            if not str(p).strip():
                raise InputError(f"{label}: an empty folder path was given; name a folder")
            path = Path(p)
            if path.exists() and not path.is_dir():
                raise InputError(f"{label} {p} is a file; give a folder")
            if _norm(p) in in_paths:
                raise InputError(f"{label} {p} is an input; choose another folder")
            base = _nearest_existing(path.absolute())
            if not base.is_dir():
                raise InputError(f"{label} {p}: {base} is a file, not a folder; choose another folder")
            check_writable_folder(base, f"{label} {p}")
        return self

    @contextlib.contextmanager
    def transaction(self):
        """Stage the run's atomic outputs; rename them together when the block succeeds."""
        with output_transaction() as tx:
            yield tx


def run_files(inputs=(), lists=(), outputs=(), folders=()) -> RunFiles:
    """A :class:`RunFiles` of (label, path) pairs (``lists``: (label, [paths]) in which no file
    may appear twice), not yet checked."""
    rf = RunFiles()
    for label, paths in lists:
        rf.input_list(label, paths)
    for label, p in inputs:
        rf.input(label, p)
    for label, p in outputs:
        rf.output(label, p)
    for label, p in folders:
        rf.folder(label, p)
    return rf


def guard(inputs=(), outputs=(), folders=(), groups=()) -> RunFiles:
    """Build a :class:`RunFiles` from (label, path) pairs and :meth:`~RunFiles.check` it."""
    return run_files(inputs=inputs, lists=groups, outputs=outputs, folders=folders).check()


def check_parameters(inputs=(), lists=(), outputs=(), folders=(), numbers=None) -> RunFiles:
    """The guard for an adapter's parameters (the Processing algorithms): ``inputs``/``outputs``/
    ``folders`` (name, path), ``lists`` (name, [paths]) in which no file may appear twice,
    ``numbers`` name -> (value, default) checked with :mod:`lidarcal.options` by their names (a
    value equal to its default passes: defaults may be sentinels such as 0 = automatic)."""
    from ..options import check_parameter_numbers

    rf = run_files(inputs=inputs, lists=lists, outputs=outputs, folders=folders)
    rf.check(inputs_exist=False)
    check_parameter_numbers(numbers or {})
    return rf
