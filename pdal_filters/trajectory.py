"""PDAL filters.python stage ``trajectory``: rebuild the laser's path from multiple returns.

Pairs the first and last returns of each pulse (same ``GpsTime``) per ``PointSourceId`` and
fits the sensor positions by robust least squares (docs/trajectory-rebuild.md) into the CSV
``output`` that every other stage and command reads as ``trajectory``. The points pass through
unchanged; the per-line summary goes into the stage's metadata (``lidarcal_trajectory``).

A shim: all the work is :func:`lidarcal.pipeline.stages.trajectory` (pdalargs there and in
docs/pdal.md). ``lidarcal`` must be importable by the Python that PDAL embeds (docs/pdal.md).
"""
from lidarcal.pipeline.stages import trajectory as _engine


def trajectory(ins, outs):
    global out_metadata
    arrays, out_metadata = _engine(ins, pdalargs, spatialreference)
    outs.update(arrays)
    return True
