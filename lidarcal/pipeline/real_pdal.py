"""Running a pipeline through the real PDAL Python bindings, when they import.

``pdal`` is loaded with :func:`importlib.import_module` inside :func:`pdal_module` only: the
engine never imports PDAL at module level (house rule).
"""
from __future__ import annotations

import importlib
import json
import logging

log = logging.getLogger(__name__)


def pdal_module():
    """The ``pdal`` module, or None (with the reason logged) when it does not import."""
    try:
        return importlib.import_module("pdal")
    except Exception as exc:  # ImportError, or a broken libpdal
        log.debug("PDAL Python bindings do not import: %s", exc)
        return None


def pdal_unavailable_reason() -> str:
    try:
        importlib.import_module("pdal")
        return ""
    except Exception as exc:
        return f"the PDAL Python bindings do not import ({type(exc).__name__}: {exc})"


def run_pdal(nodes: list):
    """Execute the stage nodes with PDAL; return (count, arrays list, metadata dict)."""
    pdal = pdal_module()
    if pdal is None:
        raise RuntimeError(pdal_unavailable_reason())
    pipe = pdal.Pipeline(json.dumps({"pipeline": nodes}))
    count = pipe.execute()
    arrays = []
    for a in pipe.arrays:
        arrays.append({name: a[name] for name in a.dtype.names})
    md = pipe.metadata
    if isinstance(md, str):
        md = json.loads(md)
    return count, arrays, md


def pythonpath_for_pdal() -> str:
    """The PYTHONPATH entries the Python that PDAL embeds needs to import lidarcal's stages: the
    folders holding ``lidarcal`` and ``pdal_filters`` and those of lidarcal's own dependencies
    that it cannot import by itself (e.g. laspy/lazrs installed in a virtual environment whose
    site-packages an embedded interpreter does not see). ``os.pathsep``-joined, in import order.
    See docs/pdal.md."""
    import os
    import sys
    from pathlib import Path

    folders = []
    for name in ("lidarcal", "pdal_filters", "laspy", "lazrs", "scipy", "pyproj", "numpy", "tqdm", "matplotlib"):
        try:
            mod = importlib.import_module(name)
        except Exception:
            continue
        where = getattr(mod, "__file__", None) or next(iter(getattr(mod, "__path__", [])), None)
        if not where:
            continue
        top = Path(where).resolve().parent if Path(where).name == "__init__.py" else Path(where).resolve()
        folder = str(top.parent)
        if folder not in folders and not folder.startswith(("/usr/lib/python3/", sys.base_prefix + "/lib/python")):
            folders.append(folder)
    return os.pathsep.join(folders)
