"""Nuisance layout of the calibration: the GNSS/INS trajectory errors of every strip as
first-order Gauss-Markov series sampled at nodes (docs/calibration.md, *Honest sigmas*).

Decision: GNSS/INS errors are first-order Gauss-Markov processes with correlation times of
tens of seconds (as POS error models and the simulator have them), independent between strips
(minutes of turn apart). Each strip's six errors (E, N, U shift, pitch, roll, heading) are
sampled at nodes at most ``nuisance_seconds`` apart and interpolated linearly; their prior is
the exact GM precision of the nodes (:func:`gauss_markov_precision`), so neighbouring nodes
are tied together as strongly as the process ties them. The six columns of a node enter the
observations like the lever-arm shift and the boresight columns dw, dphi, dk of Habib Eq. 8
(:func:`lidarcal.calibration.observations._nuisance_block`).
"""
from __future__ import annotations

from typing import List, Tuple

import numpy as np

#: order of the six nuisances of a node (shifts in m, attitude errors in rad)
NUISANCE_NAMES = ("shift_X", "shift_Y", "shift_Z", "pitch", "roll", "heading")


def gauss_markov_precision(n_nodes: int, step: float, sigma: float, tau: float) -> np.ndarray:
    """Precision matrix of a stationary first-order Gauss-Markov process (standard deviation
    ``sigma``, correlation time ``tau``) sampled at ``n_nodes`` nodes ``step`` apart:
    ``x_1 ~ N(0, sigma^2)``, ``x_{i+1} = rho x_i + w``, ``rho = exp(-step / tau)``,
    ``w ~ N(0, sigma^2 (1 - rho^2))``: tridiagonal, its inverse is ``sigma^2 rho^|i-j|``."""
    Q = np.zeros((n_nodes, n_nodes))
    if n_nodes == 1 or step <= 0:
        Q[:] = 1.0 / sigma ** 2 if n_nodes == 1 else 0.0
        return Q
    rho = float(np.exp(-step / tau))
    c = 1.0 / (sigma ** 2 * (1.0 - rho ** 2))
    i = np.arange(n_nodes)
    Q[i, i] = c * (1.0 + rho ** 2)
    Q[0, 0] = Q[-1, -1] = c
    Q[i[:-1], i[1:]] = Q[i[1:], i[:-1]] = -c * rho
    return Q


def gauss_markov_chain_precision(times, sigma: float, tau: float) -> np.ndarray:
    """Precision matrix of a stationary first-order Gauss-Markov process (``sigma``, ``tau``)
    sampled at arbitrary, possibly irregular ``times`` (any order): the exact prior of one error
    series through the whole flight (docs/calibration.md, *Strip adjustment*).

    In time order, ``x_{k+1} = rho_k x_k + w_k`` with ``rho_k = exp(-dt_k / tau)`` and
    ``w_k ~ N(0, sigma^2 (1 - rho_k^2))``, so the precision is tridiagonal in time order and its
    inverse is ``sigma^2 exp(-|t_i - t_j| / tau)``; a turn between two strips is one long step.
    Returned in the order of ``times``. Times closer than 1 ms are kept 1 ms apart (a
    repeated time would make the process degenerate)."""
    t = np.asarray(times, float).reshape(-1)
    n = t.size
    Q = np.zeros((n, n))
    if n == 0:
        return Q
    order = np.argsort(t, kind="stable")
    ts = t[order]
    dt = np.maximum(np.diff(ts), 1e-3)
    rho = np.exp(-dt / float(tau))
    c = 1.0 / (1.0 - rho ** 2)                 # inverse innovation variance / sigma^-2
    d = np.ones(n)
    d[:-1] += c * rho ** 2                     # x_k enters the next step's innovation
    d[1:] += c - 1.0                            # and its own (first node: its marginal)
    Qs = np.diag(d)
    i = np.arange(n - 1)
    Qs[i, i + 1] = Qs[i + 1, i] = -c * rho
    Qs /= float(sigma) ** 2
    Q[np.ix_(order, order)] = Qs
    return Q


def nuisance_layout(data, node_dt: float) -> Tuple[List[tuple], int]:
    """Nodes of every strip's error series, at most ``node_dt`` s apart (0: one node per strip).

    Sets on each :class:`~lidarcal.calibration.observations._StripData` the global node before
    and after each used point (``node``, ``node1``) and the linear interpolation weight of the
    later one (``frac``). Returns ``([(first node, nodes, step s) per strip], total nodes)``.
    """
    node_dt = float(node_dt or 0.0)
    n_node = 0
    strip_nodes = []
    for d in data:
        t0s = float(d.t.min()) if d.t.size else 0.0
        span = (float(d.t.max()) - t0s) if d.t.size else 0.0
        k = max(2, int(np.ceil(span / node_dt)) + 1) if node_dt > 0 and span > 0 else 1
        step = span / (k - 1) if k > 1 else 0.0
        if k > 1:
            f = (d.t - t0s) / step
            j = np.clip(np.floor(f).astype(np.int64), 0, k - 2)
            d.frac = np.clip(f - j, 0.0, 1.0)
            d.node, d.node1 = n_node + j, n_node + j + 1
        else:
            d.frac = np.zeros(d.t.size)
            d.node = d.node1 = np.full(d.t.size, n_node, np.int64)
        strip_nodes.append((n_node, k, step))
        n_node += k
    return strip_nodes, n_node


def error_model(opts: dict, has_vctrl: bool) -> Tuple[np.ndarray, List[float]]:
    """The six a-priori sigmas (shift E, N, U in m; pitch, roll, heading in rad; 0 = not a
    nuisance) and correlation times (s) of the nuisances, from the options."""
    att = np.radians(opts["attitude_sigma_deg"])        # roll, pitch, heading
    pos = np.asarray(opts["position_sigma_m"], float).copy()
    vn = opts["vertical_nuisance"]
    if vn is False or (vn == "auto" and has_vctrl):
        pos[2] = 0.0
    sig = np.concatenate([pos, [att[1], att[0], att[2]]])  # order: shifts, pitch, roll, heading
    taus = [float(opts["position_tau_s"])] * 3 + [float(opts["attitude_tau_s"])] * 3
    return sig, taus


def nuisance_prior(strip_nodes, n_node: int, sig, taus) -> np.ndarray:
    """Block-diagonal prior precision of all nodes (per strip and component the exact GM
    precision, :func:`gauss_markov_precision`; sigma 0: held at zero by a stiff prior)."""
    prior = np.zeros((6 * n_node, 6 * n_node))
    for o, k, step in strip_nodes:
        for c in range(6):
            ix = 6 * (o + np.arange(k)) + c
            if sig[c] > 0:
                prior[np.ix_(ix, ix)] = gauss_markov_precision(k, step, sig[c], taus[c])
            else:   # sigma 0: that error is not a nuisance (held at zero)
                prior[ix, ix] = 1e16
    return prior


def estimated_error_model(nuisance: np.ndarray, strip_nodes, sig, taus) -> dict:
    """The GNSS/INS error model seen in the estimated nuisances, next to the prior (issue 11).

    Per component (shift E, N, U; pitch, roll, heading): the RMS of the estimated node values
    and the variance factor ``x^T Q x / n`` of the component's prior (Helmert's estimate
    without the redundancy correction: about 1 or below when the errors fit the prior, well
    above 1 when the nuisances take up a signal the prior does not expect, e.g. a bias they
    cannot be told from); and the lag-one correlation of the node series over all strips,
    with the correlation time it implies (``-step / ln rho``). Diagnostic only: the prior is
    not changed (docs/calibration.md, *Robustness matrix*, why).
    """
    x = np.asarray(nuisance, float).reshape(-1, 6)
    out = {}
    for c, name in enumerate(NUISANCE_NAMES):
        if not sig[c] > 0:
            continue
        q, n, num, den, steps = 0.0, 0, 0.0, 0.0, []
        for o, k, step in strip_nodes:
            v = x[o:o + k, c]
            q += float(v @ gauss_markov_precision(k, step, sig[c], taus[c]) @ v)
            n += k
            if k > 2:
                u = v - v.mean()
                num += float(u[1:] @ u[:-1])
                den += float(u @ u)
                steps.append(step)
        rho = num / den if den > 0 else float("nan")
        tau = float(-np.mean(steps) / np.log(rho)) if steps and 0 < rho < 1 else float("nan")
        unit = 1.0 if c < 3 else 180.0 * 3600.0 / np.pi      # m, or arc-seconds for the angles
        out[name] = {"prior_sigma": float(sig[c] * unit), "prior_tau_s": float(taus[c]),
                     "rms": float(np.sqrt(np.mean(x[:, c] ** 2)) * unit),
                     "variance_factor": q / max(n, 1),
                     "lag1_correlation": rho if np.isfinite(rho) else None,
                     "implied_tau_s": tau if np.isfinite(tau) else None,
                     "unit": "m" if c < 3 else "arcsec"}
    return out
