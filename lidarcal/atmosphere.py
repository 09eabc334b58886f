"""Atmospheric extinction and two-way transmission of a laser pulse (docs/conventions.md Section 5).

``eta_atm(R) = exp(-2 a R)`` for a two-way path of range ``R`` (Habib Eq. 35-36), with the
extinction coefficient ``a`` from the meteorological visibility by the Kruse/Kim relation
(``a = 3.912 / V * (lambda / 0.55 um) ** -q``, ``V`` the visibility at which contrast falls to
2 %). Decision where the spec is silent: temperature, pressure and relative humidity scale the
molecular (Rayleigh) part, ``a_R = a_R0 (lambda/0.55)^-4 (P/P0) (T0/T)``, and the aerosol part is
enhanced by humidity above 40 % by the growth factor ``(1 - RH)^-0.25`` normalised to RH = 40 %
(a common hygroscopic growth law). At 1.064 um and 23 km visibility this gives
a ~ 0.08 /km, close to published clear-air values.
"""
from __future__ import annotations

import numpy as np

RAYLEIGH_055 = 1.16e-5  # molecular extinction at 0.55 um, 1013.25 hPa, 15 C, per metre


def kim_q(visibility_km: float) -> float:
    """Size-distribution exponent q of Kim et al. (2001) for a visibility in km."""
    v = float(visibility_km)
    if v > 50:
        return 1.6
    if v > 6:
        return 1.3
    if v > 1:
        return 0.16 * v + 0.34
    if v > 0.5:
        return v - 0.5
    return 0.0


def extinction_coefficient(visibility_km: float = 23.0, wavelength_um: float = 1.064,
                           temperature_c: float = 15.0, pressure_kpa: float = 101.325,
                           humidity_pct: float = 40.0) -> float:
    """Extinction coefficient ``a`` in 1/m for the flight's atmosphere."""
    if visibility_km <= 0:
        raise ValueError("visibility must be positive (km)")
    if wavelength_um <= 0:
        raise ValueError("wavelength must be positive (micrometres)")
    q = kim_q(visibility_km)
    aerosol = 3.912 / (visibility_km * 1000.0) * (wavelength_um / 0.55) ** (-q)
    rh = min(max(humidity_pct, 0.0), 99.0) / 100.0
    if rh > 0.4:
        aerosol *= ((1.0 - rh) / 0.6) ** -0.25
    t_k = temperature_c + 273.15
    rayleigh = RAYLEIGH_055 * (wavelength_um / 0.55) ** -4 * (pressure_kpa / 101.325) * (288.15 / t_k)
    return aerosol + rayleigh


def transmission(range_m, extinction: float):
    """Two-way transmission ``exp(-2 a R)`` (Habib Eq. 35-36) for ranges in metres."""
    return np.exp(-2.0 * extinction * np.asarray(range_m, float))
