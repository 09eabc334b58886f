"""Circular and linear error (CE/LE) from covariance matrices (NGA.SIG.0004 Section 6.3).

NGA Eq. 63-64: CE_p comes from the 2x2 horizontal block of the 3x3 ground covariance, LE_p
from ``sigma_Z^2``; the horizontal-vertical correlations are ignored (NGA 6.3).

- ``le(sigma_z, p)``: ``LE_p = z_{(1+p)/2} sigma_z`` (``LE90 = 1.6449 sigma_z``).
- ``ce(cov, p)``: the radius ``r`` with ``P(|e| <= r) = p`` for ``e ~ N(0, C)``, *exact* for
  elliptical errors. With the eigenvalues ``l1 >= l2`` of ``C``, ``|e|^2 = l1 Z1^2 + l2 Z2^2``
  (a weighted sum of two chi-square(1) variables) and (derivation below)

      P(|e| <= r) = 1 - (1 / 2 pi) * integral_0^{2 pi} exp(-r^2 / (2 s(t)^2)) dt,
      s(t)^2 = l1 cos^2 t + l2 sin^2 t.

  Derivation: in polar coordinates the radial integral of the bivariate density over the
  disk is closed-form, ``(1 - exp(-r^2 a(phi)/2)) / a(phi)`` with
  ``a = cos^2 phi / l1 + sin^2 phi / l2``; the substitution ``tan phi = sqrt(l2/l1) tan t``
  turns ``dphi / a`` into ``sqrt(l1 l2) dt`` and gives the form above, which stays smooth
  when ``l2 -> 0`` (the degenerate, linear case ``erf(r / sqrt(2 l1))``). The integrand is
  smooth and periodic, so the midpoint rule on ``[0, pi/2]`` (symmetry) converges
  exponentially (64-128 nodes, 2048 for small ``r / sqrt(l1)``; absolute error < 1e-11 for
  any axis ratio and p >= 0.1, checked against scipy.integrate and erf in the tests).
  ``r`` is then found by safeguarded Newton iteration inside the bracket
  ``[sqrt(l1) z_{(1+p)/2}, sqrt(l1) sqrt(-2 ln(1-p))]`` (the 1-D and the circular cases
  of the larger axis), vectorised over any number of covariances.
- Approximations for comparison (``method=``): ``'circular'`` uses
  ``sigma_c = sqrt((sX^2 + sY^2) / 2)`` in the circular formula ``sqrt(-2 ln(1-p)) sigma_c``
  (``CE90 = 2.1460 sigma_c``), ``'mean'`` uses ``sigma_c = (s1 + s2) / 2`` of the principal
  axes (the usual "CE90 = 2.1460 (s1 + s2)/2" rule, good for s2/s1 > ~0.6), ``'max'`` the larger
  axis (an upper bound). ``'exact'`` is the default.
"""
from __future__ import annotations

import functools

import numpy as np
from scipy.special import ndtri

from ..errors import InputError

__all__ = ["ce", "le", "ce_le", "ce_probability", "relative_covariance", "empirical_ce", "empirical_le",
           "CE90_CIRCULAR", "LE90_FACTOR", "CE_METHODS"]

#: CE90 / sigma for a circular normal error: sqrt(-2 ln 0.1)
CE90_CIRCULAR = float(np.sqrt(-2.0 * np.log(0.1)))
#: LE90 / sigma_z: the 95 % point of the standard normal
LE90_FACTOR = float(ndtri(0.95))
CE_METHODS = ("exact", "circular", "mean", "max")


def _check_p(p):
    p = np.asarray(p, dtype=float)
    if np.any(~np.isfinite(p)) or np.any(p <= 0.0) or np.any(p >= 1.0):
        raise InputError(f"probability level must be strictly between 0 and 1 (e.g. 0.9 for CE90), got {p}")
    return p


def _horizontal(cov):
    """(…,2,2) or (…,3,3) covariances -> principal variances (l1 >= l2) of the 2x2 block."""
    C = np.asarray(cov, dtype=float)
    if C.ndim < 2 or C.shape[-1] != C.shape[-2] or C.shape[-1] not in (2, 3):
        raise InputError(f"covariance must be (…,2,2) horizontal or (…,3,3) ground matrices, got shape {C.shape}")
    if not np.all(np.isfinite(C)):
        raise InputError("covariance contains NaN or infinite values; remove those points first")
    H = C[..., :2, :2]
    a, b, c = H[..., 0, 0], H[..., 1, 1], 0.5 * (H[..., 0, 1] + H[..., 1, 0])
    scale = np.maximum(np.abs(a) + np.abs(b), 1e-300)
    if np.any(np.abs(H[..., 0, 1] - H[..., 1, 0]) > 1e-9 * scale):
        raise InputError("covariance must be symmetric (sigma_XY == sigma_YX)")
    half_tr, half_diff = 0.5 * (a + b), np.hypot(0.5 * (a - b), c)
    l1, l2 = half_tr + half_diff, half_tr - half_diff
    if np.any(l2 < -1e-12 * scale) or np.any(a < 0) or np.any(b < 0):
        raise InputError("covariance is not positive semi-definite (negative variance or |rho| > 1); "
                         "check the variances and the XY covariance")
    return np.maximum(l1, 0.0), np.maximum(l2, 0.0)


def _nodes(n):
    t = (np.arange(n) + 0.5) * (np.pi / 2.0) / n                # midpoints of [0, pi/2]
    return np.cos(t) ** 2, np.sin(t) ** 2


_FAST, _COARSE, _FINE = _nodes(64), _nodes(128), _nodes(2048)
#: below this r / sqrt(l1) the integrand has a sharp edge near t = pi/2: use the fine nodes
_RHO_FINE = 0.5
_CHUNK_VALUES = 1 << 22      # ~32 MB per work array


def _cdf(r2, l1, l2):
    """P(|e|^2 <= r2) for principal variances l1, l2 (1-D arrays of one length) and dP/dr.

    Midpoint rule with 64 nodes where ``r >= sqrt(l1)``, 128 below, 2048 where
    ``r / sqrt(l1) < 0.5`` (low probabilities, where the integrand turns sharply near
    t = pi/2); absolute error below 1e-11 for p >= 0.1.
    """
    P = np.ones_like(r2)
    dP = np.zeros_like(r2)
    pos = l1 > 0
    fine = pos & (r2 < _RHO_FINE ** 2 * l1)
    fast = pos & (r2 >= l1)
    for mask, (c2, s2n) in ((fast, _FAST), (pos & ~fine & ~fast, _COARSE), (fine, _FINE)):
        where = np.flatnonzero(mask)
        step = max(1, _CHUNK_VALUES // c2.size)            # bound the (points x nodes) work arrays
        for start in range(0, where.size, step):
            w = where[start:start + step]
            s2 = l1[w, None] * c2 + l2[w, None] * s2n
            e = np.exp(-r2[w, None] / (2.0 * s2))
            P[w] = 1.0 - e.mean(axis=-1)
            dP[w] = (np.sqrt(r2[w])[:, None] / s2 * e).mean(axis=-1)
    P = np.where(pos, P, (r2 >= 0).astype(float))
    return P, dP


def ce_probability(cov, r):
    """Exact ``P(|e_h| <= r)`` of the horizontal error for covariances (…,2,2) or (…,3,3)."""
    l1, l2 = _horizontal(cov)
    r = np.asarray(r, dtype=float)
    if np.any(r < 0) or np.any(~np.isfinite(r)):
        raise InputError("radius must be a finite non-negative number of metres")
    l1, l2, r = np.broadcast_arrays(l1, l2, r)
    shape = r.shape
    P, _ = _cdf((r * r).ravel(), l1.ravel().astype(float), l2.ravel().astype(float))
    return _out(P.reshape(shape))


def ce(cov, p=0.9, method="exact"):
    """CE_p (circular error at probability ``p``) of horizontal covariances, NGA 6.3 Eq. 64.

    ``cov``: (…,2,2) or (…,3,3) (the upper-left 2x2 block is used); ``p`` scalar or
    broadcastable array; ``method`` one of :data:`CE_METHODS`. Returns an array of shape
    ``…`` (a float for a single matrix). ``ce(C, 0.9)`` is CE90, ``ce(C, 0.5)`` CE50 (CEP).
    """
    p = p_in = _check_p(p)
    if method not in CE_METHODS:
        raise InputError(f"unknown CE method {method!r}; use one of {', '.join(CE_METHODS)}")
    l1, l2 = _horizontal(cov)
    try:
        np.broadcast_shapes(np.shape(l1), np.shape(p))
    except ValueError:
        raise InputError(f"probability levels of shape {np.shape(p)} do not broadcast with "
                         f"{np.shape(l1)} covariances") from None
    k_circ = np.sqrt(-2.0 * np.log1p(-p))
    if method == "circular":
        return _out(k_circ * np.sqrt(0.5 * (l1 + l2)))
    if method == "mean":
        return _out(k_circ * 0.5 * (np.sqrt(l1) + np.sqrt(l2)))
    if method == "max":
        return _out(k_circ * np.sqrt(l1))
    l1, l2, p = (a.ravel().astype(float) for a in np.broadcast_arrays(l1, l2, p))
    shape = np.broadcast_shapes(np.shape(_horizontal(cov)[0]), np.shape(p_in))
    s1 = np.sqrt(l1)
    lo = s1 * ndtri(0.5 * (1.0 + p))          # l2 = 0: the 1-D case
    hi = s1 * np.sqrt(-2.0 * np.log1p(-p))     # l2 = l1: the circular case
    if np.ndim(p_in) == 0 and l1.size > 64:
        # many covariances at one level: CE / s1 depends on q = s2 / s1 only; start from an
        # exactly solved table in q (interpolation error ~1e-8), Newton then polishes
        q = np.sqrt(np.divide(l2, l1, out=np.zeros_like(l2), where=l1 > 0))
        r = np.clip(s1 * np.interp(q, _Q_GRID, _ratio_table(float(p_in))), lo, hi)
    else:
        # start from the circular approximation with the RMS sigma, inside the bracket
        r = np.clip(np.sqrt(-2.0 * np.log1p(-p) * 0.5 * (l1 + l2)), lo, hi)
    for _ in range(100):
        F, dF = _cdf(r * r, l1, l2)
        g = F - p
        lo = np.where(g < 0, r, lo)
        hi = np.where(g > 0, r, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            new = r - np.where(dF > 0, g / dF, np.inf)
        bad = ~np.isfinite(new) | (new <= lo) | (new >= hi)
        new = np.where(bad, 0.5 * (lo + hi), new)
        done = (np.abs(new - r) <= 1e-14 * np.maximum(hi, 1e-300)) | (l1 == 0)
        r = new
        if np.all(done):
            break
    return _out(np.where(l1 == 0, 0.0, r).reshape(shape))


_Q_GRID = np.linspace(0.0, 1.0, 2049)


@functools.lru_cache(maxsize=16)
def _ratio_table(p: float) -> np.ndarray:
    """CE_p / s1 on :data:`_Q_GRID` (s2 / s1), solved exactly by :func:`ce`."""
    return ce(np.stack([np.diag([1.0, q * q]) for q in _Q_GRID[:64]] +
                       [np.diag([1.0, q * q]) for q in _Q_GRID[64:]]), np.full(_Q_GRID.size, p))


def le(sigma_z=None, p=0.9, cov=None):
    """LE_p = z_{(1+p)/2} sigma_z (NGA 6.3): LE90 = 1.6449 sigma_z, LE95 = 1.9600 sigma_z.

    Give ``sigma_z`` (m, any shape) or ``cov`` ((…,3,3): ``sigma_z^2 = cov[..., 2, 2]``, the
    XZ/YZ correlations ignored as NGA 6.3 prescribes).
    """
    p = _check_p(p)
    if (sigma_z is None) == (cov is None):
        raise InputError("le needs exactly one of sigma_z= or cov=")
    if cov is not None:
        C = np.asarray(cov, dtype=float)
        if C.ndim < 2 or C.shape[-2:] != (3, 3):
            raise InputError(f"le(cov=...) needs (…,3,3) ground covariances, got shape {C.shape}")
        var = C[..., 2, 2]
        if np.any(~np.isfinite(var)) or np.any(var < 0):
            raise InputError("sigma_Z^2 must be a finite non-negative variance")
        sigma_z = np.sqrt(var)
    s = np.asarray(sigma_z, dtype=float)
    if np.any(~np.isfinite(s)) or np.any(s < 0):
        raise InputError("sigma_z must be finite and non-negative (metres)")
    return _out(ndtri(0.5 * (1.0 + p)) * s)


def ce_le(cov, p=0.9, method="exact"):
    """(CE_p, LE_p) of (…,3,3) ground covariances (NGA 6.3: e.g. CE90 and LE90)."""
    return ce(cov, p, method), le(cov=cov, p=p)


def _out(a):
    a = np.asarray(a, dtype=float)
    return float(a) if a.ndim == 0 else a


def relative_covariance(joint_cov, i=0, j=1):
    """3x3 covariance of ``P_i - P_j`` from a joint (3N, 3N) covariance (NGA Eq. A-15 / B-5,
    NGA 6.3.2 relative accuracy): ``C_ii + C_jj - C_ij - C_ji``, symmetrised; feed it to
    :func:`ce` / :func:`le`. The one implementation (the propagation and the covariance sets use it)."""
    C = np.asarray(joint_cov, dtype=float)
    if C.ndim != 2 or C.shape[0] != C.shape[1] or C.shape[0] % 3:
        raise InputError(f"joint covariance must be (3N, 3N), got shape {C.shape}")
    n = C.shape[0] // 3
    i, j = int(i), int(j)
    if not (0 <= i < n and 0 <= j < n):
        raise InputError(f"point indices {i}, {j} out of range 0..{n - 1}")
    a, b = slice(3 * i, 3 * i + 3), slice(3 * j, 3 * j + 3)
    rel = C[a, a] + C[b, b] - C[a, b] - C[b, a]
    return 0.5 * (rel + rel.T)


def empirical_ce(errors, p=0.9):
    """CE_p of observed horizontal errors (N,2) or (N,3): the p-quantile of ``hypot(dX, dY)``
    (check points against control; compare with :func:`ce` of the predicted covariance).
    For equal x/y spreads ``ce(..., method='circular')`` is ``1.5175 RMSE_r`` at 90 %."""
    e = np.asarray(errors, dtype=float)
    if e.ndim != 2 or e.shape[1] not in (2, 3) or e.shape[0] == 0 or not np.all(np.isfinite(e)):
        raise InputError("errors must be a finite, non-empty (N, 2) or (N, 3) array of metres")
    return float(np.quantile(np.hypot(e[:, 0], e[:, 1]), float(_check_p(p))))


def empirical_le(dz, p=0.9):
    """LE_p of observed vertical errors (N,): the p-quantile of ``|dZ|``."""
    z = np.asarray(dz, dtype=float).ravel()
    if z.size == 0 or not np.all(np.isfinite(z)):
        raise InputError("vertical errors must be a finite, non-empty array of metres")
    return float(np.quantile(np.abs(z), float(_check_p(p))))
