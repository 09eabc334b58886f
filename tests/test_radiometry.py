"""Radiometric correction (Habib Section 3, Eq. 35-36; docs/conventions.md Section 5) and its evaluation."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lidarcal import atmosphere
from lidarcal.errors import InputError, TimeSpanError
from lidarcal.radiometry import (FLAG_CLIPPED, FLAG_NO_NORMAL, class_statistics, correct_intensity, grid_normals,
                                 r_squared, variance_to_mean_by_slope)
from lidarcal.radiometry.normals import smallest_eigenvector
from lidarcal.trajectory import Trajectory

H, V, L = 1000.0, 60.0, 900.0


def _trajectory():
    tt = np.arange(-2.0, L / V + 2.0, 0.01)
    return Trajectory(tt, np.column_stack([np.zeros_like(tt), V * tt, np.full_like(tt, H)]))


def _scene(n=150_000, seed=1, extinction=2e-4, noise=0.02):
    """Hilly terrain under a straight flight line; intensity from the radar equation (Habib Eq. 35)."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(0, L, n)
    x = rng.uniform(-300, 300, n)
    A = 40.0
    z = A * np.sin(x / 60) * np.cos(y / 90)
    dzdx = A / 60 * np.cos(x / 60) * np.cos(y / 90)
    dzdy = -A / 90 * np.sin(x / 60) * np.sin(y / 90)
    nrm = np.column_stack([-dzdx, -dzdy, np.ones(n)])
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    t = y / V + rng.normal(0, 0.01, n)
    o = np.argsort(t)
    x, y, z, nrm, t = x[o], y[o], z[o], nrm[o], t[o]
    traj = _trajectory()
    xyz = np.column_stack([x, y, z])
    d = xyz - traj.position(t)
    R = np.linalg.norm(d, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", d, nrm)) / R
    rho = np.where(x > 0, 0.3, 0.6) * np.where((y // 150) % 2 == 0, 1.0, 0.5)
    inten = 5e9 * rho * cos * np.exp(-2 * extinction * R) / R ** 2 * (1 + noise * rng.normal(size=n))
    return dict(xyz=xyz, t=t, inten=inten, rho=rho, traj=traj, R=R, cos=cos, normals=nrm, extinction=extinction)


def test_closed_form_with_given_normals():
    s = _scene(5000, noise=0.0)
    a = 3e-4
    r = correct_intensity(s["xyz"], s["t"], s["inten"], s["traj"], normals=s["normals"], extinction=a,
                          reference_range=1000.0)
    expect = s["inten"] * (s["R"] / 1000.0) ** 2 / s["cos"] * np.exp(-2 * a * 1000.0) / np.exp(-2 * a * s["R"])
    np.testing.assert_allclose(r.corrected, expect, rtol=2e-6)
    np.testing.assert_allclose(r.range, s["R"], rtol=1e-12)
    np.testing.assert_allclose(r.incidence, np.arccos(s["cos"]), atol=1e-9)
    assert r.corrected.dtype == np.float32 and r.intensity_u16.dtype == np.uint16
    np.testing.assert_array_equal(r.intensity_u16, np.clip(np.rint(r.corrected.astype(float)), 0, 65535))
    assert r.n_clipped == 0 and r.n_no_normal == 0
    # range exponent and PRF normalisation: P_t,ref / P_t = PRF / PRF_ref
    r3 = correct_intensity(s["xyz"], s["t"], s["inten"], s["traj"], normals=s["normals"], extinction=a,
                           reference_range=1000.0, range_exponent=3.0, prf=np.full(5000, 100e3), prf_reference=50e3)
    np.testing.assert_allclose(r3.corrected, expect * (s["R"] / 1000.0) * 2.0, rtol=2e-6)


def test_atmosphere_term_uses_the_extinction_of_the_flight():
    s = _scene(3000, noise=0.0)
    kw = dict(visibility_km=48.3, temperature_c=29.8, pressure_kpa=101.81, humidity_pct=50.0)  # Habib Section 4
    r = correct_intensity(s["xyz"], s["t"], s["inten"], s["traj"], normals=s["normals"], **kw)
    a = atmosphere.extinction_coefficient(48.3, 1.064, 29.8, 101.81, 50.0)
    assert r.extinction == pytest.approx(a)
    r0 = correct_intensity(s["xyz"], s["t"], s["inten"], s["traj"], normals=s["normals"], extinction=0.0,
                           reference_range=r.reference_range)
    np.testing.assert_allclose(r.corrected / r0.corrected, np.exp(2 * a * (s["R"] - r.reference_range)), rtol=1e-5)


def test_corrected_intensity_recovers_reflectance_with_estimated_normals():
    s = _scene()
    r = correct_intensity(s["xyz"], s["t"], s["inten"], s["traj"], extinction=s["extinction"])
    r2_raw = r_squared(s["inten"], s["rho"])
    r2_cor = r_squared(r.corrected, s["rho"])
    assert r2_cor > 0.99 and (1 - r2_cor) < 0.2 * (1 - r2_raw)
    err = np.degrees(np.abs(r.incidence - np.arccos(s["cos"])))
    assert np.nanmedian(err) < 0.5
    # within-class coefficient of variation drops for every reflectance class
    for rho in np.unique(s["rho"]):
        m = s["rho"] == rho
        cv_raw = s["inten"][m].std() / s["inten"][m].mean()
        cv_cor = r.corrected[m].std() / r.corrected[m].mean()
        assert cv_cor < 0.5 * cv_raw
    before = variance_to_mean_by_slope(s["inten"], r.slope)
    after = variance_to_mean_by_slope(r.corrected * s["inten"].mean() / r.corrected.mean(), r.slope)
    ok = np.isfinite(before["vmr"]) & np.isfinite(after["vmr"])
    assert ok.sum() >= 4 and np.all(after["vmr"][ok] < before["vmr"][ok])


def test_grazing_points_are_clipped_and_isolated_points_flagged():
    s = _scene(20000, noise=0.0)
    nrm = s["normals"].copy()
    nrm[:10] = [1.0, 0.0, 0.0]          # walls facing across track: near-grazing for most points
    lone = np.array([[5000.0, 100.0, 0.0]])
    xyz = np.vstack([s["xyz"], lone])
    t = np.append(s["t"], s["t"][-1])
    inten = np.append(s["inten"], 50.0)
    r = correct_intensity(xyz[:-1], t[:-1], inten[:-1], s["traj"], normals=nrm, max_incidence_deg=75.0)
    grazing = np.degrees(np.arccos(np.abs(np.einsum("ij,ij->i", xyz[:-1] - s["traj"].position(t[:-1]), nrm))
                                   / r.range)) > 75.0
    assert r.n_clipped == int(grazing.sum()) > 0
    assert np.all((r.flags & FLAG_CLIPPED).astype(bool) == grazing)
    cos_c = math.cos(math.radians(75.0))
    np.testing.assert_allclose(r.corrected[grazing],
                               inten[:-1][grazing] * (r.range[grazing] / r.reference_range) ** 2 / cos_c
                               * np.exp(2 * r.extinction * (r.range[grazing] - r.reference_range)), rtol=1e-5)
    # estimated normals: a lone point far away has no neighbourhood -> range-only, flagged
    r2 = correct_intensity(xyz, t, inten, s["traj"])
    assert r2.flags[-1] & FLAG_NO_NORMAL and np.isnan(r2.incidence[-1])
    assert r2.n_no_normal >= 1
    expect = 50.0 * (r2.range[-1] / r2.reference_range) ** 2 * np.exp(2 * r2.extinction * (r2.range[-1] - r2.reference_range))
    assert r2.corrected[-1] == pytest.approx(expect, rel=1e-5)


def test_u16_rescale_and_flags_are_the_whole_array_expressions():
    """``to_u16`` in blocks gives ``clip(rint(c * scale), 0, 65535)`` bit for bit (ties to even,
    negatives, values above 65535, a NaN, several blocks); the flags and the incidence angle of
    a correction are the fancy-indexed bits and the arccos of its cosine."""
    from lidarcal.radiometry.correction import FLAG_NO_NORMAL, to_u16

    rng = np.random.default_rng(4)
    c = np.concatenate([rng.uniform(-50, 70000, 200_000), np.arange(-3, 9) + 0.5, [np.nan, 65535.4, 65535.6]])
    c = c.astype(np.float32)
    for scale in (1.0, 0.93, 65535.0 / 70000.0):
        with np.errstate(invalid="ignore"):          # the NaN's cast, the same in both
            want = np.clip(np.rint(c.astype(float) * scale), 0, 65535).astype(np.uint16)
            got = to_u16(c, scale)
        assert np.array_equal(got, want), scale
    s = _scene(5000, noise=0.0)
    nrm = s["normals"].copy()
    nrm[::7] = np.nan                         # no normal
    nrm[3::11] = [1.0, 0.0, 0.0]              # grazing: clipped
    r = correct_intensity(s["xyz"], s["t"], s["inten"], s["traj"], normals=nrm, max_incidence_deg=75.0)
    has = np.isfinite(r.cos_incidence)
    flags = np.zeros(r.flags.size, np.uint8)
    flags[~has] |= FLAG_NO_NORMAL
    flags[has & (r.cos_incidence < math.cos(math.radians(75.0)))] |= FLAG_CLIPPED
    assert (~has).sum() > 0 and (flags & FLAG_CLIPPED).any() and np.array_equal(r.flags, flags)
    assert np.array_equal(r.incidence, np.arccos(r.cos_incidence), equal_nan=True)


def test_closed_form_eigenvector_matches_eigh():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(2000, 3, 3))
    C = np.einsum("kij,klj->kil", A, A) + np.eye(3) * 1e-3
    C[:500, 2, :] *= 1e-3
    C[:500, :, 2] *= 1e-3       # nearly flat (a plane)
    v, lam = smallest_eigenvector(C[:, 0, 0], C[:, 0, 1], C[:, 0, 2], C[:, 1, 1], C[:, 1, 2], C[:, 2, 2])
    w, U = np.linalg.eigh(C)
    np.testing.assert_allclose(np.abs(np.einsum("ki,ki->k", v, U[:, :, 0])), 1.0, atol=1e-6)
    np.testing.assert_allclose(lam[2], w[:, 0], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(lam[0], w[:, 2], rtol=1e-9)


def test_grid_normals_of_a_tilted_plane():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 200, (40000, 2))
    z = 0.3 * xy[:, 0] - 0.2 * xy[:, 1]
    nrm, cell = grid_normals(np.column_stack([xy, z]))
    expect = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
    np.testing.assert_allclose(nrm, np.broadcast_to(expect, nrm.shape), atol=1e-9)
    assert 0.5 < cell < 3


@pytest.mark.parametrize("band_cells", [3_000, 20_000, 60_000])
def test_grid_normals_in_bands_of_rows_are_the_one_grid_normals(monkeypatch, band_cells):
    """A grid larger than BAND_CELLS is fitted band by band (a line at an angle to the grid, in
    time order, with roofs and trees that refuse some planes): the same normals, bit for bit."""
    import lidarcal.radiometry.normals as N

    rng = np.random.default_rng(band_cells)
    n = 60_000
    a = np.radians(37.0)
    u, v = rng.uniform(0, 900, n), rng.uniform(-60, 60, n)
    order = np.argsort(u + rng.uniform(0, 2, n))            # swept along the line
    u, v = u[order], v[order]
    x, y = 1000 + u * np.cos(a) - v * np.sin(a), 2000 + u * np.sin(a) + v * np.cos(a)
    z = 0.05 * u + np.where((u % 100) < 20, 8.0 + rng.normal(0, 0.6, n), rng.normal(0, 0.02, n))
    xyz = np.column_stack([x, y, z])
    one, cell = grid_normals(xyz)
    monkeypatch.setattr(N, "BAND_CELLS", band_cells)
    bands = N._banded_normals
    used = []
    monkeypatch.setattr(N, "_banded_normals", lambda *a: used.append(1) or bands(*a))
    banded, cell2 = grid_normals(xyz)
    assert cell2 == cell and used
    assert np.isnan(one[:, 0]).any() and not np.isnan(one[:, 0]).all()
    np.testing.assert_array_equal(banded, one)


def test_bad_inputs_give_clear_messages():
    s = _scene(2000)
    with pytest.raises(InputError, match="no GPS time"):
        correct_intensity(s["xyz"], None, s["inten"], s["traj"])
    with pytest.raises(TimeSpanError):
        correct_intensity(s["xyz"], s["t"] + 1e5, s["inten"], s["traj"])
    with pytest.raises(InputError, match="one of each"):
        correct_intensity(s["xyz"], s["t"][:10], s["inten"], s["traj"])
    with pytest.raises(InputError, match="range exponent"):
        correct_intensity(s["xyz"], s["t"], s["inten"], s["traj"], range_exponent=0)
    with pytest.raises(InputError, match="visibility"):
        correct_intensity(s["xyz"], s["t"], s["inten"], s["traj"], visibility_km=-1)


def test_vmr_and_class_statistics_by_hand():
    v = np.array([1.0, 3.0, 10.0, 14.0])
    slope = np.radians([2.0, 3.0, 12.0, 13.0])
    out = variance_to_mean_by_slope(v, slope, bins_deg=[0, 5, 10, 15], min_count=2)
    assert out["vmr"][0] == pytest.approx(np.var([1, 3], ddof=1) / 2.0)
    assert np.isnan(out["vmr"][1]) and out["vmr"][2] == pytest.approx(np.var([10, 14], ddof=1) / 12.0)
    st = class_statistics(v, np.array([1, 1, 2, 2]), names={1: "a", 2: "b"})
    assert st[1]["name"] == "b" and st[1]["mean"] == 12.0 and st[1]["std"] == pytest.approx(np.std([10, 14], ddof=1))


def test_cli_intensity_round_trip(tmp_path):
    from lidarcal.io.las import new_las, read_las
    from lidarcal.trajectory import write_trajectory_csv

    s = _scene(30000)
    cls = np.where(s["rho"] > 0.35, 3, 4).astype(np.uint8)
    inten_u16 = np.clip(np.rint(s["inten"]), 0, 65535).astype(np.uint16)
    src = tmp_path / "in.laz"
    new_las(src, s["xyz"], {"intensity": inten_u16, "classification": cls}, crs="EPSG:32610", gps_time=s["t"])
    traj_path = tmp_path / "traj.csv"
    write_trajectory_csv(traj_path, s["traj"])
    before = src.read_bytes()
    out = tmp_path / "out.laz"
    rc = _cli(["intensity", str(src), str(out), "--trajectory", str(traj_path), "--visibility", "30", "--evaluate",
               "--diagnostics", "--no-progress"])
    assert rc == 0
    assert src.read_bytes() == before            # input untouched
    o = read_las(out)
    np.testing.assert_array_equal(o.dims["intensity_original"], inten_u16)
    assert o.dims["intensity_corrected"].dtype == np.float32
    np.testing.assert_array_equal(o.dims["intensity"],
                                  np.clip(np.rint(o.dims["intensity_corrected"].astype(float)), 0, 65535))
    assert r_squared(o.dims["intensity_corrected"], s["rho"]) > 0.98
    # without --diagnostics (streamed): the corrected Intensity, the original and the flags only
    rc = _cli(["intensity", str(src), str(tmp_path / "lean.laz"), "--trajectory", str(traj_path), "--visibility",
               "30", "--no-progress"])
    assert rc == 0
    lean = read_las(tmp_path / "lean.laz")
    import laspy
    with laspy.open(str(tmp_path / "lean.laz")) as f:
        assert list(f.header.point_format.extra_dimension_names) == ["intensity_original", "radiometric_flags"]
    np.testing.assert_array_equal(lean.dims["intensity"], o.dims["intensity"])
    np.testing.assert_array_equal(lean.dims["radiometric_flags"], o.dims["radiometric_flags"])
    assert (tmp_path / "lean.laz").stat().st_size < 0.8 * out.stat().st_size
    assert (tmp_path / "out_vmr.png").stat().st_size > 1000
    js = json.loads((tmp_path / "out_radiometry.json").read_text())
    assert {c["class"] for c in js["classes_after"]} == {3, 4}
    # a trajectory that misses the points: one clear line, exit 2
    far = Trajectory(s["traj"].time + 1e4, s["traj"].xyz)
    write_trajectory_csv(tmp_path / "far.csv", far)
    assert _cli(["intensity", str(src), str(tmp_path / "x.laz"), "--trajectory", str(tmp_path / "far.csv"),
                 "--no-progress"]) == 2
    assert not (tmp_path / "x.laz").exists()


# --- simulated missions: the must-show figures ------------------------------------------------

def _experiment(mission, tmp_path_factory, name):
    from lidarcal.demo.steps_radiometry import radiometric_experiment

    return radiometric_experiment(mission, tmp_path_factory.mktemp(name), write_strips=False)


@pytest.fixture(scope="module")
def small_experiment(small_mission, tmp_path_factory):
    return _experiment(small_mission, tmp_path_factory, "rad_small")


@pytest.fixture(scope="module")
def bcit_experiment(bcit_mission, tmp_path_factory):
    return _experiment(bcit_mission, tmp_path_factory, "rad_bcit")


def _check_radiometry(res):
    r2 = res.r2
    # single returns: the simulator splits the beam energy of multiple returns in a way no
    # intensity model can know, so R^2 >= 0.9 is asked of single returns; all returns must improve
    assert r2["corrected_single"] >= 0.9, r2
    assert r2["corrected_single"] > r2["raw_single"] + 0.2, r2
    assert r2["corrected_all"] > r2["raw_all"] + 0.2, r2
    # against the apparent reflectance (reflectance x the return's share of the beam energy)
    assert r2["corrected_all_apparent"] >= 0.95, r2
    for b, a in zip(res.class_stats_before, res.class_stats_after):
        assert b["class"] == a["class"]
        assert a["cv"] < b["cv"], (b, a)
    # Figure 5: the VMR drops in every slope bin up to 60 deg with >= 100 points (beyond, walls seen
    # near grazing incidence, where 1/cos(theta) amplifies any normal error; reported, not asked)
    vb, va = res.vmr_before["vmr"], res.vmr_after["vmr"]
    ok = (np.isfinite(vb) & np.isfinite(va) & (res.vmr_before["centres_deg"] < 60)
          & (res.vmr_before["count"] >= 100))              # bins of a few dozen points are noise
    assert ok.sum() >= 3
    assert np.all(va[ok] < 0.8 * vb[ok]), (vb, va)


def _check_classification(res):
    o, c = res.acc_original, res.acc_corrected
    assert o.n == c.n >= 500
    assert c.overall_accuracy > o.overall_accuracy + 0.05
    assert c.kappa > o.kappa + 0.1


def test_small_mission_radiometry(small_experiment):
    _check_radiometry(small_experiment)


def test_small_mission_classification_improves(small_experiment):
    _check_classification(small_experiment)


def test_small_mission_cli_reproduces_the_engine_classification(small_experiment, tmp_path):
    res = small_experiment
    p = res.paths
    assert _cli(["classify", p["ndsm_corrected"], p["intensity_corrected"], "--training", p["training_sites"],
                 "--out", str(tmp_path / "cls.tif"), "--no-progress"]) == 0
    assert _cli(["accuracy", str(tmp_path / "cls.tif"), "--check", p["check_points"], "--json",
                 str(tmp_path / "acc.json"), "--no-progress"]) == 0
    acc = json.loads((tmp_path / "acc.json").read_text())
    assert acc["overall_accuracy"] == pytest.approx(res.acc_corrected.overall_accuracy)
    assert acc["kappa"] == pytest.approx(res.acc_corrected.kappa)


@pytest.mark.bcit
def test_bcit_radiometry_must_show(bcit_experiment):
    res = bcit_experiment
    print("bcit R2", res.r2, "timings", res.timings)
    _check_radiometry(res)


@pytest.mark.bcit
def test_bcit_classification_tables_6_7(bcit_experiment):
    res = bcit_experiment
    print(res.acc_original.text())
    print(res.acc_corrected.text())
    _check_classification(res)


def test_cli_intensity_without_gps_time_is_refused(tmp_path, capsys):
    from lidarcal.io.las import new_las
    from lidarcal.trajectory import write_trajectory_csv

    s = _scene(2000)
    src = tmp_path / "nogps.las"
    new_las(src, s["xyz"], {"intensity": np.full(2000, 100, np.uint16)}, crs="EPSG:32610", point_format=2)
    write_trajectory_csv(tmp_path / "t.csv", s["traj"])
    assert _cli(["intensity", str(src), str(tmp_path / "o.las"), "--trajectory", str(tmp_path / "t.csv"),
                 "--no-progress"]) == 2
    assert "no GPS time" in capsys.readouterr().err
    assert not (tmp_path / "o.las").exists()


def _cli(argv):
    """Run the real ``lidarcal`` command line (one clear line and exit 2 on a LidarcalError)."""
    from lidarcal.cli import main

    return main(argv)


def test_correct_by_source_fits_normals_within_each_flight_line():
    from lidarcal.io.las import Strip
    from lidarcal.radiometry import correct_by_source, correct_strip

    n = 300_000
    s = _scene(n, noise=0.0)
    xyz = s["xyz"].copy()
    src = np.where(np.arange(n) % 2 == 0, 1, 2).astype(np.uint16)
    xyz[src == 2, 2] += 0.5                      # a second, vertically offset flight line
    strip = Strip(xyz=xyz, gps_time=s["t"], dims={"intensity": s["inten"], "point_source_id": src})
    merged = correct_strip(strip, s["traj"], extinction=0.0)
    split = correct_by_source(strip, s["traj"], extinction=0.0)
    assert merged.n_no_normal > 0.5 * strip.n        # planes fitted across both lines are refused
    assert split.n_no_normal < 0.01 * strip.n
    one = correct_strip(strip.subset(src == 2), s["traj"], extinction=0.0)
    np.testing.assert_array_equal(split.corrected[src == 2], one.corrected)
    assert split.options["flight_lines"] == 2


@pytest.mark.parametrize("n", [1, 2, 9, 8193, 250_001])
def test_frame_means_and_cell_size_are_the_broadcast_numbers(n):
    """normal_frame's column means are ``mean(axis=0)`` of a row-major copy, bit for bit, in either
    layout; default_cell's column-wise cells are the broadcast's."""
    from lidarcal.radiometry import normals as N

    rng = np.random.default_rng(n)
    a = rng.normal(0, 1, (n, 3)) * np.array([300.0, 200.0, 5.0]) + np.array([5e5, 5.4e6, 100.0])
    want = np.ascontiguousarray(a).mean(axis=0).tobytes()
    assert N._column_means(a).tobytes() == want
    assert N._column_means(np.asfortranarray(a)).tobytes() == want
    sub = a[:, :2][::3]
    mn, mx = sub.min(axis=0), sub.max(axis=0)
    span = np.maximum(mx - mn, 1e-6)
    cell = max(float(np.sqrt(4.0 * span[0] * span[1] / sub.shape[0])), 1e-3)
    ij = np.floor((sub - mn) / cell).astype(np.int64)
    occupied = int(np.count_nonzero(np.bincount(ij[:, 1] * (int(ij[:, 0].max()) + 1) + ij[:, 0])))
    want_cell = float(np.sqrt(4.0 / (sub.shape[0] / (occupied * cell * cell) * 3)))
    assert N.default_cell_from_sample(sub, 3) == want_cell


@pytest.mark.parametrize("w,h", [(1, 1), (3, 3), (5, 4), (935, 40), (40, 900), (3000, 5)])
def test_block_sums_in_runs_are_the_whole_grid_sums(w, h):
    """block_sums in cache-sized runs: the separable whole-grid additions bit for bit, whatever
    the run length; the 9-cell sums to rounding; the one-cell border zero."""
    from lidarcal.radiometry.normals import block_sums

    rng = np.random.default_rng(w * h)
    M = rng.normal(0, 1, (10, w * h)) * np.array([1.0, 1e3, 1e6, 1.0, 1e-3, 1.0, 1.0, 5.0, 1.0, 1.0])[:, None]
    size = w * h
    want = np.zeros_like(M)
    a, b = w + 1, size - w - 1
    if b > a:
        H = M[:, :size - 2] + M[:, 1:size - 1]
        H += M[:, 2:]
        want[:, a:b] = H[:, :b - a] + H[:, w:w + b - a]
        want[:, a:b] += H[:, 2 * w:2 * w + b - a]
    for block in (0, 1, 7, 4096):
        assert block_sums(M, w, block).tobytes() == want.tobytes()
    if h >= 3 and w >= 3:
        G = M.reshape(10, h, w)
        nine = sum(G[:, 1 + dy:h - 1 + dy, 1 + dx:w - 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1))
        inner = block_sums(M, w).reshape(10, h, w)[:, 1:h - 1, 1:w - 1]
        np.testing.assert_allclose(inner, nine, rtol=1e-12, atol=1e-9)
