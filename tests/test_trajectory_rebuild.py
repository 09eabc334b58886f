"""Sensor positions rebuilt from multiple-return pulses (docs/trajectory-rebuild.md).

Known answers: a synthetic path with beams through it (closed form), the simulator's laser
origins (:mod:`lidarcal.simulate.laser_truth`), and the delivered trajectory of the real NCALM
Titan scan cycle.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from lidarcal.errors import InputError, TimeSpanError
from lidarcal.trajectory_rebuild import Beams, fit_line, pulse_pairs, read_rebuild_metadata, rebuild_trajectory

T0 = 3.0e8


def _rms3(d):
    return float(np.sqrt(np.mean(np.sum(np.asarray(d) ** 2, axis=1))))


# --------------------------------------------------------------- closed form: a known path
def _path(t):
    """Eastbound at 60 m/s, 1000 m up, with a lateral and vertical wander (40 s, 55 s periods)."""
    s = t - T0
    return np.column_stack([500.0 + 60.0 * s, 200.0 + 1.5 * np.sin(2 * np.pi * s / 40.0),
                            1000.0 + 0.8 * np.sin(2 * np.pi * s / 55.0 + 1.0)])


def _synthetic_beams(n=3000, span=30.0, lateral=0.0, outliers=0.0, seed=1):
    rng = np.random.default_rng(seed)
    t = np.sort(T0 + rng.uniform(0.0, span, n))
    P = _path(t)
    ang = np.radians(rng.uniform(-25.0, 25.0, n))             # across track (north), in the scan plane
    d = np.column_stack([np.zeros(n), np.sin(ang), -np.cos(ang)])   # sensor -> ground
    R = P[:, 2] / np.cos(ang)
    L = rng.uniform(3.0, 20.0, n)
    last = P + R[:, None] * d
    first = P + (R - L)[:, None] * d
    if lateral:
        for q in (last, first):
            e = rng.normal(0.0, lateral, (n, 3))
            e -= (e * d).sum(axis=1)[:, None] * d
            q += e
    if outliers:
        bad = rng.random(n) < outliers
        first[bad, 1] += rng.choice([-1, 1], bad.sum()) * rng.uniform(2.0, 5.0, bad.sum())
    v = first - last
    sep = np.linalg.norm(v, axis=1)
    return Beams(time=t, last=last, first=first, u=v / sep[:, None], sep=sep)


def test_exact_beams_give_the_path():
    b = _synthetic_beams()
    fit = fit_line(b)
    err = fit.position(b.time) - _path(b.time)
    assert _rms3(err) < 0.003, _rms3(err)
    tt = np.linspace(T0 + 1, T0 + 29, 50)
    assert np.max(np.abs(fit.velocity(tt) - np.gradient(_path(tt), tt, axis=0))) < 0.05


def test_robust_weights_reject_bad_beams():
    """10 % of the pulses with a first return metres off the beam (a branch beside it)."""
    clean = _synthetic_beams(lateral=0.005, seed=2)
    b = _synthetic_beams(lateral=0.005, outliers=0.10, seed=2)
    bad = np.abs(np.cross(b.first - b.last, clean.first - clean.last)).sum(axis=1) > 1e-6
    ref = _rms3(fit_line(clean).position(b.time) - _path(b.time))
    plain = _rms3(fit_line(b, robust="huber", huber_k=1e9).position(b.time) - _path(b.time))
    huber = _rms3(fit_line(b, robust="huber").position(b.time) - _path(b.time))
    fit = fit_line(b)                                   # default: Huber start, Tukey biweight
    err = _rms3(fit.position(b.time) - _path(b.time))
    print(f"clean {ref:.3f} m, outliers: plain {plain:.1f} m, Huber {huber:.2f} m, Tukey {err:.3f} m")
    assert err < 1.5 * ref + 0.01 and plain > 10 * err and huber > err, (ref, plain, huber, err)
    assert np.all(~fit.inlier[bad]) and fit.inlier[~bad].mean() > 0.99


def test_error_falls_with_pulse_count_and_sigma_is_honest():
    """Error ~ 1/sqrt(pulses); the covariance's sigmas match the actual errors (Monte Carlo)."""
    rms, z = {}, []
    for n in (200, 1600, 12800):
        errs = []
        for seed in range(3):
            b = _synthetic_beams(n=n, lateral=0.01, seed=10 + seed)
            fit = fit_line(b)
            tt = np.linspace(T0 + 3, T0 + 27, 25)
            e = fit.position(tt) - _path(tt)
            errs.append(e)
            z.append(e / fit.sigma(tt))
        rms[n] = _rms3(np.concatenate(errs))
    print("3-D RMS by pulse count", rms)
    # 8x the pulses: sqrt(8) = 2.8 for pure noise; the smoothing term helps the sparse fits
    assert rms[200] > 1.6 * rms[1600] > 1.6 * 1.6 * rms[12800], rms
    zr = float(np.sqrt(np.mean(np.concatenate(z) ** 2)))
    assert 0.5 < zr < 1.5, zr


def test_pulse_pairs_pair_first_and_last_of_each_pulse():
    t = np.array([5.0, 5.0, 5.0, 6.0, 7.0, 7.0, 8.0, 8.0])
    rn = np.array([2, 1, 3, 1, 1, 2, 1, 2])
    xyz = np.array([[0, 0, 5], [0, 0, 10], [0, 0, 0], [9, 9, 9], [1, 1, 4], [1, 1, 0], [2, 2, 1], [2, 2, 0]], float)
    b, counts = pulse_pairs(xyz, t, rn, min_separation=3.0)
    assert counts == {"pulses": 4, "multiple": 3, "used": 2}
    assert np.allclose(b.time, [5.0, 7.0])
    assert np.allclose(b.first, [[0, 0, 10], [1, 1, 4]]) and np.allclose(b.last, [[0, 0, 0], [1, 1, 0]])
    assert np.allclose(b.u, [[0, 0, 1], [0, 0, 1]]) and np.allclose(b.sep, [10, 4])


# --------------------------------------------------------------- real: NCALM Titan scan cycle
def test_ncalm_titan_scan_cycle_within_25_cm_of_the_delivered_trajectory(real_data, tmp_path):
    from lidarcal.io.las import read_las
    from lidarcal.trajectory import read_trajectory

    d = real_data / "ncalm-titan"
    strip = read_las(d / "112-one-scan-cycle.laz")
    delivered = read_trajectory(d / "112-trajectory.txt", crs=strip.crs)
    res = rebuild_trajectory([strip], rate=0.01)
    fit = res.fits[0]
    assert 240 <= res.lines[0]["pulses_used"] <= 280          # "about 260 pulses"
    t = fit.beams.time
    err = fit.position(t) - delivered.position(t)
    rms = _rms3(err)
    print(f"NCALM Titan: {res.lines[0]['pulses_used']} pulses, 3-D RMS {rms:.3f} m, sigma "
          f"{res.summary()['sigma_3d_median_m']:.3f} m")
    assert rms < 0.25, rms
    assert rms < 3 * res.summary()["sigma_3d_median_m"]
    # heading and pitch of the scan plane against the delivered attitude
    _, pitch, heading = delivered.attitude(res.time)
    dh = np.degrees(np.abs((res.heading - heading + np.pi) % (2 * np.pi) - np.pi))
    assert dh.max() < 0.2 and np.degrees(np.abs(res.pitch - pitch)).max() < 0.2, (dh, res.pitch, pitch)
    # the CSV reads back as a trajectory, with its summary
    out = res.save(tmp_path / "rebuilt.csv")
    back = read_trajectory(out, crs=strip.crs)
    assert np.allclose(back.xyz, res.xyz, atol=1e-4) and np.allclose(back.heading, res.heading, atol=1e-6)
    meta = read_rebuild_metadata(out)
    assert meta["pulses_used"] == res.lines[0]["pulses_used"] and meta["lines"][0]["point_source_id"] == 112
    assert read_rebuild_metadata(d / "112-trajectory.txt") is None


def test_single_returns_fail_with_the_count(real_data, tmp_path):
    """leeward is decimated to single returns of different pulses: a clear error, no file."""
    out = tmp_path / "t.csv"
    r = subprocess.run([sys.executable, "-m", "lidarcal", "trajectory", str(real_data / "leeward" / "points.las"),
                        "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2 and not out.exists()
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith("lidarcal: error:") and "only 0 multiple-return pulses" in line, line
    assert "1 with two or more returns" in line


# --------------------------------------------------------------- simulated canopy missions
@pytest.fixture(scope="module")
def canopy(tmp_path_factory):
    from conftest import _mission
    from lidarcal.simulate.laser_truth import canopy_overrides

    ov = canopy_overrides(heights=(800.0, 1400.0), extent_m=(300.0, 400.0), density=0.25)
    return (_mission(tmp_path_factory, "small", zero=False, seed=5, overrides=ov, tag="-canopy"),
            _mission(tmp_path_factory, "small", zero=True, seed=5, overrides=ov, tag="-canopy"))


def test_canopy_mission_laser_positions_within_10_cm(canopy):
    from lidarcal.io.las import read_strips
    from lidarcal.simulate.laser_truth import beam_scatter, laser_positions

    m = canopy[0]
    strips = read_strips(m.strip_paths)
    heights = [s["height"] for s in m.settings["strips"]]
    for label, ss in (("axis", strips),
                      ("scatter 3 mm", [beam_scatter(m, s, 0.003, np.random.default_rng(k))
                                          for k, s in enumerate(strips)])):
        res = rebuild_trajectory(ss)
        errs, sig = [], []
        for fit, ln in zip(res.fits, res.lines):
            t = fit.beams.time
            e = _rms3(fit.position(t) - laser_positions(m, t))
            errs.append(e)
            sig.append(ln["sigma_3d_median_m"])
            print(f"{label}: {ln['name']} {ln['pulses_used']} pulses, 3-D RMS {e:.3f} m, sigma {sig[-1]:.3f} m")
        if label == "axis":
            # the simulator's returns lie on the beam axis up to the LAZ's 1 mm (issue 17 must-show)
            assert max(errs) < 0.10, (label, errs)
        # with the real sample's scatter the error is as large as the covariance says
        assert all(e < 3 * s + 0.003 for e, s in zip(errs, sig)), (label, errs, sig)
        if label != "axis":
            # the same beam error weighs more from higher up (lever R / L)
            lo = np.mean([s for s, h in zip(sig, heights) if h == 800.0])
            hi = np.mean([s for s, h in zip(sig, heights) if h == 1400.0])
            assert hi > 1.2 * lo, (lo, hi)


def test_canopy_fraction_sets_the_pulse_count_and_the_error(tmp_path):
    from lidarcal.io.las import read_strips
    from lidarcal.simulate import simulate
    from lidarcal.simulate.laser_truth import canopy_overrides, beam_scatter, laser_positions

    out = {}
    for n_trees in (0, 40, 600):
        ov = canopy_overrides(heights=(1000.0,), extent_m=(250.0, 300.0), n_trees=n_trees, density=0.25)
        ov["strips"], ov["n_control"], ov["n_buildings"] = ov["strips"][:1], 4, 3
        m = simulate("small", tmp_path / f"t{n_trees}", seed=7, overrides=ov)
        s = beam_scatter(m, read_strips(m.strip_paths)[0], 0.003)
        if n_trees == 0:
            with pytest.raises(InputError, match="only 0 multiple-return pulses usable"):
                rebuild_trajectory([s])
            continue
        res = rebuild_trajectory([s])
        fit = res.fits[0]
        t = fit.beams.time
        out[n_trees] = (res.lines[0]["pulses_used"], _rms3(fit.position(t) - laser_positions(m, t)),
                        res.lines[0]["sigma_3d_median_m"])
    print(out)
    assert out[600][0] > 4 * out[40][0]
    assert out[600][2] < 0.5 * out[40][2]                  # more canopy, more beams, smaller sigma
    assert all(e < 3 * sg + 0.003 for _n, e, sg in out.values()), out


def test_calibrate_with_the_rebuilt_trajectory_matches_the_delivered_one(canopy, tmp_path):
    """CLI: trajectory -> calibrate -> apply; worst strip after/floor within 1.05x of the same
    with the delivered trajectory (issue 17 must-show), and calibration.json says it was rebuilt."""
    from lidarcal.calibration import apply_calibration, calibrate, CalibrationResult
    from lidarcal.cli import main
    from lidarcal.io.control import read_control
    from lidarcal.io.las import read_las, read_strips
    from lidarcal.trajectory import read_trajectory

    m, z = canopy
    paths = [str(p) for p in m.strip_paths]
    rebuilt = tmp_path / "rebuilt.csv"
    cal = tmp_path / "calibration.json"
    opt = ["--option", "max_points_per_pair=2000"]
    assert main(["trajectory", *paths, "--out", str(rebuilt), "--no-progress"]) == 0
    assert main(["calibrate", *paths, "-t", str(rebuilt), "--control", str(m.control_path), "--out", str(cal),
                 "--no-progress", *opt]) == 0
    data = json.loads(cal.read_text())
    assert data["inputs"]["trajectory_rebuilt"]["pulses_used"] > 1000
    assert any("rebuilt from multiple-return pulses" in w for w in data["warnings"])
    strips = read_strips(m.strip_paths)
    delivered = m.trajectory("csv")
    res_d = calibrate(strips, delivered, control=read_control(m.control_path), max_points_per_pair=2000)
    res_r = CalibrationResult.load(cal)
    traj_r = read_trajectory(rebuilt, crs=m.crs)
    truth, ztruth, zero = m.truth(), z.truth(), read_strips(z.strip_paths)
    worst = {}
    for name, res, traj in (("delivered", res_d, delivered), ("rebuilt", res_r, traj_r)):
        ratios = []
        for i, s in enumerate(strips):
            xyz, _ = apply_calibration(s, traj, res)
            ratios.append(_rms3(xyz - truth[i]["xyz"]) / _rms3(zero[i].xyz - ztruth[i]["xyz"]))
        worst[name] = max(ratios)
    # `lidarcal apply` reads the rebuilt trajectory as well
    out = tmp_path / "s1.laz"
    assert main(["apply", "--calibration", str(cal), "-t", str(rebuilt), paths[0], str(out)]) == 0
    assert np.allclose(read_las(out).xyz, apply_calibration(strips[0], traj_r, res_r)[0], atol=2e-3)
    print(worst)
    assert worst["rebuilt"] <= 1.05 * worst["delivered"], worst


def test_pdal_stage_is_the_engine(real_data, tmp_path):
    from lidarcal.io.las import read_las
    from lidarcal.pipeline import StageError, call_stage, load_module, run_pipeline, stages_dir

    laz = real_data / "ncalm-titan" / "112-one-scan-cycle.laz"
    ins = run_pipeline([str(laz)], backend="embedded").views[0]
    mod = load_module(script=stages_dir() / "trajectory.py", module="lidarcal_trajectory")
    srs = read_las(laz).crs.to_wkt()
    outs, md = call_stage(mod.trajectory, mod, ins, {"output": str(tmp_path / "p.csv"), "rate": "0.01"}, srs)
    assert outs == {}
    ref = rebuild_trajectory([read_las(laz)], rate=0.01).save(tmp_path / "e.csv")
    a = np.loadtxt(tmp_path / "p.csv", delimiter=",", comments="#", skiprows=3)
    b = np.loadtxt(ref, delimiter=",", comments="#", skiprows=3)
    assert np.allclose(a, b, atol=1e-3)
    assert json.loads(md["value"])["pulses_used"] == int(a[0, -1])
    with pytest.raises(StageError, match="pdalargs must give output"):
        call_stage(mod.trajectory, mod, ins, {}, srs)



def test_qgis_algorithm_is_the_engine(real_data, tmp_path):
    pytest.importorskip("qgis.core")
    import qgis_harness
    from qgis.core import QgsProcessingContext, QgsProcessingFeedback

    qgis_harness.start_qgis()
    from qgis_plugin.algorithms.trajectory import RebuildTrajectory

    laz = real_data / "ncalm-titan" / "112-one-scan-cycle.laz"
    alg = RebuildTrajectory().createInstance()
    alg.initAlgorithm()
    out = tmp_path / "q.csv"
    res, ok = alg.run({"STRIPS": [str(laz)], "RATE": 0.01, "OUTPUT": str(out)}, QgsProcessingContext(),
                      QgsProcessingFeedback())
    assert ok, res
    from lidarcal.io.las import read_las

    ref = rebuild_trajectory([read_las(laz)], rate=0.01)
    assert res["PULSES"] == ref.summary()["pulses_used"]
    a = np.loadtxt(out, delimiter=",", comments="#", skiprows=3)
    assert np.allclose(a[:, 1:4], ref.xyz, atol=1e-3)
    # too few multiple returns: a Processing error with the engine's message, no file
    bad = tmp_path / "bad.csv"
    res, ok = alg.run({"STRIPS": [str(real_data / "leeward" / "points.las")], "OUTPUT": str(bad)},
                      QgsProcessingContext(), QgsProcessingFeedback())
    assert not ok and not bad.exists()


def test_time_gap_splits_a_flight_line(real_data):
    """One point source id, two passes 20 s apart: two lines, each fitted on its own."""
    from lidarcal.io.las import Strip, read_las
    from lidarcal.trajectory import read_trajectory

    d = real_data / "ncalm-titan"
    s = read_las(d / "112-one-scan-cycle.laz")
    delivered = read_trajectory(d / "112-trajectory.txt", crs=s.crs)
    shift = np.array([300.0, -200.0, 15.0])
    dims = {k: np.concatenate([s.dims[k], s.dims[k]]) for k in ("return_number", "number_of_returns",
                                                                 "point_source_id", "scan_angle")}
    two = Strip(xyz=np.vstack([s.xyz, s.xyz + shift]), gps_time=np.concatenate([s.gps_time, s.gps_time + 20.0]),
                dims=dims, crs=s.crs, name="two")
    res = rebuild_trajectory([two], rate=0.01)
    assert len(res.lines) == 2 and all(ln["point_source_id"] == 112 for ln in res.lines)
    for k, fit in enumerate(res.fits):
        t = fit.beams.time
        err = fit.position(t) - (delivered.position(t - 20.0 * k) + k * shift)
        assert _rms3(err) < 0.25
    traj = res.to_trajectory()
    assert traj.time.size == res.time.size and traj.heading is not None
    with pytest.raises(TimeSpanError):      # the 20 s gap is no trajectory to interpolate across
        traj.check_covers(np.array([res.time[0] + 10.0]))


def test_tiles_of_one_line_join_and_overlapping_lines_are_refused(real_data):
    """A flight line cut into two tiles (same point source id, same times) is one line; two
    point source ids at the same time cannot share one trajectory."""
    from lidarcal.io.las import read_las

    s = read_las(real_data / "ncalm-titan" / "112-one-scan-cycle.laz")
    whole = rebuild_trajectory([s], rate=0.01)
    west = s.xyz[:, 0] < np.median(s.xyz[:, 0])
    tiles = rebuild_trajectory([s.subset(west), s.subset(~west)], rate=0.01)
    assert len(tiles.lines) == 1 and tiles.lines[0]["pulses_used"] >= whole.lines[0]["pulses_used"] - 5
    assert np.allclose(tiles.xyz, whole.xyz, atol=0.05)
    other = s.subset(np.arange(s.n))
    other.dims["point_source_id"] = np.full(s.n, 113, np.uint16)
    with pytest.raises(InputError, match="overlap in time"):
        rebuild_trajectory([s, other])


def test_cli_compare_prints_the_difference_from_the_delivered_trajectory(real_data, tmp_path, capsys):
    from lidarcal.cli import main

    d = real_data / "ncalm-titan"
    out = tmp_path / "r.csv"
    assert main(["trajectory", str(d / "112-one-scan-cycle.laz"), "--out", str(out), "--rate", "0.01",
                 "--compare", str(d / "112-trajectory.txt"), "--no-progress"]) == 0
    text = capsys.readouterr().out
    rms = float(text.split("3-D RMS ")[1].split(" m")[0])
    assert 0.05 < rms < 0.25 and out.exists()
    # a missing --compare file: exit 2, nothing written
    out2 = tmp_path / "r2.csv"
    assert main(["trajectory", str(d / "112-one-scan-cycle.laz"), "--out", str(out2),
                 "--compare", str(tmp_path / "none.txt"), "--no-progress"]) == 2
    assert not out2.exists()


def test_trajectory_stage_through_real_pdal_is_the_engine(real_data, tmp_path):
    from lidarcal.io.las import read_las
    from lidarcal.pipeline import run_pipeline, stages_dir
    from lidarcal.pipeline.real_pdal import pdal_unavailable_reason

    reason = pdal_unavailable_reason()
    if reason:
        pytest.skip(f"real PDAL not available: {reason}")
    laz = real_data / "ncalm-titan" / "112-one-scan-cycle.laz"
    out = tmp_path / "pdal.csv"
    nodes = [str(laz), {"type": "filters.python", "script": str(stages_dir() / "trajectory.py"),
                        "module": "lidarcal_trajectory", "function": "trajectory",
                        "pdalargs": {"output": str(out), "rate": 0.01}}]
    res = run_pipeline(nodes, backend="pdal")
    ref = rebuild_trajectory([read_las(laz)], rate=0.01).save(tmp_path / "e.csv")
    a = np.loadtxt(out, delimiter=",", comments="#", skiprows=3)
    b = np.loadtxt(ref, delimiter=",", comments="#", skiprows=3)
    assert a.shape == b.shape and np.allclose(a, b, atol=1e-3)
    assert len(res.views[0]["X"]) == read_las(laz).n  # the points pass through
