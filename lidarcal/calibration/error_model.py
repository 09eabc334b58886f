"""The GNSS/INS error model estimated from the calibration's own data (issue 11 item 3;
docs/calibration.md, *The error model estimated from the data*).

The nuisances of :mod:`lidarcal.calibration.nuisance` are first-order Gauss-Markov series
(shift E, N, U; pitch, roll, heading) whose prior sigma and correlation time were so far
assumed (``--gnss-*``/``--ins-*``). Here they are estimated by **restricted maximum
likelihood** (REML, the likelihood of the point-patch observations with the biases
integrated out under a flat prior and the nuisances under their GM prior) from the normal
equations of one iteration (Habib Eq. 25 augmented by the nuisance columns):

``-2 log L_R = q log s0^2 + log|Q^-1| + log|C| + (l'Pl - b'C^-1 b / s0^2) / s0^2``

with ``C = N / s0^2 + diag(0, Q)`` the coefficient matrix of the mixed model (biases,
nuisances), ``Q`` the GM precision of the nodes (:func:`gm_blocks`), ``s0^2`` the variance
factor of the observations and ``q`` their number (Henderson's mixed-model equations; the
redundancy correction of Helmert's variance-component estimate is what the ``log|C|`` term
adds to the plain ``x'Qx / n`` of :func:`lidarcal.calibration.nuisance.estimated_error_model`).
Estimated (``error_model_fit``): ``'tau'`` (default) the variance factor ``s0^2`` and the
correlation times of the position and of the attitude errors, the sigmas kept at the priors;
``'all'`` also one sigma scale for the horizontal shifts, one for the vertical shift and one
for the three attitude errors (multiplying the priors' sigmas); ``'auto'`` keeps the prior
where the prior's long process plus a short one fits better than the short one alone
(:func:`two_scale_blocks`). 'all' and 'auto' were measured worse on the robustness matrix
(docs/calibration.md).

Decision (how the user's priors are combined with the estimate): the prior is the null
model; the estimate replaces it when it raises the restricted likelihood by more than
``error_model_min_gain`` (``2 delta log L``; default 10, a likelihood-ratio test), else the
prior is kept. Sigma scales are bounded to [0.01, 10] x the prior and correlation times to
[0.2, 1000] s. The reported sigmas stay honest under the prior model as well
(:func:`prior_model_covariance`).
"""
from __future__ import annotations

import math
from typing import List, Optional, Tuple

import numpy as np
import scipy.sparse as sp
from scipy import optimize
from scipy.sparse.linalg import splu

#: bounds of the estimated parameters (sigma scales relative to the prior; tau in s)
SCALE_BOUNDS = (0.01, 10.0)
TAU_BOUNDS = (0.2, 1000.0)
#: component groups: horizontal shifts, vertical shift, attitude (pitch, roll, heading)
GROUPS = (0, 0, 1, 2, 2, 2)


def gm_blocks(strip_nodes, sig, taus, index) -> Tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Sparse triplets (rows, cols, values) of the GM precision of every strip's nodes and
    ``log|Q^-1|`` (``index[6 node + c]``: position of that nuisance among the unknowns, -1:
    not an unknown). A GM process sampled ``h`` apart with ``rho = exp(-h / tau)`` has the
    tridiagonal precision of :func:`lidarcal.calibration.nuisance.gauss_markov_precision` and
    ``|Q^-1| = sigma^(2k) (1 - rho^2)^(k - 1)``."""
    rows, cols, vals = [], [], []
    logdet_cov = 0.0
    for o, k, step in strip_nodes:
        for c in range(6):
            if not sig[c] > 0:
                continue
            ix = index[6 * (o + np.arange(k)) + c]
            s2 = float(sig[c]) ** 2
            if k == 1 or step <= 0:
                rows.append(ix), cols.append(ix), vals.append(np.full(ix.size, 1.0 / s2))
                logdet_cov += ix.size * math.log(s2)
                continue
            rho = math.exp(-step / float(taus[c]))
            one = max(1.0 - rho * rho, 1e-12)
            cc = 1.0 / (s2 * one)
            d = np.full(k, cc * (1.0 + rho * rho))
            d[0] = d[-1] = cc
            rows += [ix, ix[:-1], ix[1:]]
            cols += [ix, ix[1:], ix[:-1]]
            vals += [d, np.full(k - 1, -cc * rho), np.full(k - 1, -cc * rho)]
            logdet_cov += k * math.log(s2) + (k - 1) * math.log(one)
    if not rows:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0), 0.0
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals), logdet_cov


def two_scale_blocks(strip_nodes, sig, taus, sig_s, taus_s, index):
    """As :func:`gm_blocks` for the sum of two independent GM processes per component, a long
    one (``sig``, ``taus``: the prior) and a short one (``sig_s``, ``taus_s``): per strip the
    node covariance ``s_L^2 rho_L^|i-j| + s_S^2 rho_S^|i-j|`` is inverted (dense, k x k)."""
    rows, cols, vals = [], [], []
    logdet_cov = 0.0
    for o, k, step in strip_nodes:
        lag = np.abs(np.subtract.outer(np.arange(k), np.arange(k))) * float(step)
        for c in range(6):
            if not sig[c] > 0:
                continue
            ix = index[6 * (o + np.arange(k)) + c]
            S = float(sig[c]) ** 2 * np.exp(-lag / float(taus[c]))
            if sig_s[c] > 0:
                S = S + float(sig_s[c]) ** 2 * np.exp(-lag / float(taus_s[c]))
            L = np.linalg.cholesky(S)
            Li = np.linalg.inv(L)
            Q = Li.T @ Li
            logdet_cov += 2.0 * float(np.sum(np.log(np.diag(L))))
            rr, cc = np.meshgrid(ix, ix, indexing="ij")
            rows.append(rr.ravel()), cols.append(cc.ravel()), vals.append(Q.ravel())
    if not rows:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0), 0.0
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals), logdet_cov


class RemlProblem:
    """The restricted likelihood of one iteration's normal equations as a function of the
    error model (module docstring). ``N``, ``b``, ``lpl``, ``q``: sums of the observations
    (weights as used); ``bias_idx``: solved biases (flat prior); the nuisances follow the 8
    biases, six per node, in ``strip_nodes`` order."""

    def __init__(self, N, b, lpl: float, q: int, bias_idx, strip_nodes, prior_sig, n_bias: int = 8,
                 long_taus=None):
        prior_sig = np.asarray(prior_sig, float)
        n_node = sum(k for _, k, _ in strip_nodes)
        nui = np.arange(6 * n_node)
        active = prior_sig[nui % 6] > 0
        keep = np.concatenate([np.asarray(bias_idx, int), n_bias + nui[active]])
        self.C0 = sp.csc_matrix(np.asarray(N, float)[np.ix_(keep, keep)])
        self.b0 = np.asarray(b, float)[keep]
        self.lpl, self.q = float(lpl), int(q)
        self.m = len(bias_idx)
        self.index = np.full(6 * n_node, -1, np.int64)
        self.index[nui[active]] = self.m + np.arange(int(active.sum()))
        self.strip_nodes, self.prior_sig = strip_nodes, prior_sig
        # two-scale model: the prior (sigma, tau) as the long process, theta the short one
        self.long_taus = None if long_taus is None else [float(t) for t in long_taus]

    def model(self, theta) -> Tuple[float, np.ndarray, List[float]]:
        """``(s0^2, sigmas (6,), taus (6,))`` of the parameter vector ``theta`` =
        log(s0^2, horizontal scale, vertical scale, attitude scale, tau position, tau attitude)."""
        t = np.exp(np.asarray(theta, float))
        sig = self.prior_sig * t[1:4][list(GROUPS)]
        taus = [float(t[4])] * 3 + [float(t[5])] * 3
        return float(t[0]), sig, taus

    def minus2loglik(self, theta) -> float:
        """``-2 log L_R`` (module docstring, constants dropped); inf where C is not positive definite."""
        s02, sig, taus = self.model(theta)
        if self.long_taus is None:
            r, c, v, logdet_cov = gm_blocks(self.strip_nodes, sig, taus, self.index)
        else:
            r, c, v, logdet_cov = two_scale_blocks(self.strip_nodes, self.prior_sig, self.long_taus, sig, taus,
                                                   self.index)
        n = self.C0.shape[0]
        C = (self.C0 / s02 + sp.csc_matrix((v, (r, c)), shape=(n, n))).tocsc()
        # equilibrated (unit diagonal; metres, radians and the unitless scale differ by 1e6)
        dg = C.diagonal()
        if not np.all(dg > 0):
            return float("inf")
        dinv = sp.diags(1.0 / np.sqrt(dg))
        C = (dinv @ C @ dinv).tocsc()
        # sparse symmetric factorisation (the nuisance block is sparse: a node meets the
        # nodes of the strips it overlaps); log|C| from the pivots, all positive when C is
        try:
            lu = splu(C, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                      options={"SymmetricMode": True})
        except RuntimeError:
            return float("inf")
        piv = lu.U.diagonal()
        if not np.all(piv > 0):
            return float("inf")
        bs = self.b0 / s02 / np.sqrt(dg)
        quad = self.lpl / s02 - float(bs @ lu.solve(bs))
        logdet_c = float(np.sum(np.log(piv)) + np.sum(np.log(dg)))
        return float(self.q * math.log(s02) + logdet_cov + logdet_c + quad)


def _clip(theta):
    lo = np.log([1e-12, SCALE_BOUNDS[0], SCALE_BOUNDS[0], SCALE_BOUNDS[0], TAU_BOUNDS[0], TAU_BOUNDS[0]])
    hi = np.log([1e12, SCALE_BOUNDS[1], SCALE_BOUNDS[1], SCALE_BOUNDS[1], TAU_BOUNDS[1], TAU_BOUNDS[1]])
    return np.clip(theta, lo, hi)


def fit_error_model(prob: RemlProblem, prior_taus, s02: float, grid=(1.0, 4.0, 20.0, 100.0),
                    max_eval: int = 160, free=(0, 1, 2, 3, 4, 5), two_scale: bool = False) -> dict:
    """REML estimate of the error model: the best of a coarse grid of correlation times
    (position x attitude), then L-BFGS-B (finite differences) on all six log-parameters (bounded).

    Returns ``{'theta', 'm2ll', 'prior_m2ll', 'evaluations'}``; ``prior_m2ll`` is the value at
    the prior model (its sigmas and taus, the variance factor estimated)."""
    big = [None]

    def f(th):
        v = prob.minus2loglik(_clip(th))
        if np.isfinite(v):
            big[0] = v if big[0] is None else max(big[0], v)
            return v
        return (big[0] or 0.0) + 1e6       # not positive definite: far worse than any model
    ls0 = math.log(max(s02, 1e-12))
    # the prior model: only s0^2 free (a 1-D search in log s0^2)
    tp, ta = math.log(prior_taus[0]), math.log(prior_taus[3])
    # two-scale: the null is the prior alone (the short process at the lowest scale)
    a0 = math.log(SCALE_BOUNDS[0]) if two_scale else 0.0
    res0 = optimize.minimize_scalar(lambda u: f([u, a0, a0, a0, tp, ta]), bracket=(ls0 - 1, ls0 + 1),
                                    options={"xtol": 1e-3, "maxiter": 40})
    prior_theta = np.array([res0.x, a0, a0, a0, tp, ta])
    prior_m2ll = float(res0.fun)
    n_eval = int(res0.nfev)
    best, best_v = prior_theta, prior_m2ll
    if two_scale:
        grid = (0.5, 1.0, 2.0, 4.0)
    for gp in grid:
        for ga in grid:
            th = np.array([res0.x, 0, 0, 0, math.log(gp), math.log(ga)])
            v = f(th)
            n_eval += 1
            if v < best_v:
                best, best_v = th, v
    lo = np.log([1e-12, SCALE_BOUNDS[0], SCALE_BOUNDS[0], SCALE_BOUNDS[0], TAU_BOUNDS[0], TAU_BOUNDS[0]])
    hi = np.log([1e12, SCALE_BOUNDS[1], SCALE_BOUNDS[1], SCALE_BOUNDS[1], TAU_BOUNDS[1], TAU_BOUNDS[1]])
    free = np.asarray(free, int)
    x0 = np.clip(best, lo, hi)

    def g(u):
        th = x0.copy()
        th[free] = u
        return f(th)
    res = optimize.minimize(g, x0[free], method="L-BFGS-B", bounds=list(zip(lo[free], hi[free])),
                            options={"maxfun": max_eval, "eps": 1e-4, "ftol": 1e-10, "gtol": 1e-3})
    xr = x0.copy()
    xr[free] = res.x
    res.x = xr
    n_eval += int(res.nfev)
    theta = _clip(res.x) if res.fun < best_v else best
    return {"theta": theta, "m2ll": float(min(res.fun, best_v)), "prior_theta": prior_theta,
            "prior_m2ll": prior_m2ll, "evaluations": n_eval}


def estimate_error_model(ne, solved, strip_nodes, prior_sig, prior_taus, opts):
    """The error model to use and how it was found (the entry
    ``estimability.error_model['model']`` of calibration.json): REML on the normal equations
    ``ne`` of one iteration, laid out on ``strip_nodes`` (module docstring). Returns
    ``(sigmas (6,), taus (6,), info)``."""
    idx = np.flatnonzero(np.asarray(solved, bool))
    min_gain = float(opts.get("error_model_min_gain", 10.0))
    Nb = ne.N[np.ix_(idx, idx)]
    try:   # the plain weighted solution's variance factor starts the search
        xb = np.linalg.solve(Nb, ne.b[idx])
        s02 = max((ne.lpl - float(ne.b[idx] @ xb)) / max(ne.q - idx.size, 1), 1e-12)
    except np.linalg.LinAlgError:
        s02 = 1.0
    mode = opts.get("error_model_fit", "tau")
    free = (0, 1, 2, 3, 4, 5) if mode == "all" else (0, 4, 5)
    prob = RemlProblem(ne.N, ne.b, ne.lpl, ne.q, idx, strip_nodes, prior_sig)
    fit = fit_error_model(prob, prior_taus, s02, free=free)
    gain = fit["prior_m2ll"] - fit["m2ll"]
    s0e, sig_e, tau_e = prob.model(fit["theta"])
    info = {"method": "REML on the normal equations of iteration %d, nodes as finely spaced as affordable "
                      "(docs/calibration.md)" % int(opts.get("error_model_iteration", 1)),
            "fit": mode, "likelihood_gain": float(gain), "min_gain": min_gain,
            "evaluations": fit["evaluations"], "variance_factor_observations": float(s0e),
            "prior": _describe(prior_sig, prior_taus), "estimate": _describe(sig_e, tau_e)}
    use = gain > min_gain
    reason = ("the estimate fits better than the prior (2 delta log L %.0f > %g)" % (gain, min_gain) if use
              else "the data do not contradict the prior (2 delta log L %.1f <= %g)" % (gain, min_gain))
    if use and mode == "auto":
        # is the prior's long-correlated process there as well? the prior (long) plus the
        # estimated short process against the short one alone
        two = RemlProblem(ne.N, ne.b, ne.lpl, ne.q, idx, strip_nodes, prior_sig, long_taus=prior_taus)
        fit2 = fit_error_model(two, prior_taus, s0e, free=(0, 4, 5), two_scale=True)
        long_gain = fit["m2ll"] - fit2["m2ll"]
        info["long_process_gain"] = float(long_gain)
        info["evaluations"] += fit2["evaluations"]
        if long_gain > min_gain:
            use = False
            reason = ("the prior's long-correlated process is seen in the data as well (2 delta log L "
                      "%.0f > %g for prior + short against short alone): the prior model is kept" %
                      (long_gain, min_gain))
    info["used"], info["reason"] = ("estimate" if use else "prior"), reason
    sig = sig_e if use else np.asarray(prior_sig, float)
    taus = tau_e if use else list(map(float, prior_taus))
    info["used_model"] = _describe(sig, taus)
    return np.asarray(sig, float), [float(t) for t in taus], info


def _describe(sig, taus) -> dict:
    from .nuisance import NUISANCE_NAMES

    out = {}
    for c, name in enumerate(NUISANCE_NAMES):
        unit = 1.0 if c < 3 else 180.0 * 3600.0 / math.pi
        out[name] = {"sigma": float(sig[c]) * unit, "tau_s": float(taus[c]),
                     "unit": "m" if c < 3 else "arcsec"}
    return out


def node_spacing(taus, sig, strip_spans, opts, floor_s: Optional[float] = None) -> float:
    """Node spacing of the nuisance series for correlation times ``taus``: at most half the
    shortest correlation time of a component in use, at most ``nuisance_seconds``, at least
    what keeps the nodes of all strips within ``max_nuisance_nodes`` (the dense normal
    matrix grows with their square) and at least ``floor_s`` (the estimation layout's)."""
    used = [t for t, s in zip(taus, sig) if s > 0]
    dt = min(float(opts["nuisance_seconds"]), 0.5 * min(used)) if used else float(opts["nuisance_seconds"])
    total = float(sum(strip_spans))
    cap = int(opts["max_nuisance_nodes"])
    n_strips = max(len(strip_spans), 1)
    if cap > n_strips and total > 0:
        dt = max(dt, total / (cap - n_strips))
    if floor_s:
        dt = max(dt, float(floor_s))
    return float(dt)


def prior_model_covariance(ne, solved, prior, strip_nodes, sig_prior, taus_prior, sigma0: float) -> np.ndarray:
    """Covariance (8, 8) of the biases estimated with the nuisance precision ``prior`` (the
    estimated model) if the GNSS/INS errors follow the user's prior model instead
    (``sig_prior``, ``taus_prior``: e.g. a long-correlated process the estimate cannot tell
    from the nugget of the point-patch pairs). The estimate is linear,
    ``z = (N + Q)^-1 (A'W l)`` with the nuisance columns shared by both models, so its error
    covariance is ``(N + Q)^-1 (s0^2 N + Q S Q) (N + Q)^-1`` with ``S`` the prior's node
    covariance (``sigma^2 exp(-|dt| / tau)`` per strip and component): a sandwich that equals
    the model covariance ``(N + Q)^-1`` when both models agree (docs/calibration.md)."""
    M = 8
    idx = np.flatnonzero(np.asarray(solved, bool))
    n_nui = ne.N.shape[0] - M
    full = np.concatenate([idx, M + np.arange(n_nui)])
    m = idx.size
    N = ne.N[np.ix_(full, full)]
    Q = np.asarray(prior, float)
    stiff = np.diag(Q) > 1e15                      # components held at zero
    S = np.zeros((n_nui, n_nui))
    for o, k, step in strip_nodes:
        lag = np.abs(np.subtract.outer(np.arange(k), np.arange(k))) * float(step)
        for c in range(6):
            if sig_prior[c] > 0:
                ix = 6 * (o + np.arange(k)) + c
                S[np.ix_(ix, ix)] = float(sig_prior[c]) ** 2 * np.exp(-lag / float(taus_prior[c]))
    S[stiff, :] = 0.0
    S[:, stiff] = 0.0
    Nf = N.copy()
    Nf[m:, m:] += Q
    rhs = np.zeros((full.size, m))
    rhs[np.arange(m), np.arange(m)] = 1.0
    K = np.linalg.solve(Nf, rhs).T                 # rows of (N + Q)^-1 for the biases
    meat = max(float(sigma0), 1.0) ** 2 * N
    Qm = Q.copy()
    Qm[stiff, :] = 0.0
    Qm[:, stiff] = 0.0
    meat[m:, m:] += Qm @ S @ Qm
    cov = np.zeros((M, M))
    cov[np.ix_(idx, idx)] = K @ meat @ K.T
    return cov
