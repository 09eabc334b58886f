"""Quality assessment (Habib Section 2.4 / 5.2): ICPatch strip-pair transforms, check points,
profiles, the ``quality`` sub-command. Known answers: closed-form rigid motions applied to a
copy of a strip, a plane where TIN interpolation is exact, and the simulator's injected biases.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from lidarcal.errors import DegenerateError, InputError
from lidarcal.io.control import ControlPoints
from lidarcal.quality import (ARCSEC, apply_transform, assess, assess_arrays, assess_quality,
                              auto_profile_line, auto_profile_lines, calibration_report, check_point_accuracy, profile_figure, profile_points, quality_report,
                              rotation_matrix, strip_pair_transform)

TRUE = np.array([0.3, -0.2, 0.15, 20 * ARCSEC, -30 * ARCSEC, 60 * ARCSEC])


# ----------------------------------------------------------------------------- helpers
def _strips(mission):
    from lidarcal.io.las import read_strips

    return read_strips(mission.strip_paths)


def _window(strips, x0, y0, size_x, size_y):
    """Crop every strip to the same window (offsets from the common minimum corner)."""
    lo = np.min([s.xyz[:, :2].min(axis=0) for s in strips], axis=0)
    out = []
    for s in strips:
        rel = s.xyz[:, :2] - lo
        m = (rel[:, 0] >= x0) & (rel[:, 0] < x0 + size_x) & (rel[:, 1] >= y0) & (rel[:, 1] < y0 + size_y)
        out.append(s.subset(m))
    return out


def _plane_cloud(n_side=60, spacing=1.0, seed=0, noise=0.0, z=lambda x, y: 10.0 + 0 * x):
    rng = np.random.default_rng(seed)
    g = np.arange(n_side) * spacing
    x, y = np.meshgrid(g, g, indexing="ij")
    x = x.ravel() + rng.uniform(-0.2, 0.2, x.size) * spacing
    y = y.ravel() + rng.uniform(-0.2, 0.2, y.size) * spacing
    return np.column_stack([x, y, z(x, y) + rng.normal(0, noise, x.size) if noise else z(x, y)])


# ----------------------------------------------------------------------------- transforms
def test_rotation_convention_closed_form():
    # kappa = +90 deg turns +X into +Y (counter-clockwise seen from above), about the centroid
    c = np.array([10.0, 20.0, 5.0])
    p = apply_transform([[11.0, 20.0, 5.0]], [0.5, 0, 0, 0, 0, np.pi / 2], c)
    np.testing.assert_allclose(p, [[10.5, 21.0, 5.0]], atol=1e-12)
    # omega = +90 deg turns +Y into +Z
    np.testing.assert_allclose(rotation_matrix(np.pi / 2, 0, 0) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # small angles: R ~ I + [theta]x with theta = (omega, phi, kappa)
    w, f, k = 1e-5, -2e-5, 3e-5
    skew = np.array([[0, -k, f], [k, 0, -w], [-f, w, 0]])
    np.testing.assert_allclose(rotation_matrix(w, f, k), np.eye(3) + skew, atol=1e-9)


@pytest.fixture(scope="module")
def strip_window(small_mission):
    """Strip 1 of the small mission inside a 160 m x 160 m window with buildings."""
    return _window(_strips(small_mission)[:1], 70.0, 120.0, 160.0, 160.0)[0].xyz


def test_icpatch_recovers_known_rigid_motion_exactly(strip_window):
    a = strip_window
    c = a.mean(axis=0)
    b = apply_transform(a, TRUE, c)        # exact copy moved by the closed-form truth
    res = strip_pair_transform(a, b, normal="triangle", max_points=8000)
    assert res.status == ("estimated",) * 6
    assert res.converged
    # a moved about c vs. the overlap centroid: same rotation, translation differs by (R - I)(c' - c)
    shift = (rotation_matrix(*TRUE[3:]) - np.eye(3)) @ (res.centroid - c)
    np.testing.assert_allclose(res.params[:3], TRUE[:3] + shift, atol=1e-3)
    np.testing.assert_allclose(res.params[3:] / ARCSEC, TRUE[3:] / ARCSEC, atol=0.5)
    # the robust fit is exact (sigma0 ~ 0); the RMS keeps the few pairs that meet another surface
    # (multiple returns of one pulse share an XY, and the TIN keeps only one of them)
    assert res.sigma0 < 1e-6
    assert res.rms_before > 0.1 and res.rms_after < 0.3 * res.rms_before
    assert res.n > 3000


def test_icpatch_recovers_known_rigid_motion_noisy_copy(strip_window):
    """Default plane patches, the copy carries independent 3 cm noise: truth within tolerance."""
    a = strip_window
    c = a.mean(axis=0)
    rng = np.random.default_rng(7)
    b = apply_transform(a, TRUE, c) + rng.normal(0, 0.03, a.shape)
    res = strip_pair_transform(a, b, max_points=8000)
    assert res.status == ("estimated",) * 6
    np.testing.assert_allclose(res.params[:3], TRUE[:3], atol=0.02)
    err = np.abs(res.params[3:] - TRUE[3:])
    assert np.all(err < 3 * res.sigmas[3:] + 3 * ARCSEC), (res.params[3:] / ARCSEC, res.sigmas[3:] / ARCSEC)
    assert res.rms_after < 0.6 * res.rms_before
    assert np.all(np.isfinite(res.sigmas)) and np.all(res.sigmas > 0)


def test_icpatch_flat_terrain_holds_planimetry_fixed():
    """A flat plane determines ZT, omega, phi only: XT, YT, kappa are fixed, never invented."""
    a = _plane_cloud(n_side=100, noise=0.01, seed=1)
    b = _plane_cloud(n_side=100, noise=0.01, seed=2)
    truth = np.array([0.3, -0.2, 0.15, 20 * ARCSEC, -30 * ARCSEC, 0.0])
    b = apply_transform(b, truth, a.mean(axis=0))
    res = strip_pair_transform(a, b, tile_size=100.0)
    assert [res.status[i] for i in (0, 1, 5)] == ["fixed"] * 3
    assert [res.status[i] for i in (2, 3, 4)] == ["estimated"] * 3
    # held at zero (composition with the small omega/phi updates leaves sub-micrometre traces)
    assert np.all(np.abs(res.params[:2]) < 1e-5) and abs(res.params[5]) < 0.01 * ARCSEC
    assert np.isnan(res.sigmas[[0, 1, 5]]).all()
    assert abs(res.params[2] - 0.15) < 0.003
    assert np.all(res.sigmas[2:5] < [0.002, 2 * ARCSEC, 2 * ARCSEC])
    assert np.all(np.abs(res.params[2:5] - truth[2:5]) < 4 * res.sigmas[2:5])
    d = res.to_dict()
    assert d["parameters"]["XT"]["status"] == "fixed" and d["parameters"]["XT"]["sigma"] is None
    json.dumps(d)  # JSON-safe (no NaN)


def test_icpatch_no_overlap_is_an_input_error():
    a = _plane_cloud()
    b = a + [1000.0, 0.0, 0.0]
    with pytest.raises(InputError, match="do not overlap"):
        strip_pair_transform(a, b)
    with pytest.raises(InputError, match=r"\(n, 3\)"):
        strip_pair_transform(a[:, :2], b)


def test_icpatch_too_far_apart_is_degenerate():
    a = _plane_cloud()
    with pytest.raises(DegenerateError, match="max_distance"):
        strip_pair_transform(a, a + [0, 0, 5.0], max_distance=1.0)


def test_icpatch_dense_strip_is_thinned_and_tiled():
    """Dense B is thinned to max_density and the tiles capped; the known shift still comes back."""
    a = _plane_cloud(n_side=200, spacing=0.5, noise=0.01, seed=4,
                     z=lambda x, y: 10 + 2.0 * np.sin(x / 7.0) + 1.5 * np.cos(y / 9.0))
    truth = np.array([0.2, -0.1, 0.05, 0.0, 0.0, 0.0])
    b = apply_transform(a, truth, a.mean(axis=0)) + np.random.default_rng(9).normal(0, 0.01, a.shape)
    res = strip_pair_transform(a, b, max_density=1.0, max_tiles=2, max_points=4000)
    np.testing.assert_allclose(res.params[:3], truth[:3], atol=0.01)
    assert res.n < 4000


# ----------------------------------------------------------------------------- check points
def test_check_points_match_hand_computation():
    """On a plane the TIN height is exact: dZ = plane(x, y) - z_check, by hand."""
    plane = lambda x, y: 10.0 + 0.1 * x + 0.2 * y  # noqa: E731
    s1 = _plane_cloud(n_side=30, z=plane, seed=3)
    s2 = s1 + [0.0, 0.0, 0.05]                    # second strip 5 cm higher
    ids = np.array(["A", "B", "C", "OUT", "NOZ"])
    xy = np.array([[5.0, 5.0], [12.3, 20.7], [25.5, 3.25], [500.0, 500.0], [8.0, 8.0]])
    offs = np.array([0.10, -0.04, 0.02])          # check point heights below the surface by offs
    z = np.concatenate([plane(xy[:3, 0], xy[:3, 1]) - offs, [0.0, np.nan]])
    cp = ControlPoints(ids, np.column_stack([xy, z]))
    res = check_point_accuracy([s1, s2], cp, names=["s1", "s2"])
    obs = np.concatenate([offs, offs + 0.05])     # LiDAR minus control, both strips
    zst = res["axes"]["Z"]
    assert zst["n"] == 6
    assert zst["mean"] == pytest.approx(obs.mean(), abs=1e-9)              # 0.05333...
    assert zst["std"] == pytest.approx(np.std(obs, ddof=1), abs=1e-9)
    assert zst["rmse"] == pytest.approx(np.sqrt(np.mean(obs ** 2)), abs=1e-9)
    assert zst["mean"] == pytest.approx((0.10 - 0.04 + 0.02 + 0.15 + 0.01 + 0.07) / 6, abs=1e-9)
    assert res["total"]["rmse"] == pytest.approx(zst["rmse"])
    assert res["axes"]["X"] is None and res["axes"]["Y"] is None
    nz = 1.0 / np.sqrt(1 + 0.1 ** 2 + 0.2 ** 2)    # normal distance = dZ * n_z on a plane
    assert res["axes"]["N"]["mean"] == pytest.approx(obs.mean() * nz, abs=1e-9)
    assert res["per_strip"]["s1"]["mean"] == pytest.approx(offs.mean(), abs=1e-9)
    assert res["per_strip"]["s2"]["rmse"] == pytest.approx(np.sqrt(np.mean((offs + 0.05) ** 2)), abs=1e-9)
    assert res["not_covered"] == ["OUT"]
    assert res["n_points"] == 3 and res["n_observations"] == 6
    pts = {p["id"]: p for p in res["points"]}
    assert pts["B"]["dZ"]["s2"] == pytest.approx(0.01, abs=1e-9)
    assert any("skipped" in n for n in res["notes"])


def test_check_points_outside_every_strip():
    s1 = _plane_cloud(n_side=20)
    cp = ControlPoints(np.array(["far"]), np.array([[900.0, 900.0, 10.0]]))
    with pytest.raises(InputError, match="none of the 1 check points"):
        check_point_accuracy([s1], cp)
    with pytest.raises(InputError, match="no check point has X, Y and Z"):
        check_point_accuracy([s1], ControlPoints(np.array(["a"]), np.array([[5.0, 5.0, np.nan]])))


# ----------------------------------------------------------------------------- mission truth
@pytest.fixture(scope="module")
def mission_window(small_mission):
    """The four small-mission strips in a common 200 m x 170 m window (all overlap there)."""
    return _window(_strips(small_mission), 50.0, 115.0, 200.0, 170.0)


@pytest.fixture(scope="module")
def assessed(small_mission, mission_window):
    from lidarcal.trajectory import read_trajectory

    traj = read_trajectory(small_mission.sbet_path, crs=mission_window[0].crs)
    return assess_quality(mission_window, traj, control=small_mission.control_path,
                          calibration=small_mission.biases, pairs="1-2,1-3,3-4",
                          icpatch={"max_points": 8000})


def test_true_biases_shrink_strip_discrepancies(assessed):
    """Correcting with the injected biases (known truth) reduces every pair's discrepancy."""
    for p in assessed.pairs:
        b, a = p["before"], p["after"]
        assert a.rms_before < b.rms_before, p["pair"]          # RMS normal distance at the identity
        if p["relation"] != "same":
            # opposite / crossing strips: the biases shift them apart (Habib Table 3 circled cells);
            # strips flown the same way barely see them (Habib: "minor improvement for strips 5&6")
            assert np.linalg.norm(a.params[:3]) < 0.5 * np.linalg.norm(b.params[:3]), p["pair"]
    p34 = assessed.pairs[2]
    assert p34["after"].rms_before < 0.6 * p34["before"].rms_before   # the vertical shift goes away
    assert abs(p34["after"].params[2]) < 0.5 * abs(p34["before"].params[2])
    p12 = assessed.pairs[0]
    assert p12["relation"] == "opposite" and p34["relation"] == "same"
    # opposite strips: the roll bias (-91") shows as an across-track (X) shift of ~ 2 H droll
    assert p12["before"].params[0] < -0.4 and abs(p12["after"].params[0]) < 0.1
    assert abs(p12["before"].params[4]) > 100 * ARCSEC > 5 * abs(p12["after"].params[4])


def test_true_biases_reduce_check_point_rmse(assessed):
    before, after = assessed.control_before, assessed.control_after
    assert before["n_points"] >= 4
    assert after["axes"]["Z"]["rmse"] < 0.5 * before["axes"]["Z"]["rmse"]
    assert abs(after["axes"]["Z"]["mean"]) < abs(before["axes"]["Z"]["mean"])


def test_quality_result_outputs(assessed, tmp_path):
    from lidarcal.report import Report

    out = assessed.save(tmp_path / "quality.json")
    d = json.loads(out.read_text())
    assert d["kind"] == "quality" and len(d["pairs"]) == 3
    assert d["pairs"][0]["before"]["parameters"]["XT"]["value"] == pytest.approx(assessed.pairs[0]["before"].params[0])
    assert d["calibration"]["delta"]["dphi"] == pytest.approx(-0.00044118, rel=1e-3)
    pngs = assessed.save_profiles(tmp_path / "profiles")
    assert 1 <= len(pngs) <= 3 and pngs[0].name == "profile.png"
    assert len(d["profile_lines"]) == len(pngs) and d["profile_line"] == d["profile_lines"][0]
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    rep = assessed.report(Report("quality"))
    html = rep.save(tmp_path / "quality.html").read_text()
    assert "Table 3" in html and "Table 4" in html and "data:image/png;base64" in html


def test_calibration_room_adapters(mission_window, tmp_path):
    """``assess``/``quality_report`` (used by cmd_calibrate.py) on arrays: a known 0.5 m shift."""
    xyz = [s.xyz for s in mission_window[:2]]
    q = assess([xyz[0] + [0.5, 0, 0], xyz[1]], xyz, names=["s1", "s2"], pairs="1-2", figures=tmp_path,
               max_points=4000)
    before, after = q.pairs[0]["before"], q.pairs[0]["after"]
    assert before.params[0] - after.params[0] == pytest.approx(-0.5, abs=0.03)
    assert (tmp_path / "profile.png").stat().st_size > 5000 and q.figures
    assert "Table 3" in quality_report(q).to_html()


def test_assess_arrays_progress_and_single_strip():
    wavy = lambda x, y: 10 + 2.0 * np.sin(x / 7.0) + 1.5 * np.cos(y / 9.0)  # noqa: E731
    a = _plane_cloud(n_side=80, noise=0.01, seed=4, z=wavy)
    b = _plane_cloud(n_side=80, noise=0.01, seed=5, z=wavy) + [0.0, 0.0, 0.1]
    calls = []
    q = assess_arrays([a, b], None, ["a", "b"], progress=lambda f, m: calls.append(f), profile=False)
    assert q.pairs[0]["before"].params[2] == pytest.approx(0.1, abs=0.005)
    assert calls[-1] == 1.0 and all(0.0 <= f <= 1.0 for f in calls)
    assert all(f2 >= f1 - 1e-12 for f1, f2 in zip(calls, calls[1:]))
    with pytest.raises(InputError, match="nothing to assess"):
        assess_arrays([a], None, ["a"])


def test_calibration_report_page():
    """``calibration_report`` (kept for ``lidarcal calibrate --report``) renders a result."""
    from lidarcal.calibration import CalibrationResult

    delta = np.zeros(8)
    delta[4] = -91 * ARCSEC
    res = CalibrationResult(delta=delta, covariance=np.diag(np.full(8, 1e-10)),
                            status={"dphi": "estimated"}, sigma0=0.03, q=1000, m=1)
    html = calibration_report(res).to_html()
    assert "dphi" in html and "-91" in html
    # a CalibrationResult is accepted as the calibration of assess_quality (the demo passes one)
    from lidarcal.quality import _calibration_delta

    res.options = {"dt": 0.25}
    delta_out, dt, _ = _calibration_delta(res)
    np.testing.assert_array_equal(delta_out, delta)
    assert dt == 0.25
    full = json.loads(json.dumps(res.to_dict()))            # the calibration.json structure
    np.testing.assert_allclose(_calibration_delta(full)[0], delta)


# ----------------------------------------------------------------------------- profiles
def test_auto_profile_lines_cross_buildings(mission_window):
    xyz = [s.xyz for s in mission_window]
    lines = auto_profile_lines(xyz, n=3)
    assert 2 <= len(lines) <= 3
    np.testing.assert_allclose(np.array(auto_profile_line(xyz)), np.array(lines[0]))
    for start, end in lines:
        d, z = profile_points(np.concatenate(xyz), start, end, 2.0)
        assert d.size > 50
        # a building: the middle of the line stands well above both ends
        ends = np.concatenate([z[d < 5], z[d > d.max() - 5]])
        mid = z[np.abs(d - d.max() / 2) < 5]
        assert np.median(mid) - np.median(ends) > 3.0


def test_profile_figure_and_bad_line(mission_window):
    from lidarcal.report import figure_png

    xyz = [s.xyz for s in mission_window]
    fig = profile_figure(xyz, [x + [0, 0, 0.1] for x in xyz])
    assert len(fig.axes) == 4                     # before / after, each with the wall detail
    wall = fig.axes[1].get_xlim()
    assert wall[1] - wall[0] == pytest.approx(6.0)
    png = figure_png(fig)
    assert png[:4] == b"\x89PNG" and len(png) > 5000
    with pytest.raises(InputError, match="no point lies within"):
        profile_figure(xyz, None, (0.0, 0.0), (10.0, 0.0))


# ----------------------------------------------------------------------------- CLI
def _cli(argv):
    """``lidarcal ...`` through the real entry point (errors -> one line on stderr, exit 2)."""
    from lidarcal.cli import main

    return main(argv)


@pytest.fixture(scope="module")
def cli_inputs(small_mission, mission_window, tmp_path_factory):
    from lidarcal.biasmodel import PARAM_NAMES
    from lidarcal.calibration import CalibrationResult
    from lidarcal.io.las import write_las

    d = tmp_path_factory.mktemp("quality_cli")
    paths = []
    for i, s in enumerate(mission_window[:2]):
        p = d / f"crop{i + 1}.laz"
        write_las(p, s)
        paths.append(p)
    cal = CalibrationResult(delta=[small_mission.biases[n] for n in PARAM_NAMES], covariance=np.zeros((8, 8)))
    cal.save(d / "calibration.json")
    return d, paths


def test_cli_quality_writes_everything(small_mission, cli_inputs, capsys):
    d, paths = cli_inputs
    rc = _cli(["quality", *map(str, paths), "--trajectory", str(small_mission.sbet_path),
               "--control", str(small_mission.control_path), "--calibration", str(d / "calibration.json"),
               "--pairs", "1-2", "--max-points", "6000", "--out", str(d / "q.json"),
               "--report", str(d / "q.html"), "--profiles", str(d / "prof"), "--no-progress"])
    assert rc == 0
    q = json.loads((d / "q.json").read_text())
    assert q["pairs"][0]["pair"] == "1-2"
    assert q["pairs"][0]["after"]["rms_before"] < q["pairs"][0]["before"]["rms_before"]
    assert q["control_after"]["axes"]["Z"]["rmse"] < q["control_before"]["axes"]["Z"]["rmse"]
    assert (d / "prof" / "profile.png").stat().st_size > 5000
    assert "Table 3" in (d / "q.html").read_text()
    assert "pair 1-2 before" in capsys.readouterr().out


def test_cli_quality_bad_input_writes_nothing(small_mission, cli_inputs, tmp_path, capsys):
    from lidarcal.io.las import read_las, write_las

    d, paths = cli_inputs
    s = read_las(paths[0])
    west = s.subset(s.xyz[:, 0] < s.xyz[:, 0].min() + 40)
    east = s.subset(s.xyz[:, 0] > s.xyz[:, 0].max() - 40)
    write_las(tmp_path / "w.laz", west)
    write_las(tmp_path / "e.laz", east)
    out = tmp_path / "q.json"
    rc = _cli(["quality", str(tmp_path / "w.laz"), str(tmp_path / "e.laz"), "--pairs", "1-2",
               "--out", str(out), "--no-progress"])
    assert rc == 2 and not out.exists()
    assert "do not overlap" in capsys.readouterr().err
    # check points outside every strip
    far = tmp_path / "far.csv"
    far.write_text("id,x,y,z\nP1,0.0,0.0,10.0\n")
    rc = _cli(["quality", str(tmp_path / "w.laz"), str(tmp_path / "e.laz"), "--control", str(far),
               "--out", str(out), "--no-progress"])
    assert rc == 2 and not out.exists()
    assert "none of the 1 check points" in capsys.readouterr().err
    # a calibration without the trajectory
    rc = _cli(["quality", *map(str, paths), "--calibration", str(d / "calibration.json"), "--out", str(out)])
    assert rc == 2 and not out.exists()
    assert "--trajectory" in capsys.readouterr().err


def test_cli_quality_corrected_strips_match_calibration(small_mission, cli_inputs, tmp_path):
    """--corrected (strips written after Eq. 13) gives what --calibration gives (to the LAS mm)."""
    from lidarcal.biasmodel import PARAM_NAMES, reconstruct
    from lidarcal.io.las import read_las, write_las
    from lidarcal.trajectory import read_trajectory, strip_geometry

    d, paths = cli_inputs
    traj = read_trajectory(small_mission.sbet_path, crs=read_las(paths[0]).crs)
    delta = np.array([small_mission.biases[n] for n in PARAM_NAMES])
    fixed = []
    for i, p in enumerate(paths):
        s = read_las(p)
        write_las(tmp_path / f"fixed{i}.laz", s, xyz=reconstruct(s.xyz, strip_geometry(s, traj), delta))
        fixed.append(str(tmp_path / f"fixed{i}.laz"))
    out = tmp_path / "q.json"
    rc = _cli(["quality", *map(str, paths), "--corrected", *fixed, "--pairs", "1-2", "--max-points", "6000",
               "--control", str(small_mission.control_path), "--out", str(out), "--no-progress"])
    assert rc == 0
    q = json.loads(out.read_text())
    rc = _cli(["quality", *map(str, paths), "--calibration", str(d / "calibration.json"), "--trajectory",
               str(small_mission.sbet_path), "--pairs", "1-2", "--max-points", "6000",
               "--out", str(tmp_path / "ref.json"), "--no-progress"])
    assert rc == 0
    ref = json.loads((tmp_path / "ref.json").read_text())["pairs"][0]["after"]["parameters"]
    after = q["pairs"][0]["after"]["parameters"]
    assert abs(after["XT"]["value"]) < 0.1 and q["calibration"]["source"] == "corrected strips"
    assert q["control_after"]["axes"]["Z"]["rmse"] < 0.5 * q["control_before"]["axes"]["Z"]["rmse"]
    for name in ("XT", "YT", "ZT"):
        assert after[name]["value"] == pytest.approx(ref[name]["value"], abs=0.005)
    rc = _cli(["quality", *map(str, paths), "--corrected", fixed[0], "--out", str(out), "--no-progress"])
    assert rc == 2


def test_assess_quality_rejects_bad_pairs_and_calibration(mission_window):
    with pytest.raises(InputError, match="strip pair 1-9"):
        assess_quality(mission_window, pairs="1-9", profile=False)
    with pytest.raises(InputError, match="unknown bias"):
        assess_quality(mission_window, calibration={"roll": 1.0}, profile=False)
    with pytest.raises(InputError, match="needs the trajectory"):
        assess_quality(mission_window, calibration=np.zeros(8), profile=False)


def test_assess_quality_cancel(mission_window):
    from lidarcal.errors import CancelledError
    from lidarcal.progress import Cancel

    c = Cancel()
    c.cancel()
    with pytest.raises(CancelledError):
        assess_quality(mission_window[:2], pairs="1-2", cancel=c, profile=False)


# ----------------------------------------------------------------------------- bcit
@pytest.mark.bcit
def test_bcit_true_biases_shrink_discrepancies(bcit_mission):
    """One opposite pair of the bcit mission, in a 220 m square of its overlap."""
    from lidarcal.biasmodel import PARAM_NAMES, reconstruct
    from lidarcal.io.las import read_strips
    from lidarcal.trajectory import read_trajectory, strip_geometry

    strips = read_strips(bcit_mission.strip_paths[:2])
    traj = read_trajectory(bcit_mission.sbet_path, crs=strips[0].crs)
    lo = np.maximum(strips[0].xyz[:, :2].min(0), strips[1].xyz[:, :2].min(0))
    hi = np.minimum(strips[0].xyz[:, :2].max(0), strips[1].xyz[:, :2].max(0))
    assert np.all(hi > lo), "the first two bcit strips should overlap"
    mid = (lo + hi) / 2
    crop = [s.subset(np.all(np.abs(s.xyz[:, :2] - mid) < 110.0, axis=1)) for s in strips]
    delta = np.array([bcit_mission.biases[n] for n in PARAM_NAMES])
    fixed = [reconstruct(s.xyz, strip_geometry(s, traj), delta) for s in crop]
    before = strip_pair_transform(crop[0].xyz, crop[1].xyz, max_points=8000)
    after = strip_pair_transform(fixed[0], fixed[1], max_points=8000)
    assert after.rms_before < before.rms_before
    assert np.linalg.norm(after.params[:3]) < np.linalg.norm(before.params[:3])
    # the roll bias separates opposite strips across track by about 2 H droll (> 0.5 m here)
    assert np.linalg.norm(before.params[:2]) > 0.5 > 2 * np.linalg.norm(after.params[:2])


def test_a_calibration_result_is_applied_as_apply_does(small_mission, mission_window):
    """With a calibration made in the full-attitude mode (NGA Eq. 3 partials), the strips after
    calibration are the points `lidarcal apply` writes, not Eq. 8's: the same ICPatch results
    as the corrected strips from apply_calibration, and different from Eq. 8's by the model."""
    from lidarcal.biasmodel import PARAM_NAMES
    from lidarcal.calibration import CalibrationResult, apply_calibration
    from lidarcal.trajectory import read_trajectory

    traj = read_trajectory(small_mission.sbet_path, crs=mission_window[0].crs)
    assert traj.has_attitude
    res = CalibrationResult(delta=[small_mission.biases[n] for n in PARAM_NAMES], covariance=np.zeros((8, 8)),
                            estimability={"bias_model": {"kind": "full-attitude", "reason": "test"}})
    strips = mission_window[:2]
    fixed = [apply_calibration(s, traj, res)[0] for s in strips]
    kw = dict(pairs="1-2", profile=False, icpatch={"max_points": 4000})
    a = assess_quality(strips, traj, calibration=res, **kw)
    b = assess_quality(strips, corrected=fixed, **kw)
    ta, tb = a.pairs[0]["after"], b.pairs[0]["after"]
    assert ta.rms_before == tb.rms_before and np.array_equal(ta.params, tb.params)


def test_checkpoint_tin_uses_every_point_at_map_coordinates():
    """Regression: qhull at map coordinates (5e6 m) left points out of the TIN, so check-point
    heights depended on where the data lie. The TIN heights of a curved surface at map
    coordinates equal those of the same points near the origin, and a check point on a vertex
    gets that vertex's height."""
    from lidarcal.quality.checkpoints import _tin_heights

    rng = np.random.default_rng(3)
    local = rng.uniform(0, 60, (3000, 2))
    z = 100 + 3 * np.sin(local[:, 0] / 5) * np.cos(local[:, 1] / 7)
    origin = np.array([500_000.0, 5_450_000.0])
    q_local = rng.uniform(5, 55, (500, 2))
    z_loc, _ = _tin_heights(np.column_stack([local, z]), np.column_stack([q_local, np.zeros(500)]), 10.0)
    z_map, _ = _tin_heights(np.column_stack([local + origin, z]),
                            np.column_stack([q_local + origin, np.zeros(500)]), 10.0)
    assert np.isfinite(z_loc).all()
    assert np.allclose(z_map, z_loc, atol=1e-6)
    on_vertex = np.column_stack([local[:200] + origin, np.zeros(200)])
    zv, _ = _tin_heights(np.column_stack([local + origin, z]), on_vertex, 10.0)
    assert np.allclose(zv, z[:200], atol=1e-6)
