"""Streamed products and Dask (docs/scale.md): the streamed file is the whole-file one, byte for byte.

Small chunk sizes (a few thousand points, not multiples of LAZ's 50 000-point chunks) exercise
the chunk boundaries; the Dask tests start a LocalCluster of 2 worker processes.
"""
from __future__ import annotations

import json
import tracemalloc

import numpy as np
import pytest

from lidarcal.calibration import CalibrationResult, apply_calibration
from lidarcal.io.las import read_las, write_las
from lidarcal.radiometry.strips import EXTRA_DIMS
from lidarcal.trajectory import read_trajectory, strip_geometry

DELTA = np.array([0.05, -0.03, 0.08, np.radians(0.01), np.radians(-0.02), np.radians(0.015), 0.02, 1e-4])


@pytest.fixture(scope="module")
def setup(small_mission):
    strip_path = small_mission.strip_paths[2]
    s = read_las(strip_path)
    traj = read_trajectory(small_mission.csv_path, crs=s.crs)
    res = CalibrationResult(delta=DELTA, covariance=np.eye(8) * 1e-8)
    return small_mission, strip_path, s, traj, res


def _whole_apply(path, strip, traj, res, extra_dims):
    xyz, corr = apply_calibration(strip, traj, res)
    extra = None
    if extra_dims:
        extra = {"corr_x": corr[:, 0].astype("f4"), "corr_y": corr[:, 1].astype("f4"),
                 "corr_z": corr[:, 2].astype("f4")}
    write_las(path, strip, xyz=xyz, extra_dims=extra)
    return corr


@pytest.mark.parametrize("ext,chunk,extra_dims", [("laz", 7777, True), ("las", 20_000, False),
                                                  ("laz", 10 ** 6, False)])
def test_streamed_apply_is_the_whole_file_apply(setup, tmp_path, ext, chunk, extra_dims):
    from lidarcal.streaming import apply_calibration_file

    _, src, strip, traj, res = setup
    corr = _whole_apply(tmp_path / f"whole.{ext}", strip, traj, res, extra_dims)
    s = apply_calibration_file(src, tmp_path / f"stream.{ext}", traj, res, extra_dims=extra_dims, chunk_size=chunk)
    assert (tmp_path / f"stream.{ext}").read_bytes() == (tmp_path / f"whole.{ext}").read_bytes()
    assert s["points"] == strip.n
    np.testing.assert_allclose(s["mean_correction"], corr.mean(axis=0), rtol=1e-9, atol=1e-12)
    assert not list(tmp_path.glob(".*part*"))


def test_streamed_apply_moves_the_offset_when_the_coordinates_overflow(setup, tmp_path):
    """A correction that leaves the int32 range of the header offset: a first pass for the
    bounds, then the offset write_las chooses (floor of the centre), every coordinate to half a
    scale unit. (write_las itself writes wrong coordinates in this case: docs/scale.md.)"""
    import laspy

    from lidarcal.streaming import apply_calibration_file

    _, src, strip, traj, _ = setup
    big = CalibrationResult(delta=np.r_[2.5e6, DELTA[1:]], covariance=np.eye(8) * 1e-8)
    xyz, _ = apply_calibration(strip, traj, big)
    apply_calibration_file(src, tmp_path / "stream.laz", traj, big, chunk_size=9000)
    out = laspy.read(str(tmp_path / "stream.laz"))
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    np.testing.assert_array_equal(out.header.offsets, np.floor((lo + hi) / 2.0))
    got = np.column_stack([np.asarray(out.x), np.asarray(out.y), np.asarray(out.z)])
    assert np.abs(got - xyz).max() <= 0.0005 + 1e-9
    np.testing.assert_array_equal(np.asarray(out.gps_time), strip.gps_time)


def test_streamed_apply_peak_memory_follows_the_chunk(setup, tmp_path):
    """numpy reports its buffers to tracemalloc: the streamed peak is a fraction of the whole-file one."""
    from lidarcal.streaming import apply_calibration_file

    _, src, _, traj, res = setup
    tracemalloc.start()
    s = read_las(src)
    xyz, _ = apply_calibration(s, traj, res)
    write_las(tmp_path / "whole.laz", s, xyz=xyz)
    del s, xyz
    whole = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    tracemalloc.start()
    apply_calibration_file(src, tmp_path / "stream.laz", traj, res, chunk_size=5000)
    streamed = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert streamed < whole / 4, (streamed, whole)


def test_streamed_geometry_and_cli(setup, tmp_path):
    from lidarcal.cli import main

    m, src, strip, traj, _ = setup
    g = strip_geometry(strip, traj)
    write_las(tmp_path / "whole.laz", strip, extra_dims={
        "qr_x": g.x.astype(np.float32), "qr_z": g.z.astype(np.float32), "qr_k": g.k.astype(np.float32),
        "qr_beta": g.beta.astype(np.float32), "range": g.range.astype(np.float32)})
    rc = main(["geometry", str(src), str(tmp_path / "cli.laz"), "-t", str(m.csv_path), "--chunk-size", "6000"])
    assert rc == 0
    assert (tmp_path / "cli.laz").read_bytes() == (tmp_path / "whole.laz").read_bytes()


def test_streamed_tpu_is_tpu_file(setup, tmp_path):
    from lidarcal.csm.tpu import tpu_file
    from lidarcal.streaming import tpu_stream_file

    m, src, _, _, _ = setup
    unc = tmp_path / "unc.json"
    unc.write_text(json.dumps({"sensor_x": 0.02, "sensor_y": 0.02, "sensor_z": 0.03, "roll": 1e-5,
                               "pitch": 1e-5, "yaw": 2e-5, "range": 0.02, "scan_angle": 1e-5}))
    a = tpu_file(src, tmp_path / "whole.laz", m.csv_path, unc)
    b = tpu_stream_file(src, tmp_path / "stream.laz", m.csv_path, unc, chunk_size=11_111)
    assert (tmp_path / "stream.laz").read_bytes() == (tmp_path / "whole.laz").read_bytes()
    for k in ("points", "median_std_z", "p95_std_z", "median_std_h"):
        assert a[k] == b[k]


def test_cli_apply_streams(setup, tmp_path):
    from lidarcal.cli import main

    m, src, strip, traj, res = setup
    res.save(tmp_path / "cal.json")
    _whole_apply(tmp_path / "whole.laz", strip, traj, res, True)
    rc = main(["apply", "--calibration", str(tmp_path / "cal.json"), "-t", str(m.csv_path), str(src),
               str(tmp_path / "cli.laz"), "--extra-dims", "--chunk-size", "12345", "--no-progress"])
    assert rc == 0
    assert (tmp_path / "cli.laz").read_bytes() == (tmp_path / "whole.laz").read_bytes()
    assert main(["apply", "--calibration", str(tmp_path / "cal.json"), "-t", str(m.csv_path), str(src),
                 str(tmp_path / "x.laz"), "--dask", "nonsense"]) == 2
    assert main(["apply", "--calibration", str(tmp_path / "cal.json"), "-t", str(m.csv_path), str(src),
                 str(tmp_path / "x.laz"), "--chunk-size", "0"]) == 2
    assert not (tmp_path / "x.laz").exists()


def test_dask_local_cluster_equals_local_run(setup, tmp_path):
    """2 worker processes: one task per chunk, and one task per file; the files are the local ones."""
    pytest.importorskip("distributed")
    from distributed import Client, LocalCluster

    from lidarcal.distributed import run_files
    from lidarcal.streaming import map_files
    from lidarcal.radiometry.streamed import correct_intensity_file
    from lidarcal.streaming import apply_calibration_file, apply_product

    m, src, strip, traj, res = setup
    _whole_apply(tmp_path / "whole.laz", strip, traj, res, True)
    _whole_intensity(tmp_path / "int_whole.laz", src, traj)
    other = m.strip_paths[0]
    apply_calibration_file(other, tmp_path / "other_local.laz", traj, res, extra_dims=True, chunk_size=10 ** 6)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        apply_calibration_file(src, tmp_path / "dask_chunks.laz", traj, res, extra_dims=True, chunk_size=8000,
                               dask=client)
        out = map_files(client, [(src, tmp_path / "dask_file.laz"), (other, tmp_path / "other_dask.laz")],
                        apply_product(res, extra_dims=True), traj, chunk_size=15_000)
        (si,) = run_files(client, correct_intensity_file, [(src, tmp_path / "int_dask.laz")], traj,
                          chunk_size=12_000)
    assert si["streamed"]
    assert (tmp_path / "int_dask.laz").read_bytes() == (tmp_path / "int_whole.laz").read_bytes()
    whole = (tmp_path / "whole.laz").read_bytes()
    assert (tmp_path / "dask_chunks.laz").read_bytes() == whole
    assert (tmp_path / "dask_file.laz").read_bytes() == whole
    assert (tmp_path / "other_dask.laz").read_bytes() == (tmp_path / "other_local.laz").read_bytes()
    assert [o["points"] for o in out] == [strip.n, read_las(other).n]


def test_dask_spec_from_python_and_the_plugin_dimension_names(setup, tmp_path):
    """The engine functions take a spec as well as a client (``dask='local:2'`` starts and
    closes a LocalCluster of 2 worker processes); with the QGIS plugin's names for the
    correction dimensions the file is the whole-file one the plugin writes, and the largest
    correction is the largest |A delta| (Habib Eq. 13)."""
    pytest.importorskip("distributed")
    from lidarcal.streaming import apply_calibration_file

    _, src, strip, traj, res = setup
    xyz, corr = apply_calibration(strip, traj, res)
    names = ("CalibDX", "CalibDY", "CalibDZ")
    write_las(tmp_path / "plugin.laz", strip, xyz=xyz,
              extra_dims={n: corr[:, j].astype("float32") for j, n in enumerate(names)})
    s = apply_calibration_file(src, tmp_path / "spec.laz", traj, res, extra_dims=True, chunk_size=9000,
                               dask="local:2", extra_names=names)
    assert (tmp_path / "spec.laz").read_bytes() == (tmp_path / "plugin.laz").read_bytes()
    assert s["max_correction"] == float(np.abs(corr).max())
    assert apply_calibration_file(src, tmp_path / "empty.laz", traj, res, dask="  ")["points"] == strip.n


def test_dask_spec_parsing():
    from lidarcal.distributed import parse_spec
    from lidarcal.errors import InputError

    assert parse_spec("local") == ("local", None)
    assert parse_spec("local:3") == ("local", 3)
    assert parse_spec("tcp://10.0.0.1:8786") == ("remote", "tcp://10.0.0.1:8786")
    for bad in ("local:0", "local:x", "10.0.0.1:8786"):
        with pytest.raises(InputError):
            parse_spec(bad)


# ------------------------------------------------------------------ intensity (halo normals)
def _whole_intensity(path, src, traj, diagnostics=False, **options):
    from lidarcal.radiometry import correct_by_source, write_corrected_strip

    s = read_las(src)
    r = correct_by_source(s, traj, **options)
    write_corrected_strip(path, s, r, diagnostics=diagnostics)
    return r


def _merged(tmp_path, paths, order=None):
    """One file holding several flight lines (point source ids), optionally reordered."""
    import laspy

    las = [laspy.read(str(p)) for p in paths]
    h = las[0].header
    out = laspy.LasData(h)
    out.points = laspy.ScaleAwarePointRecord(np.concatenate([a.points.array for a in las]), h.point_format,
                                             h.scales, h.offsets)
    out.x = np.concatenate([a.x for a in las])
    out.y = np.concatenate([a.y for a in las])
    out.z = np.concatenate([a.z for a in las])
    if order is not None:
        out.points = out.points[order(len(out.points))]
    p = tmp_path / "merged.laz"
    out.write(str(p))
    return p


def test_streamed_intensity_is_the_whole_file_correction(setup, tmp_path, monkeypatch):
    import lidarcal.radiometry.halo as halo
    from lidarcal.cli import main
    from lidarcal.radiometry.streamed import correct_intensity_file

    m, src, _, traj, _ = setup
    r = _whole_intensity(tmp_path / "whole.laz", src, traj)
    whole = (tmp_path / "whole.laz").read_bytes()
    s = correct_intensity_file(src, tmp_path / "stream.laz", traj, chunk_size=7000)
    assert s["streamed"] and s["points"] == r.range.size
    assert (s["n_clipped"], s["n_no_normal"], s["normal_cell"]) == (r.n_clipped, r.n_no_normal, r.normal_cell)
    assert (tmp_path / "stream.laz").read_bytes() == whole
    with monkeypatch.context() as mp:      # the sparse block sums (chunks spread over a large area)
        mp.setattr(halo, "_DENSE_CELLS", 0)
        correct_intensity_file(src, tmp_path / "sparse.laz", traj, chunk_size=7000)
    assert (tmp_path / "sparse.laz").read_bytes() == whole
    assert main(["intensity", str(src), str(tmp_path / "cli.laz"), "-t", str(m.csv_path), "--chunk-size", "20000",
                 "--no-progress"]) == 0
    assert (tmp_path / "cli.laz").read_bytes() == whole
    # a reference range that pushes the corrected values past 65535: the rescaling of Intensity
    # (the 99.99th percentile) is found while streaming and the file written again with it
    r = _whole_intensity(tmp_path / "whole100.laz", src, traj, reference_range=100.0)
    assert r.u16_scale < 1.0
    s = correct_intensity_file(src, tmp_path / "stream100.laz", traj, chunk_size=9000, reference_range=100.0)
    assert s["u16_scale"] == r.u16_scale
    assert (tmp_path / "stream100.laz").read_bytes() == (tmp_path / "whole100.laz").read_bytes()
    import laspy
    with laspy.open(str(tmp_path / "stream100.laz")) as f:   # rescaled: the unrounded value is kept
        assert "intensity_corrected" in f.header.point_format.extra_dimension_names


@pytest.mark.parametrize("chunk", [7000, 1500])
def test_streamed_intensity_frame_from_the_head_of_a_long_line(setup, tmp_path, monkeypatch, chunk):
    """A line longer than the head (FRAME_POINTS, shrunk here to a few thousand points): the grid
    comes from its first points, the chunks wait for them (several chunks when they are short),
    and the one pass writes the whole-file correction's bytes, with and without diagnostics."""
    import laspy
    import lidarcal.radiometry.normals as normals
    from lidarcal.radiometry.streamed import correct_intensity_file

    _, src, _, traj, _ = setup
    n = read_las(src).n
    monkeypatch.setattr(normals, "FRAME_POINTS", 4000)
    assert n > 3 * 4000
    full = normals.default_cell(read_las(src).xyz[:, :2])
    for diag in (False, True):
        r = _whole_intensity(tmp_path / f"whole{diag}.laz", src, traj, diagnostics=diag)
        assert r.normal_cell != full          # the head's density, not the whole line's
        s = correct_intensity_file(src, tmp_path / f"stream{diag}.laz", traj, chunk_size=chunk, diagnostics=diag)
        assert s["streamed"] and s["normal_cell"] == r.normal_cell
        assert (tmp_path / f"stream{diag}.laz").read_bytes() == (tmp_path / f"whole{diag}.laz").read_bytes()
        with laspy.open(str(tmp_path / f"stream{diag}.laz")) as f:
            names = list(f.header.point_format.extra_dimension_names)
        assert names == (list(EXTRA_DIMS) if diag else ["intensity_original", "radiometric_flags"])


def test_streamed_intensity_several_flight_lines_and_unordered_points(small_mission, setup, tmp_path):
    from lidarcal.radiometry.streamed import correct_intensity_file

    _, _, _, traj, _ = setup
    merged = _merged(tmp_path, small_mission.strip_paths[:2])
    _whole_intensity(tmp_path / "whole.laz", merged, traj)
    s = correct_intensity_file(merged, tmp_path / "stream.laz", traj, chunk_size=8000)
    assert s["streamed"]
    assert (tmp_path / "stream.laz").read_bytes() == (tmp_path / "whole.laz").read_bytes()
    # shuffled points: the halo cannot hold the neighbourhoods; detected, whole-file fallback
    shuffled = _merged(tmp_path, small_mission.strip_paths[:1], order=lambda n: np.random.default_rng(0).permutation(n))
    _whole_intensity(tmp_path / "whole_s.laz", shuffled, traj)
    s = correct_intensity_file(shuffled, tmp_path / "stream_s.laz", traj, chunk_size=8000)
    assert not s["streamed"]
    assert (tmp_path / "stream_s.laz").read_bytes() == (tmp_path / "whole_s.laz").read_bytes()


def test_streamed_intensity_heads_of_several_lines_and_a_stray_group(small_mission, setup, tmp_path, monkeypatch):
    """Two flight lines one after the other, heads shrunk to 4,000 points: the second line's
    chunks wait for its head in the middle of the file; the bytes are the whole-file ones. A
    handful of points of another line at the start of a long file hold every chunk (its head
    never fills): past three heads of points held, the run falls back to the whole-file path."""
    import lidarcal.radiometry.normals as normals
    from lidarcal.radiometry.streamed import correct_intensity_file

    _, _, _, traj, _ = setup
    monkeypatch.setattr(normals, "FRAME_POINTS", 4000)
    merged = _merged(tmp_path, small_mission.strip_paths[:2])
    _whole_intensity(tmp_path / "whole.laz", merged, traj)
    s = correct_intensity_file(merged, tmp_path / "stream.laz", traj, chunk_size=1500)
    assert s["streamed"]
    assert (tmp_path / "stream.laz").read_bytes() == (tmp_path / "whole.laz").read_bytes()
    n1 = read_las(small_mission.strip_paths[0]).n
    assert n1 > 3 * 4000
    stray = tmp_path / "stray"
    stray.mkdir()
    odd = _merged(stray, small_mission.strip_paths[:2],
                  order=lambda n: np.concatenate([np.arange(n1, n1 + 100), np.arange(n1)]))
    _whole_intensity(tmp_path / "whole_odd.laz", odd, traj)
    s = correct_intensity_file(odd, tmp_path / "stream_odd.laz", traj, chunk_size=1500)
    assert not s["streamed"]
    assert (tmp_path / "stream_odd.laz").read_bytes() == (tmp_path / "whole_odd.laz").read_bytes()
    import lidarcal.radiometry.streamed as streamed
    monkeypatch.setattr(streamed, "_HELD", 10 ** 6)       # no limit: everything waits for the end
    s = correct_intensity_file(odd, tmp_path / "stream_odd2.laz", traj, chunk_size=1500)
    assert s["streamed"]                                  # so the limit was what made it fall back
    assert (tmp_path / "stream_odd2.laz").read_bytes() == (tmp_path / "whole_odd.laz").read_bytes()


@pytest.mark.parametrize("n", [1, 2, 3, 17, 1000, 12_345, 100_001])
def test_percentile_from_the_top_values_is_numpys(n):
    from lidarcal.radiometry.streamed import _quantile_from_top

    v = (np.random.default_rng(n).random(n) * 70_000).astype(np.float32)
    k = int(np.ceil(1e-4 * n)) + 2
    assert _quantile_from_top(np.sort(v)[-k:], n) == float(np.quantile(v, 0.9999))


# ------------------------------------------------------------------ raster (bin mode)
def test_streamed_rasters_are_the_whole_file_rasters(small_mission, tmp_path):
    from lidarcal.cli import main
    from lidarcal.raster import GridSpec, bin_points, make_dsm, make_intensity_raster, make_ndsm, read_geotiff

    paths = small_mission.strip_paths[:2]
    strips = [read_las(p) for p in paths]
    xyz = np.vstack([s.xyz for s in strips])
    inten = np.concatenate([np.asarray(s.dims["intensity"], float) for s in strips])
    cls = np.concatenate([s.dims["classification"] for s in strips])
    grid = GridSpec.from_points(xyz, 2.0, strips[0].crs)
    bins = bin_points(xyz[:, 0], xyz[:, 1], grid)
    want = {"dsm": make_dsm(xyz, grid=grid, window_size=2, bins=bins).array,
            "int": make_intensity_raster(xyz, inten, grid=grid, window_size=2, bins=bins).array,
            "ndsm": make_ndsm(xyz, grid=grid, ground_mask=(cls == 2) if np.any(cls == 2) else None,
                              window_m=25.0, window_size=2, bins=bins).array}
    rc = main(["raster", *map(str, paths), "--dsm", str(tmp_path / "dsm.tif"), "--intensity",
               str(tmp_path / "int.tif"), "--ndsm", str(tmp_path / "ndsm.tif"), "--resolution", "2",
               "--chunk-size", "7000"])
    assert rc == 0
    for name, arr in want.items():
        got, g = read_geotiff(tmp_path / f"{name}.tif")
        assert g.same_grid(grid)
        np.testing.assert_array_equal(np.where(np.isfinite(arr), arr, -9999.0).astype(np.float32),
                                      np.where(np.isfinite(got), got, -9999.0).astype(np.float32))


def test_a_failed_stream_leaves_no_file(setup, tmp_path):
    """The trajectory covers the first half of the strip only: the chunk past its end fails,
    the half-written temporary file is removed and an existing output survives."""
    from lidarcal.cli import main

    m, src, strip, _, res = setup
    res.save(tmp_path / "cal.json")
    lines = m.csv_path.read_text().splitlines()
    t_mid = float(np.median(strip.gps_time))
    keep = [lines[0]] + [ln for ln in lines[1:] if float(ln.split(",")[0]) <= t_mid]
    (tmp_path / "half.csv").write_text("\n".join(keep) + "\n")
    out = tmp_path / "out.laz"
    out.write_bytes(b"old")
    rc = main(["apply", "--calibration", str(tmp_path / "cal.json"), "-t", str(tmp_path / "half.csv"), str(src),
               str(out), "--chunk-size", "10000", "--no-progress"])
    assert rc == 2
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json", "half.csv", "out.laz"]


def test_streamed_apply_with_trajectory_errors(setup, tmp_path):
    """--trajectory-errors (the strip's estimated GNSS/INS errors, interpolated in time) streams too."""
    from lidarcal.streaming import apply_calibration_file

    _, src, strip, traj, _ = setup
    t0, t1 = float(strip.gps_time.min()), float(strip.gps_time.max())
    nodes = 6
    values = np.random.default_rng(3).normal(0, 1, (nodes, 6)) * [0.02, 0.02, 0.03, 2e-5, 2e-5, 4e-5]
    res = CalibrationResult(delta=DELTA, covariance=np.eye(8) * 1e-8, trajectory_errors=[
        {"t0": t0, "step": (t1 - t0) / (nodes - 1), "nodes": nodes, "values": values.tolist()}])
    xyz, _ = apply_calibration(strip, traj, res, trajectory_errors=True)
    write_las(tmp_path / "whole.laz", strip, xyz=xyz)
    apply_calibration_file(src, tmp_path / "stream.laz", traj, res, trajectory_errors=True, chunk_size=13_000)
    assert (tmp_path / "stream.laz").read_bytes() == (tmp_path / "whole.laz").read_bytes()


@pytest.mark.parametrize("las,traj,crs,local", [
    ("leeward/points.las", "leeward/sbet.out", "EPSG:32611", 400),
    ("ncalm-titan/112-one-scan-cycle.laz", "ncalm-titan/112-trajectory.txt", None, 4000)])
def test_streamed_intensity_on_the_real_samples(real_data, tmp_path, monkeypatch, las, traj, crs, local):
    """Real files (LAS 1.2 format 3 from an SBET; LAS 1.4 with extra dimensions from a text
    trajectory): the one-pass correction writes the whole-file bytes, with the head whole or
    shrunk below the file (chunks wait for it), with and without diagnostics. Chunks shorter
    than ``local`` points are not local enough for the halo and fall back to the whole-file
    path; on the Titan scan cycle that is most of the cycle (the sweeps come back over the same
    cells), which the check finds."""
    import lidarcal.radiometry.normals as normals
    from lidarcal.radiometry.streamed import correct_intensity_file

    src = real_data / las
    s = read_las(src)
    tr = read_trajectory(real_data / traj, crs=s.crs or crs, time_system=s.time_system)
    for head, diag in ((normals.FRAME_POINTS, False), (s.n // 3, True)):
        monkeypatch.setattr(normals, "FRAME_POINTS", head)
        r = _whole_intensity(tmp_path / f"whole{head}.laz", src, tr, diagnostics=diag)
        assert 0 < r.n_no_normal < s.n          # sparse real points: some get a normal, some do not
        for chunk in (local // 2, local, s.n):
            out = tmp_path / f"stream{head}_{chunk}.laz"
            got = correct_intensity_file(src, out, tr, chunk_size=chunk, diagnostics=diag)
            assert got["streamed"] == (chunk >= local) and got["points"] == s.n
            assert out.read_bytes() == (tmp_path / f"whole{head}.laz").read_bytes()


@pytest.mark.parametrize("n, chunk, levels", [(100_001, 7_000, 0), (250_000, 20_000, 0), (250_000, 20_000, 40)])
def test_top_values_kept_chunk_by_chunk_give_numpys_percentile(n, chunk, levels):
    """The streamed pass keeps the largest values chunk by chunk, adding only those above the
    smallest kept one; ties (``levels``: values rounded to a few levels) change nothing."""
    from types import SimpleNamespace

    from lidarcal.radiometry.streamed import _keep_top, _quantile_from_top

    v = (np.random.default_rng(n).random(n) * 70_000).astype(np.float32)
    if levels:
        v = np.round(v / 70_000 * levels).astype(np.float32)
    line = SimpleNamespace(top=None)
    for a in range(0, n, chunk):
        _keep_top(line, v[a:a + chunk], n)
    k = int(np.ceil(1e-4 * n)) + 2
    np.testing.assert_array_equal(np.sort(line.top), np.sort(v)[-k:])
    assert _quantile_from_top(line.top, n) == float(np.quantile(v, 0.9999))


def test_streamed_intensity_of_a_line_at_an_angle_to_the_grid(setup, tmp_path, monkeypatch):
    """A flight line at 37 degrees to the grid: a chunk fills a third of its cells' box, and the
    neighbours' points in the rest of the box enter no block. The halo keeps only those near the
    chunk's cells and the sums run on the compact grid of its rows' spans: the file is still the
    whole-file one byte for byte, and so it is on the box's grid and on the sorted cells."""
    import lidarcal.radiometry.halo as halo
    from lidarcal.radiometry.streamed import correct_intensity_file
    from lidarcal.trajectory import Trajectory

    _, src, strip, traj, _ = setup
    a = np.radians(37.0)
    c = strip.xyz[:, :2].mean(axis=0)

    def turn(xyz):
        out = np.array(xyz, float)
        d = out[:, :2] - c
        out[:, 0] = c[0] + d[:, 0] * np.cos(a) - d[:, 1] * np.sin(a)
        out[:, 1] = c[1] + d[:, 0] * np.sin(a) + d[:, 1] * np.cos(a)
        return out

    line = tmp_path / "turned.laz"
    write_las(line, strip, xyz=turn(strip.xyz))
    tr = Trajectory(time=traj.time, xyz=turn(traj.xyz), crs=traj.crs, time_system=traj.time_system)
    _whole_intensity(tmp_path / "whole.laz", line, tr)
    whole = (tmp_path / "whole.laz").read_bytes()
    used = []
    compact = halo._compact_block_sums
    monkeypatch.setattr(halo, "_compact_block_sums", lambda *a: used.append(1) or compact(*a))
    s = correct_intensity_file(line, tmp_path / "stream.laz", tr, chunk_size=6000)
    assert s["streamed"] and used, "the compact grid was not used"
    assert (tmp_path / "stream.laz").read_bytes() == whole
    for name, value in (("_COMPACT", 0.0), ("_NEED", 10.0), ("_DENSE_CELLS", 0)):   # box grid; no cut; sorted
        with monkeypatch.context() as mp:
            mp.setattr(halo, name, value)
            n = len(used)
            correct_intensity_file(line, tmp_path / f"stream{name}.laz", tr, chunk_size=6000)
            assert len(used) == n, name
        assert (tmp_path / f"stream{name}.laz").read_bytes() == whole, name


def test_column_major_chunks_and_their_row_gathers(setup, tmp_path):
    """``open_chunks(order="F")`` gives the row-major chunks' numbers in columns; ``take_rows``
    and the column-wise subtraction give numpy's rows (the streamed intensity reads this way)."""
    from lidarcal.arrays import take_rows
    from lidarcal.io.chunked import open_chunks
    from lidarcal.radiometry.correction import _subtract_rows

    path = setup[1]
    with open_chunks(path) as a, open_chunks(path, order="F") as b:
        for ca, cb in zip(a.chunks(40_000), b.chunks(40_000)):
            assert ca.xyz.flags.c_contiguous and cb.xyz.flags.f_contiguous
            assert ca.xyz.tobytes() == np.ascontiguousarray(cb.xyz).tobytes()
            idx = np.flatnonzero(np.arange(ca.n) % 7 == 3)
            assert take_rows(cb.xyz, idx).tobytes("F") == np.take(ca.xyz, idx, axis=0).tobytes("F")
            assert take_rows(ca.xyz, idx).flags.c_contiguous
            for rows in (slice(None), slice(5, 3000)):       # a whole chunk, a block of its rows
                pos = ca.xyz[rows][::-1] * 0.5
                out_a, out_b = np.empty_like(pos), np.empty_like(pos)
                _subtract_rows(ca.xyz[rows], pos, out_a)
                _subtract_rows(cb.xyz[rows], pos, out_b)
                assert out_a.tobytes() == out_b.tobytes() == (ca.xyz[rows] - pos).tobytes()
                blk = cb.xyz[rows]
                assert take_rows(blk, idx[idx < blk.shape[0]]).tobytes() == \
                    np.take(np.ascontiguousarray(blk), idx[idx < blk.shape[0]], axis=0).tobytes()
    with pytest.raises(ValueError, match="order"):
        open_chunks(path, order="K")
