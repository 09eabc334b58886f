"""Geometry helpers of the frame-scanner model: the omega-phi-kappa matrix with its analytic
derivatives (NGA Eq. 48-49) and the ARDC refraction constant with its derivatives (NGA Eq. 5).

``opk_and_derivatives(omega, phi, kappa)`` returns ``M = M_kappa M_phi M_omega`` (ground ->
sensor, NGA Eq. 48) and ``dM/domega, dM/dphi, dM/dkappa``, from the one rotation module,
:mod:`lidarcal.sensor.rotations` (docs/conventions.md Section 4).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..sensor.rotations import opk_matrix, opk_matrix_derivatives

__all__ = ["opk_and_derivatives", "ardc_k"]


def opk_and_derivatives(omega: float, phi: float, kappa: float):
    """NGA Eq. 48: ``M = M_kappa @ M_phi @ M_omega`` and its three partial derivatives.

    ``M`` maps ground-frame components to sensor-frame components (``a = k M A``, NGA Eq. 46).
    Returns ``(M, dM_domega, dM_dphi, dM_dkappa)``, each (3, 3): :func:`opk_matrix` and
    :func:`opk_matrix_derivatives` of :mod:`lidarcal.sensor.rotations`.
    """
    w, p, k = float(omega), float(phi), float(kappa)
    return (opk_matrix(w, p, k), *opk_matrix_derivatives(w, p, k))


def ardc_k(sensor_height_m, ground_height_m):
    """NGA Eq. 5 (ARDC model): refraction constant ``K`` (radians) and its height derivatives.

    ``K = 2410 H / (H^2 - 6 H + 250) - 2410 h / (h^2 - 6 h + 250) * (h / H)`` micro-radians
    with the flying height ``H`` and the object height ``h`` in kilometres above MSL. Inputs
    here are metres; returns ``(K, dK/dH, dK/dh)`` in rad, rad/m, rad/m (arrays broadcast).
    The angular displacement of a ray at ``alpha`` from the vertical is ``K tan(alpha)``
    (NGA Eq. 4).
    """
    H = np.asarray(sensor_height_m, dtype=float) / 1000.0
    h = np.asarray(ground_height_m, dtype=float) / 1000.0
    if np.any(~np.isfinite(H)) or np.any(H <= 0.0):
        raise InputError("atmospheric refraction (NGA Eq. 5) needs a sensor height above mean sea "
                         "level (> 0 m); check the sensor Z or switch refraction off")
    if np.any(~np.isfinite(h)):
        raise InputError("atmospheric refraction (NGA Eq. 5) got a non-finite ground height; "
                         "check the heights/ranges passed in")
    dH = H * H - 6.0 * H + 250.0          # > 0 for every H (discriminant 36 - 1000 < 0)
    dh = h * h - 6.0 * h + 250.0
    k = 2410.0 * H / dH - 2410.0 * h * h / (dh * H)
    dk_dH = 2410.0 * (250.0 - H * H) / (dH * dH) + 2410.0 * h * h / (dh * H * H)
    dk_dh = -(2410.0 / H) * (500.0 * h - 6.0 * h * h) / (dh * dh)
    # micro-radians per km -> radians per metre
    return k * 1e-6, dk_dH * 1e-9, dk_dh * 1e-9


def collinearity_projection(u, f):
    """Image coordinates of camera-frame vectors ``u`` (N, 3) by the collinearity equations
    (NGA Eq. 46-47: x' = -f u1/u3, y' = -f u2/u3) and their Jacobian d(x', y')/du (N, 2, 3)."""
    u = np.asarray(u, float)
    u3 = u[:, 2]
    xp, yp = -f * u[:, 0] / u3, -f * u[:, 1] / u3
    Du = np.zeros((u.shape[0], 2, 3))
    Du[:, 0, 0] = -f / u3
    Du[:, 0, 2] = f * u[:, 0] / u3 ** 2
    Du[:, 1, 1] = -f / u3
    Du[:, 1, 2] = f * u[:, 1] / u3 ** 2
    return xp, yp, Du
