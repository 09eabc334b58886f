"""Block adjustment of overlapping swaths (NGA.SIG.0004 Section 6.2, Eq. 57-62).

Unknowns: per-swath sensor parameters ``S_i`` (a chosen subset of the seven of
:data:`lidarcal.csm.pointcloud.PARAM_NAMES`) and the ground coordinates ``G_j`` of tie points.
Each observation of tie point ``j`` in swath ``i`` gives the condition (NGA Eq. 57)::

    F_ij = groundToModel_i(G_j) - X_mod_ij = 0

linearised as ``v + B'_ij dS_i + B''_ij dG_j = f_ij`` (Eq. 58) with ``B'`` from
``compute_all_sensor_partials`` (Eq. 59) and ``B''`` from ``compute_ground_partials``
(Eq. 60), ``f = X_mod - groundToModel(G)`` and the tie-point measurement covariance of
Eq. 62 as weight. The normal equations (Eq. 61) add the a-priori sensor covariance
``Sigma_SS`` (``f_S`` = current minus a-priori values). Ground control, when given, enters
as weighted observations of ``G_j``.

The ground unknowns are eliminated point by point (their normal blocks are 3x3), the
reduced sensor system is solved, the ground corrections back-substituted; the iteration
repeats until the corrections are negligible (NGA 6.2 steps 1-3). Without control and
without a-priori sensor covariance the block has a datum defect (a common shift, and for
parallel swaths a common roll, of everything): it is then solved with inner constraints
(minimum-norm corrections of the scaled sensor parameters, i.e. the pseudo-inverse of the
reduced normal matrix) and :attr:`BlockResult.datum` says so. After convergence the
inverse of the normal matrix gives the parameter covariance (step 4), written back into
each swath's model, so ``model_to_ground(..., with_cov=True)`` returns the adjusted
coordinates with their precision.

Decisions where the spec is silent: angles are scaled by the mean range before the
pseudo-inverse, so "minimum norm" weighs metres and radians alike; the a-posteriori
covariance is the inverse normal matrix scaled by the variance factor sigma0^2 (reported
both ways).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from lidarcal.csm.pointcloud import PARAM_NAMES, PointCloudModel
from lidarcal.errors import DegenerateError, InputError
from lidarcal.progress import tick

log = logging.getLogger(__name__)

DEFAULT_ADJUST = ("dX", "dY", "dZ", "domega", "dphi", "dkappa")


@dataclass
class TieObservations:
    """Observations of tie points in swaths: one row per (swath, point) measurement.

    swath (K,) int, point (K,) int (0..J-1), xyz (K,3) model coordinates, time (K,) GPS s,
    cov (K,3,3) measurement covariance (NGA Eq. 62; default sigma 0.05 m isotropic).
    """

    swath: np.ndarray
    point: np.ndarray
    xyz: np.ndarray
    time: np.ndarray
    cov: np.ndarray = None

    def __post_init__(self):
        self.swath = np.asarray(self.swath, int)
        self.point = np.asarray(self.point, int)
        self.xyz = np.asarray(self.xyz, float).reshape(-1, 3)
        self.time = np.asarray(self.time, float)
        k = self.xyz.shape[0]
        if not (self.swath.shape == self.point.shape == self.time.shape == (k,)):
            raise InputError("tie observations: swath, point, xyz and time must have the same length")
        if self.cov is None:
            self.cov = np.broadcast_to(np.eye(3) * 0.05 ** 2, (k, 3, 3)).copy()
        else:
            c = np.asarray(self.cov, float)
            self.cov = np.broadcast_to(c if c.ndim >= 2 else np.eye(3) * c ** 2, (k, 3, 3)).copy()


@dataclass
class BlockResult:
    """Outcome of :func:`block_adjust`."""

    params: np.ndarray            # (m, 7) adjusted parameter values of every swath
    adjusted: tuple               # names of the adjusted parameters
    cov: np.ndarray               # (m*u, m*u) a-posteriori covariance of the adjusted parameters
    cov_unscaled: np.ndarray      # the inverse normal matrix (sigma0 = 1)
    ground: np.ndarray            # (J, 3) adjusted tie-point ground coordinates
    ground_cov: np.ndarray        # (J, 3, 3) their covariance (a posteriori)
    sigma0: float
    dof: int
    iterations: int
    converged: bool
    datum: str                    # 'control', 'a-priori sensor covariance', 'inner constraints'
    defect: int = 0
    residuals: np.ndarray = field(default=None, repr=False)  # (K,3)

    def sigmas(self):
        """(m, u) standard deviations of the adjusted parameters."""
        m = self.params.shape[0]
        return np.sqrt(np.diag(self.cov)).reshape(m, len(self.adjusted))

    def summary_rows(self):
        """Rows (swath, parameter, value, sigma) for a report table."""
        s = self.sigmas()
        rows = []
        for i in range(self.params.shape[0]):
            for k, name in enumerate(self.adjusted):
                j = PARAM_NAMES.index(name)
                rows.append((i, name, float(self.params[i, j]), float(s[i, k])))
        return rows


def _check_inputs(models, ties, control, adjust):
    """Refuse inputs a block adjustment cannot use: ``(parameter indices, J tie points, counts)``."""
    m = len(models)
    if m < 1:
        raise InputError("block adjustment needs at least one swath model")
    for mod in models:
        if not isinstance(mod, PointCloudModel):
            raise InputError("block adjustment needs lidarcal.csm.PointCloudModel swath models")
    idx = [PARAM_NAMES.index(a) if a in PARAM_NAMES else None for a in adjust]
    if None in idx or not idx:
        raise InputError(f"adjust must name parameters of {PARAM_NAMES}, got {adjust}")
    K = ties.xyz.shape[0]
    if ties.swath.min(initial=0) < 0 or ties.swath.max(initial=0) >= m:
        raise InputError(f"tie swath indices must be 0..{m - 1}")
    J = int(ties.point.max()) + 1 if K else 0
    counts = np.bincount(ties.point, minlength=J)
    if J == 0 or np.any(counts < 1):
        raise InputError("every tie point index 0..J-1 needs at least one observation")
    if len(np.unique(ties.swath)) < min(m, 2) and control is None:
        raise DegenerateError("tie points are seen in one swath only: give overlapping swaths or control")
    return idx, J, counts


def _control_arrays(control, J):
    """Ground control ``(point_indices, xyz, cov or sigma)`` as (indices, xyz, weights) arrays."""
    ctrl_idx = np.zeros(0, int)
    ctrl_xyz = np.zeros((0, 3))
    ctrl_W = np.zeros((0, 3, 3))
    if control is not None:
        ci, cx, cc = control
        ctrl_idx = np.asarray(ci, int)
        ctrl_xyz = np.asarray(cx, float).reshape(-1, 3)
        cc = np.asarray(cc, float)
        cc = np.broadcast_to(cc if cc.ndim >= 2 else np.eye(3) * cc ** 2, (ctrl_idx.size, 3, 3))
        ctrl_W = np.linalg.inv(cc)
        if ctrl_idx.size and (ctrl_idx.min() < 0 or ctrl_idx.max() >= J):
            raise InputError(f"control point indices must refer to tie points 0..{J - 1}")
    return ctrl_idx, ctrl_xyz, ctrl_W


def block_adjust(models, ties: TieObservations, control=None, adjust=DEFAULT_ADJUST, use_prior=True,
                 max_iter=10, tol=1e-6, progress=None, cancel=None) -> BlockResult:
    """NGA 6.2 block adjustment (Eq. 57-62) of the swath ``models`` (modified in place).

    ``control``: optional ``(point_indices (C,), xyz (C,3), cov (C,3,3) or sigma)`` ground
    control. ``adjust``: parameter names to solve (others held at their current values).
    ``use_prior``: add each model's parameter covariance as a-priori weight (Eq. 61).
    """
    models = list(models)
    m = len(models)
    idx, J, counts = _check_inputs(models, ties, control, adjust)
    u = len(idx)
    K = ties.xyz.shape[0]
    W = np.linalg.inv(ties.cov)  # (K,3,3)
    ctrl_idx, ctrl_xyz, ctrl_W = _control_arrays(control, J)

    prior_vals = np.array([mod.params[idx] for mod in models])           # (m,u)
    prior_W = [np.linalg.pinv(mod.param_cov[np.ix_(idx, idx)]) for mod in models] if use_prior else None

    # initial ground: mean of the observations mapped to ground with the current parameters
    G = np.zeros((J, 3))
    for i, mod in enumerate(models):
        sel = ties.swath == i
        if sel.any():
            np.add.at(G, ties.point[sel], mod.model_to_ground(ties.xyz[sel], ties.time[sel]))
    G /= counts[:, None]
    if ctrl_idx.size:
        G[ctrl_idx] = ctrl_xyz

    # scaling: angles times the mean range so metres and radians weigh alike
    rng = np.mean([np.linalg.norm(ties.xyz[ties.swath == i] - models[i].nav.position(ties.time[ties.swath == i]),
                                  axis=1).mean() for i in range(m) if np.any(ties.swath == i)])
    scale = np.array([rng if 3 <= k < 6 else 1.0 for k in idx])
    datum = "control" if ctrl_idx.size else ("a-priori sensor covariance" if use_prior else "inner constraints")
    if datum == "inner constraints":
        log.info("block adjustment without control or a-priori sensor covariance: solving with inner "
                 "constraints (minimum-norm datum); absolute offsets are not determined")
    defect = 0
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        if cancel is not None:
            cancel.check()
        Bs = np.empty((K, 3, u))
        Bg = np.empty((K, 3, 3))
        f = np.empty((K, 3))
        for i, mod in enumerate(models):  # loop over swaths, vectorised over their points
            sel = np.nonzero(ties.swath == i)[0]
            if not sel.size:
                continue
            g = G[ties.point[sel]]
            t = ties.time[sel]
            Bs[sel] = mod.compute_all_sensor_partials(g, t)[:, :, idx] / scale  # unknowns s * scale
            Bg[sel] = mod.compute_ground_partials(g, t)
            f[sel] = ties.xyz[sel] - mod.ground_to_model(g, t)
        # normal blocks
        BsW = np.einsum("kai,kab->kib", Bs, W)                  # (K,u,3)
        Nss_k = np.einsum("kib,kbj->kij", BsW, Bs)              # (K,u,u)
        Nsg_k = np.einsum("kib,kbj->kij", BsW, Bg)              # (K,u,3)
        BgW = np.einsum("kai,kab->kib", Bg, W)
        Ngg_k = np.einsum("kib,kbj->kij", BgW, Bg)
        bs_k = np.einsum("kib,kb->ki", BsW, f)
        bg_k = np.einsum("kib,kb->ki", BgW, f)
        Nss = np.zeros((m, u, m, u))
        bs = np.zeros((m, u))
        for i in range(m):
            sel = ties.swath == i
            Nss[i, :, i, :] = Nss_k[sel].sum(0)
            bs[i] = bs_k[sel].sum(0)
        Ngg = np.zeros((J, 3, 3))
        bg = np.zeros((J, 3))
        np.add.at(Ngg, ties.point, Ngg_k)
        np.add.at(bg, ties.point, bg_k)
        if ctrl_idx.size:
            np.add.at(Ngg, ctrl_idx, ctrl_W)
            np.add.at(bg, ctrl_idx, np.einsum("cab,cb->ca", ctrl_W, ctrl_xyz - G[ctrl_idx]))
        if use_prior:
            for i, mod in enumerate(models):
                Ps = prior_W[i] / np.outer(scale, scale)
                Nss[i, :, i, :] += Ps
                bs[i] -= Ps @ ((mod.params[idx] - prior_vals[i]) * scale)   # - Sigma_SS^-1 f_S
        # N_sg as dense (m*u, J*3)
        Nsg = np.zeros((m, u, J, 3))
        np.add.at(Nsg, (ties.swath, slice(None), ties.point), Nsg_k)
        try:
            Ngg_inv = np.linalg.inv(Ngg)
        except np.linalg.LinAlgError as exc:
            raise DegenerateError("a tie point is not determined (seen once, no control?): "
                                  "drop tie points seen by a single swath") from exc
        Y = np.einsum("iujc,jcd->iujd", Nsg, Ngg_inv)           # N_sg N_gg^-1
        Nred = Nss.reshape(m * u, m * u) - Y.reshape(m * u, 3 * J) @ Nsg.reshape(m * u, 3 * J).T
        bred = bs.ravel() - Y.reshape(m * u, 3 * J) @ bg.ravel()
        Nred = 0.5 * (Nred + Nred.T)
        ev = np.linalg.eigvalsh(Nred)
        small = ev < 1e-9 * ev.max()
        defect = int(small.sum())
        if defect and datum != "inner constraints":
            log.warning("block adjustment: %d datum defect(s) remain with %s; using inner constraints",
                        defect, datum)
            datum = "inner constraints"
        Q = np.linalg.pinv(Nred, rcond=1e-9, hermitian=True) if defect else np.linalg.inv(Nred)
        ds = Q @ bred
        dg = np.einsum("jab,jb->ja", Ngg_inv, bg - np.einsum("iujc,iu->jc", Nsg, ds.reshape(m, u)))
        ds_u = ds.reshape(m, u) / scale
        for i, mod in enumerate(models):
            mod.params[idx] += ds_u[i]
        G += dg
        tick(progress, it / max_iter, f"block adjustment iteration {it}")
        step = max(np.abs(ds).max(), np.abs(dg).max())
        log.info("block adjustment iteration %d: max correction %.3g m", it, step)
        if step < tol:
            converged = True
            break

    # residuals and variance factor at the solution
    v = np.empty((K, 3))
    for i, mod in enumerate(models):
        sel = ties.swath == i
        if sel.any():
            v[sel] = mod.ground_to_model(G[ties.point[sel]], ties.time[sel]) - ties.xyz[sel]
    vtpv = float(np.einsum("ka,kab,kb->", v, W, v))
    n_obs = 3 * K + 3 * ctrl_idx.size + (m * u if use_prior else 0)
    if use_prior:
        for i, mod in enumerate(models):
            d = mod.params[idx] - prior_vals[i]
            vtpv += float(d @ prior_W[i] @ d)
    if ctrl_idx.size:
        dc = G[ctrl_idx] - ctrl_xyz
        vtpv += float(np.einsum("ca,cab,cb->", dc, ctrl_W, dc))
    dof = n_obs - (m * u + 3 * J) + defect
    sigma0 = float(np.sqrt(vtpv / dof)) if dof > 0 else 1.0
    Qs = Q / np.outer(np.repeat(scale[None], m, 0).ravel(), np.repeat(scale[None], m, 0).ravel())
    cov = sigma0 ** 2 * Qs
    # ground covariance: N_gg^-1 + N_gg^-1 N_gs Q N_sg N_gg^-1 (per point)
    Yu = Y.reshape(m * u, J, 3)
    Gq = Ngg_inv + np.einsum("ajx,ab,bjy->jxy", Yu, Q, Yu)
    for i, mod in enumerate(models):
        pc = mod.param_cov.copy()
        pc[np.ix_(idx, idx)] = cov[i * u:(i + 1) * u, i * u:(i + 1) * u]
        mod.param_cov = 0.5 * (pc + pc.T)
    if not converged:
        log.warning("block adjustment did not converge in %d iterations", max_iter)
    return BlockResult(params=np.array([mod.params.copy() for mod in models]), adjusted=tuple(adjust),
                       cov=cov, cov_unscaled=Qs, ground=G, ground_cov=sigma0 ** 2 * Gq, sigma0=sigma0,
                       dof=int(dof), iterations=it, converged=converged, datum=datum, defect=defect,
                       residuals=v)
