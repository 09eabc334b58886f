"""Modified least squares of point-patch pairs (Habib Section 2.3.2, Eq. 22-34) and estimability.

Each pair i contributes the 3-vector observation ``y_i`` (Habib Eq. 11 or 12) with design
block ``A_i`` (3 x 8) and the rank-1 weight ``P'_i = w_i n_i n_i^T`` (Habib Eq. 30-33: the
weight matrix rotated into the patch frame UVW keeps only P_W, then rotated back). Because
``P'`` has rank one, each pair is exactly the scalar equation

    l_i = n_i . y_i  =  g_i . delta + e_i,     g_i = A_i^T n_i,   weight w_i

so ``N = sum w g g^T = sum A^T P' A`` and ``b = sum w g l = sum A^T P' y`` (Habib Eq. 25),
``Cov = sigma0^2 N^-1`` (Eq. 26) and ``sigma0^2 = e^T P' e / (q - m)`` with q the number of
pairs, i.e. the sum of the ranks of P' (Eq. 28).

:class:`NormalEquations` holds the partial sums of one tile (or of many); they add, so tiles
can be processed on any engine. Besides N, b and l^T P l it keeps, per *cluster* (a strip
pair and a block of ``cluster_seconds`` of flight time, or one control point), the sums
needed for a cluster-robust covariance, and per *group* (strip pair / control) unweighted
sums for RMS normal distances at any delta.

Honest sigmas (decision, see docs/calibration.md): errors of the trajectory are correlated in
time, so the pairs are not independent and ``sigma0^2 N^-1`` is far too optimistic. The
reported covariance is the cluster-robust ("sandwich") covariance
``N^-1 (sum_j s_j s_j^T) N^-1 * J/(J-1)``, with ``s_j = b_j - N_j delta`` the score of cluster
j, which is valid whatever the correlation inside a cluster; it is never taken smaller than
the formal one (elementwise on the diagonal through a scalar inflation when needed).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .biasmodel import PARAM_NAMES
from .errors import DegenerateError

log = logging.getLogger(__name__)
M = len(PARAM_NAMES)


def rank1_weight(normal: np.ndarray, w=1.0) -> np.ndarray:
    """Habib Eq. 30-33: ``P' = M^T diag(0, 0, P_W) M = P_W n n^T`` for (n, 3) unit normals."""
    normal = np.asarray(normal, float).reshape(-1, 3)
    w = np.broadcast_to(np.asarray(w, float), (normal.shape[0],))
    return w[:, None, None] * normal[:, :, None] * normal[:, None, :]


def reduce_pairs(A: np.ndarray, y: np.ndarray, normal: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Rank-1 reduction of 3-vector observations: ``g = A^T n`` (n, 8), ``l = n . y`` (n,)."""
    g = np.einsum("nij,ni->nj", A, normal)
    l = np.einsum("ni,ni->n", y, normal)
    return g, l


@dataclass
class GroupStats:
    """Unweighted sums of one group (a strip pair or the control) for RMS at any delta."""

    count: int = 0
    sum_l2: float = 0.0
    sum_gl: np.ndarray = field(default_factory=lambda: np.zeros(M))
    sum_gg: np.ndarray = field(default_factory=lambda: np.zeros((M, M)))

    def __add__(self, other: "GroupStats") -> "GroupStats":
        return GroupStats(self.count + other.count, self.sum_l2 + other.sum_l2,
                          self.sum_gl + other.sum_gl, self.sum_gg + other.sum_gg)

    def rms(self, delta=None) -> float:
        """RMS of ``l - g.delta`` over the group (the normal distances after applying delta)."""
        if self.count == 0:
            return float("nan")
        d = np.zeros(M) if delta is None else np.asarray(delta, float)
        ss = self.sum_l2 - 2 * d @ self.sum_gl + d @ self.sum_gg @ d
        return float(np.sqrt(max(ss, 0.0) / self.count))


def _cluster_sums(inv, nc, gm, gwm, l, g, wr, sparse):
    """Per cluster (``inv``: each pair's cluster, 0..nc-1): ``(N_j, b_j)`` of the bias columns
    and, with the weighted residuals ``wr``, the scores ``sum w r g`` on all columns (rows of
    ``S``). One small matrix product per cluster on its rows (contiguous when the pairs come
    in time order, as the calibration's do)."""
    import scipy.sparse as sp

    order = None if np.all(inv[1:] >= inv[:-1]) else np.argsort(inv, kind="stable")
    if order is not None:
        inv, gm, gwm, l = inv[order], gm[order], gwm[order], l[order]
        g = g[order]
        wr = None if wr is None else wr[order]
    cut = np.searchsorted(inv, np.arange(nc + 1))
    out = []
    S = None if wr is None else np.zeros((nc, g.shape[1]))
    for j in range(nc):
        s = slice(cut[j], cut[j + 1])
        out.append((gwm[s].T @ gm[s], gwm[s].T @ l[s]))
        if wr is not None:
            S[j] = (sp.csr_matrix(wr[s]) @ g[s]).toarray().ravel() if sparse else wr[s] @ g[s]
    return out, S


@dataclass
class NormalEquations:
    """Additive partial sums of the modified least squares (Habib Eq. 25, 28).

    ``N`` (P, P), ``b`` (P,) = A^T P' y, ``lpl`` = y^T P' y, ``q`` = number of pairs (sum of
    the ranks of P'), ``clusters`` key -> (N_j, b_j) of the first 8 (bias) unknowns,
    ``groups`` name -> :class:`GroupStats`, ``R`` (8,) reference sums for :func:`analyse`.
    P = 8 bias parameters, plus nuisance parameters when the caller appends them.
    """

    N: Optional[np.ndarray] = None
    b: Optional[np.ndarray] = None
    lpl: float = 0.0
    q: int = 0
    clusters: Dict[tuple, Tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    groups: Dict[str, GroupStats] = field(default_factory=dict)
    R: np.ndarray = field(default_factory=lambda: np.zeros(M))
    scores: Dict[tuple, np.ndarray] = field(default_factory=dict)
    Nx: Optional[np.ndarray] = None   # (P, 8) sum w g a^T with a the pairs' full bias columns

    @classmethod
    def from_pairs(cls, g, l: np.ndarray, w: np.ndarray, cluster: Optional[np.ndarray],
                   group: str, a2: Optional[np.ndarray] = None,
                   resid: Optional[np.ndarray] = None,
                   a_full: Optional[np.ndarray] = None) -> "NormalEquations":
        """Sums of scalar pairs ``l = g.x`` with weights ``w`` (Habib Eq. 25 after the rank-1
        reduction). ``g`` is (n, P) with the 8 bias columns first, dense or a scipy.sparse
        matrix (nuisance columns touch few parameters per pair); ``cluster`` (n,) int labels
        or None; ``a2`` (n, 8): squared 3D column norms of each pair's A (the parameter's full
        effect), whose weighted sum ``R`` is the reference of the visibility test; ``resid``
        (n,): residuals ``l - g.x`` at the current estimate, whose per-cluster scores
        ``sum w r g`` (all P columns) feed the cluster-robust covariance with nuisances;
        ``a_full`` (n, 8): the pairs' bias columns before any was moved to the observation side
        (the range bias, see :mod:`lidarcal.calibration`), whose cross sums ``Nx = sum w g a^T``
        give the sensitivity of the estimate to parameters held fixed ("consider" covariance).
        """
        import scipy.sparse as sp

        l = np.asarray(l, float).reshape(-1)
        w = np.asarray(w, float).reshape(-1)
        sparse = sp.issparse(g)
        if sparse:
            g = g.tocsr()
            P = g.shape[1]
        else:
            g = np.asarray(g, float)
            P = g.shape[-1] if g.ndim == 2 else M
            g = g.reshape(l.size, P)
        ne = cls(N=np.zeros((P, P)), b=np.zeros(P))
        if l.size == 0:
            ne.groups[group] = GroupStats()
            return ne
        if sparse:
            gm = g[:, :M].toarray()
            gw_s = sp.diags(w) @ g
            ne.N = np.asarray((g.T @ gw_s).todense())
            ne.b = np.asarray(gw_s.T @ l).reshape(P)
            gwm = gm * w[:, None]
        else:
            gm = g[:, :M]
            gw = g * w[:, None]
            ne.N = gw.T @ g
            ne.b = gw.T @ l
            gwm = gw[:, :M]
        ne.lpl = float(np.sum(w * l * l))
        ne.q = int(np.count_nonzero(w > 0))
        if a_full is not None:
            aw = np.asarray(a_full, float).reshape(l.size, M) * w[:, None]
            ne.Nx = np.asarray(g.T @ aw).reshape(P, M)
        if cluster is not None:
            labels, inv = np.unique(np.asarray(cluster), return_inverse=True)
            wr = None if resid is None else w * np.asarray(resid, float).reshape(-1)
            sums, S = _cluster_sums(inv, labels.size, gm, gwm, l, g, wr, sparse)
            ne.clusters = {(group, int(lab)): v for lab, v in zip(labels, sums)}
            if wr is not None:
                ne.scores = {(group, int(lab)): S[i] for i, lab in enumerate(labels)}
        ne.groups[group] = GroupStats(int(l.size), float(np.sum(l * l)), gm.T @ l, gm.T @ gm)
        if a2 is not None:
            ne.R = (np.asarray(a2, float).reshape(-1, M) * w[:, None]).sum(axis=0)
        return ne

    def __add__(self, other: "NormalEquations") -> "NormalEquations":
        if other is None or other == 0:
            return self
        if self.N is None:
            return other
        if other.N is None:
            return self
        clusters = dict(self.clusters)
        for key, (n2, b2) in other.clusters.items():
            if key in clusters:
                n1, b1 = clusters[key]
                clusters[key] = (n1 + n2, b1 + b2)
            else:
                clusters[key] = (n2, b2)
        groups = dict(self.groups)
        for key, gs in other.groups.items():
            groups[key] = groups[key] + gs if key in groups else gs
        scores = dict(self.scores)
        for key, sc in other.scores.items():
            scores[key] = scores[key] + sc if key in scores else sc
        if self.Nx is None and other.Nx is None:
            Nx = None
        else:
            Nx = self.cross() + other.cross()
        return NormalEquations(self.N + other.N, self.b + other.b, self.lpl + other.lpl,
                               self.q + other.q, clusters, groups, self.R + other.R, scores, Nx)

    __radd__ = __add__

    def cross(self) -> np.ndarray:
        """``Nx`` (P, 8): cross sums of all unknowns with the full bias columns (``N[:, :8]``
        when no column was moved to the observation side)."""
        return self.N[:, :M] if self.Nx is None else self.Nx

    @property
    def size(self) -> int:
        return 0 if self.N is None else int(self.N.shape[0])

    def epe(self, x) -> float:
        """``e^T P' e`` at ``x`` from the sums: l'Pl - 2 x.b + x' N x."""
        d = np.asarray(x, float)
        return float(self.lpl - 2 * d @ self.b + d @ self.N @ d)


@dataclass
class Solution:
    """Result of :func:`solve`: (8,) bias delta and (8, 8) covariances, zeros where fixed;
    ``nuisance`` the estimated nuisance parameters (empty without them)."""

    delta: np.ndarray
    covariance: np.ndarray
    covariance_formal: np.ndarray
    sigma0: float
    q: int
    m: int
    solved: np.ndarray  # bool (8,)
    clusters: int
    inflation: np.ndarray  # (8,) reported sigma / sigma0-N^-1 sigma without nuisances
    nuisance: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sigma_model: np.ndarray = field(default_factory=lambda: np.zeros(M))   # from the (augmented) model
    sigma_robust: np.ndarray = field(default_factory=lambda: np.zeros(M))  # cluster-robust (0: none)
    sigma_consider: np.ndarray = field(default_factory=lambda: np.zeros(M))  # from fixed parameters


def _consider(ne, Ninv, unknowns, idx, cov, consider, carried):
    """Add the "consider" covariance of parameters held fixed (or carried on the observation
    side) to ``cov`` (8, 8) in place; returns the added sigmas (8,).

    A parameter f held at a value that is wrong by e_f moves the estimate by
    ``(N^-1 sum w g a_f) e_f`` (``a_f`` its full column, ``ne.cross()``), so with an a-priori
    sigma s_f the estimate's covariance grows by ``s_f^2 v v^T`` (consider parameters, as in
    orbit determination). ``carried``: estimated parameters whose column was moved to the
    observation side in part of the pairs (at their estimate); their own sigma is used.
    """
    m = idx.size
    extra = np.zeros((m, m))
    X = ne.cross()
    for j in range(M):
        if j in idx:
            if carried is None or not carried[j]:
                continue
            col = X[unknowns, j] - ne.N[unknowns, j]
            sj = float(np.sqrt(cov[j, j]))
        else:
            if consider is None or not consider[j] > 0:
                continue
            col = X[unknowns, j]
            sj = float(consider[j])
        v = (Ninv @ col)[:m]
        if j in idx:
            v[list(idx).index(j)] = 0.0
        extra += sj ** 2 * np.outer(v, v)
    cov[np.ix_(idx, idx)] += extra
    out = np.zeros(M)
    out[idx] = np.sqrt(np.clip(np.diag(extra), 0, None))
    return out


def solve(ne: NormalEquations, solved: Sequence[bool], fixed_values=None,
          robust_covariance: bool = True, prior: Optional[np.ndarray] = None,
          consider: Optional[np.ndarray] = None, carried: Optional[np.ndarray] = None) -> Solution:
    """Habib Eq. 25, 26, 28 on the ``solved`` bias parameters; the others are held at ``fixed_values``.

    ``prior`` (P - 8,) weights (1 / sigma^2, same units as the pair weights) or a (P - 8, P - 8)
    precision matrix of zero-mean pseudo-observations of the nuisance parameters that follow
    the 8 biases in ``ne`` (trajectory errors, see :mod:`lidarcal.calibration`). With nuisances
    the reported covariance has the correlations of ``max(sigma0, 1)^2 (N + Q)^-1`` (bias
    block) and per parameter the larger of its sigma and the cluster-robust one of the
    augmented system, ``(N + Q)^-1 (sum_j s_j s_j^T J/(J-1) + Q) (N + Q)^-1`` with ``s_j`` the
    scores of cluster j (``ne.scores``): valid when the nuisance model leaves correlated errors
    behind. Without nuisances the cluster-robust one of the module docstring;
    ``covariance_formal`` is always ``sigma0^2 N^-1`` of the biases alone.

    ``consider`` (8,): a-priori sigmas of parameters held fixed (0: none) and ``carried`` (8,)
    bool: solved parameters moved to the observation side in part of the pairs; their effect
    is added to the reported covariance (:func:`_consider`, ``Solution.sigma_consider``).

    Raises :class:`DegenerateError` when the reduced normal matrix is singular or q <= m.
    """
    solved = np.asarray(solved, bool)
    P = ne.size
    n_nui = P - M
    fixed = np.zeros(M) if fixed_values is None else np.asarray(fixed_values, float)
    fixed = np.where(solved, 0.0, fixed)
    idx = np.flatnonzero(solved)
    fix_idx = np.flatnonzero(~solved)
    m = idx.size
    if m == 0:
        raise DegenerateError("no bias parameter can be estimated from this data; add strips, "
                              "overlap or control (see the estimability report)")
    if ne.q <= m:
        raise DegenerateError(f"only {ne.q} point-patch pairs for {m} unknowns; the strips do not "
                              "overlap enough: check --pairs, the thresholds, or add strips")

    Nb_inv = _inverse(ne.N[np.ix_(idx, idx)])          # bias-only system (Habib Eq. 26)
    if n_nui:
        return _solve_with_nuisances(ne, idx, fix_idx, fixed, prior, Nb_inv, robust_covariance,
                                     consider, carried, solved)
    return _solve_biases(ne, idx, fix_idx, fixed, Nb_inv, robust_covariance, consider, carried, solved)


def _inverse(Nr):
    """Inverse of a normal matrix through its correlation scaling; refuses singular ones."""
    scale = np.sqrt(np.diag(Nr))
    if np.any(scale <= 0):
        raise DegenerateError("a solved parameter has no information (zero column of N); hold "
                              "it fixed (--params)")
    Ns = Nr / np.outer(scale, scale)
    cond = np.linalg.cond(Ns)
    if not np.isfinite(cond) or cond > 1e12:
        raise DegenerateError(f"the normal matrix is singular (condition {cond:.3g}); hold more "
                              "parameters fixed (--params)")
    return np.linalg.inv(Ns) / np.outer(scale, scale)


def _solve_with_nuisances(ne, idx, fix_idx, fixed, prior, Nb_inv, robust_covariance, consider,
                          carried, solved) -> Solution:
    """Habib Eq. 25, 28 on the biases and the nuisances with their prior precision ``Q``; the
    covariance: model ``max(sigma0, 1)^2 (N + Q)^-1`` with per parameter the larger of its and
    the cluster-robust sigma of the augmented system (see :func:`solve`)."""
    P = ne.size
    n_nui = P - M
    m = idx.size
    Q = None if prior is None else np.asarray(prior, float)
    if Q is None or Q.shape not in ((n_nui,), (n_nui, n_nui)):
        raise ValueError("prior weights (a vector) or a prior precision matrix are needed for "
                         "every nuisance parameter")
    if Q.ndim == 1:
        Q = np.diag(Q)
    full = np.concatenate([idx, M + np.arange(n_nui)])
    Nf = ne.N[np.ix_(full, full)].copy()
    Nf[m:, m:] += Q
    bf = ne.b[full] - ne.N[np.ix_(full, fix_idx)] @ fixed[fix_idx]
    Nf_inv = _inverse(Nf)
    xf = Nf_inv @ bf
    x_all = np.zeros(P)
    x_all[:M] = fixed
    x_all[full] = xf
    # redundancy: q pairs + n_nui pseudo-observations - (m + n_nui) unknowns (Habib Eq. 28)
    epe = ne.epe(x_all) + float(xf[m:] @ Q @ xf[m:])
    sigma0 = float(np.sqrt(max(epe, 0.0) / (ne.q - m)))
    delta = x_all[:M].copy()
    model = max(sigma0, 1.0) ** 2 * Nf_inv[:m, :m]
    sig = np.sqrt(np.diag(model))
    s_model, s_rob = np.zeros(M), np.zeros(M)
    s_model[idx] = sig
    J = len(ne.scores)
    if robust_covariance and J > m + 1:
        # cluster-robust covariance of the augmented system: the scores of the pairs (per
        # cluster, at the previous iteration's estimate) plus the prior's own information
        meat = np.zeros((full.size, full.size))
        for sc in ne.scores.values():
            v = sc[full]
            meat += np.outer(v, v)
        meat *= J / (J - 1.0)
        meat[m:, m:] += Q
        sand = (Nf_inv @ meat @ Nf_inv)[:m, :m]
        s_rob[idx] = np.sqrt(np.clip(np.diag(sand), 0, None))
        sig = np.maximum(sig, s_rob[idx])
    # the model's correlations (stable, positive definite) with the larger of both sigmas
    ms = np.sqrt(np.diag(model))
    cov = np.zeros((M, M))
    cov[np.ix_(idx, idx)] = model / np.outer(ms, ms) * np.outer(sig, sig)
    s_con = _consider(ne, Nf_inv, full, idx, cov, consider, carried)
    cov_f = np.zeros((M, M))
    cov_f[np.ix_(idx, idx)] = sigma0 ** 2 * Nb_inv
    infl = np.ones(M)
    infl[idx] = np.sqrt(np.diag(cov)[idx] / np.maximum(np.diag(cov_f)[idx], 1e-300))
    return Solution(delta, cov, cov_f, sigma0, ne.q, m, solved, J, infl, x_all[M:], s_model, s_rob,
                    s_con)


def _solve_biases(ne, idx, fix_idx, fixed, Nb_inv, robust_covariance, consider, carried,
                  solved) -> Solution:
    """Habib Eq. 25, 26, 28 on the biases alone, with the cluster-robust (sandwich) covariance
    of the module docstring, never below the formal one."""
    m = idx.size
    bb = ne.b[idx] - ne.N[np.ix_(idx, fix_idx)] @ fixed[fix_idx]
    xr = Nb_inv @ bb
    delta = fixed.copy()
    delta[idx] = xr
    epe = ne.epe(delta)
    sigma0 = float(np.sqrt(max(epe, 0.0) / (ne.q - m)))
    cov_f = np.zeros((M, M))
    cov_f[np.ix_(idx, idx)] = sigma0 ** 2 * Nb_inv
    cov = cov_f.copy()
    J = len(ne.clusters)
    infl = np.ones(M)
    if robust_covariance and J > m + 1:
        meat = np.zeros((m, m))
        for Nj, bj in ne.clusters.values():
            s = bj[idx] - Nj[np.ix_(idx, idx)] @ xr - Nj[np.ix_(idx, fix_idx)] @ fixed[fix_idx]
            meat += np.outer(s, s)
        sand = Nb_inv @ meat @ Nb_inv * (J / (J - 1.0))
        f_diag = np.diag(cov_f)[idx]
        s_diag = np.diag(sand)
        # never below the formal sigmas: D C D with C the sandwich correlation and D the larger
        # of the two sigmas (still a valid covariance)
        sig = np.sqrt(np.maximum(s_diag, f_diag))
        corr = sand / np.sqrt(np.outer(s_diag, s_diag))
        cov[np.ix_(idx, idx)] = corr * np.outer(sig, sig)
        infl[idx] = np.sqrt(np.diag(cov)[idx] / np.maximum(f_diag, 1e-300))
        s_rob = np.zeros(M)
        s_rob[idx] = np.sqrt(s_diag)
    else:
        s_rob = np.zeros(M)
    s_con = _consider(ne, Nb_inv, idx, idx, cov, consider, carried)
    return Solution(delta, cov, cov_f, sigma0, ne.q, m, solved, J, infl, np.zeros(0),
                    np.sqrt(np.clip(np.diag(cov_f), 0, None)), s_rob, s_con)


def correlation(cov: np.ndarray) -> np.ndarray:
    """Correlation matrix of a covariance (zeros where a variance is zero)."""
    s = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        c = cov / np.outer(s, s)
    c[~np.isfinite(c)] = 0.0
    return c


@dataclass
class Estimability:
    """Outcome of :func:`analyse`: which parameters are solved, why the others are fixed."""

    solved: np.ndarray
    reasons: Dict[str, str]
    rank: int
    condition: float
    visibility: Dict[str, float]
    warnings: List[str]


def analyse(ne: NormalEquations, candidates: Sequence[bool], *, min_visibility: float = 1e-4,
            max_condition: float = 1e8, reasons: Optional[Dict[str, str]] = None,
            reference: Optional[np.ndarray] = None, forced: Sequence[bool] = ()) -> Estimability:
    """Decide which candidate parameters the normal matrix can determine (Habib Section 2.2).

    ``visibility_j = N_jj / R_jj``: the share of the parameter's 3D effect that lies along the
    patch normals (``reference`` R = the same sums with P = w I, i.e. the full 3D effect);
    below ``min_visibility`` the data do not see the parameter (e.g. planimetric biases on
    flat terrain). Then, on the correlation-scaled normal matrix, the parameter with the
    largest variance inflation is held fixed while the condition number exceeds
    ``max_condition``. ``forced`` parameters (user's --params) are never dropped here.
    """
    cand = np.asarray(candidates, bool).copy()
    forced = np.asarray(forced, bool) if len(forced) else np.zeros(M, bool)
    reasons = dict(reasons or {})
    warnings: List[str] = []
    Nm = ne.N[:M, :M]
    diag = np.diag(Nm)
    ref = (ne.R if np.any(ne.R > 0) else diag) if reference is None else np.asarray(reference, float)
    vis = {}
    for j, name in enumerate(PARAM_NAMES):
        v = float(diag[j] / ref[j]) if ref[j] > 0 else 0.0
        vis[name] = v
        if cand[j] and not forced[j] and (diag[j] <= 0 or v < min_visibility):
            cand[j] = False
            reasons[name] = (f"not determinable: the patch normals see {v:.1e} of its effect "
                             "(flat terrain or no discrepancy for this flight configuration)")
    cond = float("inf")
    while True:
        idx = np.flatnonzero(cand)
        if idx.size == 0:
            cond = float("nan")
            break
        Nr = Nm[np.ix_(idx, idx)]
        s = np.sqrt(np.diag(Nr))
        C = Nr / np.outer(s, s)
        cond = float(np.linalg.cond(C))
        if np.isfinite(cond) and cond <= max_condition:
            break
        # the weakest direction of the scaled normal matrix: hold fixed the parameter that
        # dominates it (largest share of the eigenvector of the smallest eigenvalue)
        evals, evecs = np.linalg.eigh(C)
        share = np.abs(evecs[:, 0])
        share = np.where(forced[idx], -np.inf, share)
        if not np.any(np.isfinite(share)):
            warnings.append(f"normal matrix ill-conditioned ({cond:.2g}) but all parameters forced")
            break
        k = int(np.argmax(share))
        worst = idx[k]
        partners = [PARAM_NAMES[idx[i]] for i in np.argsort(-np.abs(evecs[:, 0]))[:3] if idx[i] != worst
                    and abs(evecs[i, 0]) > 0.2]
        cand[worst] = False
        reasons[PARAM_NAMES[worst]] = (f"not determinable: dependent on {', '.join(partners) or 'the others'} "
                                       f"(condition {cond:.2g} of the scaled normal matrix)")
    rank = int(np.linalg.matrix_rank(Nm[np.ix_(idx, idx)] / np.outer(np.sqrt(np.diag(Nm)[idx]), np.sqrt(np.diag(Nm)[idx])))) if idx.size else 0
    return Estimability(cand, reasons, rank, cond, vis, warnings)
