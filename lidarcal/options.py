"""One validation layer for the physical and numeric options of every adapter.

The CLI, the PDAL stages (``pdalargs``) and the Processing algorithms (parameters) pass the
options they were given to :func:`validate` (or build one of the typed dataclasses below,
which call it): every number must be finite and inside its physical range, e.g.

- relative humidity 0-100 %, temperature above absolute zero (-273.15 C), pressure > 0 kPa,
  visibility > 0 km, wavelength > 0 um (the atmosphere model, docs/radiometry.md);
- positive sigmas, steps, resolutions, windows, widths, distances, time windows ``dt``;
- iteration counts >= 1, seeds >= 0, probabilities in (0, 1).

Rules are keyed by the engine's keyword names (``humidity_pct``, ``max_distance``, ...);
:data:`ALIASES` maps the CLI flags, pdalargs keys and Processing parameter names that differ.
A violation raises :class:`lidarcal.errors.InputError` naming the option, the value, the range
and what to do (docs/inputs-outputs.md, "Options").
"""
from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass
from typing import Mapping, Optional

from .errors import InputError


@dataclass(frozen=True)
class Rule:
    """Bounds of one option: ``lo``/``hi`` with ``lo_open``/``hi_open``; ``integer``; ``unit``."""

    lo: Optional[float] = None
    hi: Optional[float] = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    unit: str = ""
    what: str = ""

    def describe(self) -> str:
        if self.lo is not None and self.hi is not None:
            a = "(" if self.lo_open else "["
            b = ")" if self.hi_open else "]"
            return f"in {a}{self.lo:g}, {self.hi:g}{b}{(' ' + self.unit) if self.unit else ''}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}{(' ' + self.unit) if self.unit else ''}"
        if self.hi is not None:
            return f"{'<' if self.hi_open else '<='} {self.hi:g}{(' ' + self.unit) if self.unit else ''}"
        return "a finite number"

    def check(self, name: str, value):
        """Return ``value`` (a number, or a tuple/list of numbers) or raise :class:`InputError`."""
        if isinstance(value, (list, tuple)):
            return type(value)(self.check(name, v) for v in value)
        if isinstance(value, bool) or not isinstance(value, (numbers.Real, str)):
            raise InputError(f"{name} must be a number{(' (' + self.what + ')') if self.what else ''}, "
                             f"got {value!r}")
        try:
            x = float(value)
        except (TypeError, ValueError):
            raise InputError(f"{name} must be a number, got {value!r}") from None
        if not math.isfinite(x):
            want = "a finite number" if self.lo is None and self.hi is None else f"a value {self.describe()}"
            raise InputError(f"{name} = {value!r} is not a finite number; give {want}")
        if self.integer and x != int(x):
            raise InputError(f"{name} must be a whole number, got {value!r}")
        bad = ((self.lo is not None and (x < self.lo or (self.lo_open and x == self.lo)))
               or (self.hi is not None and (x > self.hi or (self.hi_open and x == self.hi))))
        if bad:
            extra = f" ({self.what})" if self.what else ""
            raise InputError(f"{name} = {value!r} is out of range{extra}: give a value {self.describe()}")
        if isinstance(value, str):
            return int(x) if self.integer else x
        return value


def _pos(unit="", what=""):
    return Rule(lo=0.0, lo_open=True, unit=unit, what=what)


def _nonneg(unit="", what=""):
    return Rule(lo=0.0, unit=unit, what=what)


def _count(lo=1, what=""):
    return Rule(lo=lo, integer=True, what=what)


FINITE = Rule()

#: engine keyword -> rule (shared by calibrate, radiometry, raster, quality, geometry, tpu, simulate)
RULES = {
    # atmosphere and radiometry (Habib Eq. 35-36; docs/radiometry.md)
    "humidity_pct": Rule(0.0, 100.0, unit="%", what="relative humidity"),
    "temperature_c": Rule(lo=-273.15, lo_open=True, unit="deg C", what="above absolute zero"),
    "pressure_kpa": _pos("kPa", "air pressure"),
    "visibility_km": _pos("km", "meteorological visibility"),
    "wavelength_um": _pos("um", "laser wavelength"),
    "reference_range": _pos("m"),
    "range_exponent": FINITE,
    "max_incidence_deg": Rule(0.0, 90.0, lo_open=True, hi_open=True, unit="deg"),
    "prf": _pos("Hz"),
    "prf_reference": _pos("Hz"),
    "normal_cell": _pos("m"),
    # trajectory geometry and calibration (Habib 2.3; lidarcal.calibration.DEFAULTS)
    "dt": _pos("s", "half-width of the local trajectory line"),
    "max_distance": _pos("m"),
    "max_edge": _pos("m"),
    "k_plane": _count(3),
    "max_roughness": _pos("m"),
    "tilt_snr": _nonneg(),
    "tile_size": _pos("m"),
    "max_tiles_per_pair": _count(1),
    "tin_points": _count(3),
    "max_points_per_pair": _count(1),
    "min_overlap": Rule(0.0, 1.0, unit="(share of the smaller footprint)"),
    "min_pairs": _count(1),
    "iterations": _count(1, "at least one Gauss-Newton iteration"),
    "tol": _pos(),
    "cluster_seconds": _pos("s"),
    "sigma_control": _pos("m"),
    "workers": _count(1),
    "chunk_size": _count(1, "at least one point per chunk"),
    "seed": _count(0, "a non-negative integer"),
    "min_visibility": _nonneg(),
    "max_condition": _pos(),
    "min_beta_spread_deg": _nonneg("deg"),
    "corr_warn": Rule(0.0, 1.0),
    "nuisance_seconds": _nonneg("s"),
    "position_tau_s": _pos("s"),
    "attitude_tau_s": _pos("s"),
    "attitude_sigma_deg": _pos("deg"),
    "position_sigma_m": _nonneg("m"),
    "vertical_sigma_m": _nonneg("m"),
    # rasters (writers.gdal conventions; docs/pdal.md)
    "resolution": _pos("m", "cell size"),
    "fill": _count(0, "cells"),
    "radius": _pos("m"),
    "ground_window": _pos("m"),
    "window_m": _pos("m"),
    "nodata": FINITE,
    # quality (Habib Tables 3-4)
    "max_points": _count(1),
    "profile_width": _pos("m"),
    "n_profiles": _count(1),
    # tpu / covariance sets (NGA.SIG.0004 Appendix A)
    "rel_step": _pos(what="relative sigma step"),
    "set_precision": _pos(),
    # classification
    "reject_probability": Rule(0.0, 1.0, lo_open=True, hi_open=True, what="a probability"),
    "prior": _pos(),
    # any a-priori standard deviation (tpu --uncertainty entries, NGA.SIG.0004 Appendix A)
    "sigma": _nonneg(what="a standard deviation"),
    # GNSS/INS error model of the CLI (docs/calibration.md)
    "gnss_tau_s": _pos("s"),
    "ins_tau_s": _pos("s"),
}

#: other spellings (CLI dests, pdalargs keys, Processing parameter names in lower case) -> rule key
ALIASES = {
    "humidity": "humidity_pct", "temperature": "temperature_c", "pressure": "pressure_kpa",
    "visibility": "visibility_km", "wavelength": "wavelength_um", "max_incidence": "max_incidence_deg",
    "set_step": "rel_step", "reject": "reject_probability", "gnss_tau": "gnss_tau_s",
    "ins_tau": "ins_tau_s", "cell": "resolution", "window": "fill",
    "ref_range": "reference_range", "exponent": "range_exponent",
}


def rule_for(name: str) -> Optional[Rule]:
    key = str(name).lower().lstrip("-").replace("-", "_")
    return RULES.get(key) or RULES.get(ALIASES.get(key, ""))


def validate(options: Mapping, prefix: str = "", skip_none: bool = True) -> dict:
    """Check every option of ``options`` that has a rule; return a copy (numbers from text
    converted). ``prefix`` goes before the name in messages (``--`` for CLI flags, or
    ``pdalargs `` for a stage). Options without a rule pass unchanged."""
    out = dict(options)
    for k, v in options.items():
        rule = rule_for(k)
        if rule is None or (v is None and skip_none):
            continue
        name = f"{prefix}{k.replace('_', '-') if prefix == '--' else k}"
        out[k] = rule.check(name, v)
    return out


def check(name: str, value, rule_key: Optional[str] = None, prefix: str = ""):
    """Check one value with the rule of ``rule_key`` (default ``name``)."""
    rule = rule_for(rule_key or name)
    if rule is None or value is None:
        return value
    return rule.check(f"{prefix}{name}", value)


# -- typed option groups ---------------------------------------------------------------------
class _Validated:
    _prefix = ""

    def __post_init__(self):
        for k, v in validate(asdict(self), prefix=self._prefix).items():
            object.__setattr__(self, k, v)

    def as_kwargs(self) -> dict:
        """The options as engine keyword arguments (None left out)."""
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass(frozen=True)
class AtmosphereOptions(_Validated):
    """Atmospheric attenuation inputs (docs/radiometry.md; :mod:`lidarcal.atmosphere`)."""

    visibility_km: float = 23.0
    wavelength_um: float = 1.064
    temperature_c: float = 15.0
    pressure_kpa: float = 101.325
    humidity_pct: float = 40.0


@dataclass(frozen=True)
class IntensityOptions(AtmosphereOptions):
    """Options of :func:`lidarcal.radiometry.correct_by_source` (Habib Eq. 35-36): the
    atmosphere's and the range, incidence and pulse-rate normalisation's."""

    reference_range: Optional[float] = None
    range_exponent: float = 2.0
    max_incidence_deg: float = 80.0
    prf: Optional[float] = None
    prf_reference: Optional[float] = None
    normal_cell: Optional[float] = None


@dataclass(frozen=True)
class RasterOptions(_Validated):
    """Grid options of ``lidarcal raster`` (writers.gdal conventions)."""

    resolution: float = 1.0
    fill: int = 2
    radius: Optional[float] = None
    ground_window: float = 25.0
    nodata: float = -9999.0


@dataclass(frozen=True)
class QualityOptions(_Validated):
    """Options of ``lidarcal quality`` (ICPatch, profiles)."""

    min_overlap: float = 0.05
    max_distance: float = 1.5
    max_points: int = 20000
    profile_width: float = 2.0
    n_profiles: int = 3


def calibration_options(options: Mapping, prefix: str = "") -> dict:
    """Check calibration engine options (``--option``, pdalargs, Processing) against
    ``lidarcal.calibration.DEFAULTS``: unknown keys are refused, numbers range-checked."""
    from .calibration import DEFAULTS

    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        raise InputError(f"unknown calibration option(s) {', '.join(unknown)}; known: "
                         f"{', '.join(sorted(DEFAULTS))} (docs/calibration.md)")
    return validate(options, prefix=prefix)


def check_parameter_numbers(numbers: Mapping) -> None:
    """Processing parameters: name -> (value, default). Every value must be finite; a value other
    than its default is range-checked with the rule of its (lower-case) name."""
    for name, (value, default) in numbers.items():
        if value is None:
            continue
        FINITE.check(name, value)
        if default is not None and value == default:
            continue
        rule = rule_for(name)
        if rule is not None:
            rule.check(name, value)
