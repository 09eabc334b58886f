"""The GNSS/INS error model estimated from the data (lidarcal.calibration.error_model;
docs/calibration.md, *The error model estimated from the data*): REML against a known answer,
synthetic observations of first-order Gauss-Markov series with known sigma and tau."""
from types import SimpleNamespace

import numpy as np
import pytest

from lidarcal.calibration.error_model import RemlProblem, estimate_error_model, gm_blocks, node_spacing
from lidarcal.calibration.nuisance import gauss_markov_precision

M = 8


def _gm(n, dt, sigma, tau, rng):
    rho = np.exp(-dt / tau)
    x = np.empty(n)
    x[0] = rng.normal(0, sigma)
    w = rng.normal(0, sigma * np.sqrt(1 - rho ** 2), n)
    for i in range(1, n):
        x[i] = rho * x[i - 1] + w[i]
    return x


def _synthetic(seed, sig, taus, h=0.5, n_strips=4, span=10.0, n_obs=2500, noise=0.01, exact=False):
    """Normal equations of scalar observations ``l = a.b + sum_c g_c e_c(t) + noise``: 8 biases
    with random columns, six GM error series per strip (sampled finely, linear nodes ``h``
    apart in the model; ``exact``: the process at the nodes, linear between them, i.e. the
    model holds exactly), attitude columns scaled by a 600 m lever like Habib Eq. 8's."""
    rng = np.random.default_rng(seed)
    k = int(round(span / h)) + 1
    strip_nodes = [(s * k, k, h) for s in range(n_strips)]
    P = M + 6 * k * n_strips
    As, ls = [], []
    bias = rng.normal(0, 1, M)
    fdt = 0.05
    nf = int(span / fdt) + 1
    for s in range(n_strips):
        proc = np.stack([_gm(nf, fdt, sig[c], taus[c], rng) for c in range(6)], 1)
        t = rng.uniform(0, span, n_obs)
        coef = rng.normal(0, 1, (n_obs, 6))
        coef[:, 3:] *= 600.0
        A = np.zeros((n_obs, P))
        A[:, :M] = rng.normal(0, 0.3, (n_obs, M))
        f = t / h
        j = np.clip(np.floor(f).astype(int), 0, k - 2)
        fr = f - j
        rows = np.arange(n_obs)
        for c in range(6):
            A[rows, M + 6 * (s * k + j) + c] += coef[:, c] * (1 - fr)
            A[rows, M + 6 * (s * k + j + 1) + c] += coef[:, c] * fr
        As.append(A)
        if exact:
            xn = np.stack([_gm(k, h, sig[c], taus[c], rng) for c in range(6)], 1)
            e = xn[j] * (1 - fr)[:, None] + xn[j + 1] * fr[:, None]
        else:
            e = proc[np.round(t / fdt).astype(int)]
        ls.append(A[:, :M] @ bias + np.sum(coef * e, 1) + rng.normal(0, noise, n_obs))
    A, l = np.vstack(As), np.concatenate(ls)
    w = np.full(l.size, 100.0)       # a-priori 0.1 m: the variance factor is estimated
    return SimpleNamespace(N=A.T @ (A * w[:, None]), b=A.T @ (w * l), lpl=float(w @ (l * l)), q=l.size), \
        strip_nodes


SIG = np.array([0.02, 0.02, 0.03, *np.radians([0.0015, 0.0015, 0.003])])


def test_gm_blocks_are_the_exact_gauss_markov_precision_and_its_determinant():
    nodes = [(0, 5, 0.7), (5, 3, 1.1)]
    taus = [2.0] * 3 + [5.0] * 3
    r, c, v, logdet_cov = gm_blocks(nodes, SIG, taus, np.arange(48))
    Q = np.zeros((48, 48))
    np.add.at(Q, (r, c), v)
    ref = np.zeros((48, 48))
    for o, k, h in nodes:
        for comp in range(6):
            ix = 6 * (o + np.arange(k)) + comp
            ref[np.ix_(ix, ix)] = gauss_markov_precision(k, h, SIG[comp], taus[comp])
    assert np.allclose(Q, ref, rtol=1e-10, atol=0)
    assert logdet_cov == pytest.approx(-np.linalg.slogdet(ref)[1], rel=1e-9)


@pytest.mark.parametrize("taus, span, h", [([2.0] * 3 + [1.0] * 3, 10.0, 0.5),
                                           ([30.0] * 3 + [60.0] * 3, 100.0, 4.0)])
def test_reml_recovers_the_simulated_sigma_and_tau(taus, span, h):
    """Known answer: the estimator recovers the correlation times within 35 % and the sigmas
    within 25 % (``error_model_fit='all'``), starting from a wrong prior (tau 30 s / 60 s,
    attitude sigmas 5/3 of the truth)."""
    ne, nodes = _synthetic(1, SIG, taus, h=h, span=span)
    prior = SIG * np.array([1, 1, 1, 5 / 3, 5 / 3, 5 / 3])
    sig, tau, info = estimate_error_model(ne, np.ones(M, bool), nodes, prior, [30.0] * 3 + [60.0] * 3,
                                          {"error_model_fit": "all"})
    assert info["used"] == "estimate"
    assert np.allclose(tau, taus, rtol=0.35), tau
    assert np.allclose(sig, SIG, rtol=0.25), sig / SIG


def test_the_prior_is_kept_when_the_data_do_not_contradict_it():
    """When the prior is the truth (and the node model exact) the likelihood gain of the
    estimate stays below the threshold (a likelihood-ratio test): the prior is used as given."""
    taus = [30.0] * 3 + [60.0] * 3
    ne, nodes = _synthetic(2, SIG, taus, h=4.0, span=100.0, exact=True)
    sig, tau, info = estimate_error_model(ne, np.ones(M, bool), nodes, SIG, taus, {})
    assert info["used"] == "prior" and info["likelihood_gain"] < info["min_gain"]
    assert list(tau) == taus and np.array_equal(sig, SIG)


def test_remlproblem_drops_components_that_are_not_nuisances():
    ne, nodes = _synthetic(3, SIG, [5.0] * 6, n_strips=2, n_obs=400)
    sig = SIG.copy()
    sig[2] = 0.0                      # vertical shift held at zero (vertical_nuisance=False)
    prob = RemlProblem(ne.N, ne.b, ne.lpl, ne.q, np.arange(M), nodes, sig)
    assert prob.C0.shape[0] == M + 5 * sum(k for _, k, _ in nodes)
    assert np.isfinite(prob.minus2loglik(np.log([0.01, 1, 1, 1, 5.0, 5.0])))


def test_node_spacing_follows_tau_within_its_bounds():
    opts = {"nuisance_seconds": 3.0, "max_nuisance_nodes": 160}
    assert node_spacing([2.0] * 6, SIG, [10.0] * 5, opts) == pytest.approx(1.0)
    assert node_spacing([60.0] * 6, SIG, [10.0] * 5, opts) == pytest.approx(3.0)
    # the node budget: 10 strips of 100 s cannot have nodes 0.25 s apart
    dt = node_spacing([0.5] * 6, SIG, [100.0] * 10, opts)
    assert dt == pytest.approx(1000.0 / 150.0)
    assert node_spacing([0.5] * 6, SIG, [10.0] * 2, opts, floor_s=0.5) == pytest.approx(0.5)


def test_prior_model_covariance_is_the_error_covariance_under_the_prior():
    """Known answer (Monte Carlo): biases estimated with a short-correlated nuisance model while
    the errors follow a long-correlated one; the sandwich of prior_model_covariance matches the
    empirical covariance of the estimates, and equals (N + Q)^-1 when both models agree."""
    from lidarcal.calibration.error_model import prior_model_covariance
    from lidarcal.calibration.nuisance import nuisance_prior

    rng = np.random.default_rng(7)
    nodes = [(0, 5, 2.0), (5, 5, 2.0)]
    n_nui = 60
    n_obs = 300
    A = rng.normal(0, 1, (n_obs, M + n_nui))
    A[:, M:] *= (rng.random((n_obs, n_nui)) < 0.15)          # each pair sees a few nodes
    A[:, M:] *= 20.0
    ne = SimpleNamespace(N=A.T @ A)
    solved = np.ones(M, bool)
    sig = np.array([0.02, 0.02, 0.03, 1e-4, 1e-4, 2e-4])
    long_t, short_t = [60.0] * 6, [0.5] * 6
    Q_long = nuisance_prior(nodes, 10, sig, long_t)
    Q_short = nuisance_prior(nodes, 10, sig, short_t)
    # identity: both models agree
    cov_same = prior_model_covariance(ne, solved, Q_long, nodes, sig, long_t, 1.0)
    Nf = ne.N.copy()
    Nf[M:, M:] += Q_long
    assert np.allclose(cov_same, np.linalg.inv(Nf)[:M, :M], rtol=1e-6, atol=1e-12)
    # Monte Carlo: estimate with Q_short, errors from the long model
    cov = prior_model_covariance(ne, solved, Q_short, nodes, sig, long_t, 1.0)
    Ls = np.linalg.cholesky(np.linalg.inv(Q_long))
    Nf = ne.N.copy()
    Nf[M:, M:] += Q_short
    X = Ls @ rng.normal(size=(n_nui, 3000))
    L = A[:, M:] @ X + rng.normal(size=(n_obs, 3000))
    est = (np.linalg.inv(Nf)[:M] @ A.T) @ L
    emp = np.cov(est)
    assert np.allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(cov)), rtol=0.08)
    assert np.all(np.diag(cov) >= np.diag(np.linalg.inv(Nf)[:M, :M]) * 0.99)


def test_report_shows_the_error_model_used_and_the_prior():
    from lidarcal.quality.report import _model_sections

    class Rep:
        def __init__(self):
            self.paragraphs, self.tables = [], []

        def paragraph(self, text):
            self.paragraphs.append(text)

        def table(self, rows, header, caption=""):
            self.tables.append((rows, header, caption))

    est = {"error_model": {
        "shift_X": {"unit": "m", "sigma": 0.02, "tau_s": 1.5, "prior_sigma": 0.02, "prior_tau_s": 30.0,
                    "rms": 0.01, "variance_factor": 0.8, "implied_tau_s": 1.2},
        "model": {"used": "estimate", "method": "REML", "likelihood_gain": 42.0, "node_seconds": 0.5}}}
    rep = Rep()
    _model_sections(rep, est)
    assert any("used: estimate" in p and "42.0" in p for p in rep.paragraphs)
    rows, header, _ = rep.tables[0]
    assert len(rows) == 1 and rows[0][0] == "shift_X" and "tau used (s)" in header and "prior tau (s)" in header
    assert rows[0][3] == "1.5" and rows[0][5] == "30"


@pytest.mark.parametrize("bad", [{"error_model": "guess"}, {"error_model_fit": "sigma"},
                                 {"max_nuisance_nodes": 1}, {"error_model_seconds": 0.0}])
def test_error_model_options_are_checked(bad):
    from lidarcal.calibration.options import _options
    from lidarcal.errors import InputError

    with pytest.raises(InputError):
        _options(bad)
    assert _options({})["error_model"] == "auto"      # the prior unless the data reject it (docs/calibration.md)
