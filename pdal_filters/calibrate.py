"""PDAL filters.python stage ``calibrate``: estimate the LiDAR system biases (Habib Eq. 8, 25-28).

Put ``filters.merge`` before it so that it sees every strip (``PointSourceId``) at once. It
writes ``calibration.json`` (pdalargs ``output``), sets the stage metadata and passes the
points through, or corrected (Habib Eq. 13) with ``"apply": true``.

A shim: all the work is :func:`lidarcal.pipeline.stages.calibrate` (pdalargs there and in
docs/pdal.md). ``lidarcal`` must be importable by the Python that PDAL embeds (pip install it
there, or put it on PYTHONPATH; docs/pdal.md).
"""
from lidarcal.pipeline.stages import calibrate as _engine


def calibrate(ins, outs):
    global out_metadata
    arrays, out_metadata = _engine(ins, pdalargs, spatialreference)
    outs.update(arrays)
    return True
