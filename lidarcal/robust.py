"""Robust statistics shared by the engine: the MAD scale and Tukey biweights.

Used by the ICPatch strip-pair transforms (:mod:`lidarcal.quality.icpatch`) and the same
definitions as the calibration's down-weighting of point-patch pairs on vegetation or changed
ground (docs/conventions.md Section 3).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

__all__ = ["MAD_TO_SIGMA", "TUKEY_C", "robust_scale", "tukey_weights"]

#: 1 / Phi^-1(3/4): the MAD of a normal distribution times this is its standard deviation
MAD_TO_SIGMA = 1.4826
#: Tukey biweight tuning constant (95 % efficiency at the normal distribution)
TUKEY_C = 4.685


def robust_scale(residual) -> float:
    """``1.4826 * median(|r - median(r)|)``: a standard deviation that outliers do not inflate
    (NaN for no data)."""
    r = np.asarray(residual, float)
    if r.size == 0:
        return float("nan")
    return float(MAD_TO_SIGMA * np.median(np.abs(r - np.median(r))))


def tukey_weights(residual, scale: float, c: float = TUKEY_C, min_scale: Optional[float] = None) -> np.ndarray:
    """Tukey biweight ``(1 - (r / (c s))^2)^2``, 0 beyond ``c s``.

    ``min_scale``: a scale below it (including 0) is raised to it. Without ``min_scale`` a scale
    that is not a positive finite number gives weights of one (no down-weighting).
    """
    r = np.asarray(residual, float)
    if min_scale is not None:
        scale = max(float(scale), float(min_scale))
    elif not np.isfinite(scale) or scale <= 0:
        return np.ones_like(r)
    u = r / (c * scale)
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
