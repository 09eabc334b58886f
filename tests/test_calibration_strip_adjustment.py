"""The strip adjustment of the same flight (``apply --trajectory-errors``,
lidarcal/calibration/strip_adjustment.py, docs/calibration.md *Strip adjustment*) against
truth, and the irregular-step Gauss-Markov chain prior in closed form."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from lidarcal.biasmodel import PARAM_NAMES

_spec = importlib.util.spec_from_file_location("_calib_blocks", Path(__file__).with_name("test_calibration.py"))
_tc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_tc)


def test_gauss_markov_chain_precision_is_the_exact_irregular_step_prior():
    """Closed form: the inverse of the chain precision is sigma^2 exp(-|t_i - t_j| / tau) for
    irregular, unsorted times (a turn of 60 s between two strips' nodes as one step); it is
    tridiagonal in time order and equals the regular-step precision for regular steps."""
    from lidarcal.calibration.nuisance import gauss_markov_chain_precision, gauss_markov_precision

    t = np.array([75.0, 0.0, 2.5, 5.0, 7.4, 67.0, 71.0, 160.0])
    sigma, tau = 0.02, 45.0
    Q = gauss_markov_chain_precision(t, sigma, tau)
    cov = sigma ** 2 * np.exp(-np.abs(t[:, None] - t[None, :]) / tau)
    np.testing.assert_allclose(np.linalg.inv(Q), cov, rtol=1e-9, atol=1e-14)
    o = np.argsort(t)
    Qs = Q[np.ix_(o, o)]
    assert np.all(np.triu(Qs, 2) == 0) and np.all(np.tril(Qs, -2) == 0)
    np.testing.assert_allclose(gauss_markov_chain_precision(np.arange(6) * 3.0, 0.1, 30.0),
                               gauss_markov_precision(6, 3.0, 0.1, 30.0), rtol=1e-12)


def test_prior_chain_ties_consecutive_strips_and_independent_does_not():
    from lidarcal.calibration.strip_adjustment import _Nodes, prior_precision

    nodes = _Nodes([np.linspace(0, 6, 50), np.linspace(66, 72, 50)], 3.0)   # 3 nodes each
    sig, taus = np.full(6, 0.02), np.full(6, 60.0)
    cov_chain = np.linalg.inv(prior_precision(nodes, sig, taus, chain=True).toarray())
    cov_ind = np.linalg.inv(prior_precision(nodes, sig, taus, chain=False).toarray())
    i, j = 6 * 2, 6 * 3            # last node of strip 1, first of strip 2 (60 s apart), shift E
    np.testing.assert_allclose(cov_chain[i, j], 0.02 ** 2 * np.exp(-1.0), rtol=1e-9)
    assert abs(cov_ind[i, j]) < 1e-12
    np.testing.assert_allclose(np.diag(cov_chain), np.diag(cov_ind), rtol=1e-9)


def _block_with_errors(seed):
    """The Habib block of test_calibration with constant per-strip GNSS/INS errors; returns the
    inputs and each strip's true errors (drawn as ``block`` draws them)."""
    strips, traj, trues, delta = _tc.block(strip_errors=True, seed=seed)
    rng = np.random.default_rng(100 + seed)
    errs = np.array([rng.normal(0, _tc.STRIP_ERR_SIGMA) for _ in strips])
    return strips, traj, trues, delta, errs


def test_strip_adjustment_recovers_the_strips_errors_and_lowers_the_rmse():
    """Truth: with the biases at their true values the strip adjustment's per-strip errors
    follow the true ones (the strip differences; the common mode is not determined by strip
    differences alone, so the estimates are compared after removing the mean over strips), and
    ``apply --trajectory-errors`` with them lowers the RMSE against the true points on the
    block as a whole and on the strips with the largest errors; old-style entries still apply."""
    from lidarcal.calibration import CalibrationResult, apply_calibration, trajectory_error_at
    from lidarcal.calibration.strip_adjustment import adjust_strips

    strips, traj, trues, delta, errs = _block_with_errors(seed=11)
    res = CalibrationResult(delta=delta.copy(), covariance=np.eye(8) * 1e-8,
                            status={n: "estimated" for n in PARAM_NAMES})
    res.options = {}
    res.trajectory_errors = adjust_strips(strips, traj, res, points_per_pair=12_000)
    assert [e["strip"] for e in res.trajectory_errors] == [s.name for s in strips]
    est = np.array([trajectory_error_at(res, s.require_time()).mean(axis=0) for s in strips])
    # the shift differences between strips: within 1 cm of the truth
    d_est, d_true = est[:, :3] - est[:, :3].mean(0), errs[:, :3] - errs[:, :3].mean(0)
    assert np.abs(d_est[:, 2] - d_true[:, 2]).max() < 0.01, (d_est, d_true)
    assert np.corrcoef(d_est.ravel(), d_true.ravel())[0, 1] > 0.8
    before, after = [], []
    for s, tru in zip(strips, trues):
        x0, _ = apply_calibration(s, traj, res)
        x1, _ = apply_calibration(s, traj, res, trajectory_errors=True)
        before.append(np.sqrt(np.mean(np.sum((x0 - tru) ** 2, 1))))
        after.append(np.sqrt(np.mean(np.sum((x1 - tru) ** 2, 1))))
    before, after = np.array(before), np.array(after)
    assert np.mean(after ** 2) < 0.8 * np.mean(before ** 2), (before, after)
    worst = int(np.argmax(before))
    assert after[worst] < before[worst]
    # an entry without the strip adjustment's keys (older files) is applied the same way
    old = CalibrationResult.from_dict(res.to_dict())
    for e in old.trajectory_errors:
        e.pop("method", None)
    x2, _ = apply_calibration(strips[0], traj, old, trajectory_errors=True)
    x1, _ = apply_calibration(strips[0], traj, res, trajectory_errors=True)
    np.testing.assert_allclose(x1, x2)


def test_strip_adjustment_control_fixes_the_vertical_common_mode():
    """Strip differences cannot see the mean vertical error of the strips; height control
    fixes it: with control the mean estimated vertical shift is within 6 mm of the truth's
    (without control, 1.8 cm off on this block: the prior alone decides the mean)."""
    from lidarcal.calibration import CalibrationResult, trajectory_error_at
    from lidarcal.calibration.strip_adjustment import adjust_strips

    strips, traj, trues, delta, errs = _block_with_errors(seed=11)
    res = CalibrationResult(delta=delta.copy(), covariance=np.eye(8) * 1e-8)
    res.options = {}
    ctrl = _tc.control_points(n=25, sigma=0.005)
    off = []
    for c in (ctrl, None):
        res.trajectory_errors = adjust_strips(strips, traj, res, control=c, points_per_pair=8_000)
        est = np.array([trajectory_error_at(res, s.require_time()).mean(axis=0) for s in strips])
        off.append(abs(est[:, 2].mean() - errs[:, 2].mean()))
    assert off[0] < 0.006 and off[1] > 2 * off[0], off


def test_calibrate_stores_the_strip_adjustment_and_keeps_the_biases():
    """``calibrate``'s last step (:func:`with_strip_adjustment`) replaces the nuisance series in
    ``trajectory_errors`` by the strip adjustment's and says so, without touching the biases;
    ``strip_adjustment_seconds=0`` keeps the nuisances; a bad value is refused."""
    import copy

    from lidarcal.calibration import calibrate
    from lidarcal.calibration.strip_adjustment import with_strip_adjustment
    from lidarcal.errors import InputError

    strips, traj, trues, delta, errs = _block_with_errors(seed=7)
    res0 = calibrate(strips, traj, iterations=2, max_tiles_per_pair=8, max_points_per_pair=6000,
                     strip_adjustment_seconds=0)
    assert "strip_adjustment" not in res0.estimability
    assert res0.trajectory_errors and all("method" not in e for e in res0.trajectory_errors)
    res = with_strip_adjustment(copy.deepcopy(res0), strips, traj, None,
                                dict(res0.options, strip_adjustment_seconds=1.0))
    info = res.estimability["strip_adjustment"]
    assert info["observations"] > 1000 and info["node_seconds"] == 1.0 and info["nodes"][0] >= 10
    assert [e["strip"] for e in res.trajectory_errors] == [s.name for s in strips]
    assert all(e["method"] == "strip_adjustment" for e in res.trajectory_errors)
    np.testing.assert_array_equal(res0.delta, res.delta)
    assert res.timings["strip_adjustment_s"] > 0
    with pytest.raises(InputError, match="strip_adjustment_seconds"):
        with_strip_adjustment(res0, strips, traj, None, dict(res0.options, strip_adjustment_seconds=-1))
    with pytest.raises(InputError, match="strip_adjustment_seconds"):
        calibrate(strips, traj, strip_adjustment_seconds=-1)   # refused before any work
    # GNSS errors correlated over less than two node spacings: skipped, the nuisances kept
    short = copy.deepcopy(res0)
    for name in ("shift_X", "shift_Y", "shift_Z"):
        short.estimability["error_model"][name]["tau_s"] = 0.8
    out = with_strip_adjustment(short, strips, traj, None, dict(res0.options, strip_adjustment_seconds=1.0))
    assert out.estimability["strip_adjustment"]["skipped"].startswith("strip adjustment skipped")
    assert out.trajectory_errors == res0.trajectory_errors


def test_error_model_of_takes_the_model_the_calibration_used():
    """Whatever sigma/tau the calibration reports per component (e.g. estimated from the data)
    is the prior; otherwise the options; the vertical series is always estimated."""
    from lidarcal.calibration import CalibrationResult
    from lidarcal.calibration.strip_adjustment import error_model_of

    res = CalibrationResult(delta=np.zeros(8), covariance=np.zeros((8, 8)))
    res.options = {"position_sigma_m": [0.02, 0.02, 0.0], "position_tau_s": 30.0,
                   "attitude_sigma_deg": [0.0025, 0.0025, 0.005], "attitude_tau_s": 60.0}
    sig, taus = error_model_of(res)
    np.testing.assert_allclose(sig[:3], [0.02, 0.02, 0.03])
    np.testing.assert_allclose(sig[3:], np.radians([0.0025, 0.0025, 0.005]))
    res.estimability = {"error_model": {"shift_Y": {"sigma": 0.05, "tau_s": 7.0},
                                        "heading": {"sigma": 36.0, "tau_s": 200.0}, "model": {}}}
    sig, taus = error_model_of(res)
    assert sig[1] == 0.05 and taus[1] == 7.0 and taus[0] == 30.0
    np.testing.assert_allclose(sig[5], np.radians(0.01))
    assert taus[5] == 200.0


def test_apply_carries_the_range_and_scale_refinement():
    """The entries' ``bias_refinement`` (dr, dS) is applied with ``--trajectory-errors`` exactly
    as if it were part of the biases; without it (older files) nothing is added."""
    from lidarcal.calibration import CalibrationResult, apply_calibration
    from lidarcal.calibration.apply import bias_refinement

    strips, traj, _, delta = _tc.block(seed=3)
    s = strips[0]
    t0, t1 = float(s.gps_time.min()), float(s.gps_time.max())
    entry = {"strip": s.name, "t0": t0, "step": t1 - t0, "nodes": 2, "values": [[0.0] * 6] * 2}
    ref = np.zeros(8)
    ref[6], ref[7] = 0.05, 2e-4
    old = CalibrationResult(delta=delta.copy(), covariance=np.eye(8) * 1e-8, trajectory_errors=[dict(entry)])
    new = CalibrationResult(delta=delta.copy(), covariance=np.eye(8) * 1e-8,
                            trajectory_errors=[dict(entry, bias_refinement=ref.tolist())])
    moved = CalibrationResult(delta=delta + ref, covariance=np.eye(8) * 1e-8)
    assert bias_refinement(old) is None
    np.testing.assert_allclose(bias_refinement(new), ref)
    x_new, _ = apply_calibration(s, traj, new, trajectory_errors=True)
    x_moved, _ = apply_calibration(s, traj, moved)
    np.testing.assert_allclose(x_new, x_moved, atol=1e-9)
    x_old, _ = apply_calibration(s, traj, old, trajectory_errors=True)
    x_plain, _ = apply_calibration(s, traj, old)
    np.testing.assert_allclose(x_old, x_plain, atol=1e-12)
    assert np.abs(x_new - x_old).max() > 0.01
