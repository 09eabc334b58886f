"""PDAL filters.python stage ``reconstruct``: apply a calibration (Habib Eq. 13).

Writes X, Y, Z (and ``CorrectionX/Y/Z`` when declared with ``add_dimension``), strip by
strip (``PointSourceId``), as ``lidarcal apply`` does per file.

A shim: all the work is :func:`lidarcal.pipeline.stages.reconstruct` (pdalargs there and in
docs/pdal.md). ``lidarcal`` must be importable by the Python that PDAL embeds (pip install it
there, or put it on PYTHONPATH; docs/pdal.md).
"""
from lidarcal.pipeline.stages import reconstruct as _engine


def reconstruct(ins, outs):
    global out_metadata
    arrays, out_metadata = _engine(ins, pdalargs, spatialreference)
    outs.update(arrays)
    return True
