"""filters.python of the embedded executor, and the stage-contract checker.

The contract is PDAL's ``filters.python`` (PDAL 2.6, python plugins 1.6):

- the script (``script`` = file, or ``source`` = code) is loaded once per stage as a module
  named by ``module``; ``function`` names ``f(ins, outs)``;
- before each call the module globals ``pdalargs`` (dict from the ``pdalargs`` JSON, None
  when absent, as PDAL 2.8.4), ``schema``, ``metadata`` (the stage's input metadata) and
  ``spatialreference`` (python plugins 1.6.7's ``{"srs": {"wkt", "compoundwkt", "json",
  ...}}`` object, :func:`lidarcal.pipeline.stages.pdal_spatialreference`) are set;
- ``ins`` maps every dimension of the point view (including the ones declared by
  ``add_dimension``, zero-filled) to a 1-D numpy array of that dimension's type;
- the function fills ``outs`` with arrays of the same length; a boolean ``Mask`` array keeps
  the points where it is true; it must return ``True`` (anything else is an error);
- a dictionary assigned to the global ``out_metadata`` becomes the stage metadata.

The function is called once per point view, as PDAL does (put ``filters.merge`` before a
stage that needs all strips at once).

Decision where PDAL is lenient: an ``outs`` array of another dtype than its dimension is
cast (PDAL converts too) and logged as a warning; :func:`call_stage` with ``strict=True``
(used by the contract tests) refuses it instead.
"""
from __future__ import annotations

import json
import logging
import types
from pathlib import Path

import numpy as np

from ..errors import InputError, LidarcalError
from . import dims as D
from .stages import pdal_spatialreference
from .view import PointView

log = logging.getLogger(__name__)

PYTHON_OPTIONS = {"script", "source", "module", "function", "add_dimension", "pdalargs"}
#: the globals PDAL sets in the module; a stage may read these and nothing else of PDAL's
PDAL_GLOBALS = ("pdalargs", "schema", "metadata", "spatialreference", "out_metadata")


class StageError(LidarcalError):
    """A filters.python function failed (raised, returned non-True, or broke the contract)."""


def parse_pdalargs(value, where="filters.python"):
    """The ``pdalargs`` global: a dict, or None when the stage has none (as PDAL 2.8.4)."""
    if value in (None, ""):
        return None
    if isinstance(value, dict):
        return dict(value)
    try:
        args = json.loads(value)
    except (json.JSONDecodeError, TypeError):
        raise InputError(f"{where}: pdalargs is not a JSON object: {value!r}; write e.g. "
                         "\"pdalargs\": {\"trajectory\": \"sbet.out\"}") from None
    if not isinstance(args, dict):
        raise InputError(f"{where}: pdalargs must be a JSON object, got {type(args).__name__}")
    return args


def parse_add_dimension(value) -> dict:
    if isinstance(value, str) and value.strip().startswith("["):
        value = json.loads(value)
    return D.parse_dimension_list(value, "filters.python add_dimension")


def load_module(script=None, source=None, module="anything", base_dirs=()) -> types.ModuleType:
    """Compile a stage script (file or source text) into a fresh module object."""
    if script:
        path = resolve_script(script, base_dirs)
        code_text, filename = path.read_text(encoding="utf-8"), str(path)
    elif source:
        code_text, filename = str(source), f"<filters.python source of {module}>"
    else:
        raise InputError("filters.python: give 'script' (a .py file) or 'source' (Python code)")
    mod = types.ModuleType(str(module or "anything"))
    mod.__file__ = mod.__name__      # as PDAL: the code is compiled under the module name
    try:
        exec(compile(code_text, filename, "exec"), mod.__dict__)
    except LidarcalError:
        raise
    except Exception as exc:
        raise StageError(f"filters.python: loading {filename} failed: {type(exc).__name__}: {exc}") from exc
    return mod


def resolve_script(script, base_dirs=()) -> Path:
    """A relative ``script`` is looked up from the working directory (as PDAL does), then in
    ``base_dirs`` (the pipeline's folder, the folder that holds the installed ``pdal_filters``)."""
    p = Path(script)
    if p.is_file():
        return p.resolve()
    if not p.is_absolute():
        for base in base_dirs:
            q = Path(base) / p
            if q.is_file():
                return q.resolve()
    raise InputError(f"filters.python: script '{script}' not found; give its full path, or "
                     "find the installed stages with `lidarcal pipeline stages`")


def call_stage(func, mod, ins: dict, pdalargs=None, srs="", metadata=None, strict=True):
    """Call ``func(ins, outs)`` the way PDAL does; return (outs, out_metadata).

    Checks the contract: returns True, ``outs`` keys are dimensions of ``ins`` (or ``Mask``),
    lengths equal the point count, dtypes equal the dimension's (``strict``) and ``ins`` is
    left unmodified.
    """
    n = len(next(iter(ins.values()))) if ins else 0
    g = mod.__dict__
    g["pdalargs"] = dict(pdalargs) if pdalargs is not None else None   # PDAL 2.8: None when absent
    g["schema"] = D.schema_of(ins)
    g["metadata"] = metadata if metadata is not None else {}
    g["spatialreference"] = srs if isinstance(srs, dict) else pdal_spatialreference(srs or "")
    g.pop("out_metadata", None)
    before = {k: v.copy() for k, v in ins.items()} if strict else None
    outs = {}
    name = getattr(func, "__name__", "function")
    try:
        ok = func(ins, outs)
    except LidarcalError as exc:
        raise StageError(f"filters.python {mod.__name__}.{name}: {exc}") from exc
    except Exception as exc:
        raise StageError(f"filters.python {mod.__name__}.{name} raised {type(exc).__name__}: {exc}") from exc
    if ok is not True:
        raise StageError(f"filters.python {mod.__name__}.{name} returned {ok!r}, not True; "
                         "a PDAL python function must return True on success")
    for k, arr in list(outs.items()):
        arr = np.asarray(arr)
        if k == "Mask":
            if arr.shape != (n,):
                raise StageError(f"filters.python {name}: Mask has shape {arr.shape}, expected ({n},)")
            outs[k] = arr.astype(bool)
            continue
        if k not in ins:
            raise StageError(f"filters.python {name}: output dimension '{k}' does not exist; "
                             f"declare it with \"add_dimension\": \"{k}=<type>\"")
        if arr.shape != (n,):
            raise StageError(f"filters.python {name}: '{k}' has shape {arr.shape}, expected ({n},)")
        if not arr.flags.c_contiguous:
            # PDAL's plugin copies the array's buffer ignoring its strides (a column of an
            # (n, 3) array comes back interleaved): refuse it in strict mode, copy otherwise
            if strict:
                raise StageError(f"filters.python {name}: '{k}' is not a contiguous array (a column "
                                 "of a 2-D array?); PDAL would read it wrongly: use np.ascontiguousarray")
            log.warning("filters.python %s: '%s' is not contiguous; PDAL would read it wrongly", name, k)
            arr = np.ascontiguousarray(arr)
        if arr.dtype != ins[k].dtype:
            if strict:
                raise StageError(f"filters.python {name}: '{k}' is {arr.dtype}, the dimension is {ins[k].dtype}")
            log.warning("filters.python %s: casting '%s' from %s to %s", name, k, arr.dtype, ins[k].dtype)
            arr = arr.astype(ins[k].dtype)
        outs[k] = arr
    if strict:
        for k, v in before.items():
            if not np.array_equal(v, ins[k], equal_nan=v.dtype.kind == "f"):
                raise StageError(f"filters.python {name}: modified the input array '{k}' in place")
    return outs, g.get("out_metadata")


class PythonStage:
    """One filters.python stage: the module is loaded once, the function runs per view."""

    def __init__(self, options: dict, base_dirs=()):
        for req in ("function", "module"):
            if not options.get(req):
                raise InputError(f"filters.python: option '{req}' is required (PDAL requires it too)")
        self.mod = load_module(options.get("script"), options.get("source"), options["module"], base_dirs)
        fname = options["function"]
        self.func = getattr(self.mod, fname, None)
        if not callable(self.func):
            raise InputError(f"filters.python: function '{fname}' not found in {options.get('script') or 'the source'}")
        self.pdalargs = parse_pdalargs(options.get("pdalargs"))
        self.new_dims = parse_add_dimension(options.get("add_dimension"))
        self.metadata = []

    def run(self, views: list, strict=False) -> list:
        out = []
        for view in views:
            arrays = dict(view.arrays)
            for k, dt in self.new_dims.items():
                if k not in arrays:
                    arrays[k] = np.zeros(view.n, dtype=dt)
            ins = {k: v.copy() for k, v in arrays.items()}
            outs, md = call_stage(self.func, self.mod, ins, self.pdalargs, view.srs,
                                  {"header": view.header}, strict=strict)
            mask = outs.pop("Mask", None)
            arrays.update(outs)
            nv = PointView(arrays, view.srs, view.header)
            out.append(nv.subset(mask) if mask is not None else nv)
            if md is not None:
                self.metadata.append(md)
        return out
