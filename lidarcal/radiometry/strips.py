"""Intensity correction of a LAS strip and the file it writes.

Output dimensions (decision where the spec is silent on names; docs/radiometry.md):
- ``Intensity`` (uint16): the corrected value, rounded, and rescaled when the 99.99th
  percentile exceeds 65535 (``IntensityResult.u16_scale``, usually 1);
- extra bytes, always: ``intensity_original`` (uint16, the input Intensity: the correction
  can be undone, and is never applied twice) and ``radiometric_flags`` (uint8: 1 no normal /
  range-only, 2 incidence clipped);
- ``intensity_corrected`` (float32, the unrounded value): when Intensity had to be rescaled,
  so the physical value is kept, and with ``diagnostics``;
- with ``diagnostics`` only: ``incidence_angle`` (float32 degrees, NaN where no normal) and
  ``range_m`` (float32). They are noisy floats that LAZ compresses badly: all five dimensions
  make a file 3.6 times the input's size, the default 1.4 times (docs/scale.md).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .correction import IntensityResult, correct_intensity, to_u16

EXTRA_DIMS = ("intensity_corrected", "intensity_original", "incidence_angle", "range_m", "radiometric_flags")


def output_dims(diagnostics: bool = False, u16_scale: float = 1.0) -> tuple:
    """The extra dimensions a corrected file holds, in :data:`EXTRA_DIMS` order (module docstring)."""
    if diagnostics:
        return EXTRA_DIMS
    keep = {"intensity_original", "radiometric_flags"} | ({"intensity_corrected"} if u16_scale != 1.0 else set())
    return tuple(d for d in EXTRA_DIMS if d in keep)


def correct_strip(strip, trajectory, progress=None, cancel=None, xyz=None, **options) -> IntensityResult:
    """:func:`correct_intensity` on a :class:`lidarcal.io.las.Strip` (checks time systems).

    A strip that was corrected before (it has ``intensity_original``) is corrected from its
    original intensity, never twice. ``xyz`` replaces the strip's coordinates (e.g. calibrated).
    """
    t = strip.require_time()
    if hasattr(trajectory, "check_covers"):
        trajectory.check_covers(t, f"points of {strip.name or 'the strip'}", time_system=strip.time_system)
    inten = strip.dims.get("intensity_original", strip.dims.get("intensity"))
    if inten is None:
        raise InputError(f"{strip.name or 'the point cloud'} has no Intensity dimension to correct")
    return correct_intensity(strip.xyz if xyz is None else xyz, t, inten, trajectory, check_time=False, progress=progress,
                             cancel=cancel, **options)


def correct_by_source(strip, trajectory, progress=None, cancel=None, **options) -> IntensityResult:
    """:func:`correct_strip` flight line by flight line (``point_source_id``), results in input order.

    Normals are fitted within each flight line only: before calibration, overlapping strips
    disagree by decimetres, and a plane fitted across them would tilt.
    """
    psid = strip.dims.get("point_source_id")
    ids = np.unique(psid) if psid is not None else np.array([])
    if ids.size <= 1:
        return correct_strip(strip, trajectory, progress=progress, cancel=cancel, **options)
    n = strip.n
    parts = []
    for k, sid in enumerate(ids):
        idx = np.flatnonzero(psid == sid)
        sub = strip.subset(idx)
        sub.name = f"{strip.name or 'points'} (point source {int(sid)})"
        parts.append((idx, correct_strip(sub, trajectory, cancel=cancel, **options)))
        if progress is not None:
            progress((k + 1) / ids.size, f"point source {int(sid)}")
    first = parts[0][1]

    def gather(name, dtype, fill=0):
        out = np.full(n, fill, dtype=dtype)
        for idx, r in parts:
            out[idx] = getattr(r, name)
        return out

    normals = np.full((n, 3), np.nan)
    for idx, r in parts:
        normals[idx] = r.normals
    scale = min(r.u16_scale for _, r in parts)
    corrected = gather("corrected", np.float32)
    u16 = to_u16(corrected, scale)
    return IntensityResult(
        corrected=corrected, intensity_u16=u16, range=gather("range", float),
        cos_incidence=gather("cos_incidence", float, np.nan), flags=gather("flags", np.uint8),
        n_clipped=sum(r.n_clipped for _, r in parts), n_no_normal=sum(r.n_no_normal for _, r in parts),
        normals=normals, reference_range=first.reference_range, extinction=first.extinction,
        u16_scale=scale, normal_cell=float(np.mean([r.normal_cell for _, r in parts])),
        options=dict(first.options, flight_lines=int(ids.size)))


def write_corrected_strip(path, strip, result: IntensityResult, xyz=None, diagnostics: bool = False) -> Path:
    """Write ``strip`` with the corrected Intensity and the extra dimensions above (atomic).

    ``xyz`` replaces the coordinates (e.g. the calibrated ones the correction used);
    ``diagnostics`` adds the unrounded value, the incidence angle and the range.
    """
    from ..io.las import write_las

    orig = strip.dims.get("intensity_original", strip.dims.get("intensity"))
    make = {     # only the dimensions written are computed
        "intensity_corrected": lambda: result.corrected.astype(np.float32),
        "intensity_original": lambda: np.asarray(orig).astype(np.uint16),
        "incidence_angle": lambda: np.degrees(result.incidence).astype(np.float32),
        "range_m": lambda: result.range.astype(np.float32),
        "radiometric_flags": lambda: result.flags.astype(np.uint8),
    }
    extra = {k: make[k]() for k in output_dims(diagnostics, result.u16_scale)}
    return write_las(path, strip, xyz=xyz, dims={"intensity": result.intensity_u16}, extra_dims=extra)
