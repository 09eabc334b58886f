"""PDAL filters.python stage ``covariance``: per-point TPU (NGA Eq. 3 linearised) and NGA Appendix B covariance sets.

Writes the declared ``TpuStdX/Y/Z``, ``TpuCovXY/XZ/YZ`` and ``CovarianceSetID``, as
``lidarcal tpu [--covariance-sets]``. PDAL calls the function once per point view; the call
number replaces ``#`` in pdalargs ``sets_output``, as ``writers.las`` numbers its files.

A shim: all the work is :func:`lidarcal.pipeline.stages.covariance` (pdalargs there and in
docs/pdal.md). ``lidarcal`` must be importable by the Python that PDAL embeds (pip install it
there, or put it on PYTHONPATH; docs/pdal.md).
"""
from lidarcal.pipeline.stages import covariance as _engine

_views = [0]


def covariance(ins, outs):
    global out_metadata
    _views[0] += 1
    arrays, out_metadata = _engine(ins, pdalargs, spatialreference, view=_views[0])
    outs.update(arrays)
    return True
