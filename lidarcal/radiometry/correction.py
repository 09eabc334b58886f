"""Range, incidence and atmosphere normalisation of LiDAR intensity (Habib Section 3, Eq. 35-36;
docs/conventions.md Section 5).

For an extended Lambertian target the radar equation (Habib Eq. 35 with Eq. 36) reduces to
``P_r ~ P_t rho cos(theta) eta_atm(R) / R^2``, so the corrected value is

    I_corr = I * (R / R_ref)^e / cos(theta) * eta_atm(R_ref) / eta_atm(R) * (P_t,ref / P_t)

with ``e`` = 2 by default, ``eta_atm(R) = exp(-2 a R)`` (:mod:`lidarcal.atmosphere`).

Decisions where the spec is silent:
- ``R`` is the distance from the trajectory position interpolated at the point's GPS time to
  the point (the lever arm, centimetres, is neglected); ``R_ref`` defaults to the median range.
- ``theta`` is the angle between the laser direction and the local surface normal of
  :func:`lidarcal.radiometry.normals.grid_normals`; it is clipped at ``max_incidence_deg``
  (default 80 degrees, where 1/cos is 5.8) and the clipped points are flagged and counted.
  Points without a normal keep a range/atmosphere-only correction and are flagged.
- Transmitted power: constant by default. With ``prf`` (Hz, scalar or per point) the pulse
  power is taken inversely proportional to the PRF (constant average laser power), so
  ``P_t,ref / P_t = PRF / PRF_ref`` with ``PRF_ref`` the median PRF unless given.
- ``intensity_u16`` = round(I_corr * scale) clipped to 0..65535, with ``scale`` = 1 unless the
  99.99th percentile of I_corr exceeds 65535 (then that percentile maps to 65535); the
  exact value stays in the float ``corrected`` array.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .. import atmosphere
from ..arrays import blocks
from ..errors import InputError
from ..progress import check, tick
from .normals import grid_normals

log = logging.getLogger(__name__)

DEFAULT_REFERENCE_RANGE = 1000.0   # m

FLAG_NO_NORMAL = 1     # no surface normal: range/atmosphere-only correction
FLAG_CLIPPED = 2       # incidence beyond max_incidence_deg: clipped there


@dataclass
class IntensityResult:
    """Output of :func:`correct_intensity` (arrays are per point, input order)."""

    corrected: np.ndarray            # float32 corrected intensity
    intensity_u16: np.ndarray        # uint16 rescaled corrected intensity
    range: np.ndarray                # m, sensor to point
    cos_incidence: np.ndarray        # cos of the incidence angle (<= 1), NaN where no normal
    flags: np.ndarray                # uint8 bit set: 1 no normal, 2 clipped incidence
    n_clipped: int
    n_no_normal: int
    normals: Optional[np.ndarray] = None
    reference_range: float = float("nan")
    extinction: float = 0.0          # 1/m
    u16_scale: float = 1.0
    normal_cell: float = float("nan")
    options: dict = field(default_factory=dict)

    @property
    def incidence(self) -> np.ndarray:
        """Incidence angle (rad), NaN where no normal; computed when first asked for (only the
        diagnostic dimensions and the evaluation use it; the arccos took 5 of the 36 ms that the
        correction of a 500,000-point chunk took)."""
        if getattr(self, "_incidence", None) is None:
            self._incidence = np.arccos(self.cos_incidence)
        return self._incidence

    @property
    def slope(self) -> np.ndarray:
        """Surface slope (rad) from the normals, NaN where none."""
        if self.normals is None:
            return np.full(self.range.shape, np.nan)
        return np.arccos(np.clip(np.abs(self.normals[:, 2]), 0.0, 1.0))

    def summary(self) -> dict:
        return {
            "points": int(self.range.size),
            "reference_range_m": float(self.reference_range),
            "extinction_per_km": float(self.extinction * 1000.0),
            "n_clipped": int(self.n_clipped),
            "n_no_normal": int(self.n_no_normal),
            "u16_scale": float(self.u16_scale),
            "normal_cell_m": float(self.normal_cell),
            **self.options,
        }


def _as_points(xyz, gps_time, intensity):
    xyz = np.asarray(xyz, float)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] == 0:
        raise InputError("points must be a non-empty (N, 3) array; the cloud is empty or malformed")
    if gps_time is None:
        raise InputError("the points have no GPS time (LAS point format 0 or 2?); the range to the sensor "
                         "needs it: use a point format with GPS time (1, 3, 6, 7, 8)")
    t = np.asarray(gps_time, float).ravel()
    inten = np.asarray(intensity, float).ravel()
    n = xyz.shape[0]
    if t.size != n or inten.size != n:
        raise InputError(f"{n} points but {t.size} GPS times and {inten.size} intensities; give one of each per point")
    if not np.all(np.isfinite(t)):
        raise InputError("some GPS times are not finite; repair the point times")
    return xyz, t, inten


_BLOCK = 65_536    # points a block of the point-wise arithmetic (lidarcal.arrays.blocks)


def _dot3(u, v, out, tmp):
    """Row-wise dot products of (m, 3) arrays, ``(u0 v0 + u1 v1) + u2 v2``, into ``out``: column by
    column (three times faster than ``np.einsum("ij,ij->i")`` on a block of 65,536 rows)."""
    np.multiply(u[:, 0], v[:, 0], out=out)
    for j in (1, 2):
        np.multiply(u[:, j], v[:, j], out=tmp)
        out += tmp
    return out


def _subtract_rows(u, v, out):
    """``np.subtract(u, v, out=out)`` of (m, 3) arrays; column by column when each column of ``u``
    is contiguous (a block of rows of a column-major array: numpy runs a mixed-layout subtraction
    at a quarter of the speed)."""
    if u.shape[0] > 1 and u.strides[0] == u.itemsize:
        for j in range(3):
            np.subtract(u[:, j], v[:, j], out=out[:, j])
    else:
        np.subtract(u, v, out=out)


def to_u16(corrected: np.ndarray, scale: float) -> np.ndarray:
    """``clip(rint(corrected * scale), 0, 65535)`` as uint16 (the corrected Intensity, Habib
    Eq. 36 rescaled to LAS), the products in float64, in cache-sized blocks: the numbers of the
    whole-array expression (tested)."""
    out = np.empty(corrected.shape[0], np.uint16)
    buf = np.empty(min(corrected.shape[0], _BLOCK))
    for a, b in blocks(corrected.shape[0], _BLOCK):
        v = buf[:b - a]
        v[:] = corrected[a:b]
        if scale != 1.0:
            v *= scale
        np.rint(v, out=v)
        np.maximum(v, 0.0, out=v)
        np.minimum(v, 65535.0, out=v)
        out[a:b] = v
    return out


def correct_intensity(xyz, gps_time, intensity, trajectory, *, visibility_km: float = 23.0,
                      wavelength_um: float = 1.064, temperature_c: float = 15.0,
                      pressure_kpa: float = 101.325, humidity_pct: float = 40.0,
                      extinction: Optional[float] = None, reference_range: float = DEFAULT_REFERENCE_RANGE,
                      range_exponent: float = 2.0, max_incidence_deg: float = 80.0,
                      normals=None, normal_cell: Optional[float] = None,
                      prf=None, prf_reference: Optional[float] = None,
                      u16_scale: Optional[float] = None, check_time: bool = True,
                      progress=None, cancel=None) -> IntensityResult:
    """Range-, incidence- and atmosphere-normalised intensity (Habib Eq. 35-36, docs/conventions.md Section 5).

    ``trajectory`` is a :class:`lidarcal.trajectory.Trajectory` in the cloud's CRS (anything
    with ``.position(t)`` and optionally ``.check_covers(t, what)``). ``normals`` (N, 3) may be
    given (e.g. from a TIN); otherwise they come from :func:`grid_normals`. ``extinction`` (1/m)
    overrides the value computed from visibility, wavelength, temperature, pressure, humidity.
    """
    xyz, t, inten = _as_points(xyz, gps_time, intensity)
    n = xyz.shape[0]
    if not range_exponent > 0:
        raise InputError(f"range exponent must be positive (2 for extended targets), got {range_exponent}")
    if not 0 < max_incidence_deg < 90:
        raise InputError(f"max incidence must be between 0 and 90 degrees, got {max_incidence_deg}")
    if check_time and hasattr(trajectory, "check_covers"):
        trajectory.check_covers(t, "points")
    tick(progress, 0.05, "ranges")
    # point by point, in blocks that stay in the processor's cache (the same numbers as whole arrays)
    vec = np.empty((n, 3))
    rng = np.empty(n)
    tmp = np.empty(min(n, _BLOCK))
    for a, b in blocks(n, _BLOCK):
        _subtract_rows(xyz[a:b], trajectory.position(t[a:b]), vec[a:b])
        _dot3(vec[a:b], vec[a:b], rng[a:b], tmp[:b - a])
        np.sqrt(rng[a:b], out=rng[a:b])
        if np.any(rng[a:b] <= 0) or not np.all(np.isfinite(rng[a:b])):
            raise InputError("some points coincide with the trajectory or have no valid range; "
                             "check that the trajectory and the points use the same CRS")
    check(cancel)

    tick(progress, 0.15, "normals")
    cell = float("nan")
    if normals is None:
        normals, cell = grid_normals(xyz, cell=normal_cell)
    else:
        normals = np.asarray(normals, float)
        if normals.shape != (n, 3):
            raise InputError(f"normals must be (N, 3) for {n} points, got {normals.shape}")
    check(cancel)
    tick(progress, 0.7, "incidence")

    if extinction is None:
        try:
            extinction = atmosphere.extinction_coefficient(visibility_km, wavelength_um, temperature_c,
                                                           pressure_kpa, humidity_pct)
        except ValueError as exc:
            raise InputError(f"atmosphere: {exc}") from None
    extinction = float(extinction)
    if reference_range is None:
        reference_range = DEFAULT_REFERENCE_RANGE
    if not reference_range > 0:
        raise InputError(f"reference range must be positive (m), got {reference_range}")
    prf_arr = ref = None
    if prf is not None:
        prf_arr = np.broadcast_to(np.asarray(prf, float), (n,))
        if np.any(prf_arr <= 0):
            raise InputError("pulse repetition frequency must be positive (Hz)")
        ref = float(np.median(prf_arr)) if prf_reference is None else float(prf_reference)
    cos_min = math.cos(math.radians(max_incidence_deg))
    cos_inc = np.empty(n)
    corrected = np.empty(n, np.float32)
    has_normal = np.empty(n, bool)
    clipped = np.empty(n, bool)
    for a, b in blocks(n, _BLOCK):
        cos_t = cos_inc[a:b]
        _dot3(vec[a:b], normals[a:b], cos_t, tmp[:b - a])
        np.abs(cos_t, out=cos_t)                                             # NaN where no normal
        cos_t /= rng[a:b]
        np.isfinite(cos_t, out=has_normal[a:b])
        np.minimum(cos_t, 1.0, out=cos_t)                                    # NaN stays NaN
        np.logical_and(has_normal[a:b], cos_t < cos_min, out=clipped[a:b])
        cos_used = np.where(has_normal[a:b], np.maximum(cos_t, cos_min), 1.0)
        ratio = rng[a:b] / reference_range
        factor = ratio * ratio if range_exponent == 2.0 else ratio ** range_exponent
        factor /= cos_used
        # eta(R_ref) / eta(R) = exp(-2 a R_ref) / exp(-2 a R)
        if extinction != 0.0:
            factor *= np.exp(2.0 * extinction * (rng[a:b] - reference_range))
        if prf_arr is not None:
            factor *= prf_arr[a:b] / ref
        corrected[a:b] = inten[a:b] * factor

    if u16_scale is None:
        top = float(np.quantile(corrected, 0.9999)) if n else 0.0
        u16_scale = 1.0 if top <= 65535 else 65535.0 / top
    u16 = to_u16(corrected, u16_scale)

    # the flag bits without a fancy-indexed pass each (the same bytes)
    flags = np.logical_not(has_normal).view(np.uint8) * np.uint8(FLAG_NO_NORMAL)
    flags |= clipped.view(np.uint8) * np.uint8(FLAG_CLIPPED)
    n_clipped = int(clipped.sum())
    n_no = int((~has_normal).sum())
    if n_clipped:
        log.info("intensity: %d of %d points beyond %.0f deg incidence were clipped", n_clipped, n, max_incidence_deg)
    if n_no:
        log.info("intensity: %d of %d points had no surface normal (range-only correction)", n_no, n)
    tick(progress, 1.0, "intensity corrected")
    return IntensityResult(
        corrected=corrected, intensity_u16=u16, range=rng, cos_incidence=cos_inc, flags=flags,
        n_clipped=n_clipped, n_no_normal=n_no, normals=normals, reference_range=float(reference_range),
        extinction=extinction, u16_scale=float(u16_scale), normal_cell=cell,
        options={"range_exponent": float(range_exponent), "max_incidence_deg": float(max_incidence_deg),
                 "visibility_km": visibility_km, "wavelength_um": wavelength_um,
                 "temperature_c": temperature_c, "pressure_kpa": pressure_kpa, "humidity_pct": humidity_pct,
                 "prf_normalised": prf is not None})
