"""``CalibrationResult``: the outcome of :func:`lidarcal.calibration.calibrate` and the
``calibration.json`` schema (docs/calibration.md, README *calibration.json*)."""
from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from .. import __version__
from ..adjustment import correlation
from ..biasmodel import ANGLE_PARAMS, ARCSEC, PARAM_NAMES, PARAM_UNITS
from ..errors import InputError
from ..io.atomic import atomic_write_json

M = len(PARAM_NAMES)


@dataclass
class CalibrationResult:
    """The outcome of :func:`calibrate`; ``save``/``load`` as ``calibration.json``.

    ``delta`` (8,) in docs/conventions.md Section 2 order and units; ``covariance`` (8, 8) honest
    (cluster-robust, zeros for fixed parameters); ``covariance_formal`` = sigma0^2 N^-1;
    ``status`` name -> 'estimated' | 'fixed'; ``reasons`` name -> why fixed.
    """

    delta: np.ndarray
    covariance: np.ndarray
    covariance_formal: np.ndarray = None
    status: Dict[str, str] = field(default_factory=dict)
    reasons: Dict[str, str] = field(default_factory=dict)
    sigma0: float = float("nan")
    q: int = 0
    m: int = 0
    iterations: int = 0
    converged: bool = False
    pairs: List[dict] = field(default_factory=list)
    control: Optional[dict] = None
    estimability: dict = field(default_factory=dict)
    warnings: List[str] = field(default_factory=list)
    options: dict = field(default_factory=dict)
    inputs: dict = field(default_factory=dict)
    history: List[List[float]] = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    version: str = __version__
    trajectory_errors: List[dict] = field(default_factory=list)

    def __post_init__(self):
        self.delta = np.asarray(self.delta, float).reshape(M)
        self.covariance = np.asarray(self.covariance, float).reshape(M, M)
        if self.covariance_formal is None:
            self.covariance_formal = self.covariance.copy()
        self.covariance_formal = np.asarray(self.covariance_formal, float).reshape(M, M)
        for name in PARAM_NAMES:
            self.status.setdefault(name, "fixed")

    @property
    def sigmas(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    @property
    def solved(self) -> List[str]:
        return [n for n in PARAM_NAMES if self.status.get(n) == "estimated"]

    @property
    def correlation(self) -> np.ndarray:
        """Correlations of the solved parameters (in ``solved`` order)."""
        idx = [PARAM_NAMES.index(n) for n in self.solved]
        return correlation(self.covariance)[np.ix_(idx, idx)]

    def value(self, name: str) -> float:
        return float(self.delta[PARAM_NAMES.index(name)])

    def to_dict(self) -> dict:
        sig = self.sigmas
        sig_f = np.sqrt(np.clip(np.diag(self.covariance_formal), 0, None))
        params = {}
        for j, name in enumerate(PARAM_NAMES):
            params[name] = {"value": float(self.delta[j]), "sigma": float(sig[j]),
                            "sigma_formal": float(sig_f[j]), "status": self.status[name],
                            "unit": PARAM_UNITS[j]}
            if name in ANGLE_PARAMS:
                params[name]["value_arcsec"] = float(self.delta[j] / ARCSEC)
                params[name]["sigma_arcsec"] = float(sig[j] / ARCSEC)
            if self.status[name] != "estimated":
                params[name]["reason"] = self.reasons.get(name, "held fixed")
        return {
            "software": "lidarcal", "version": self.version, "kind": "calibration",
            "model": ("NGA Eq. 3 full-attitude partials with Habib et al. 2011 (Eq. 25, 26, 28)"
                      if (self.estimability or {}).get("bias_model", {}).get("kind") == "full-attitude"
                      else "Habib et al. 2011 quasi-rigorous (Eq. 8, 25, 26, 28)"),
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "parameters": params,
            "parameter_order": list(PARAM_NAMES),
            "correlation": {"names": self.solved, "matrix": self.correlation.tolist()},
            "covariance": self.covariance.tolist(),
            "covariance_formal": self.covariance_formal.tolist(),
            "sigma0": self.sigma0, "q": self.q, "m": self.m, "iterations": self.iterations,
            "converged": self.converged, "pairs": self.pairs, "control": self.control,
            "estimability": self.estimability, "warnings": self.warnings,
            "options": self.options, "inputs": self.inputs, "history": self.history,
            "timings": self.timings, "trajectory_errors": self.trajectory_errors,
        }

    def save(self, path) -> Path:
        """Write ``calibration.json`` atomically."""
        return atomic_write_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: dict) -> "CalibrationResult":
        try:
            params = d["parameters"]
            delta = [params[n]["value"] for n in PARAM_NAMES]
            status = {n: params[n]["status"] for n in PARAM_NAMES}
            reasons = {n: params[n]["reason"] for n in PARAM_NAMES if "reason" in params[n]}
            cov = d.get("covariance") or np.diag([params[n]["sigma"] ** 2 for n in PARAM_NAMES])
        except (KeyError, TypeError) as exc:
            raise InputError(f"not a lidarcal calibration file (missing {exc}); produce one with "
                             "`lidarcal calibrate`") from exc
        # values must be finite numbers and the covariance 8 x 8 (a text value or NaN would be
        # written as INT_MIN coordinates by apply; docs/inputs-outputs.md)
        fix = "; use a calibration.json written by `lidarcal calibrate`"
        for n, v in zip(PARAM_NAMES, delta):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise InputError(f"parameter {n} of the calibration has value {v!r}, not a finite "
                                 f"number{fix}")
        for n, v in status.items():
            if v not in ("estimated", "fixed"):
                raise InputError(f"parameter {n} of the calibration has status {v!r} (estimated or "
                                 f"fixed){fix}")
        for key, mat in (("covariance", cov), ("covariance_formal", d.get("covariance_formal"))):
            if mat is None and key == "covariance_formal":
                continue
            try:
                arr = np.asarray(mat, dtype=float)
            except (TypeError, ValueError):
                raise InputError(f"the {key} of the calibration is not a matrix of numbers{fix}") from None
            if arr.shape != (M, M) or not np.all(np.isfinite(arr)):
                raise InputError(f"the {key} of the calibration must be {M} x {M} finite numbers "
                                 f"(got shape {arr.shape}){fix}")
        return cls(delta=delta, covariance=cov, covariance_formal=d.get("covariance_formal"),
                   status=status, reasons=reasons, sigma0=d.get("sigma0", float("nan")),
                   q=d.get("q", 0), m=d.get("m", 0), iterations=d.get("iterations", 0),
                   converged=d.get("converged", False), pairs=d.get("pairs", []),
                   control=d.get("control"), estimability=d.get("estimability", {}),
                   warnings=d.get("warnings", []), options=d.get("options", {}),
                   inputs=d.get("inputs", {}), history=d.get("history", []),
                   timings=d.get("timings", {}), version=d.get("version", "?"),
                   trajectory_errors=d.get("trajectory_errors", []))

    @classmethod
    def load(cls, path) -> "CalibrationResult":
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path} does not exist; run `lidarcal calibrate ... --out {path.name}` first")
        try:
            d = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{path} is not valid JSON ({exc}); use a calibration.json written by "
                             "`lidarcal calibrate`") from exc
        if not isinstance(d, dict):
            raise InputError(f"{path} is not a lidarcal calibration file (a JSON object written by "
                             "`lidarcal calibrate`)")
        return cls.from_dict(d)

