"""Strip adjustment of the same flight: the GNSS/INS trajectory errors of every strip estimated
with the biases held at their calibrated values (``apply --trajectory-errors``;
docs/calibration.md, *Strip adjustment*).

The calibration's nuisances (:mod:`lidarcal.calibration.nuisance`) are estimated on the sparse
sample of the calibration, with the strips' error series independent of each other and (with
control) no vertical series. Here the biases are held, so the unknowns are the six error
series of every strip (ground shift E, N, U; pitch, roll, heading acting through the dw, dphi,
dk columns of Habib Eq. 8, or of the full attitude when the calibration used it), sampled at
nodes and interpolated linearly in time. Observations: the point-to-patch normal distances of
every overlapping strip pair on the *corrected* points (Habib Eq. 11 with the biases removed,
Section 2.3.1) on a denser sample than the calibration's, and the control points against every
strip (Habib Eq. 12), which fix the vertical mean error that strip differences cannot see.
A common refinement of the solved biases, with the calibration's covariance as its prior,
takes up what is left of their error (lever arm and boresight carried into the series; range
bias and mirror scale as the entries' ``bias_refinement``, applied by ``apply``).
Prior: one first-order Gauss-Markov chain per component through the whole flight in time
order (:func:`lidarcal.calibration.nuisance.gauss_markov_chain_precision`: consecutive strips a
turn apart share most of a long-correlated error). The posterior mean (Tukey-reweighted) is
returned as the ``trajectory_errors`` entries of ``calibration.json`` (same layout as before).
"""
from __future__ import annotations

from typing import List, Optional, Sequence

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..biasmodel import design_blocks
from ..errors import InputError
from ..correspondence import overlap_fraction, point_to_patch
from ..robust import robust_scale, tukey_weights
from .nuisance import NUISANCE_NAMES, gauss_markov_chain_precision, gauss_markov_precision
from .observations import _eligible as _eligible_points, _search_opts
from .options import DEFAULTS

_ATT = (3, 4, 5)   # design columns dw, dphi, dk: an INS attitude error acts like them


def error_model_of(result, keep_vertical: bool = True):
    """The six a-priori sigmas (m, rad) and correlation times (s) of the error series: the
    calibration's error model (per component ``sigma``, ``tau_s`` of ``estimability.error_model``
    when the calibration reports the model it used, e.g. estimated from the data; else the options
    ``position_*`` / ``attitude_*``). Decision: the vertical series is always estimated
    here (``keep_vertical``), the control fixes its mean."""
    opts = result.options or {}
    pos = np.asarray(opts.get("position_sigma_m", (0.02, 0.02, 0.03)), float).copy()
    att = np.radians(np.asarray(opts.get("attitude_sigma_deg", (0.0025, 0.0025, 0.005)), float))
    sig = np.concatenate([pos, [att[1], att[0], att[2]]])
    taus = np.array([float(opts.get("position_tau_s", 30.0))] * 3 + [float(opts.get("attitude_tau_s", 60.0))] * 3)
    seen = (result.estimability or {}).get("error_model") or {}
    for c, name in enumerate(NUISANCE_NAMES):
        e = seen.get(name) or {}
        if isinstance(e, dict) and e.get("sigma") and e.get("tau_s"):     # the model the calibration used
            unit = 1.0 if c < 3 else np.pi / (180.0 * 3600.0)          # m, or arc-seconds
            sig[c] = float(e["sigma"]) * unit
            taus[c] = float(e["tau_s"])
    if keep_vertical and not sig[2] > 0:
        sig[2] = float(opts.get("vertical_sigma_m", 0.03)) or 0.03
    return sig, taus


class _Nodes:
    """Nodes of every strip's series: strip ``i`` owns ``k[i]`` nodes from ``first[i]``,
    ``step[i]`` s apart from ``t0[i]``."""

    def __init__(self, times: Sequence[np.ndarray], node_dt: float):
        self.first, self.k, self.t0, self.step = [], [], [], []
        n = 0
        for t in times:
            t0 = float(np.min(t)) if t.size else 0.0
            span = float(np.max(t)) - t0 if t.size else 0.0
            k = max(2, int(np.ceil(span / node_dt)) + 1) if node_dt > 0 and span > 0 else 1
            self.first.append(n)
            self.k.append(k)
            self.t0.append(t0)
            self.step.append(span / (k - 1) if k > 1 else 0.0)
            n += k
        self.n = n

    def times(self) -> np.ndarray:
        return np.concatenate([t0 + st * np.arange(k) for t0, st, k in zip(self.t0, self.step, self.k)])

    def weights(self, i: int, t: np.ndarray):
        """Global node before each time, after it, and the weight of the later one."""
        k, st = self.k[i], self.step[i]
        if k == 1:
            j = np.zeros(t.size, np.int64)
            return j + self.first[i], j + self.first[i], np.zeros(t.size)
        f = np.clip((t - self.t0[i]) / st, 0.0, k - 1.0)
        j = np.minimum(np.floor(f).astype(np.int64), k - 2)
        return self.first[i] + j, self.first[i] + j + 1, f - j


def prior_precision(nodes: _Nodes, sig, taus, chain: bool = True) -> sp.csr_matrix:
    """Prior precision of all 6 x n nodes (column ``6 node + c``): per component one GM chain
    through the whole flight in time order (``chain``) or one per strip (strips independent,
    as the calibration's nuisances)."""
    rows, cols, vals = [], [], []
    tt = nodes.times()
    for c in range(6):
        if chain:
            blocks = [(np.arange(nodes.n), gauss_markov_chain_precision(tt, sig[c], taus[c]))]
        else:
            blocks = [(o + np.arange(k), gauss_markov_precision(k, st, sig[c], taus[c]))
                      for o, k, st in zip(nodes.first, nodes.k, nodes.step)]
        for ix, Qc in blocks:
            r, q = np.nonzero(Qc)
            rows.append(6 * ix[r] + c)
            cols.append(6 * ix[q] + c)
            vals.append(Qc[r, q])
    n = 6 * nodes.n
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _columns(nodes: _Nodes, i: int, t, normal, A, sign: float) -> sp.csr_matrix:
    """Design rows of observations on strip ``i``: per node six columns (the normal for the
    shift; ``A^T n`` of dw, dphi, dk for pitch, roll, heading), interpolated linearly in time."""
    eff = np.column_stack([normal, np.einsum("nij,ni->nj", A[:, :, list(_ATT)], normal)]) * sign
    j0, j1, f = nodes.weights(i, t)
    r = np.repeat(np.arange(t.size), 6)
    c = np.arange(6)
    shape = (t.size, 6 * nodes.n)
    m0 = sp.csr_matrix(((eff * (1.0 - f)[:, None]).ravel(), (r, (6 * j0[:, None] + c).ravel())), shape=shape)
    m1 = sp.csr_matrix(((eff * f[:, None]).ravel(), (r, (6 * j1[:, None] + c).ravel())), shape=shape)
    return m0 + m1


def _search(opts):
    """The point-patch search options of the calibration (its defaults where ``opts`` lacks one)."""
    return _search_opts({**DEFAULTS, **opts})


def _eligible(strip, opts) -> np.ndarray:
    """The calibration's eligible points (:func:`lidarcal.calibration.observations._eligible`:
    last returns not in ``exclude_classes``; docs/calibration.md, *Decisions*)."""
    return _eligible_points(strip, {**DEFAULTS, **opts})


def _observations(corrected, times, elig, nodes, control, opts, points_per_pair, rng):
    """Design rows (sparse), normal distances and control flags of the corrected strips' pairs
    (both strips in turn as S1, Habib Eq. 11) and of the control points (Habib Eq. 12)."""
    from ..correspondence import TileSurface

    so = _search(opts)
    n = len(corrected)
    surf = [corrected[i][0][elig[i]] for i in range(n)]
    caches = [None] * n

    def cache(i):
        if caches[i] is None:
            caches[i] = TileSurface(surf[i])
        return caches[i]

    def rows(pts, b):
        c = cache(b)
        if not c.ok:
            return None
        cor = point_to_patch(pts, surf[b], tin=c.tin, tree=c.tree, **so)
        return cor if cor.n else None

    blocks, ls, flags, gb = [], [], [], []
    min_ov = float(opts.get("min_overlap", 0.05))
    for a in range(n):
        for b in range(a + 1, n):
            if overlap_fraction(surf[a][:, :2], surf[b][:, :2]) < min_ov:
                continue
            for s1, s2 in ((a, b), (b, a)):
                cand = np.arange(surf[s1].shape[0])
                take = min(cand.size, points_per_pair // 2)
                pick = np.sort(rng.choice(cand, take, replace=False))
                cor = rows(surf[s1][pick], s2)
                if cor is None:
                    continue
                ia, ib = elig[s1][pick[cor.idx_a]], elig[s2][cor.idx_b]
                A1 = design_blocks(corrected[s1][1], ia)
                A2 = design_blocks(corrected[s2][1], ib)
                blocks.append(_columns(nodes, s1, times[s1][ia], cor.normal, A1, 1.0)
                              + _columns(nodes, s2, times[s2][ib], cor.normal, A2, -1.0))
                gb.append(np.einsum("nij,ni->nj", A1 - A2, cor.normal))       # Habib Eq. 11
                ls.append(cor.distance)
                flags.append(np.zeros(cor.n, bool))
    if control is not None and len(control):
        cxyz = np.asarray(control.xyz, float)
        for i in range(n):
            cor = rows(cxyz, i)
            if cor is None:
                continue
            ib = elig[i][cor.idx_b]
            Ab = design_blocks(corrected[i][1], ib)
            blocks.append(_columns(nodes, i, times[i][ib], cor.normal, Ab, -1.0))
            gb.append(-np.einsum("nij,ni->nj", Ab, cor.normal))               # Habib Eq. 12
            ls.append(cor.distance)        # normal . (control - anchor) = -normal . E_strip
            flags.append(np.ones(cor.n, bool))
    if not ls:
        return None, None, None, None
    return sp.vstack(blocks, format="csr"), np.concatenate(ls), np.concatenate(flags), np.concatenate(gb)


def _refinable(result, with_range: bool = True) -> np.ndarray:
    """Indices of the solved biases a per-strip shift and attitude series can carry: the lever
    arm dX, dY, dZ (a shift per strip) and the boresight dw, dphi, dk (the attitude columns);
    with ``with_range`` also the range bias dr and the mirror scale dS (carried as the entries'
    ``bias_refinement``, applied by ``apply``); those with a positive definite covariance block."""
    cov = np.asarray(result.covariance, float)
    status = result.status or {}
    from ..biasmodel import PARAM_NAMES

    idx = np.array([j for j in range(8 if with_range else 6)
                    if status.get(PARAM_NAMES[j]) == "estimated" and cov[j, j] > 0], np.int64)
    if idx.size:
        try:
            np.linalg.cholesky(cov[np.ix_(idx, idx)])
        except np.linalg.LinAlgError:
            return np.zeros(0, np.int64)
    return idx


def _refinement_series(r, ref, corrected, nodes) -> np.ndarray:
    """The bias refinement ``r`` (of the biases ``ref``) as every strip's series: boresight
    refinements add to the attitude errors (the same columns), lever-arm refinements to the
    shift through the strip's mean lever-arm partials (the body-to-map rotation)."""
    out = np.zeros((nodes.n, 6))
    full = np.zeros(8)
    full[ref] = r
    for i, (_, g) in enumerate(corrected):
        n = g.x.shape[0]
        sub = np.arange(0, n, max(1, n // 2000))
        Al = design_blocks(g, sub)[:, :, 0:3].mean(axis=0)
        o, k = nodes.first[i], nodes.k[i]
        out[o:o + k, 0:3] += Al @ full[0:3]
        out[o:o + k, 3:6] += full[3:6]
    return out


def _prepare(strips, trajectory, result, opts, surface_points, rng):
    """Per strip: its eligible points (last returns, not vegetation; at most ``surface_points``,
    a seeded random sample) corrected with the calibrated biases as ``apply`` corrects them
    (Habib Eq. 13 with the calibration's bias model), their geometry and GPS times."""
    from ..biasmodel import correction
    from .apply import model_of
    from .attitude import geometry

    kind = model_of(result)
    dt = float(opts.get("dt", 0.5))
    corrected, times, elig = [], [], []
    for s in strips:
        idx = _eligible(s, opts)
        if idx.size > surface_points:
            idx = np.sort(rng.choice(idx, int(surface_points), replace=False))
        t = s.require_time()[idx]
        g = geometry(kind, s.xyz[idx], t, trajectory, dt=dt)
        corrected.append((s.xyz[idx] - correction(g, result.delta), g))
        times.append(t)
        elig.append(np.arange(idx.size))
    return corrected, times, elig


def adjust_strips(strips, trajectory, result, control=None, *, node_seconds: Optional[float] = None,
                  points_per_pair: int = 40_000, chain: bool = True, iterations: int = 3,
                  seed: int = 0, corrected=None, obs_factor: float = 1.0, info: Optional[dict] = None,
                  refine_biases: bool = True, refine_range: bool = True,
                  surface_points: int = 150_000) -> List[dict]:
    """The strip adjustment (module docstring): returns per strip a ``trajectory_errors`` entry
    ``{strip, t0, step, nodes, names, values, method}`` (values (nodes, 6): shift E, N, U in m;
    pitch, roll, heading in rad; ``bias_refinement`` when dr or dS were refined), readable by
    :func:`lidarcal.calibration.apply.trajectory_error_at`.

    ``node_seconds``: node spacing (default the option ``strip_adjustment_seconds``, 1 s);
    ``points_per_pair``: S1 points of a strip pair (half each way); ``chain``: one GM chain
    through the flight (else independent strips); ``iterations``: Tukey reweightings;
    ``obs_factor``: variance factor of the strip observations; ``refine_biases`` /
    ``refine_range``: the common bias refinement (with dr, dS); ``surface_points``: most
    eligible points a strip (seeded sample); ``info``: filled with a summary (observations,
    nodes, scale, prior, refinement); ``corrected``: optional per strip ``(xyz_corrected,
    geometry)`` of all its points with the biases applied (else :func:`_prepare` builds them).
    """
    opts = dict(result.options or {})
    node_dt = float(opts.get("strip_adjustment_seconds", 1.0) or 1.0) if node_seconds is None else float(node_seconds)
    rng = np.random.default_rng(seed)
    names = [s.name or f"strip{i + 1}" for i, s in enumerate(strips)]
    if corrected is None:
        corrected, times, elig = _prepare(strips, trajectory, result, opts, surface_points, rng)
    else:
        times = [s.require_time() for s in strips]
        elig = [_eligible(s, opts) for s in strips]
    # the nodes span every strip's whole flight time (all points, not only the sample)
    nodes = _Nodes([np.array([s.require_time().min(), s.require_time().max()]) for s in strips], node_dt)
    A, l, is_ctrl, G = _observations(corrected, times, elig, nodes, control, opts, points_per_pair, rng)
    if A is None:
        return []
    sig, taus = error_model_of(result)
    Q = prior_precision(nodes, sig, taus, chain=chain)
    ref = _refinable(result, refine_range) if refine_biases else np.zeros(0, np.int64)
    if ref.size:
        # the calibrated biases are known to their covariance, not exactly: a common refinement
        # with that covariance as its prior (Habib Eq. 11, 12 columns of the corrected points)
        A = sp.hstack([A, sp.csr_matrix(G[:, ref])], format="csr")
        Qr = np.linalg.inv(np.asarray(result.covariance, float)[np.ix_(ref, ref)])
        Q = sp.block_diag([Q, sp.csr_matrix(Qr)], format="csr")
    x = np.zeros(A.shape[1])
    sc = float(opts.get("sigma_control", 0.03))
    strip_rows = ~is_ctrl
    for it in range(max(1, int(iterations))):
        r = l - A @ x
        scale = max(robust_scale(r[strip_rows]), 0.005) if strip_rows.any() else 0.03
        w = np.where(is_ctrl, 1.0 / (sc ** 2 + scale ** 2 / 2.0), 1.0 / (obs_factor * scale ** 2))
        if it > 0 and strip_rows.any():
            w = w * np.where(is_ctrl, 1.0, tukey_weights(r - np.median(r[strip_rows]), scale))
        N = (A.T @ sp.diags(w) @ A + Q).tocsc()
        x = spla.spsolve(N, A.T @ (w * l))
    if info is not None:
        from ..biasmodel import PARAM_NAMES

        info.update({"observations": int((~is_ctrl).sum()), "control_observations": int(is_ctrl.sum()),
                     "node_seconds": node_dt, "nodes": [int(k) for k in nodes.k], "scale_m": float(scale),
                     "prior": "one Gauss-Markov chain through the flight" if chain else "independent strips",
                     "bias_refinement": {PARAM_NAMES[j]: float(v) for j, v in zip(ref, x[6 * nodes.n:])}})
    v = x[:6 * nodes.n].reshape(nodes.n, 6).copy()
    rest = np.zeros(8)
    if ref.size:
        v += _refinement_series(x[6 * nodes.n:], ref, corrected, nodes)
        rest[ref] = x[6 * nodes.n:]
        rest[:6] = 0.0                     # carried by the series; dr, dS are applied as biases
    out = [{"strip": names[i], "t0": float(nodes.t0[i]), "step": float(nodes.step[i]),
            "nodes": int(nodes.k[i]), "names": list(NUISANCE_NAMES),
            "values": v[nodes.first[i]:nodes.first[i] + nodes.k[i]].tolist(), "method": "strip_adjustment"}
           for i in range(len(strips))]
    if np.any(rest):
        for e in out:
            e["bias_refinement"] = rest.tolist()
    return out


def with_strip_adjustment(result, strips, trajectory, control, opts: dict):
    """``calibrate``'s last step: replace the calibration's nuisance series in
    ``result.trajectory_errors`` by the strip adjustment's (:func:`adjust_strips`, node spacing
    ``strip_adjustment_seconds``; 0 keeps the nuisances). Decision: only when the calibration
    modelled the trajectory errors (``nuisance=True``; without them, e.g. after the acting guard
    switched to the plain solution for short-correlated errors, there is nothing to carry).
    ``estimability.strip_adjustment`` says what was done; ``timings.strip_adjustment_s``."""
    import logging
    import time

    sec = opts.get("strip_adjustment_seconds", 0.0)
    try:
        sec = float(sec or 0.0)
    except (TypeError, ValueError):
        sec = -1.0
    if not (np.isfinite(sec) and sec >= 0):
        raise InputError(f"option strip_adjustment_seconds must be a number of seconds >= 0 (0: off), "
                         f"got {opts.get('strip_adjustment_seconds')!r}")
    if sec == 0 or not opts.get("nuisance") or not result.trajectory_errors:
        return result
    t0 = time.perf_counter()
    info: dict = {}
    # decision (docs/calibration.md, *Strip adjustment*): GNSS errors correlated over less than
    # two node spacings cannot be followed by the node series; they average out over a strip,
    # and a series fitted to them only adds noise (robustness matrix: the short rows went from
    # 1.04-1.10x with the biases only to 1.5-1.9x): the calibration's nuisances are kept
    tau_pos = float(np.min(error_model_of(result)[1][:3]))
    if tau_pos < 2.0 * sec:
        msg = (f"strip adjustment skipped: the GNSS errors are correlated over {tau_pos:.2g} s, less than "
               f"two node spacings ({sec:g} s); they average out over a strip, so apply the biases only "
               "(without --trajectory-errors)")
        logging.getLogger(__name__).warning(msg)
        result.warnings.append(msg)
        result.estimability["strip_adjustment"] = {"skipped": msg, "position_tau_s": tau_pos}
        return result
    try:
        entries = adjust_strips(strips, trajectory, result, control, node_seconds=sec,
                                seed=int(opts.get("seed", 0)), info=info)
    except (np.linalg.LinAlgError, ValueError, RuntimeError) as exc:     # keep the nuisances
        msg = f"strip adjustment failed ({exc}); trajectory_errors hold the calibration's nuisances"
        logging.getLogger(__name__).warning(msg)
        result.warnings.append(msg)
        return result
    if len(entries) == len(result.trajectory_errors):
        result.trajectory_errors = entries
        result.estimability["strip_adjustment"] = info
    took = time.perf_counter() - t0
    result.timings["strip_adjustment_s"] = round(took, 2)
    if "calibrate_s" in result.timings:          # the whole calibrate() call, this step included
        result.timings["calibrate_s"] = float(result.timings["calibrate_s"]) + took
    return result
