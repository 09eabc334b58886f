"""PDAL filters.python stage ``intensity``: range, incidence and atmosphere normalisation of
the intensity (Habib Eq. 35-36, docs/conventions.md Section 5).

Writes ``Intensity`` and, when declared, ``intensity_corrected``, ``intensity_original``,
``incidence_angle``, ``range_m``, ``radiometric_flags``, strip by strip, as ``lidarcal
intensity`` does per file.

A shim: all the work is :func:`lidarcal.pipeline.stages.intensity` (pdalargs there and in
docs/pdal.md). ``lidarcal`` must be importable by the Python that PDAL embeds (pip install it
there, or put it on PYTHONPATH; docs/pdal.md).
"""
from lidarcal.pipeline.stages import intensity as _engine


def intensity(ins, outs):
    global out_metadata
    arrays, out_metadata = _engine(ins, pdalargs, spatialreference)
    outs.update(arrays)
    return True
