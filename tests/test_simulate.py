"""The mission simulator against known answers: the conventions' bias model (Habib Eq. 8),
the radar equation on flat ground (docs/conventions.md Section 5), NGA Eq. 3 of the sensor package,
analytic scene geometry (finite differences), preset facts of Habib Section 4."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lidarcal.biasmodel import PARAM_NAMES, design_matrix
from lidarcal.errors import InputError
from lidarcal.io.control import read_control
from lidarcal.io.las import read_las
from lidarcal.simulate import NOISE_FREE, PRESETS, Mission, simulate
from lidarcal.simulate.presets import ARCSEC, DEFAULT_BIASES
from lidarcal.simulate.run import make_scene, resolve_settings
from lidarcal.trajectory import point_geometry, read_trajectory


def _light_strips(factor=0.25):
    """The small preset's strips at a fraction of the density (fast, same geometry)."""
    out = []
    for s in PRESETS["small"]["strips"]:
        s = dict(s)
        s["density"] = s["density"] * factor
        out.append(s)
    return out


def _geometry(m: Mission, i: int, strip=None):
    strip = strip or read_las(m.strip_paths[i])
    traj = read_trajectory(m.sbet_path, crs=m.crs)
    return strip, point_geometry(strip.xyz, strip.gps_time, traj, time_system=strip.time_system)


# --------------------------------------------------------------------------- outputs
def test_every_output_present_and_readable(small_mission):
    m = small_mission
    meta = m.meta
    assert len(m.strip_paths) == 4
    truth = m.truth()
    for i, (path, tr) in enumerate(zip(m.strip_paths, truth)):
        s = read_las(path)
        sid = meta["strips"][i]["id"]
        assert s.n == meta["strips"][i]["points"] == tr["xyz"].shape[0] > 10000
        assert s.las.header.point_format.id == 6
        assert np.allclose(s.las.header.scales, 0.001)
        assert s.time_system == "adjusted"
        assert s.crs is not None and s.crs.to_epsg() == 32610
        assert set(np.unique(s.dims["point_source_id"])) == {sid}
        assert np.all(np.diff(s.gps_time) >= 0)
        assert set(np.unique(s.dims["classification"])) <= {2, 3, 5, 6}
        assert np.array_equal(s.dims["classification"], tr["class"])
        assert s.dims["intensity"].dtype == np.uint16 and s.dims["intensity"].max() > 1000
        assert np.abs(s.dims["scan_angle"]).max() <= 25.01
        for key in ("reflectance", "incidence", "range", "fraction"):
            assert tr[key].shape == (s.n,)
        # stored points are within decimetres of the truth (biases of Table 2 + noise)
        d = np.linalg.norm(s.xyz - tr["xyz"], axis=1)
        assert 0.02 < np.median(d) < 0.6
    for which in ("sbet", "csv"):
        traj = m.trajectory(which)
        for st in meta["strips"]:
            traj.check_covers(np.array([st["gps_time_start"], st["gps_time_end"]]))
    t_sbet, t_csv = m.trajectory("sbet"), m.trajectory("csv")
    assert np.abs(t_sbet.xyz - t_csv.xyz).max() < 1e-3
    gh = t_sbet.grid_heading(t_sbet.time) - t_csv.grid_heading(t_csv.time)
    assert np.abs((gh + np.pi) % (2 * np.pi) - np.pi).max() < 1e-7
    ctrl = read_control(m.control_path)
    assert len(ctrl) == 12 and np.all(ctrl.has_z)
    assert meta["biases"] == pytest.approx(DEFAULT_BIASES)
    assert meta["biases_display"]["dphi"] == pytest.approx(-91.0)
    assert meta["seed"] == 1 and meta["settings"]["name"] == "small"


def test_cli_and_determinism(small_mission_zero, tmp_path):
    """The CLI with --biases zero --seed 1 reproduces the fixture (same seed) bit for bit."""
    import argparse

    from lidarcal.cli import cmd_simulate

    # the sub-command alone (independent of the other rooms' sub-commands)
    parser = argparse.ArgumentParser(prog="lidarcal")
    cmd_simulate.register(parser.add_subparsers())
    out = tmp_path / "m"
    args = parser.parse_args(["simulate", "--preset", "small", "--out", str(out), "--seed", "1",
                              "--biases", "zero", "--no-progress"])
    assert args.func(args) == 0
    m = Mission.load(out)
    assert m.biases == {k: 0.0 for k in PARAM_NAMES}
    for a, b in zip(m.strip_paths, small_mission_zero.strip_paths):
        sa, sb = read_las(a), read_las(b)
        assert np.array_equal(sa.xyz, sb.xyz)
        assert np.array_equal(sa.dims["intensity"], sb.dims["intensity"])
        assert np.array_equal(sa.gps_time, sb.gps_time)
    for ta, tb in zip(m.truth(), small_mission_zero.truth()):
        assert np.array_equal(ta["xyz"], tb["xyz"])
    assert m.sbet_path.read_bytes() == small_mission_zero.sbet_path.read_bytes()


def test_other_seed_differs(tmp_path):
    ov = {"strips": _light_strips(0.1)[:2]}
    calls = []
    a = simulate("small", tmp_path / "a", seed=3, overrides=ov, progress=lambda f, msg: calls.append((f, msg)))
    fr = [f for f, _ in calls]
    assert len(fr) >= 4 and fr == sorted(fr) and fr[-1] == 1.0 and all(0 <= f <= 1 for f in fr)
    assert any("strip 1" in msg for _, msg in calls)
    b = simulate("small", tmp_path / "b", seed=4, overrides=ov)
    c = simulate("small", tmp_path / "c", seed=3, overrides=ov, workers=2)   # same result in 2 processes
    xa, xb, xc = (read_las(m.strip_paths[0]).xyz for m in (a, b, c))
    assert np.array_equal(xa, xc)
    assert np.array_equal(read_las(a.strip_paths[1]).dims["intensity"], read_las(c.strip_paths[1]).dims["intensity"])
    for ta, tc in zip(a.truth(), c.truth()):
        assert np.array_equal(ta["xyz"], tc["xyz"]) and np.array_equal(ta["reflectance"], tc["reflectance"])
    assert xa.shape != xb.shape or not np.allclose(xa, xb)


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="unknown preset"):
        simulate("huge", tmp_path)
    with pytest.raises(InputError, match="unknown bias"):
        simulate("small", tmp_path, biases={"dq": 1})
    with pytest.raises(InputError, match="not valid JSON"):
        simulate("small", tmp_path, biases="{dr: 1")
    with pytest.raises(InputError, match="unknown simulation setting"):
        simulate("small", tmp_path, overrides={"colour": 1})
    with pytest.raises(InputError, match="output folder"):
        simulate("small", None)
    with pytest.raises(InputError, match="no mission.json"):
        Mission.load(tmp_path)
    assert not any(tmp_path.iterdir())


# --------------------------------------------------------------------------- presets
def test_bcit_preset_facts():
    """Habib Section 4 / Tables 1-2: heights, strip pattern, control count, sensor, biases."""
    s = resolve_settings("bcit")
    st = {x["id"]: x for x in s["strips"]}
    assert sorted(st) == [1, 2, 3, 4, 5, 6]
    assert {st[i]["height"] for i in (1, 2)} == {1150.0} and {st[i]["height"] for i in (3, 4, 5, 6)} == {540.0}
    assert {st[1]["density"], st[3]["density"]} == {1.5, 3.7}
    h = {i: st[i]["heading_deg"] for i in st}
    opposite = lambda a, b: abs(((h[a] - h[b]) % 360) - 180) < 1e-9  # noqa: E731
    assert opposite(1, 2) and opposite(3, 4) and opposite(4, 5) and h[5] == h[6]
    # 5 & 6 parallel, offset across track, and overlapping
    c5, c6 = np.array(st[5]["center"]), np.array(st[6]["center"])
    assert 0 < np.linalg.norm(c6 - c5) < st[5]["swath_m"]
    assert s["n_control"] == 37 and s["fov_deg"] == 50.0
    assert s["wavelength_um"] == 1.064 and s["beam_divergence_mrad"] == 0.33
    b = DEFAULT_BIASES
    assert b["dw"] / ARCSEC == pytest.approx(-29.0) and b["dphi"] / ARCSEC == pytest.approx(-91.0)
    assert b["dk"] / ARCSEC == pytest.approx(3.6) and b["dr"] == 0.118 and b["dS"] == 0.000104


def _density_check(m: Mission, tol=0.2):
    """Points per m2 in the interior of each strip's footprint within tol of the target."""
    meta = m.meta
    x0, y0 = meta["origin"]
    xmin, ymin, xmax, ymax = meta["settings"]["extent"]
    for i, st in enumerate(meta["strips"]):
        s = read_las(m.strip_paths[i])
        xy = s.xyz[:, :2] - [x0, y0]
        spec = meta["settings"]["strips"][i]
        c = np.array(spec["center"])
        hd = math.radians(spec["heading_deg"])
        d = np.array([math.sin(hd), math.cos(hd)])
        u = np.array([d[1], -d[0]])
        a = (xy - c) @ u
        half = min(0.3 * spec["swath_m"], 100.0)
        inner = (np.abs(a) < half) & (xy[:, 0] > xmin + 20) & (xy[:, 0] < xmax - 20) \
            & (xy[:, 1] > ymin + 20) & (xy[:, 1] < ymax - 20)
        along = (xy[inner] - c) @ d
        length = along.max() - along.min()
        dens = inner.sum() / (2 * half * length)
        assert dens == pytest.approx(st["target_density_per_m2"], rel=tol), (st["id"], dens)


def test_small_preset_facts(small_mission):
    meta = small_mission.meta
    st = {x["id"]: x for x in meta["strips"]}
    assert abs(((st[1]["heading_deg"] - st[2]["heading_deg"]) % 360) - 180) < 1e-9
    assert st[3]["heading_deg"] == st[4]["heading_deg"]
    assert len({x["height_m"] for x in meta["strips"]}) == 2
    assert sum(x["points"] for x in meta["strips"]) < 500_000
    # flight directions seen in the written trajectory
    traj = small_mission.trajectory()
    for sid, x in st.items():
        t = np.array([x["gps_time_start"], x["gps_time_end"]])
        p = traj.position(t)
        v = p[1] - p[0]
        az = math.degrees(math.atan2(v[0], v[1])) % 360
        assert abs(((az - x["heading_deg"]) + 180) % 360 - 180) < 1.0
    _density_check(small_mission)


@pytest.mark.bcit
def test_bcit_mission(bcit_mission):
    meta = bcit_mission.meta
    assert len(read_control(bcit_mission.control_path)) == 37
    assert 4e6 < sum(x["points"] for x in meta["strips"]) < 12e6
    _density_check(bcit_mission)


# --------------------------------------------------------------------------- bias model
CASES = [{k: DEFAULT_BIASES[k]} for k in PARAM_NAMES if DEFAULT_BIASES[k]] + [
    {"dZ": 0.05}, {"dw": 300 * ARCSEC}, {"dk": -200 * ARCSEC}, {"dS": 5e-4}, dict(DEFAULT_BIASES)]


@pytest.mark.parametrize("bias", CASES, ids=lambda b: "all" if len(b) > 1 else next(iter(b)))
def test_stored_minus_true_is_design_matrix_times_delta(bias, tmp_path):
    """Noise-free, no wander: X_biased - X_true = A(x, z, k, beta) @ delta per point, to
    second order (sub-millimetre here), with x, z, k, beta from the written trajectory."""
    full = {k: 0.0 for k in PARAM_NAMES}
    full.update(bias)
    ov = dict(NOISE_FREE, strips=_light_strips(0.15))
    m = simulate("small", tmp_path, seed=2, biases=full, overrides=ov)
    delta = np.array([full[k] for k in PARAM_NAMES])
    for i, tr in enumerate(m.truth()):
        s, g = _geometry(m, i)
        pred = design_matrix(g.x, g.z, g.k, g.beta) @ delta
        d = s.xyz - tr["xyz"]
        res = np.abs(d - pred).max(axis=0)
        # the displacement is real (the test can fail), the residual is second order + mm rounding
        assert np.abs(pred).max() > 0.002   # a sign error would leave > 4 mm
        assert res.max() < 6e-4 + 2e-3 * np.abs(pred).max(), (i, res, np.abs(pred).max())


def test_bias_model_dominates_with_noise(small_mission):
    """With wander and noise on, X_biased - X_true is still mostly A @ delta: a least-squares
    fit of delta on all points recovers the injected biases."""
    m = small_mission
    delta = m.delta
    A_all, d_all = [], []
    for i, tr in enumerate(m.truth()):
        s, g = _geometry(m, i)
        A = design_matrix(g.x, g.z, g.k, g.beta)
        sel = np.arange(0, s.n, 7)
        A_all.append(A[sel].reshape(-1, 8))
        d_all.append((s.xyz - tr["xyz"])[sel].reshape(-1))
        pred = A @ delta
        r = (s.xyz - tr["xyz"]) - pred
        assert np.sqrt(np.mean(r ** 2)) < 0.5 * np.sqrt(np.mean(pred ** 2))
    A, d = np.vstack(A_all), np.concatenate(d_all)
    free = [0, 1, 3, 4, 5, 6, 7]                    # dZ is not separable from dr: hold it (= 0)
    est = np.linalg.lstsq(A[:, free], d, rcond=None)[0]
    truth = delta[free]
    ang = np.array([2, 3, 4])                       # dw, dphi, dk within free
    # INS attitude errors (Gauss-Markov, 9"/9"/18", 60 s) are near-constant over a strip and
    # alias into the boresight: the noise floor of the angles is ~10" here
    assert np.all(np.abs(est[ang] - truth[ang]) < 25 * ARCSEC), (est[ang] / ARCSEC, truth[ang] / ARCSEC)
    assert abs(est[5] - truth[5]) < 0.03            # dr
    assert np.all(np.abs(est[:2] - truth[:2]) < 0.06)


def test_fast_forward_matches_sensor_model():
    """The simulator's component-wise NGA Eq. 3 equals lidarcal.sensor.pointscanner.forward_local."""
    from lidarcal.sensor.pointscanner import Mounting, forward_local
    from lidarcal.simulate.forward import forward_points

    rng = np.random.default_rng(0)
    n = 500
    args = (rng.uniform(200, 1500, n), rng.uniform(-0.45, 0.45, n), rng.normal(0, 0.05, n),
            rng.normal(0, 0.05, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-1e3, 1e3, (n, 3)))
    bore, lever = (0.001, -0.002, 0.003), (0.3, -0.1, 0.5)
    ref = forward_local(*args, mounting=Mounting(boresight=bore, r_ins=lever))
    got = forward_points(*args, bore, lever)
    assert np.abs(ref - got).max() < 1e-8


# --------------------------------------------------------------------------- radiometry
def _flat_patch(m, i, tr):
    """Single returns on the exactly flat inner part of the plazas (normal straight up)."""
    from lidarcal.simulate.scene import PLAZA_FLAT

    c = m.control_truth()
    xyz = tr["xyz"]
    near = np.zeros(xyz.shape[0], bool)
    for cx, cy, _ in c:
        near |= np.hypot(xyz[:, 0] - cx, xyz[:, 1] - cy) < PLAZA_FLAT - 1.0
    return near


def test_intensity_follows_radar_equation_on_flat_ground(tmp_path):
    """Conventions Section 5: I = G rho cos(theta) (R_ref/R)^2 eta(R)/eta(R_ref), with theta and
    R recomputed here from the trajectory and the point (flat ground: normal = up)."""
    from lidarcal.atmosphere import transmission

    ov = dict(NOISE_FREE, strips=_light_strips(0.5))
    m = simulate("small", tmp_path, seed=5, biases="zero", overrides=ov)
    meta = m.meta
    a = meta["extinction_per_m"]
    G = meta["settings"]["intensity_ref_dn"]
    r_ref = meta["settings"]["intensity_ref_range_m"]
    traj = m.trajectory()
    lever = np.array(meta["settings"]["lever_arm_m"])
    checked = 0
    for i, tr in enumerate(m.truth()):
        s = read_las(m.strip_paths[i])
        sel = _flat_patch(m, i, tr) & (s.dims["number_of_returns"] == 1)
        assert sel.sum() > 20
        fire = traj.position(s.gps_time[sel])
        # laser origin = IMU + lever arm (level flight: lever arm is lateral/along/up in the map)
        v = tr["xyz"][sel] - fire
        R = tr["range"][sel]
        assert np.abs(np.linalg.norm(v, axis=1) - R).max() < np.linalg.norm(lever) + 1e-3
        cos_t = np.cos(tr["incidence"][sel])
        # incidence on flat ground = off-nadir angle of the beam
        off_nadir_cos = -v[:, 2] / np.linalg.norm(v, axis=1)
        assert np.abs(cos_t - off_nadir_cos).max() < 2e-3
        I = s.dims["intensity"][sel].astype(float)
        corr = I * (R / r_ref) ** 2 / off_nadir_cos * transmission(r_ref, a) / transmission(R, a)
        ratio = corr / (G * tr["reflectance"][sel])
        assert np.abs(ratio - 1).max() < 0.004 + 0.5 / I.min()
        checked += sel.sum()
    assert checked > 200


def test_intensity_noise_and_range_dependence(small_mission):
    """Noise on: the corrected intensity / reflectance is G on average with the set spread."""
    from lidarcal.atmosphere import transmission

    meta = small_mission.meta
    a, G = meta["extinction_per_m"], meta["settings"]["intensity_ref_dn"]
    r_ref = meta["settings"]["intensity_ref_range_m"]
    ratios, ranges, raw = [], [], []
    for i, tr in enumerate(small_mission.truth()):
        s = read_las(small_mission.strip_paths[i])
        one = (s.dims["number_of_returns"] == 1) & (s.dims["intensity"] < 65535)
        R, th = tr["range"][one], tr["incidence"][one].astype(float)
        I = s.dims["intensity"][one].astype(float)
        corr = I * (R / r_ref) ** 2 / np.cos(th) * transmission(r_ref, a) / transmission(R, a)
        ratios.append(corr / (G * tr["reflectance"][one]))
        ranges.append(R)
        raw.append(I / tr["reflectance"][one])
    ratio = np.concatenate(ratios)
    assert np.median(ratio) == pytest.approx(1.0, abs=0.01)
    assert np.std(ratio[np.abs(ratio - 1) < 0.2]) == pytest.approx(meta["settings"]["intensity_noise"], rel=0.25)
    # uncorrected intensity falls with range: the 600 m strips are ~4x darker than the 300 m ones
    lo, hi = np.median(raw[0]), np.median(raw[2])
    assert 2.5 < hi / lo < 5.5


# --------------------------------------------------------------------------- scene and returns
def test_multiple_returns_under_trees(small_mission):
    s = read_las(small_mission.strip_paths[2])
    tr = small_mission.truth()[2]
    n = s.dims["number_of_returns"]
    r = s.dims["return_number"]
    multi = n > 1
    assert multi.mean() > 0.01 and (n == 3).sum() > 50
    assert np.all(r <= n) and np.all(r >= 1)
    first = multi & (r == 1)
    last = multi & (r == n)
    assert np.all(s.dims["classification"][first] == 5)
    assert np.mean(np.isin(s.dims["classification"][last], (2, 3, 6))) > 0.5
    # the returns of a pulse share its GPS time and follow one another along the beam
    idx = np.nonzero(first)[0]
    k = idx[n[idx] == 2]
    assert np.array_equal(s.gps_time[k], s.gps_time[k + 1])
    assert np.all(tr["range"][k + 1] - tr["range"][k] >= 3.0 - 1e-9)
    assert np.all(tr["xyz"][k, 2] > tr["xyz"][k + 1, 2])


def test_true_points_lie_on_the_scene(small_mission):
    """Ray casting: non-canopy returns lie on terrain or roof (1e-4 m), wall hits between."""
    m = small_mission
    scene = make_scene(m.settings, m.seed)
    x0, y0 = m.meta["origin"]
    tr = m.truth()[0]
    keep = tr["class"] != 5
    x, y, z = (tr["xyz"][keep] - [x0, y0, 0]).T
    h, _, _ = scene.terrain(x, y)
    oid = scene.lookup(x, y)
    b = np.full(x.size, -1)
    isb = oid >= 0
    isb[isb] = scene.obj_kind[oid[isb]] == 0
    b[isb] = scene.obj_index[oid[isb]]
    top = h.copy()
    if isb.any():
        hr = scene.roof(b[isb], x[isb], y[isb])[0]
        top[isb] = np.maximum(top[isb], hr)
    err = z - top
    on_surface = np.abs(err) < 1e-4
    assert on_surface.mean() > 0.995
    walls = ~on_surface & isb
    assert walls.sum() == (~on_surface).sum()
    # the rest entered a building through a wall (on its footprint edge: look 1 mm inside),
    # below the roof and above the terrain, with a near-horizontal normal
    p = scene.bld[b[walls]]
    dx, dy = p[:, 0] - x[walls], p[:, 1] - y[walls]
    f = 1e-3 / np.hypot(dx, dy)
    roof_in = scene.roof(b[walls], x[walls] + f * dx, y[walls] + f * dy)[0]
    assert np.all(z[walls] <= roof_in + 1e-4) and np.all(z[walls] >= h[walls] - 1e-4)
    assert np.all(tr["class"][keep][walls] == 6)
    assert tr["class"][keep][isb & (np.abs(z - h) > 0.5)].tolist().count(6) > 100


def test_scene_normals_and_variety():
    s = resolve_settings("small")
    scene = make_scene(s, 1)
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 300, 4000), rng.uniform(0, 400, 4000)
    h, gx, gy = scene.terrain(x, y)
    e = 1e-4
    fx = (scene.terrain(x + e, y)[0] - scene.terrain(x - e, y)[0]) / (2 * e)
    fy = (scene.terrain(x, y + e)[0] - scene.terrain(x, y - e)[0]) / (2 * e)
    assert np.abs(fx - gx).max() < 1e-5 and np.abs(fy - gy).max() < 1e-5
    aspect = np.degrees(np.arctan2(-gx, -gy)) % 360
    steep = np.hypot(gx, gy) > 0.01
    assert len(np.unique((aspect[steep] // 45).astype(int))) == 8
    # roofs: gradient by finite differences inside the footprints, all roof types, many azimuths
    assert set(scene.roof_type.tolist()) == {0, 1, 2}
    b = np.repeat(np.arange(scene.bld.shape[0]), 200)
    p = scene.bld[b]
    u, v = rng.uniform(-0.9, 0.9, b.size) * p[:, 3], rng.uniform(-0.9, 0.9, b.size) * p[:, 4]
    ca, sa = np.cos(p[:, 2]), np.sin(p[:, 2])
    X, Y = p[:, 0] + u * ca - v * sa, p[:, 1] + u * sa + v * ca
    hr, rgx, rgy, inside = scene.roof(b, X, Y)
    assert inside.all()
    fx = (scene.roof(b, X + e, Y)[0] - scene.roof(b, X - e, Y)[0]) / (2 * e)
    fy = (scene.roof(b, X, Y + e)[0] - scene.roof(b, X, Y - e)[0]) / (2 * e)
    good = np.isfinite(fx) & np.isfinite(fy) & (np.abs(fx - rgx) < 1e-3)  # ridges/hips excluded
    assert good.mean() > 0.97 and np.abs(fy[good] - rgy[good]).max() < 1e-3
    assert np.ptp(np.degrees(scene.bld[:, 2]) % 180) > 60


def test_control_points_on_flat_open_ground(small_mission):
    m = small_mission
    ctrl = read_control(m.control_path)
    seen = np.zeros(len(ctrl), int)
    for tr in m.truth():
        xyz = tr["xyz"]
        for j, (cx, cy, cz) in enumerate(ctrl.xyz):
            near = np.hypot(xyz[:, 0] - cx, xyz[:, 1] - cy) < 5.0
            if near.sum() >= 5:
                seen[j] += 1
                assert set(np.unique(tr["class"][near])) <= {2, 3}
                assert np.abs(xyz[near, 2] - cz).max() < 1e-3
    assert np.all(seen >= 2)


def test_mission_json_records_everything(small_mission):
    meta = json.loads(small_mission.mission_path.read_text())
    for key in ("settings", "biases", "biases_display", "seed", "crs", "strips", "extinction_per_m",
                "bias_units", "files"):
        assert key in meta
    assert meta["bias_units"]["dphi"] == "rad"
    assert meta["settings"]["visibility_km"] == 48.3
    assert 1e-5 < meta["extinction_per_m"] < 1e-4


def test_week_time_and_biases_from_file(tmp_path):
    """GPS week seconds on request (LAS global encoding bit clear), biases read from a JSON file."""
    f = tmp_path / "b.json"
    f.write_text(json.dumps({"dr": 0.25, "dphi": 0.0}))
    ov = {"strips": _light_strips(0.1)[2:3], "gps_time_type": "week"}
    m = simulate("small", tmp_path / "m", seed=1, biases=str(f), overrides=ov)
    assert m.biases["dr"] == 0.25 and m.biases["dphi"] == 0.0 and m.biases["dw"] == DEFAULT_BIASES["dw"]
    s = read_las(m.strip_paths[0])
    assert s.time_system == "week" and 0 <= s.gps_time.min() and s.gps_time.max() < 604800
    traj = read_trajectory(m.sbet_path, crs=m.crs)
    assert traj.time_system == "week"
    traj.check_covers(s.gps_time, time_system="week")


def test_true_sensor_block_reproduces_truth(tmp_path):
    """mission.json 'sensor.true' with NGA Eq. 3 (forward_local) and the noise-free trajectory
    gives back the true points from the true ranges and the true mirror angles."""
    from lidarcal.sensor.pointscanner import Mounting, inverse_local

    ov = dict(NOISE_FREE, strips=_light_strips(0.1))
    b = {k: 3 * v for k, v in DEFAULT_BIASES.items()}
    m = simulate("small", tmp_path, seed=7, biases=b, overrides=ov)
    sens = m.meta["sensor"]["true"]
    mount = Mounting(boresight=tuple(sens["boresight"]), r_ins=tuple(sens["r_ins"]))
    traj = m.trajectory("csv")
    for i, tr in enumerate(m.truth()):
        s = read_las(m.strip_paths[i])
        t = s.gps_time
        roll, pitch, _ = traj.attitude(t)
        inv = inverse_local(tr["xyz"], roll, pitch, traj.grid_heading(t), traj.position(t), mounting=mount)
        assert np.abs(inv.range - tr["range"]).max() < 2e-4     # CSV positions: 0.1 mm
        enc = np.radians(s.dims["scan_angle"])          # quantised to 0.006 deg in format 6
        assert np.abs(inv.scan_across - enc * sens["scan_scale"]).max() < np.radians(0.0031)
        assert np.abs(inv.scan_along).max() < 2e-7     # CSV rounding (0.1 mm, 1e-7 deg)
