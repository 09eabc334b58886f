"""The steps of :func:`lidarcal.calibration.calibrate` (Habib Section 2, steps 1-7), in order:

1. :func:`plan_pairs_and_tiles` - the strip pairs and the tiles of their overlap (Habib 2.3.1);
2. :func:`strip_geometry` - x, z, k, beta of the points used (docs/conventions.md Section 1, Habib
   step I, the geometry of Eq. 8);
3. :func:`structural_rules` and :func:`choose_parameters` - estimability (Habib Section 2.2);
4. :func:`lidarcal.calibration.nuisance.nuisance_layout` - the trajectory-error nuisances;
5. :func:`iteration_sums` - one iteration's normal equations of Habib Eq. 11, 12 (tiles and
   control), summed in a fixed order; then :func:`lidarcal.adjustment.solve` (Eq. 25, 26, 28);
6. :func:`final_covariance` - the reported covariance (Eq. 26 made honest, docs/calibration.md);
7. :func:`build_result` - :class:`~lidarcal.calibration.result.CalibrationResult`.

Decisions where the paper is silent: docs/calibration.md.
"""
from __future__ import annotations

import concurrent.futures as cf
import logging
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree

from ..adjustment import NormalEquations, analyse, correlation
from ..arrays import col_min
from ..robust import robust_scale, tukey_weights
from ..biasmodel import PARAM_NAMES, correction
from ..correspondence import make_tiles, overlap_fraction, tile_groups
from ..errors import DegenerateError, InputError
from ..pairs import parse_pairs, relation
from ..progress import check, tick
from ..trajectory import point_geometry
from . import attitude
from .nuisance import NUISANCE_NAMES
from .observations import (_choose_tiles, _control_task, _eligible, _Pair, _StripData, _TileCache, TileInput,
                           StripTileInput, slim_geometry, batch_tile_sums)
from .processes import ProcessTiles, choose_engine
from .reduce import TreeSum, in_index_order, single_blas_thread, tile_batches

log = logging.getLogger(__name__)
M = len(PARAM_NAMES)


@dataclass
class Plan:
    """Step 1: the strip pairs with their tiles, and the usable control points."""

    pairs: List[_Pair]
    headings: List[float]
    skipped: list
    ctrl_ok: Optional[np.ndarray] = None
    crab_deg: List[float] = field(default_factory=list)    # per strip: heading minus track (SBET)
    pitch_deg: List[float] = field(default_factory=list)   # per strip: mean recorded pitch


def plan_pairs_and_tiles(strips, trajectory, control, pairs, opts, rng, cancel=None) -> Plan:
    """Habib Section 2.3.1 set-up: every pair of strips whose footprints overlap by
    ``min_overlap`` of the smaller one (or the given ``pairs``), each overlap cut into
    ``tile_size`` tiles, at most ``max_tiles_per_pair`` spread over it (seeded ``rng``) and
    S1 thinned to ``max_points_per_pair``. The relation of a pair (opposite, same, crossing)
    comes from the strips' mean headings k (docs/conventions.md Section 1)."""
    n = len(strips)
    given = parse_pairs(pairs, n)
    thin = [np.ascontiguousarray(s.xyz[:: max(1, s.n // 200_000), :2]) for s in strips]
    cand = given if given is not None else [(a, b) for a in range(n) for b in range(a + 1, n)]
    headings, crabs, pitches = [], [], []
    for s in strips:
        sub = np.arange(0, s.n, max(1, s.n // 20_000))
        g0 = point_geometry(s.xyz[sub], s.gps_time[sub], trajectory, dt=opts["dt"], check=False)
        headings.append(float(np.arctan2(np.sin(g0.k).mean(), np.cos(g0.k).mean())))
        if trajectory.heading is not None and trajectory.pitch is not None:
            # crab: the recorded heading (clockwise) minus the track line's (k, counter-clockwise)
            d = -trajectory.grid_heading(s.gps_time[sub]) - g0.k
            crabs.append(float(np.degrees(np.arctan2(np.sin(d).mean(), np.cos(d).mean()))))
            pitches.append(float(np.degrees(np.mean(trajectory.attitude(s.gps_time[sub])[1]))))
    pair_list: List[_Pair] = []
    skipped = []
    origin = np.min([col_min(s.xyz, 2) for s in strips], axis=0)
    groups = {}
    elig = [_eligible(s, opts) for s in strips]

    def _groups(i):
        if i not in groups:
            g = tile_groups(strips[i].xyz[elig[i]], origin, opts["tile_size"])
            groups[i] = {k: elig[i][v] for k, v in g.items()}   # back to strip indices
        return groups[i]

    for a, b in cand:
        check(cancel)
        frac = overlap_fraction(thin[a], thin[b])
        if frac < (opts["min_overlap"] if given is None else 1e-3):
            skipped.append((a, b, frac))
            continue
        tiles = make_tiles(strips[a].xyz, strips[b].xyz, opts["tile_size"], margin=opts["max_edge"],
                           min_points=20, origin=origin, groups_a=_groups(a), groups_b=_groups(b),
                           select=lambda t: _choose_tiles(t, opts, rng))
        if not tiles:
            skipped.append((a, b, frac))
            continue
        pair_list.append(_Pair(a, b, f"{a + 1}&{b + 1}", relation(headings[a], headings[b]), tiles))
    if given is not None and skipped:
        txt = ", ".join(f"{a + 1}-{b + 1}" for a, b, _ in skipped)
        raise DegenerateError(f"strip pair(s) {txt} do not overlap; choose pairs that share ground "
                              "(or use --pairs auto)")
    ctrl_ok = None
    if control is not None:
        ctrl_ok = np.flatnonzero(control.has_xy & control.has_z)
        if ctrl_ok.size == 0:
            raise InputError("the control file has no point with x, y and z; vertical control needs x "
                             "and y to locate the point on the strips")
    if not pair_list and control is None:
        raise DegenerateError("no two strips overlap (" + ", ".join(
            f"{a + 1}-{b + 1}: {100 * f:.1f}%" for a, b, f in skipped) + "); the calibration needs "
            "overlapping flight lines: check that the strips belong to the same block")
    return Plan(pair_list, headings, skipped, ctrl_ok, crabs, pitches)


def strip_geometry(strips, trajectory, control, plan: Plan, names, opts, cancel=None,
                   kind: str = "quasi-rigorous"):
    """Conventions Section 1 geometry (x, z, k, beta of Habib Eq. 8) of the points used by
    the tiles and near the control, from the local trajectory line (``dt``); for ``kind``
    'full-attitude' the body-frame geometry of :mod:`lidarcal.calibration.attitude`.

    Returns ``(data, near_local)``: one :class:`_StripData` per strip and, per strip, the
    local indices of its points near a control point (None without control)."""
    n = len(strips)
    used = [[] for _ in range(n)]
    for p in plan.pairs:
        for t in p.tiles:
            used[p.a].append(t.idx_a)
            used[p.b].append(t.idx_b)
    ctrl_near = [None] * n
    if control is not None:
        ctrl_tree = cKDTree(control.xyz[plan.ctrl_ok, :2])
        for i, s in enumerate(strips):
            d, _ = ctrl_tree.query(s.xyz[:, :2], distance_upper_bound=3 * opts["max_edge"])
            ctrl_near[i] = np.flatnonzero(np.isfinite(d))
            used[i].append(ctrl_near[i])
    data: List[_StripData] = []
    for i, s in enumerate(strips):
        check(cancel)
        u = np.unique(np.concatenate(used[i])) if used[i] else np.zeros(0, np.int64)
        if u.size:
            geom = attitude.geometry(kind, s.xyz[u], s.gps_time[u], trajectory, dt=opts["dt"])
        else:
            geom = attitude.geometry(kind, s.xyz[:1], s.gps_time[:1], trajectory, dt=opts["dt"])
            u = np.zeros(1, np.int64)
        data.append(_StripData(names[i], s.xyz[u], s.gps_time[u], slim_geometry(geom), plan.headings[i], u))
    near_local = [None if ctrl_near[i] is None else data[i].local(ctrl_near[i]) for i in range(n)]
    return data, near_local


def structural_rules(pair_list, has_vctrl: bool, forced):
    """Habib Section 2.2 remarks 1-3, 6, 7: the parameters a flight configuration cannot
    determine whatever the terrain. Returns ``(rules name -> reason, candidates (8,) bool)``."""
    rules: Dict[str, str] = {}
    cands = np.ones(M, bool)
    if not has_vctrl:
        rules["dZ"] = "needs vertical control: a lever-arm Z bias causes no strip discrepancy (Habib 2.2 remark 1)"
        rules["dr"] = "needs vertical control: a range bias causes almost no strip discrepancy (Habib 2.2 remarks 2, 7)"
    else:
        rules["dZ"] = ("not solved together with dr (almost identical effect, Habib 2.2 remark 7); the "
                       "in-situ lever arm is kept. Use --params to solve dZ instead of dr")
    rels = {p.relation for p in pair_list}
    if pair_list and rels == {"opposite"}:
        rules["dk"] = ("needs parallel strips flown in the same direction or crossing strips: for opposite "
                       "strips its effect cancels (Habib 2.2 remarks 3, 6)")
    for name in rules:
        cands[PARAM_NAMES.index(name)] = False
    if forced is not None:
        cands = forced.copy()
    return rules, cands


def choose_parameters(ne_total: NormalEquations, betas, cands, rules, forced, opts):
    """Habib Section 2.2 on the first iteration's normal matrix: dS needs well-spread scan
    angles (remark 8), then :func:`lidarcal.adjustment.analyse` (visibility, condition).
    Raises :class:`DegenerateError` when nothing (or a forced parameter) is not determinable."""
    reasons = dict(rules)
    bcat = np.concatenate(betas) if betas else np.zeros(0)
    spread = float(np.degrees(np.std(bcat))) if bcat.size else 0.0
    if forced is None and cands[7] and spread < opts["min_beta_spread_deg"]:
        cands[7] = False
        reasons["dS"] = (f"needs well-spread scan angles (std {spread:.1f} deg < "
                         f"{opts['min_beta_spread_deg']} deg, Habib 2.2 remark 8)")
    est = analyse(ne_total, cands, min_visibility=opts["min_visibility"],
                  max_condition=opts["max_condition"], reasons=reasons,
                  forced=cands if forced is not None else ())
    if forced is not None:
        blind = [nm for j, nm in enumerate(PARAM_NAMES)
                 if forced[j] and est.visibility[nm] < opts["min_visibility"]]
        if blind:
            raise DegenerateError(
                f"--params asks for {', '.join(blind)}, which these data cannot determine (the "
                "patch normals see " + ", ".join(f"{nm}: {est.visibility[nm]:.1e}" for nm in blind)
                + " of their effect; flat terrain or an unsuitable flight configuration); drop them "
                "from --params or add strips over sloped terrain")
    if not est.solved.any():
        raise DegenerateError("no bias parameter is determinable from these strips: " + "; ".join(
            f"{k}: {v}" for k, v in est.reasons.items()) + ". Add strips with other directions, "
            "heights or sloped terrain, or vertical control")
    return est


@dataclass
class IterationSums:
    """Step 5 output: the summed normal equations of one iteration and what goes with them."""

    ne: NormalEquations
    resid: List[np.ndarray]
    betas: List[np.ndarray]
    pair_stats: Dict[str, dict]
    ctrl_info: Optional[dict] = None


@dataclass
class Workspace:
    """What every iteration needs and keeps: strips reduced to the points used, the (pair,
    tile) tasks and their caches (TINs built once), the control caches, the number of unknowns
    ``P`` (8 + nuisances) and the engine of the tile tasks: ``dask`` a ``dask.distributed.Client``,
    or None for this machine: ``workers`` forked processes (:mod:`lidarcal.calibration.processes`,
    option ``engine``) or threads (docs/scale.md)."""

    data: List[_StripData]
    pairs: List[_Pair]
    opts: dict
    P: int
    control_xyz: Optional[np.ndarray] = None   # usable control points (x, y, z)
    ctrl_ok_ids: Optional[np.ndarray] = None   # their indices in the control file (cluster labels)
    near_local: list = field(default_factory=list)
    caches: dict = field(default_factory=dict)
    ctrl_caches: list = field(default_factory=list)
    dask: object = None
    pool: list = field(default_factory=list)   # [ProcessTiles] once forked; shared with step 4b's workspaces
    tasks: list = field(default_factory=list)
    _remote: object = None

    def __post_init__(self):
        self.tasks = [(p, j, t) for p in self.pairs for j, t in enumerate(p.tiles)]
        if not self.caches:
            self.caches = {k: _TileCache() for k in range(len(self.tasks))}
        if not self.ctrl_caches:
            self.ctrl_caches = [_TileCache() for _ in self.data]

    def tile_input(self, k: int) -> TileInput:
        p, _, t = self.tasks[k]
        return TileInput.from_strips(k, p.name, t, self.data[p.a], self.data[p.b])

    def local_input(self, k: int) -> TileInput:
        """The tile input of the local run (gathered as it is read: :class:`StripTileInput`)."""
        p, _, t = self.tasks[k]
        return StripTileInput(k, p.name, t, self.data[p.a], self.data[p.b])

    def tile_results(self, delta, scale, it, xfull, cancel=None):
        """``(k, TileSums or None)`` of every tile task, in task-index order."""
        if self.dask is not None:
            if self._remote is None:
                from ..distributed import CalibrationTiles

                self._remote = CalibrationTiles(self.dask, [self.tile_input(k) for k in range(len(self.tasks))],
                                                self.opts, self.P)
            yield from self._remote.results(delta, scale, it, xfull, cancel)
            return
        if not self.pool and choose_engine(self.opts) == "processes":
            try:
                self.pool.append(ProcessTiles(self, int(self.opts["workers"])))
            except OSError as exc:        # e.g. a process limit: the threads give the same bytes
                log.warning("could not start the calibration's worker processes (%s); using threads", exc)
                self.opts = dict(self.opts, engine="threads")
        if self.pool:
            yield from self.pool[0].results(delta, scale, it, xfull, self.P, self.opts, cancel)
            return

        def task(ks):
            return batch_tile_sums([self.local_input(k) for k in ks], [self.caches[k] for k in ks], delta, scale,
                                   it, self.opts, self.P, xfull)

        workers = max(1, int(self.opts["workers"]))
        blas = single_blas_thread().__enter__()
        ex = cf.ThreadPoolExecutor(max_workers=workers)
        futs = [ex.submit(task, ks) for ks in tile_batches(len(self.tasks), workers)]
        try:
            k = 0
            for _, outs in in_index_order(futs, cancel):
                for out in outs:
                    yield k, out
                    k += 1
        finally:
            ex.shutdown(wait=True)
            blas.__exit__(None, None, None)

    def close(self) -> None:
        """Stop the worker processes; release the tile inputs and caches a Dask run left on the
        workers."""
        if self.pool:
            self.pool.pop().close()
        if self._remote is not None:
            self._remote.close()
            self._remote = None


def iteration_sums(ws: Workspace, it: int, n_iter: int, delta, scale, xfull, progress=None,
                   cancel=None) -> IterationSums:
    """One iteration's observations (Habib steps 5-6): S1 reconstructed with the current
    ``delta`` (Eq. 13), point-patch pairs of every (pair, tile) task (Eq. 11, on a thread
    pool or Dask) and of the control (Eq. 12), with Tukey weights from the second iteration on.

    Deterministic: the tasks' partial sums are added in a fixed binary tree over the task
    index (:mod:`lidarcal.calibration.reduce`), not in completion order, so two runs, local or
    on Dask, give identical bytes."""
    opts = ws.opts
    n = len(ws.data)
    data = ws.data
    tasks = ws.tasks
    acc = TreeSum()
    resid_all, betas = [], []
    pair_stats: Dict[str, dict] = {p.name: {} for p in ws.pairs}
    done = 0
    for k, out in ws.tile_results(delta, scale, it, xfull, cancel):
        done += 1
        tick(progress, 0.05 + 0.95 * (it + done / max(len(tasks), 1)) / (n_iter + 1),
             f"iteration {it + 1}: tile {done}/{len(tasks)}")
        if out is None:
            acc.push(None)
            continue
        acc.push(out.partial())
        resid_all.append(out.resid)
        betas.append(out.beta)
        ps = pair_stats[tasks[k][0].name]
        for key, v in out.stats.items():
            ps[key] = ps.get(key, 0) + v
    ne_total = acc.result()
    ne_total = NormalEquations() if ne_total is None else ne_total.full(ws.P)
    ctrl_info = None
    if ws.control_xyz is not None:
        corr = [correction(d.geom, delta) for d in data]  # A delta per used point (Habib Eq. 13)
        parts = [_control_task(si, d, corr[si], ws.control_xyz, ws.near_local[si], delta, scale,
                               opts, ws.P, n, xfull, ws.ctrl_caches[si]) for si, d in enumerate(data)]
        parts = [q for q in parts if q is not None]
        if parts:
            import scipy.sparse as sp
            g = sp.vstack([q[0] for q in parts], format="csr") if ws.P > M else \
                np.concatenate([q[0] for q in parts])
            l, w, cid, cres, a2 = (np.concatenate([q[k] for q in parts]) for k in range(1, 6))
            if opts["robust"] and it > 0:
                csc = max(robust_scale(cres), opts["sigma_control"], 0.01)
                w = w * tukey_weights(cres - np.median(cres), csc)
            ne_total = ne_total + NormalEquations.from_pairs(
                g, l, w, ws.ctrl_ok_ids[cid], "control", a2=a2, resid=cres if ws.P > M else None)
            ctrl_info = {"points": int(np.unique(cid).size), "observations": int(l.size)}
        else:
            ctrl_info = {"points": 0, "observations": 0}
    return IterationSums(ne_total, resid_all, betas, pair_stats, ctrl_info)


def check_sums(sums: IterationSums, pair_list, opts, warnings: List[str]) -> None:
    """Refuse an iteration without observations; warn about strip pairs with fewer than
    ``min_pairs`` point-patch pairs."""
    ne_total = sums.ne
    if ne_total.q == 0:
        if not pair_list:
            raise DegenerateError("no control point lies on a strip; check the control coordinates "
                                  "and CRS against the point clouds")
        raise DegenerateError("no point-patch correspondences were found between the strips; check "
                              "that they overlap and are in the same CRS, or raise max_distance")
    for p in pair_list:
        gs = ne_total.groups.get(p.name)
        cnt = 0 if gs is None else gs.count
        if cnt < opts["min_pairs"]:
            msg = (f"strip pair {p.name}: only {cnt} point-patch pairs (< min_pairs "
                   f"{opts['min_pairs']}); the strips barely overlap or the thresholds are too tight")
            if msg not in warnings:
                warnings.append(msg)
                log.warning(msg)


def final_covariance(sol, prior, opts, n_strips: int, solved) -> np.ndarray:
    """The reported covariance (Habib Eq. 26 made honest, docs/calibration.md *Honest sigmas*):
    the solution's, plus, when the vertical GNSS errors are not nuisances, their mean over the
    strips, which acts like dZ (and, cos(beta) ~ 1, like dr) and cannot be separated from them."""
    cov_final = sol.covariance.copy()
    if opts["nuisance"] and (prior is not None and prior[2, 2] > 1e15) and opts["vertical_sigma_m"] > 0:
        for name in ("dZ", "dr"):
            j = PARAM_NAMES.index(name)
            if solved[j]:
                cov_final[j, j] += opts["vertical_sigma_m"] ** 2 / n_strips
    return cov_final


def correlation_warnings(cov, solved, corr_warn: float) -> List[str]:
    """Warnings for correlations above ``corr_warn`` between solved parameters."""
    out = []
    cor = correlation(cov)
    idx = np.flatnonzero(solved)
    for i in range(idx.size):
        for j in range(i + 1, idx.size):
            c = cor[idx[i], idx[j]]
            if abs(c) > corr_warn:
                msg = (f"correlation {c:+.2f} between {PARAM_NAMES[idx[i]]} and {PARAM_NAMES[idx[j]]}: "
                       "their estimates are not separable with this flight configuration")
                out.append(msg)
                log.warning(msg)
    return out


def pair_summaries(pair_list, data, first_groups, ne_total, first_stats, delta) -> List[dict]:
    """Per strip pair: tiles, point-patch pairs and RMS normal distance before and after."""
    out = []
    for p in pair_list:
        g0 = first_groups.get(p.name)
        g1 = ne_total.groups.get(p.name)
        out.append({"pair": p.name, "strips": [data[p.a].name, data[p.b].name],
                    "relation": p.relation, "tiles": len(p.tiles),
                    "n_before": 0 if g0 is None else g0.count,
                    "rms_before": None if g0 is None else g0.rms(None),
                    "n_after": 0 if g1 is None else g1.count,
                    "rms_after": None if g1 is None else g1.rms(delta),
                    "search": dict(first_stats.get(p.name, {}))})
    return out


def control_summary(ctrl_info, first_groups, ne_total, delta) -> dict:
    g0, g1 = first_groups.get("control"), ne_total.groups.get("control")
    out = dict(ctrl_info or {})
    out.update({"n_before": 0 if g0 is None else g0.count,
                "rms_before": None if g0 is None else g0.rms(None),
                "n_after": 0 if g1 is None else g1.count,
                "rms_after": None if g1 is None else g1.rms(delta)})
    return out


def trajectory_error_entries(sol, data, names, strip_nodes, n_node):
    """Per strip the estimated nuisances: mean per strip (``strip_errors``) and the node series
    stored in ``calibration.json`` under ``trajectory_errors`` (``apply --trajectory-errors``)."""
    nu = sol.nuisance.reshape(n_node, 6)
    means = {names[i]: dict(zip(NUISANCE_NAMES, nu[o:o + k].mean(axis=0).tolist()))
             for i, (o, k, _) in enumerate(strip_nodes)}
    entries = [{"strip": names[i], "t0": float(data[i].t.min()) if data[i].t.size else 0.0,
                "step": float(step), "nodes": int(k), "names": list(NUISANCE_NAMES),
                "values": nu[o:o + k].tolist()}
               for i, (o, k, step) in enumerate(strip_nodes)]
    return means, entries


def nuisance_guard(ne: NormalEquations, solved, delta, cov, opts) -> Tuple[dict, List[str]]:
    """Issue 11 guard: the plain weighted solution of the same pairs and weights (Habib Eq. 25
    on the biases alone, no nuisances) and how far the nuisance model moved each bias from it,
    in reported sigmas. Where it moved one by more than ``guard_sigma`` (1), the error-model
    choice decides the estimate: that is warned about (the warning is in the report)."""
    idx = np.flatnonzero(solved)
    fix = np.flatnonzero(~np.asarray(solved, bool))
    Nb = ne.N[np.ix_(idx, idx)]
    bb = ne.b[idx] - ne.N[np.ix_(idx, fix)] @ np.zeros(fix.size)
    try:
        xp = np.linalg.solve(Nb, bb)
    except np.linalg.LinAlgError:
        return {}, []
    sig = np.sqrt(np.clip(np.diag(cov), 0, None))[idx]
    out, warns = {}, []
    for i, j in enumerate(idx):
        shift = float((delta[j] - xp[i]) / sig[i]) if sig[i] > 0 else 0.0
        out[PARAM_NAMES[j]] = {"plain": float(xp[i]), "shift_sigma": shift}
        if abs(shift) > float(opts.get("guard_sigma", 1.0)):
            warns.append(f"{PARAM_NAMES[j]}: the GNSS/INS error model (nuisances) moved the estimate by "
                         f"{shift:+.1f} sigma from the plain weighted solution of the same pairs; the error "
                         "model decides this bias: check --gnss-tau/--ins-tau against the trajectory report, "
                         "or compare with --option nuisance=False")
    return out, warns
