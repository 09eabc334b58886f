"""Modified least squares (Habib Eq. 22-34, 25, 26, 28), partial sums and estimability."""
import numpy as np
import pytest

from lidarcal.adjustment import (GroupStats, NormalEquations, analyse, correlation, rank1_weight,
                                 reduce_pairs, solve)
from lidarcal.robust import robust_scale, tukey_weights
from lidarcal.errors import DegenerateError


def _rot_to_normal(n):
    """A rotation M whose third row is n (Habib Eq. 30: UVW with W along the patch normal)."""
    n = n / np.linalg.norm(n)
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(a, n)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return np.vstack([u, v, n])


def test_rank1_weight_is_habib_eq_33_and_kills_in_plane_vectors():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(5, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    P = rank1_weight(n, w=4.0)
    for i in range(5):
        M = _rot_to_normal(n[i])
        P_uvw = np.diag([0, 0, 4.0])                        # Habib Eq. 32
        np.testing.assert_allclose(P[i], M.T @ P_uvw @ M, atol=1e-12)   # Eq. 33
        D = M.T @ np.array([rng.normal(), rng.normal(), 0])             # in the patch plane
        np.testing.assert_allclose(P[i] @ D, 0, atol=1e-12)             # Eq. 34
        assert np.linalg.matrix_rank(P[i]) == 1


def test_reduction_equals_full_weighted_normal_equations():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(50, 3, 8))
    y = rng.normal(size=(50, 3))
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w = rng.uniform(0.5, 2, 50)
    P = rank1_weight(n, w)
    N_full = np.einsum("nji,njk,nkl->il", A, P, A)
    b_full = np.einsum("nji,njk,nk->i", A, P, y)
    g, l = reduce_pairs(A, y, n)
    ne = NormalEquations.from_pairs(g, l, w, np.zeros(50, int), "g")
    np.testing.assert_allclose(ne.N, N_full, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ne.b, b_full, rtol=1e-10, atol=1e-10)
    assert ne.lpl == pytest.approx(np.einsum("ni,nij,nj->", y, P, y))


def _synthetic(nobs=3000, seed=0, noise=0.05, cluster_sd=0.0, n_clusters=30):
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(nobs, 8))
    x = rng.normal(size=8) * 0.1
    cl = rng.integers(0, n_clusters, nobs)
    e = rng.normal(0, noise, nobs) + rng.normal(0, cluster_sd, n_clusters)[cl]
    return g, g @ x + e, x, cl


def test_partial_sums_add_up():
    g, l, x, cl = _synthetic()
    w = np.ones(l.size)
    whole = NormalEquations.from_pairs(g, l, w, cl, "a")
    parts = NormalEquations()
    for s in np.array_split(np.arange(l.size), 7):
        parts = parts + NormalEquations.from_pairs(g[s], l[s], w[s], cl[s], "a")
    np.testing.assert_allclose(parts.N, whole.N)
    np.testing.assert_allclose(parts.b, whole.b)
    assert parts.q == whole.q and parts.lpl == pytest.approx(whole.lpl)
    assert set(parts.clusters) == set(whole.clusters)
    for k in whole.clusters:
        np.testing.assert_allclose(parts.clusters[k][0], whole.clusters[k][0])
    assert parts.groups["a"].count == l.size
    assert sum([NormalEquations.from_pairs(g, l, w, cl, "a")], NormalEquations()).q == whole.q


def test_solve_recovers_truth_and_sigma0_eq_28():
    g, l, x, cl = _synthetic(noise=0.05)
    ne = NormalEquations.from_pairs(g, l, np.full(l.size, 1 / 0.05 ** 2), cl, "a")
    sol = solve(ne, np.ones(8, bool), robust_covariance=False)
    np.testing.assert_allclose(sol.delta, np.linalg.lstsq(g, l, rcond=None)[0], atol=1e-10)
    assert sol.sigma0 == pytest.approx(1.0, abs=0.05)
    assert sol.q == l.size and sol.m == 8
    # Eq. 26: sigma0^2 N^-1
    np.testing.assert_allclose(sol.covariance_formal, sol.sigma0 ** 2 * np.linalg.inv(ne.N), rtol=1e-8)
    assert np.all(np.abs(sol.delta - x) < 4 * np.sqrt(np.diag(sol.covariance)))


def test_fixed_parameters_are_held():
    g, l, x, cl = _synthetic(noise=0.01)
    ne = NormalEquations.from_pairs(g, l, np.ones(l.size), cl, "a")
    mask = np.ones(8, bool)
    mask[[2, 6]] = False
    sol = solve(ne, mask, fixed_values=x)
    np.testing.assert_allclose(sol.delta[[2, 6]], x[[2, 6]])
    assert np.all(sol.covariance[[2, 6]] == 0)
    assert np.all(np.abs(sol.delta - x) < 0.01)


def test_cluster_robust_sigma_covers_correlated_errors():
    """Errors shared inside clusters (time-correlated trajectory errors): the formal sigma is far
    too small, the cluster-robust one is about the empirical spread over repeated samples."""
    est, formal, robust = [], [], []
    for seed in range(30):
        g, l, x, cl = _synthetic(nobs=2000, seed=seed, noise=0.01, cluster_sd=0.05, n_clusters=40)
        g[:, 0] = 1.0 + 0.1 * g[:, 0]                       # a parameter that sees the cluster offsets
        l = g @ x + (l - _synthetic(nobs=2000, seed=seed, noise=0.01, cluster_sd=0.05, n_clusters=40)[0] @ x)
        ne = NormalEquations.from_pairs(g, l, np.ones(l.size), cl, "a")
        sol = solve(ne, np.ones(8, bool))
        est.append(sol.delta[0] - x[0])
        formal.append(np.sqrt(sol.covariance_formal[0, 0]))
        robust.append(np.sqrt(sol.covariance[0, 0]))
    spread = np.std(est)
    assert np.median(formal) < 0.3 * spread
    assert 0.6 * spread < np.median(robust) < 1.6 * spread


def test_prior_nuisance_matches_augmented_least_squares():
    rng = np.random.default_rng(5)
    g8 = rng.normal(size=(500, 8))
    gn = rng.normal(size=(500, 4))
    g = np.hstack([g8, gn])
    l = g @ rng.normal(size=12) * 0.1 + rng.normal(0, 0.01, 500)
    w = np.full(500, 1e4)
    prior = np.array([1e2, 1e3, 1e4, 1e5])
    ne = NormalEquations.from_pairs(g, l, w, None, "a")
    sol = solve(ne, np.ones(8, bool), prior=prior)
    Aug = np.vstack([g * np.sqrt(w)[:, None], np.hstack([np.zeros((4, 8)), np.diag(np.sqrt(prior))])])
    yy = np.concatenate([l * np.sqrt(w), np.zeros(4)])
    ref = np.linalg.lstsq(Aug, yy, rcond=None)[0]
    np.testing.assert_allclose(sol.delta, ref[:8], rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(sol.nuisance, ref[8:], rtol=1e-7, atol=1e-10)
    cov_ref = np.linalg.inv(Aug.T @ Aug)[:8, :8] * max(sol.sigma0, 1) ** 2
    np.testing.assert_allclose(sol.covariance, cov_ref, rtol=1e-6)


def test_analyse_reports_invisible_and_dependent_parameters():
    rng = np.random.default_rng(2)
    g = rng.normal(size=(1000, 8))
    g[:, 1] = 0.0                       # dY unseen (e.g. flat terrain)
    g[:, 4] = 2.0 * g[:, 3]             # dphi indistinguishable from dw
    a2 = np.ones((1000, 8))
    ne = NormalEquations.from_pairs(g, g @ np.ones(8), np.ones(1000), None, "a", a2=a2)
    est = analyse(ne, np.ones(8, bool))
    assert not est.solved[1] and "not determinable" in est.reasons["dY"]
    assert est.solved[3] != est.solved[4]
    dropped = "dw" if not est.solved[3] else "dphi"
    assert "dependent" in est.reasons[dropped]
    assert est.solved[[0, 2, 5, 6, 7]].all()
    # solving the held set is refused with a clear message
    with pytest.raises(DegenerateError, match="no information|singular"):
        solve(ne, np.ones(8, bool))


def test_too_few_pairs():
    g, l, x, cl = _synthetic(nobs=6)
    ne = NormalEquations.from_pairs(g, l, np.ones(6), cl, "a")
    with pytest.raises(DegenerateError, match="pairs"):
        solve(ne, np.ones(8, bool))


def test_group_rms_and_robust_helpers():
    g, l, x, cl = _synthetic(nobs=200)
    gs = NormalEquations.from_pairs(g, l, np.ones(200), cl, "a").groups["a"]
    assert gs.rms(None) == pytest.approx(np.sqrt(np.mean(l ** 2)))
    assert gs.rms(x) == pytest.approx(np.sqrt(np.mean((l - g @ x) ** 2)))
    assert GroupStats().count == 0
    r = np.random.default_rng(0).normal(0, 2.0, 20000)
    assert robust_scale(r) == pytest.approx(2.0, rel=0.05)
    w = tukey_weights(np.array([0.0, 1.0, 100.0]), 1.0)
    assert w[0] == 1 and 0 < w[1] < 1 and w[2] == 0
    c = correlation(np.array([[4.0, 2.0], [2.0, 4.0]]))
    np.testing.assert_allclose(c, [[1, 0.5], [0.5, 1]])


def test_consider_covariance_covers_a_wrongly_fixed_parameter():
    """A parameter held at 0 while its true value is drawn from N(0, s^2): the estimates of
    the others scatter as the consider covariance says (closed form and Monte Carlo), also
    with sparse nuisance columns and Gauss-Markov-like priors."""
    import scipy.sparse as sp

    rng = np.random.default_rng(11)
    n = 3000
    g8 = rng.normal(size=(n, 8))
    g8[:, 7] = 0.6 * g8[:, 0] + 0.8 * g8[:, 7]       # dS correlated with dX
    solved = np.ones(8, bool)
    solved[7] = False                                  # dS held fixed
    s_f = 0.5
    consider = np.zeros(8)
    consider[7] = s_f
    nui = sp.random(n, 6, density=0.3, random_state=1, format="csr")
    prior = np.full(6, 4.0)
    est, sig = [], None
    for _ in range(300):
        x_true = np.concatenate([np.zeros(7), [rng.normal(0, s_f)]])
        l = g8 @ x_true + rng.normal(0, 0.01, n)
        g = g8.copy()
        g[:, 7] = 0.0                                  # the fixed column is not in the solve
        G = sp.hstack([sp.csr_matrix(g), nui], format="csr")
        ne = NormalEquations.from_pairs(G, l, np.full(n, 1e4), None, "a", a_full=g8)
        sol = solve(ne, solved, prior=prior, consider=consider)
        est.append(sol.delta[0])
        sig = sol.sigma_consider[0]
    # closed form of the consider term for dX
    Nf = ne.N[:14, :14][np.ix_(list(range(7)) + list(range(8, 14)), list(range(7)) + list(range(8, 14)))]
    Nf[7:, 7:] += np.diag(prior)
    v = np.linalg.solve(Nf, ne.cross()[list(range(7)) + list(range(8, 14)), 7])
    assert sig == pytest.approx(abs(v[0]) * s_f, rel=1e-9)
    assert 0.85 * sig < np.std(est) < 1.15 * sig
    # without a consider sigma the reported dX sigma is far too small
    assert sol.sigma_model[0] < 0.2 * np.std(est)
