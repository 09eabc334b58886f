"""Per-point TPU (lidarcal.csm.tpu): closed forms, file formats, real samples vs Monte Carlo."""
import hashlib
import json
import zlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidarcal.csm import load_uncertainty, point_tpu
from lidarcal.csm.tpu import UNCERTAINTY_KEYS, covariance_matrices, tpu_file
from lidarcal.errors import InputError, TimeSpanError

DEG = np.pi / 180
ENU = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
ZERO = {k: 0.0 for k in UNCERTAINTY_KEYS}


def _level_north(n=11):
    t = np.linspace(0, 10, n)
    return {"time": t, "xyz": np.c_[np.zeros(n), 50.0 * t, np.full(n, 1000.0)],
            "roll": np.zeros(n), "pitch": np.zeros(n), "heading": np.zeros(n)}


# ---------------------------------------------------------------- closed forms

def test_closed_form_level_flight():
    traj = _level_north()
    t = np.array([5.0, 5.0])
    S = np.array([0.0, 250.0, 1000.0])
    xyz = S + np.array([[0.0, 0, -1000], [300.0, 0, -1000]])
    # range only: sigma along the unit line of sight
    r = point_tpu(xyz, t, traj, dict(ZERO, range=0.05))
    assert r["std_z"][0] == pytest.approx(0.05, rel=1e-12)
    los = np.array([300.0, 0, -1000]) / np.hypot(300, 1000)
    assert r["std_x"][1] == pytest.approx(0.05 * abs(los[0]), rel=1e-9)
    assert r["cov_xz"][1] == pytest.approx(0.05 ** 2 * los[0] * los[2], rel=1e-9)
    # roll only (heading north: roll axis = north): J = (-H, 0, -x) sigma
    s = 1e-4
    r = point_tpu(xyz, t, traj, dict(ZERO, roll=s))
    np.testing.assert_allclose(r["std_x"], 1000 * s, rtol=1e-9)
    np.testing.assert_allclose(r["std_z"], [0.0, 300 * s], rtol=1e-9, atol=1e-15)
    assert r["cov_xz"][1] == pytest.approx(1000 * 300 * s * s, rel=1e-9)
    # pitch only: along-track displacement H sigma, no vertical at nadir
    r = point_tpu(xyz, t, traj, dict(ZERO, pitch=s))
    np.testing.assert_allclose(r["std_y"], 1000 * s, rtol=1e-9)
    # yaw only: rotation about the vertical moves the off-nadir point along track by x sigma
    r = point_tpu(xyz, t, traj, dict(ZERO, yaw=s))
    np.testing.assert_allclose(r["std_y"], [0.0, 300 * s], rtol=1e-9, atol=1e-15)
    # position only: copied through
    r = point_tpu(xyz, t, traj, dict(ZERO, sensor_x=0.1, sensor_y=0.2, sensor_z=0.3))
    np.testing.assert_allclose(np.c_[r["std_x"], r["std_y"], r["std_z"]], [[0.1, 0.2, 0.3]] * 2)
    C = covariance_matrices(r)
    assert C.shape == (2, 3, 3) and np.allclose(C, np.swapaxes(C, 1, 2))


def test_covariances_are_psd_and_heading_rotates_them():
    rng = np.random.default_rng(3)
    n = 500
    t = np.linspace(0, 10, 11)
    unc = dict(ZERO, roll=5e-5, pitch=5e-5, yaw=8e-5, range=0.02, sensor_x=0.03, sensor_y=0.03,
               sensor_z=0.05, beam_divergence=3e-4, lever_arm_x=0.01)
    tp = rng.uniform(0, 10, n)
    off = np.c_[rng.uniform(-500, 500, n), np.zeros(n), np.full(n, -1000.0)]
    north = dict(_level_north(), roll=0.02 * np.ones(11))
    east = {"time": t, "xyz": np.c_[50.0 * t, np.zeros(11), np.full(11, 1000.0)],
            "roll": 0.02 * np.ones(11), "pitch": np.zeros(11), "heading": np.full(11, np.pi / 2)}
    a = point_tpu(off + north["xyz"][0] + [0, 1, 0] * (50 * tp[:, None]), tp, north, unc)
    # the same geometry flown east: lateral offset along -north
    off_e = np.c_[np.zeros(n), -off[:, 0], off[:, 2]]
    b = point_tpu(off_e + [1, 0, 0] * (50 * tp[:, None]) + [0, 0, 1000], tp, east, unc)
    np.testing.assert_allclose(a["std_x"], b["std_y"], rtol=1e-9)
    np.testing.assert_allclose(a["std_y"], b["std_x"], rtol=1e-9)
    np.testing.assert_allclose(a["std_z"], b["std_z"], rtol=1e-9)
    assert np.linalg.eigvalsh(covariance_matrices(a)).min() > 0


# ---------------------------------------------------------------- formats and errors

def test_load_titan_json_converts_units(real_data):
    u = load_uncertainty(real_data / "ncalm-titan" / "Titan-C2-1064nm.json")
    assert u["range"] == 0.008
    assert u["roll"] == pytest.approx(0.005 * DEG) and u["pitch"] == pytest.approx(0.005 * DEG)
    assert u["yaw"] == pytest.approx(0.007 * DEG)
    assert u["boresight_yaw"] == pytest.approx(0.004 * DEG)
    assert u["sensor_x"] == u["sensor_y"] == 0.01 and u["sensor_z"] == 0.02
    assert u["lever_arm_z"] == 0.02 and u["scan_angle"] == pytest.approx(0.001 * DEG)
    assert u["beam_divergence"] == pytest.approx(0.49e-3)


def test_load_leeward_toml(real_data):
    u = load_uncertainty(real_data / "leeward" / "config.toml")
    assert u["sensor_z"] == 0.1 and u["yaw"] == pytest.approx(5.235988e-5)
    assert u["boresight_yaw"] == pytest.approx(6.981317e-5) and u["range"] == 0.02
    assert u["beam_divergence"] == pytest.approx(0.25e-3)


def test_bad_inputs(tmp_path):
    traj = _level_north()
    xyz = np.array([[0.0, 250, 0]])
    with pytest.raises(InputError, match="unknown uncertainty keys"):
        point_tpu(xyz, [5.0], traj, {"rnage": 0.1})
    with pytest.raises(InputError, match=">= 0"):
        point_tpu(xyz, [5.0], traj, {"range": -0.1})
    with pytest.raises(TimeSpanError):
        point_tpu(xyz, [500.0], traj, {"range": 0.1})
    with pytest.raises(InputError, match="do not match"):
        point_tpu(xyz, [5.0, 6.0], traj, {"range": 0.1})
    bad = tmp_path / "u.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid"):
        load_uncertainty(bad)
    with pytest.raises(InputError, match="cannot read"):
        load_uncertainty(tmp_path / "missing.json")
    flat = tmp_path / "flat.json"
    flat.write_text(json.dumps({"range": 0.03, "roll": 1e-4}))
    assert load_uncertainty(flat)["range"] == 0.03


# ---------------------------------------------------------------- independent Monte Carlo

def _mc_covariance(xyz, t, traj, u, m, rng):
    """Georeference each point m times with sampled observation errors.

    Independent of lidarcal.csm: attitude matrices from scipy's Rotation, positions and
    angles from lidarcal.trajectory.Trajectory, the beam perturbed as rotations of the sensor.
    """
    n = len(t)
    S = traj.position(t)
    roll, pitch, _ = traj.attitude(t)
    head = traj.grid_heading(t)
    roll = np.zeros(n) if roll is None else roll
    pitch = np.zeros(n) if pitch is None else pitch
    C = ENU @ Rotation.from_euler("ZYX", np.c_[head, pitch, roll]).as_matrix()
    w = np.einsum("nji,nj->ni", C, xyz - S)
    rho = np.linalg.norm(w, axis=1)
    b0 = w / rho[:, None]
    rep = lambda a: np.repeat(a, m, axis=0)  # noqa: E731
    N = n * m
    g = lambda s, k=1: rng.normal(0.0, s, (N, k)) if k > 1 else rng.normal(0.0, s, N)  # noqa: E731
    att = Rotation.from_euler("ZYX", np.c_[rep(head) + g(u["yaw"]), rep(pitch) + g(u["pitch"]),
                                           rep(roll) + g(u["roll"])]).as_matrix()
    bore = Rotation.from_euler("ZYX", np.c_[g(u["boresight_yaw"]), g(u["boresight_pitch"]),
                                            g(u["boresight_roll"])]).as_matrix()
    sd = u["beam_divergence"] / 4
    scan = Rotation.from_rotvec(np.c_[g(u["scan_angle"]) + g(sd), g(sd), np.zeros(N)]).as_matrix()
    beam = np.einsum("nij,nj->ni", bore @ scan, rep(b0)) * (rep(rho) + g(u["range"]))[:, None]
    lever = g(1.0, 3) * [u["lever_arm_x"], u["lever_arm_y"], u["lever_arm_z"]]
    X = rep(S) + g(1.0, 3) * [u["sensor_x"], u["sensor_y"], u["sensor_z"]] \
        + np.einsum("ij,njk,nk->ni", ENU, att, lever + beam)
    X = X.reshape(n, m, 3)
    d = X - X.mean(axis=1, keepdims=True)
    return np.einsum("nmi,nmj->nij", d, d) / (m - 1), rho


def _compare(xyz, t, traj, u, seed, m=4000):
    rng = np.random.default_rng(seed)
    mc, rho = _mc_covariance(xyz, t, traj, u, m, rng)
    C = covariance_matrices(point_tpu(xyz, t, traj, u))
    d = np.sqrt(np.einsum("nii->ni", C))
    se = np.sqrt((d[:, :, None] ** 2 * d[:, None, :] ** 2 + C ** 2) / m)  # std error of a sample cov
    z = np.abs(mc - C) / (se + 1e-9 * d.max() ** 2)  # floor: float round-off of the MC
    assert z.max() < 5.5, f"MC disagrees: max {z.max():.1f} standard errors"
    big = d > 1e-3 * d.max()
    ratio = np.sqrt(np.einsum("nii->ni", mc))[big] / d[big]
    assert np.all(np.abs(ratio - 1) < 0.06 * np.sqrt(4000 / m)), ratio
    return C, rho


def _read(real_data, las, traj, crs=None):
    from lidarcal.io.las import read_las
    from lidarcal.trajectory import read_trajectory
    s = read_las(real_data / las)
    tr = read_trajectory(real_data / traj, crs=s.crs or crs, time_system=s.time_system)
    return s, tr


def test_titan_sample_tpu_plausible_and_matches_monte_carlo(real_data):
    s, tr = _read(real_data, "ncalm-titan/112-one-scan-cycle.laz", "ncalm-titan/112-trajectory.txt")
    u = load_uncertainty(real_data / "ncalm-titan" / "Titan-C2-1064nm.json")
    r = point_tpu(s.xyz, s.gps_time, tr, u, scan_angle=s.dims["scan_angle"])
    assert len(r["std_z"]) == s.n and all(np.all(np.isfinite(v)) for v in r.values())
    # about 580 m range: vertical sigma a few cm, horizontal dominated by divergence + attitude
    assert 0.02 < np.median(r["std_z"]) < 0.06
    assert 0.04 < np.median(np.hypot(r["std_x"], r["std_y"])) < 0.2
    # vertical sigma grows off nadir (attitude errors times lateral distance)
    sa = np.abs(s.dims["scan_angle"])
    assert np.corrcoef(sa, r["std_z"])[0, 1] > 0.8
    idx = np.linspace(0, s.n - 1, 30).astype(int)
    _, rho = _compare(s.xyz[idx], s.gps_time[idx], tr, u, seed=11)
    assert 540 < rho.min() and rho.max() < 620


def test_leeward_sample_tpu_matches_monte_carlo(real_data):
    s, tr = _read(real_data, "leeward/points.las", "leeward/sbet.out", crs="EPSG:32611")
    u = load_uncertainty(real_data / "leeward" / "config.toml")
    r = point_tpu(s.xyz, s.gps_time, tr, u, scan_angle=s.dims["scan_angle"])
    # 4.4-5.3 km ranges, 0.1 m GNSS height sigma: decimetres
    assert 0.1 <= np.median(r["std_z"]) < 0.4
    assert np.all(r["std_z"] >= 0.1 - 1e-9)  # never below the GNSS height sigma
    idx = np.linspace(0, s.n - 1, 25).astype(int)
    _, rho = _compare(s.xyz[idx], s.gps_time[idx], tr, u, seed=12)
    assert 4300 < rho.min() and rho.max() < 5400


def test_tpu_file_writes_extra_dims_and_leaves_input(real_data, tmp_path):
    import laspy
    src = real_data / "ncalm-titan" / "112-one-scan-cycle.laz"
    before = hashlib.sha256(src.read_bytes()).hexdigest()
    out = tmp_path / "tpu.laz"
    summary = tpu_file(src, out, real_data / "ncalm-titan" / "112-trajectory.txt",
                       real_data / "ncalm-titan" / "Titan-C2-1064nm.json")
    assert hashlib.sha256(src.read_bytes()).hexdigest() == before
    las = laspy.read(str(out))
    assert len(las.points) == summary["points"] == 6184
    z = np.asarray(las["TpuStdZ"])
    assert 0.02 < np.median(z) < 0.06 and summary["median_std_z"] == pytest.approx(np.median(z), rel=1e-6)
    for name in ("TpuStdX", "TpuStdY", "TpuCovXY", "TpuCovXZ", "TpuCovYZ"):
        assert name in las.point_format.dimension_names


@pytest.mark.parametrize("key", [k for k in UNCERTAINTY_KEYS])
def test_each_error_source_alone_matches_monte_carlo(real_data, key):
    """One source at a time on the Titan geometry, so a wrong term cannot hide behind the others."""
    s, tr = _read(real_data, "ncalm-titan/112-one-scan-cycle.laz", "ncalm-titan/112-trajectory.txt")
    u = load_uncertainty(real_data / "ncalm-titan" / "Titan-C2-1064nm.json")
    u1 = dict(ZERO, **{key: u[key]})
    idx = np.linspace(0, s.n - 1, 12).astype(int)
    C, _ = _compare(s.xyz[idx], s.gps_time[idx], tr, u1, seed=zlib.crc32(key.encode()) % 1000, m=2000)  # stable across runs
    assert np.all(np.einsum("nii->n", C) > 0)


def test_cli_tpu_with_covariance_sets(real_data, tmp_path, capsys):
    from lidarcal.cli import main
    from lidarcal.csm.precomputed import read_sets
    out = tmp_path / "lw.las"
    rc = main(["tpu", str(real_data / "leeward" / "points.las"), str(out), "--trajectory",
               str(real_data / "leeward" / "sbet.out"), "--uncertainty", str(real_data / "leeward" / "config.toml"),
               "--crs", "EPSG:32611", "--covariance-sets", "--no-progress"])
    assert rc == 0 and "median std Z" in capsys.readouterr().out
    ids, sets = read_sets(out)
    assert ids.size == 1325 and sets.ids.size > 1
    # a trajectory of another flight: one clear error line, exit 2
    rc = main(["tpu", str(real_data / "ncalm-titan" / "112-one-scan-cycle.laz"), str(tmp_path / "x.laz"),
               "--trajectory", str(real_data / "leeward" / "sbet.out"), "--crs", "EPSG:32615",
               "--uncertainty", str(real_data / "ncalm-titan" / "Titan-C2-1064nm.json"), "--no-progress"])
    assert rc == 2 and "do not overlap in time" in capsys.readouterr().err
    assert not (tmp_path / "x.laz").exists()


def test_tpu_predicts_simulated_vertical_errors(small_mission):
    """Simulated points minus truth (injected biases removed, Habib Eq. 13): the pooled vertical
    RMS error agrees with the pooled predicted sigma (GNSS errors are slow Gauss-Markov
    processes, so one strip is nearly one draw: only the pooled value is compared)."""
    from lidarcal.demo.steps_csm import tpu_experiment
    rows, maps, unc = tpu_experiment(small_mission, max_points=20000)
    assert len(rows) == len(small_mission.strip_paths)
    actual = np.sqrt(np.mean([r["rms_z"] ** 2 for r in rows]))
    predicted = np.sqrt(np.mean([r["pred_rms_z"] ** 2 for r in rows]))
    assert 0.6 < actual / predicted < 1.6, (actual, predicted)
    assert all(r["sets"] >= 1 and r["le90"] > r["std_z"] for r in rows)


def _georeference(S, C, w, obs):
    """Independent forward model (scipy rotations): the point for perturbed observations."""
    n = len(S)
    att = Rotation.from_euler("ZYX", np.c_[obs["yaw"], obs["pitch"], obs["roll"]]).as_matrix()
    bore = Rotation.from_euler("ZYX", np.c_[np.full(n, obs["boresight_yaw"]), np.full(n, obs["boresight_pitch"]),
                                            np.full(n, obs["boresight_roll"])]).as_matrix()
    scan = Rotation.from_rotvec(np.tile([obs["scan_angle"] + obs["beam_divergence_x"], obs["beam_divergence_y"], 0],
                                        (n, 1))).as_matrix()
    rho = np.linalg.norm(w, axis=1)
    beam = np.einsum("nij,nj->ni", bore @ scan, w / rho[:, None]) * (rho + obs["range"])[:, None]
    lever = np.array([obs["lever_arm_x"], obs["lever_arm_y"], obs["lever_arm_z"]])
    return S + [obs["sensor_x"], obs["sensor_y"], obs["sensor_z"]] + np.einsum("ij,njk,nk->ni", ENU, att, lever + beam)


def test_observation_jacobian_matches_finite_differences(real_data):
    """Every analytic TPU partial against central differences of an independent forward model."""
    from lidarcal.csm.tpu import observation_jacobian, point_covariance
    s, tr = _read(real_data, "ncalm-titan/112-one-scan-cycle.laz", "ncalm-titan/112-trajectory.txt")
    idx = np.linspace(0, s.n - 1, 40).astype(int)
    xyz, t = s.xyz[idx], s.gps_time[idx]
    J = observation_jacobian(xyz, t, tr)
    S = tr.position(t)
    roll, pitch, _ = tr.attitude(t)
    roll = np.zeros(len(t)) if roll is None else roll
    head = tr.grid_heading(t)
    C = ENU @ Rotation.from_euler("ZYX", np.c_[head, pitch, roll]).as_matrix()
    w = np.einsum("nji,nj->ni", C, xyz - S)
    base = {k: 0.0 for k in J}
    base.update(roll=roll, pitch=pitch, yaw=head)
    np.testing.assert_allclose(_georeference(S, C, w, base), xyz, atol=1e-6)
    for k in J:
        h = 1e-3 if k.startswith(("sensor", "lever", "range")) else 1e-5
        up, dn = dict(base), dict(base)
        up[k] = base[k] + h
        dn[k] = base[k] - h
        fd = (_georeference(S, C, w, up) - _georeference(S, C, w, dn)) / (2 * h)
        err = np.abs(fd - J[k]).max() / np.abs(J[k]).max()
        assert err < 1e-6, (k, err)
    # point_covariance is sum sigma^2 J J^T of these columns
    u = {k: 1e-4 * (i + 1) for i, k in enumerate(UNCERTAINTY_KEYS)}
    c = point_covariance(xyz, t, tr, u)
    var = dict(u, beam_divergence_x=u["beam_divergence"] / 4, beam_divergence_y=u["beam_divergence"] / 4)
    ref = sum(var[k] ** 2 * np.einsum("ni,nj->nij", J[k], J[k]) for k in J)
    for name, (i, j) in zip(("xx", "yy", "zz", "xy", "xz", "yz"), ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
        np.testing.assert_allclose(c[name], ref[:, i, j], rtol=1e-9, atol=1e-18)
