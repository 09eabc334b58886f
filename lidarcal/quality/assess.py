"""The whole quality assessment of a set of strips, before and after a calibration
(Habib Section 2.4 and 5.2): :func:`assess_quality` (strips, files), :func:`assess_arrays`
((n, 3) arrays) and their result, :class:`QualityResult`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np

from ..errors import DegenerateError, InputError
from ..pairs import is_auto, overlapping_pairs, parse_pairs, relation
from ..progress import check, sub_progress, tick
from .checkpoints import check_point_accuracy
from .icpatch import ARCSEC, _as_xyz, strip_pair_transform
from .profiles import auto_profile_lines, profile_figure

log = logging.getLogger(__name__)


def _flight_heading(strip) -> float:
    """Grid heading (docs/conventions.md Section 1: ``k = atan2(-dX, dY)``) of a strip from XY against time."""
    t = getattr(strip, "gps_time", None)
    if t is None or len(t) < 2:
        return float("nan")
    tc = t - t.mean()
    den = float(np.dot(tc, tc)) or 1.0
    vx = float(np.dot(tc, strip.xyz[:, 0] - strip.xyz[:, 0].mean()) / den)
    vy = float(np.dot(tc, strip.xyz[:, 1] - strip.xyz[:, 1].mean()) / den)
    return float(np.arctan2(-vx, vy))




def _as_result(calibration):
    """The :class:`CalibrationResult` of a result, a calibration.json path or its dict; None for
    bare biases (a name -> value dict or an (8,) array) and for no calibration."""
    from ..calibration import CalibrationResult

    if isinstance(calibration, CalibrationResult):
        return calibration
    if isinstance(calibration, (str, Path)):
        return CalibrationResult.load(calibration)
    if isinstance(calibration, dict) and "parameters" in calibration:
        return CalibrationResult.from_dict(calibration)
    return None


def _calibration_delta(calibration):
    """(delta (8,), dt, description) from a CalibrationResult, a calibration.json path, a dict
    (calibration JSON or name -> value) or an (8,) array."""
    from ..biasmodel import PARAM_NAMES

    if calibration is None:
        return None, None, None
    if isinstance(calibration, (str, Path)):
        from ..calibration import CalibrationResult

        res = CalibrationResult.load(calibration)
        return res.delta.copy(), float(res.options.get("dt", 0.5)), str(calibration)
    if hasattr(calibration, "delta"):
        opts = getattr(calibration, "options", {}) or {}
        return np.asarray(calibration.delta, float).reshape(8), float(opts.get("dt", 0.5)), "calibration result"
    if isinstance(calibration, dict):
        if "parameters" in calibration:
            try:
                delta = [float(calibration["parameters"][n]["value"]) for n in PARAM_NAMES]
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(f"not a lidarcal calibration (missing {exc}); use `lidarcal calibrate` output") from None
            dt = float((calibration.get("options") or {}).get("dt", 0.5))
            return np.array(delta), dt, "calibration JSON"
        bad = [k for k in calibration if k not in PARAM_NAMES]
        if bad:
            raise InputError(f"unknown bias name(s) {bad}; use {', '.join(PARAM_NAMES)}")
        return np.array([float(calibration.get(n, 0.0)) for n in PARAM_NAMES]), 0.5, "given biases"
    delta = np.asarray(calibration, float)
    if delta.shape != (8,):
        raise InputError(f"a calibration as an array must hold the 8 biases {PARAM_NAMES}; got shape {delta.shape}")
    return delta, 0.5, "given biases"


def _last_returns(strip) -> Optional[np.ndarray]:
    """Mask of last returns for the check-point TIN (canopy first returns are not the terrain
    surface), or None when the strip records no returns."""
    dims = getattr(strip, "dims", None) or {}
    rn, nr = dims.get("return_number"), dims.get("number_of_returns")
    if rn is None or nr is None:
        return None
    last = np.asarray(rn) >= np.asarray(nr)
    return last if last.sum() >= 3 else None


@dataclass
class QualityResult:
    """The outcome of :func:`assess_quality`; ``to_dict``/``save`` (JSON), ``report(Report)``.

    ``pairs``: one dict per strip pair (``pair`` '1-2', ``a``, ``b``, ``relation``, ``overlap``,
    ``before``/``after`` :class:`PairTransform` or None, ``error`` when it failed);
    ``control_before``/``control_after``: :func:`check_point_accuracy` dicts.
    """

    strips: List[str]
    pairs: List[dict] = field(default_factory=list)
    control_before: Optional[dict] = None
    control_after: Optional[dict] = None
    calibration: Optional[dict] = None
    profile_line: Optional[Tuple[List[float], List[float]]] = None
    profile_png: Optional[bytes] = None
    profiles: List[dict] = field(default_factory=list)   # {'line': ([x0, y0], [x1, y1]), 'png': bytes}
    figures: List[str] = field(default_factory=list)
    warnings: List[str] = field(default_factory=list)
    timings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        from .. import __version__

        pairs = []
        for p in self.pairs:
            d = {k: v for k, v in p.items() if k not in ("before", "after")}
            for state in ("before", "after"):
                if p.get(state) is not None:
                    d[state] = p[state].to_dict()
            pairs.append(d)
        return {"software": "lidarcal", "version": __version__, "kind": "quality",
                "method": "Habib et al. 2011 Section 2.4 (ICPatch, Table 3; check points, Table 4; Figure 4)",
                "transform": "X_B = c + T + R_x(omega) R_y(phi) R_z(kappa) (X_A - c)",
                "strips": list(self.strips), "pairs": pairs, "control_before": self.control_before,
                "control_after": self.control_after, "calibration": self.calibration,
                "profile_line": self.profile_line, "profile_lines": [p["line"] for p in self.profiles],
                "figures": list(self.figures),
                "warnings": list(self.warnings), "timings": self.timings}

    def save(self, path) -> Path:
        """Write ``quality.json`` atomically."""
        from ..io.atomic import atomic_write_json

        return atomic_write_json(path, self.to_dict())

    def save_profiles(self, directory) -> List[Path]:
        """Write the profile figures as ``profile.png``, ``profile_2.png``, ... in ``directory``
        (atomic); returns the paths."""
        from ..io.atomic import atomic_path

        pngs = [p["png"] for p in self.profiles] or ([self.profile_png] if self.profile_png else [])
        if not pngs:
            return []
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        paths = []
        for k, png in enumerate(pngs):
            out = directory / ("profile.png" if k == 0 else f"profile_{k + 1}.png")
            with atomic_path(out) as tmp:
                Path(tmp).write_bytes(png)
            if str(out) not in self.figures:
                self.figures.append(str(out))
            paths.append(out)
        return paths

    def pair_table(self) -> List[list]:
        rows = []
        for p in self.pairs:
            for state in ("before", "after"):
                t = p.get(state)
                if t is None:
                    continue
                rows.append([p["pair"], p.get("relation", ""), state, *[float(v) for v in t.params[:3]],
                             *[float(v / ARCSEC) for v in t.params[3:]], t.rms_before, t.rms_after, t.n])
        return rows

    def control_table(self) -> List[list]:
        rows = []
        states = [(s, c) for s, c in (("before", self.control_before), ("after", self.control_after))
                  if c is not None]
        if not states:
            return rows
        for label, key, axis in (("Mean dZ (m)", "mean", "Z"), ("sigma Z (m)", "std", "Z"),
                                 ("RMSE Z (m)", "rmse", "Z"), ("Mean normal distance (m)", "mean", "N"),
                                 ("RMSE normal distance (m)", "rmse", "N")):
            rows.append([label] + [_val(c["axes"][axis], key) for _, c in states])
        rows.append(["RMSE total (m)"] + [_val(c["total"], "rmse") for _, c in states])
        rows.append(["check points / observations"] + [f"{c['n_points']} / {c['n_observations']}" for _, c in states])
        return rows

    def point_rows(self) -> List[list]:
        if self.control_before is None:
            return []
        after = {p["id"]: p for p in (self.control_after or {}).get("points", [])}
        rows = []
        for p in self.control_before["points"]:
            row = [p["id"], _nan(p["dZ_mean"])]
            if self.control_after is not None:
                row.append(_nan(after.get(p["id"], {}).get("dZ_mean")))
            rows.append(row)
        return rows

    def report(self, report):
        """Add the quality sections (Habib Tables 3-4, Figure 4) to a :class:`lidarcal.report.Report`."""
        from .report import quality_sections

        return quality_sections(self, report)



def _nan(v):
    return float("nan") if v is None else float(v)


def _val(d, key):
    if d is None or d.get(key) is None:
        return float("nan")
    return float(d[key])


def _pair_transforms(before, after, names, chosen, overlaps, headings, pairs, icpatch, workers, warnings,
                     progress=None, cancel=None):
    """ICPatch of every chosen pair, before and (given) after, on a thread pool: the pair entries of
    :class:`QualityResult`, in the order of ``chosen``. A pair that fails is an entry with
    ``error`` when the pairs were chosen automatically, an error naming the pair otherwise; a
    transform that did not converge adds a warning naming its pair."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    opts = dict(icpatch or {})
    entries, jobs = [], []
    for (i, j) in chosen:
        entry = {"pair": f"{i + 1}-{j + 1}", "a": names[i], "b": names[j],
                 "relation": relation(headings[i], headings[j]), "overlap": overlaps.get((i, j))}
        entries.append(entry)
        jobs += [(entry, state, clouds[i], clouds[j]) for state, clouds in (("before", before), ("after", after))
                 if clouds is not None]
    workers = max(1, min(workers or min(4, os.cpu_count() or 1), len(jobs) or 1))
    done = [0]

    def one(job):
        entry, state, a, b = job
        check(cancel)
        label = f"pair {entry['pair']} ({entry['a']}, {entry['b']}) {state} calibration"
        sp = None
        if workers == 1:
            k = done[0]
            sp = sub_progress(progress, 0.1 + 0.75 * k / len(jobs), 0.1 + 0.75 * (k + 1) / len(jobs))
        try:
            return strip_pair_transform(a, b, progress=sp, cancel=cancel, **{"label": label, **opts}), None
        except (InputError, DegenerateError) as exc:
            return None, exc
        finally:
            done[0] += 1
            tick(progress, 0.1 + 0.75 * done[0] / len(jobs), f"ICPatch {label}")

    if workers == 1:
        results = [one(job) for job in jobs]
    else:
        with ThreadPoolExecutor(workers) as pool:
            results = list(pool.map(one, jobs))
    for (entry, state, _, _), (t, exc) in zip(jobs, results):
        if exc is not None:
            if not is_auto(pairs):
                raise type(exc)(f"strip pair {entry['pair']} ({entry['a']}, {entry['b']}): {exc}") from None
            entry["error"] = f"{state}: {exc}"
            entry[state] = None
            log.warning("pair %s %s: %s", entry["pair"], state, exc)
            continue
        entry[state] = t
        if t.warning:
            warnings.append(t.warning)
    return entries


def assess_arrays(before: Sequence, after: Optional[Sequence] = None, names=None, control=None, pairs="auto",
                  progress=None, cancel=None, *, min_overlap: float = 0.05, profile: bool = True,
                  profile_line=None, profile_width: float = 2.0, n_profiles: int = 3,
                  icpatch: Optional[dict] = None, check_options: Optional[dict] = None, headings=None,
                  surface_masks=None, workers: Optional[int] = None,
                  result: Optional[QualityResult] = None) -> QualityResult:
    """The work of :func:`assess_quality` on strips given as (n, 3) arrays (before and after).

    ``n_profiles``: profiles across the largest buildings when no ``profile_line`` is given;
    ``headings``: grid heading per strip (for the pair relation); ``surface_masks``: per strip
    a boolean mask of the points the check-point TIN uses (None: all); ``workers``: threads for the
    strip-pair transforms (default: up to 4, one per core; the result does not depend on it).
    """
    import time

    before = [_as_xyz(x, f"strip {i + 1}") for i, x in enumerate(before)]
    if not before:
        raise InputError("no strips were given; pass one or more strips")
    if after is not None:
        after = [_as_xyz(x, f"corrected strip {i + 1}") for i, x in enumerate(after)]
        if len(after) != len(before):
            raise InputError(f"{len(after)} corrected strips for {len(before)} originals; give them in the same order")
    names = list(names) if names is not None else [f"strip{i + 1}" for i in range(len(before))]
    result = result or QualityResult(strips=names)
    if isinstance(control, (str, Path)):
        from ..io.control import read_control

        control = read_control(control)
    t1 = time.time()
    chosen = parse_pairs(pairs, len(before))
    overlaps = {}
    if chosen is None:
        chosen, fractions = overlapping_pairs(before, min_overlap)
        overlaps = {k: fractions[k] for k in chosen}
        if not chosen and len(before) > 1:
            msg = (f"no two of the {len(before)} strips overlap (by at least {min_overlap:.0%} of the smaller "
                   "footprint); relative accuracy needs overlapping strips (check their CRS)")
            if control is None:
                raise InputError(msg + "; or give check points (--control) for the absolute accuracy")
            result.warnings.append(msg)
    if len(before) == 1 and control is None:
        raise InputError("one strip and no check points: nothing to assess; give two or more overlapping "
                         "strips (relative accuracy) or check points (--control) for the absolute accuracy")
    headings = list(headings) if headings is not None else [float("nan")] * len(before)
    result.pairs.extend(_pair_transforms(before, after, names, chosen, overlaps, headings, pairs, icpatch,
                                         workers, result.warnings, progress, cancel))
    result.timings["pairs_s"] = round(time.time() - t1, 3)

    t2 = time.time()
    if control is not None:
        copts = dict(check_options or {})
        masks = list(surface_masks) if surface_masks is not None else [None] * len(before)
        surf_b = [x if m is None else x[m] for x, m in zip(before, masks)]
        result.control_before = check_point_accuracy(surf_b, control, names=names, **copts)
        if after is not None:
            surf_a = [x if m is None else x[m] for x, m in zip(after, masks)]
            result.control_after = check_point_accuracy(surf_a, control, names=names, **copts)
    tick(progress, 0.9, "check points done")
    result.timings["control_s"] = round(time.time() - t2, 3)

    t3 = time.time()
    if profile:
        from ..report import figure_png

        try:
            if profile_line is not None:
                lines = [(np.asarray(profile_line[0], float), np.asarray(profile_line[1], float))]
            else:
                lines = auto_profile_lines(before, n=n_profiles)
            for start, end in lines:
                fig = profile_figure(before, after, start, end, width=profile_width, names=names)
                result.profiles.append({"line": ([float(v) for v in start], [float(v) for v in end]),
                                        "png": figure_png(fig)})
            result.profile_png = result.profiles[0]["png"]
            result.profile_line = result.profiles[0]["line"]
        except InputError as exc:
            result.warnings.append(f"no profile figure: {exc}")
    result.timings["profile_s"] = round(time.time() - t3, 3)
    tick(progress, 1.0, "quality assessment done")
    return result


def assess_quality(strips, trajectory=None, control=None, calibration=None, pairs="auto", progress=None,
                   cancel=None, *, min_overlap: float = 0.05, profile: bool = True, profile_line=None,
                   profile_width: float = 2.0, n_profiles: int = 3, icpatch: Optional[dict] = None,
                   check_options: Optional[dict] = None, corrected=None,
                   workers: Optional[int] = None) -> QualityResult:
    """Relative and absolute accuracy of strips before and after calibration (Habib Section 2.4, 5.2).

    ``strips``: :class:`lidarcal.io.las.Strip` objects or LAS/LAZ paths; ``trajectory``: a
    :class:`lidarcal.trajectory.Trajectory` or path (needed with ``calibration``); ``control``:
    ControlPoints or path of check points; ``calibration``: CalibrationResult, calibration.json
    path, dict (calibration JSON or name -> bias) or (8,) biases -- the strips are then
    reconstructed by Habib Eq. 13 and everything is reported before and after. ``pairs``:
    'auto' (every pair whose footprints overlap by ``min_overlap`` of the smaller one) or
    '1-2,3-4'. ``icpatch``: options of :func:`strip_pair_transform`. Check points are compared
    with the TIN of the last returns when the strips record returns. ``corrected``: instead of
    ``calibration``, the already corrected strips (Strips, paths or (n, 3) arrays, same order
    and points as ``strips``, e.g. written by ``lidarcal apply``). ``workers``: threads for the
    strip-pair transforms (:func:`assess_arrays`).
    """
    import time

    from ..biasmodel import PARAM_NAMES, reconstruct
    from ..io.las import Strip, read_strips

    t0 = time.time()
    strips = list(strips)
    if not strips:
        raise InputError("no strips were given; pass one or more LAS/LAZ strips")
    strips = [s for p in strips for s in ([p] if isinstance(p, Strip) else read_strips([p]))]
    names = [s.name or f"strip{i + 1}" for i, s in enumerate(strips)]
    res = _as_result(calibration)           # read once; applied as `lidarcal apply` does
    delta, dt, cal_desc = _calibration_delta(res if res is not None else calibration)
    if isinstance(calibration, (str, Path)):
        cal_desc = str(calibration)
    if isinstance(trajectory, (str, Path)):
        from ..trajectory import read_trajectory

        trajectory = read_trajectory(trajectory, crs=strips[0].crs)
    result = QualityResult(strips=names)
    after = None
    if delta is not None:
        if trajectory is None:
            raise InputError("applying a calibration needs the trajectory (Habib Eq. 13 uses each point's "
                             "x, z, k, beta): pass --trajectory")
        from ..calibration import apply_calibration
        from ..trajectory import strip_geometry

        # a calibration result is applied as `lidarcal apply` does (its bias model: Habib Eq. 8,
        # or the full attitude where it was calibrated with it); bare biases by Eq. 8
        after = []
        for i, s in enumerate(strips):
            check(cancel)
            after.append(apply_calibration(s, trajectory, res)[0] if res is not None else
                         reconstruct(s.xyz, strip_geometry(s, trajectory, dt=dt), delta))
            tick(progress, 0.1 * (i + 1) / len(strips), f"reconstructed {names[i]}")
        result.calibration = {"source": cal_desc, "dt": dt, "delta": dict(zip(PARAM_NAMES, map(float, delta)))}
    if corrected is not None:
        if delta is not None:
            raise InputError("give either a calibration or the corrected strips, not both")
        corrected = [s for p in corrected
                     for s in ([p] if isinstance(p, (Strip, np.ndarray)) else read_strips([p]))]
        after = [np.asarray(c.xyz if isinstance(c, Strip) else c, float) for c in corrected]
        if len(after) != len(strips) or any(x.shape != s.xyz.shape for x, s in zip(after, strips)):
            raise InputError(f"the {len(after)} corrected strips do not match the {len(strips)} originals point "
                             "for point; give the files written by `lidarcal apply`, in the same order")
        result.calibration = {"source": "corrected strips"}
    result.timings["reconstruct_s"] = round(time.time() - t0, 3)
    assess_arrays([s.xyz for s in strips], after, names, control, pairs, progress, cancel,
                  min_overlap=min_overlap, profile=profile, profile_line=profile_line,
                  profile_width=profile_width, n_profiles=n_profiles, icpatch=icpatch, check_options=check_options,
                  headings=[_flight_heading(s) for s in strips],
                  surface_masks=[_last_returns(s) for s in strips], workers=workers, result=result)
    result.timings["total_s"] = round(time.time() - t0, 3)
    return result


def assess(before: Sequence, after: Optional[Sequence] = None, names=None, checkpoints=None, pairs="auto",
           figures=None, progress=None, **icp_options) -> QualityResult:
    """:func:`assess_arrays` with the argument names of ``lidarcal calibrate``; ``figures``: folder
    for ``profile.png`` (none written when None)."""
    res = assess_arrays(before, after, names, checkpoints, pairs, progress, profile=figures is not None,
                        icpatch=icp_options or None)
    if figures is not None:
        res.save_profiles(figures)
    return res
