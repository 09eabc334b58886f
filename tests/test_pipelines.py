"""Every pipeline in pipelines/ runs (embedded executor) on the small simulated mission and gives
the same points and rasters as the equivalent lidarcal engine calls that the lidarcal commands
make; through real PDAL too when ``import pdal`` works (skipped otherwise, reason shown).

To keep the suite fast the mission's strips are thinned to every 4th point (a copy written by
``lidarcal.io.las.write_las``) and the calibration runs 2 iterations on one worker, the same
options on both sides, so the comparison is exact.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from lidarcal.io.las import Strip, read_las, read_strips, write_las
from lidarcal.pipeline import run_pipeline
from lidarcal.pipeline.real_pdal import pdal_unavailable_reason
from lidarcal.trajectory import read_trajectory

PIPES = Path(__file__).resolve().parents[1] / "pipelines"
FAST = {"iterations": 2, "min_pairs": 50, "workers": 1}
PDAL_REASON = pdal_unavailable_reason()
BACKENDS = ["embedded", pytest.param("pdal", marks=pytest.mark.skipif(
    bool(PDAL_REASON), reason=f"real PDAL not available: {PDAL_REASON}"))]


@pytest.fixture(scope="module")
def thin(small_mission, tmp_path_factory):
    d = tmp_path_factory.mktemp("thin")
    (d / "strips").mkdir()
    for p in small_mission.strip_paths:
        s = read_las(p)
        write_las(d / "strips" / Path(p).name, s.subset(np.arange(0, s.n, 4)))
    paths = sorted((d / "strips").glob("*.laz"))
    strips = read_strips(paths)
    traj = read_trajectory(small_mission.sbet_path, crs=strips[0].crs, time_system=strips[0].time_system)
    return {"dir": d, "glob": str(d / "strips" / "*.laz"), "paths": paths, "strips": strips, "traj": traj,
            "sbet": str(small_mission.sbet_path)}


@pytest.fixture(scope="module")
def engine_cal(thin):
    from lidarcal.calibration import calibrate

    res = calibrate(thin["strips"], thin["traj"], **FAST)
    path = thin["dir"] / "engine_calibration.json"
    res.save(path)
    return res, path


def _glob_order(thin):
    """The strips in the order readers.las globs them: directory order, as PDAL (unsorted)."""
    import glob

    names = [Path(p).name for p in glob.glob(thin["glob"])]
    return [thin["strips"][[p.name for p in thin["paths"]].index(n)] for n in names]


def _fast(tag):
    return [f"{tag}.pdalargs.{k}={v}" for k, v in FAST.items()]


@pytest.mark.parametrize("backend", BACKENDS)
def test_calibrate_pipeline_equals_engine(thin, engine_cal, tmp_path, backend):
    ref, _ = engine_cal
    out = tmp_path / "calibration.json"
    res = run_pipeline(PIPES / "calibrate.json", [f"readers.las.filename={thin['glob']}",
                                                   f"calibrate.pdalargs.trajectory={thin['sbet']}",
                                                   f"calibrate.pdalargs.output={out}"] + _fast("calibrate"),
                       backend=backend, strict=True)
    from lidarcal.calibration import CalibrationResult

    got = CalibrationResult.load(out)
    assert np.allclose(got.delta, ref.delta, rtol=1e-9, atol=1e-12)
    assert got.status == ref.status and got.sigma0 == pytest.approx(ref.sigma0, rel=1e-9)
    # points pass through unchanged, all strips in one view (in the glob's directory order)
    assert res.count == sum(s.n for s in thin["strips"])
    assert np.array_equal(res.views[0]["X"], np.concatenate([s.xyz[:, 0] for s in _glob_order(thin)]))
    if backend == "pdal":
        return                      # PDAL's metadata document has its own layout
    md = res.metadata["calibrate"][0]
    assert md["name"] == "lidarcal_calibration"
    assert json.loads(md["value"])["dX"] == pytest.approx(ref.delta[0])
    assert {c["name"] for c in md["children"]} >= {"dX", "dX_sigma", "sigma0"}


def _records(path):
    """The LAS integer records X, Y, Z and the header scale/offset (what 'bit for bit' compares)."""
    import laspy

    las = laspy.read(str(path))
    return np.column_stack([las.X, las.Y, las.Z]), las.header.scales, las.header.offsets


@pytest.mark.parametrize("backend", BACKENDS)
def test_apply_pipeline_equals_lidarcal_apply(thin, engine_cal, tmp_path, backend):
    """apply.json on each strip (one file in, one out: every header value forwarded) against
    the `lidarcal apply` command: the same LAS records bit for bit."""
    from lidarcal.cli import main

    ref, cal_path = engine_cal
    for i, (path, strip) in enumerate(zip(thin["paths"], thin["strips"]), start=1):
        run_pipeline(PIPES / "apply.json", [f"readers.las.filename={path}",
                                             f"reconstruct.pdalargs.trajectory={thin['sbet']}",
                                             f"reconstruct.pdalargs.calibration={cal_path}",
                                             f"corrected.filename={tmp_path / f'corrected_{i}.laz'}"],
                     backend=backend, strict=True)
        assert main(["apply", "--calibration", str(cal_path), "--trajectory", thin["sbet"], str(path),
                     str(tmp_path / f"cmd_{i}.laz")]) == 0
        got, want = read_las(tmp_path / f"corrected_{i}.laz"), read_las(tmp_path / f"cmd_{i}.laz")
        (rg, sg, og), (rw, sw, ow) = _records(tmp_path / f"corrected_{i}.laz"), _records(tmp_path / f"cmd_{i}.laz")
        assert np.array_equal(sg, sw) and np.array_equal(og, ow)
        assert np.array_equal(rg, rw), i                                  # bit for bit
        assert np.abs(got.xyz - strip.xyz).max() > 0.01                 # something was corrected
        for k in ("intensity", "classification", "point_source_id", "scan_angle"):
            assert np.array_equal(got.dims[k], want.dims[k]), k
        assert np.array_equal(got.gps_time, want.gps_time)


@pytest.mark.parametrize("backend", BACKENDS)
def test_intensity_pipeline_equals_lidarcal_intensity(thin, tmp_path, backend):
    """intensity.json on each strip against the `lidarcal intensity` command: Intensity and every
    extra dimension bit for bit, coordinates unchanged."""
    from lidarcal.cli import main
    from lidarcal.radiometry.strips import EXTRA_DIMS

    for i, (path, strip) in enumerate(zip(thin["paths"][:2], thin["strips"][:2]), start=1):
        run_pipeline(PIPES / "intensity.json", [f"readers.las.filename={path}",
                                                 f"intensity.pdalargs.trajectory={thin['sbet']}",
                                                 f"corrected.filename={tmp_path / f'int_{i}.laz'}"],
                     backend=backend, strict=True)
        assert main(["intensity", str(path), str(tmp_path / f"cmd_{i}.laz"), "--trajectory", thin["sbet"],
                     "--diagnostics", "--no-progress"]) == 0
        got, want = read_las(tmp_path / f"int_{i}.laz"), read_las(tmp_path / f"cmd_{i}.laz")
        assert np.array_equal(got.dims["intensity"], want.dims["intensity"])
        assert not np.array_equal(got.dims["intensity"], strip.dims["intensity"])
        for k in EXTRA_DIMS:
            assert got.dims[k].dtype == want.dims[k].dtype, k
            assert np.array_equal(got.dims[k], want.dims[k], equal_nan=got.dims[k].dtype.kind == "f"), k
        assert np.array_equal(_records(tmp_path / f"int_{i}.laz")[0], _records(path)[0])


@pytest.mark.parametrize("backend", BACKENDS)
def test_rasters_pipeline_equals_engine(thin, tmp_path, backend):
    from lidarcal.raster import make_dsm, make_intensity_raster, read_geotiff

    run_pipeline(PIPES / "rasters.json", [f"readers.las.filename={thin['glob']}",
                                           f"dsm.filename={tmp_path / 'dsm.tif'}",
                                           f"intensity_raster.filename={tmp_path / 'int.tif'}"], backend=backend, strict=True)
    xyz = np.concatenate([s.xyz for s in thin["strips"]])
    inten = np.concatenate([s.dims["intensity"] for s in thin["strips"]])
    for name, ref in (("dsm", make_dsm(xyz, 1.0, crs=thin["strips"][0].crs)),
                      ("int", make_intensity_raster(xyz, inten, 1.0, crs=thin["strips"][0].crs))):
        arr, grid = read_geotiff(tmp_path / f"{name}.tif")
        assert grid.same_grid(ref.grid), name
        assert np.array_equal(np.isnan(arr), np.isnan(ref.array)), name
        ok = ~np.isnan(arr)
        assert ok.mean() > 0.9
        assert np.allclose(arr[ok], ref.array[ok].astype(np.float32), rtol=0, atol=1e-3), name
    # and with the `lidarcal raster` command itself (same files, byte-for-byte values)
    from lidarcal.cli import main

    assert main(["raster", *map(str, thin["paths"]), "--dsm", str(tmp_path / "cmd_dsm.tif"),
                 "--intensity", str(tmp_path / "cmd_int.tif"), "--no-progress"]) == 0
    for a, b in (("dsm", "cmd_dsm"), ("int", "cmd_int")):
        pa, ga = read_geotiff(tmp_path / f"{a}.tif")
        pb, gb = read_geotiff(tmp_path / f"{b}.tif")
        assert ga.same_grid(gb) and np.array_equal(np.isnan(pa), np.isnan(pb))
        assert np.array_equal(pa[~np.isnan(pa)], pb[~np.isnan(pb)]), a


@pytest.mark.parametrize("backend", BACKENDS)
def test_tpu_pipeline_equals_lidarcal_tpu(thin, tmp_path, backend):
    """tpu.json (with sets_output) against `lidarcal tpu --covariance-sets`: the TPU dimensions
    to 1e-12 (both float32: bit for bit), the same CovarianceSetID, and the table the stage wrote
    is read back by the engine's read_sets."""
    from lidarcal.cli import main
    from lidarcal.csm.precomputed import read_sets
    from lidarcal.csm.tpu import point_tpu

    unc = {"sensor_x": 0.05, "sensor_y": 0.05, "sensor_z": 0.08, "range": 0.02, "roll": 5e-5,
           "pitch": 5e-5, "yaw": 1e-4, "scan_angle": 5e-5}
    (tmp_path / "unc.json").write_text(json.dumps(unc))
    path, strip = thin["paths"][0], thin["strips"][0]
    out = tmp_path / "tpu.laz"
    run_pipeline(PIPES / "tpu.json", [f"readers.las.filename={path}",
                                       f"covariance.pdalargs.trajectory={thin['sbet']}",
                                       f"covariance.pdalargs.uncertainty={tmp_path / 'unc.json'}",
                                       f"covariance.pdalargs.sets_output={out}.covsets.json",
                                       f"tpu.filename={out}"], backend=backend, strict=True)
    assert main(["tpu", str(path), str(tmp_path / "cmd.laz"), "--trajectory", thin["sbet"], "--uncertainty",
                 str(tmp_path / "unc.json"), "--covariance-sets"]) == 0
    got, want = read_las(out), read_las(tmp_path / "cmd.laz")
    ref = point_tpu(strip.xyz, strip.gps_time, thin["traj"], unc)
    for k, key in (("TpuStdX", "std_x"), ("TpuStdY", "std_y"), ("TpuStdZ", "std_z"), ("TpuCovXY", "cov_xy"),
                   ("TpuCovXZ", "cov_xz"), ("TpuCovYZ", "cov_yz")):
        assert got.dims[k].dtype == want.dims[k].dtype == np.float32, k
        assert np.allclose(got.dims[k], want.dims[k], rtol=1e-12, atol=0), k
        assert np.allclose(got.dims[k], ref[key], rtol=1e-6), k
    ids, sets = read_sets(out)
    ids_cmd, sets_cmd = read_sets(tmp_path / "cmd.laz")
    assert got.dims["CovarianceSetID"].dtype == np.uint32 and ids.min() == 1
    assert np.array_equal(ids, ids_cmd)
    assert np.array_equal(sets.ids, sets_cmd.ids)
    assert np.allclose(sets.cov, sets_cmd.cov, rtol=1e-12, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_full_chain_equals_engine_chain(thin, engine_cal, tmp_path, backend):
    """strips -> calibrate (apply) -> intensity -> corrected LAZ + DSM + intensity raster, against
    calibrate -> apply_calibration -> correct_strip -> make_dsm / make_intensity_raster."""
    from lidarcal.calibration import CalibrationResult, apply_calibration
    from lidarcal.radiometry import correct_strip
    from lidarcal.raster import make_dsm, make_intensity_raster, read_geotiff

    ref, _ = engine_cal
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in thin["paths"]}
    res = run_pipeline(PIPES / "full_chain.json", [
        f"readers.las.filename={thin['glob']}", f"calibrate.pdalargs.trajectory={thin['sbet']}",
        f"calibrate.pdalargs.output={tmp_path / 'calibration.json'}", f"intensity.pdalargs.trajectory={thin['sbet']}",
        f"corrected.filename={tmp_path / 'corrected.laz'}", f"dsm.filename={tmp_path / 'dsm.tif'}",
        f"intensity_raster.filename={tmp_path / 'int.tif'}"] + _fast("calibrate"), backend=backend, strict=True)
    assert {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in thin["paths"]} == before   # inputs untouched
    assert np.allclose(CalibrationResult.load(tmp_path / "calibration.json").delta, ref.delta, rtol=1e-9, atol=1e-12)
    xyz, inten, inten_c = [], [], []
    for s in _glob_order(thin):
        c, _ = apply_calibration(s, thin["traj"], ref)
        sc = Strip(xyz=c, gps_time=s.gps_time, dims=dict(s.dims), crs=s.crs, time_system=s.time_system, name=s.name)
        r = correct_strip(sc, thin["traj"])
        keep = sc.dims["classification"] != 7
        xyz.append(c[keep])
        inten.append(r.intensity_u16[keep])
        inten_c.append(r.corrected[keep].astype(np.float32))
    xyz, inten, inten_c = np.concatenate(xyz), np.concatenate(inten), np.concatenate(inten_c)
    got = read_las(tmp_path / "corrected.laz")
    assert got.n == xyz.shape[0]
    if backend == "embedded":
        assert res.count == got.n
    assert np.abs(got.xyz - xyz).max() <= 0.0005 + 1e-9                   # LAS scale 0.001
    assert np.array_equal(got.dims["intensity"], inten)
    assert np.array_equal(got.dims["intensity_corrected"], inten_c)
    # the intensity raster grids intensity_corrected, as `lidarcal raster` does for corrected strips
    for name, want in (("dsm", make_dsm(xyz, 1.0)), ("int", make_intensity_raster(xyz, inten_c, 1.0))):
        arr, grid = read_geotiff(tmp_path / f"{name}.tif")
        assert grid.same_grid(want.grid)
        ok = ~np.isnan(arr)
        assert np.array_equal(ok, ~np.isnan(want.array))
        assert np.allclose(arr[ok], want.array[ok].astype(np.float32), atol=1e-3), name


# ---------------------------------------------------------------- real samples (shared/data/real)
@pytest.mark.parametrize("name", ["leeward/points.las", "ncalm-titan/112-one-scan-cycle.laz"])
def test_real_files_round_trip(real_data, tmp_path, name):
    """LAS 1.2 format 3 (GPS week time, int8 scan angle) and LAS 1.4 format 6 with extra dims."""
    import laspy

    src = real_data / name
    out = tmp_path / ("out" + src.suffix)
    res = run_pipeline([str(src), {"type": "writers.las", "filename": str(out), "forward": "all",
                                   "extra_dims": "all"}], backend="embedded")
    a, b = laspy.read(str(src)), laspy.read(str(out))
    assert res.count == len(a.points) and b.header.point_format.id == a.header.point_format.id
    assert (b.header.version.major, b.header.version.minor) == (a.header.version.major, a.header.version.minor)
    for dim in a.point_format.dimension_names:
        assert np.array_equal(np.asarray(b[dim]), np.asarray(a[dim])), dim
    assert b.header.global_encoding.gps_time_type == a.header.global_encoding.gps_time_type
    v = res.views[0]
    deg = np.asarray(a["scan_angle"], float) * 0.006 if "scan_angle" in a.point_format.dimension_names \
        else np.asarray(a["scan_angle_rank"], float)
    assert np.allclose(v["ScanAngleRank"], deg, atol=1e-4)


@pytest.mark.parametrize("backend", BACKENDS)
def test_real_titan_tpu_pipeline_equals_lidarcal_tpu(real_data, tmp_path, backend):
    """tpu.json on the NCALM Titan sample against lidarcal's own TPU writer (``lidarcal tpu``)."""
    from lidarcal.csm.tpu import tpu_file

    d = real_data / "ncalm-titan"
    run_pipeline(PIPES / "tpu.json", [f"readers.las.filename={d / '112-one-scan-cycle.laz'}",
                                       f"covariance.pdalargs.trajectory={d / '112-trajectory.txt'}",
                                       f"covariance.pdalargs.uncertainty={d / 'Titan-C2-1064nm.json'}",
                                       f"tpu.filename={tmp_path / 'tpu_#.laz'}"], backend=backend, strict=True)
    tpu_file(d / "112-one-scan-cycle.laz", tmp_path / "ref.laz", d / "112-trajectory.txt", d / "Titan-C2-1064nm.json")
    got, want = read_las(tmp_path / "tpu_1.laz"), read_las(tmp_path / "ref.laz")
    for k in ("TpuStdX", "TpuStdY", "TpuStdZ", "TpuCovXY", "TpuCovXZ", "TpuCovYZ"):
        assert np.allclose(got.dims[k], want.dims[k], rtol=1e-5, atol=1e-9), k
    assert 0.01 < float(np.median(got.dims["TpuStdZ"])) < 1.0          # centimetre-to-decimetre TPU


# ---------------------------------------------------------------- user-written pipelines, `pdal pipeline`
def _pdal_pipeline(tmp_path, name, stages, *args):
    """Run ``pdal pipeline`` (the command, not the bindings) on a user-written pipeline, with
    PYTHONPATH set so that PDAL's embedded Python imports lidarcal (docs/pdal.md)."""
    import os
    import shutil
    import subprocess

    from lidarcal.pipeline.real_pdal import pythonpath_for_pdal

    exe = shutil.which("pdal")
    if PDAL_REASON or exe is None:
        pytest.skip(f"real PDAL not available: {PDAL_REASON or 'no pdal command on PATH'}")
    path = tmp_path / name
    path.write_text(json.dumps({"pipeline": stages}, indent=1))
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (pythonpath_for_pdal(), env.get("PYTHONPATH")) if p)
    run = subprocess.run([exe, "pipeline", str(path), *args], env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    return run


def _stage(name, pdalargs, **extra):
    from lidarcal.pipeline import stages_dir

    return dict({"type": "filters.python", "script": str(stages_dir() / f"{name}.py"), "module": f"my_{name}",
                 "function": name, "pdalargs": pdalargs}, **extra)


def test_user_calibrate_pipeline_with_pdal_command_equals_lidarcal_calibrate(thin, engine_cal, tmp_path):
    """readers.las glob -> filters.merge -> calibrate, run with `pdal pipeline`, gives the biases
    of `lidarcal calibrate` (same options) to 1e-9 relative."""
    from lidarcal.calibration import CalibrationResult
    from lidarcal.cli import main

    out = tmp_path / "calibration.json"
    _pdal_pipeline(tmp_path, "cal.json", [
        {"type": "readers.las", "filename": thin["glob"]}, {"type": "filters.merge"},
        _stage("calibrate", dict({"trajectory": thin["sbet"], "output": str(out)}, **FAST))],
        "--metadata", str(tmp_path / "md.json"))
    opts = [a for k, v in FAST.items() for a in ("--option", f"{k}={v}")]
    assert main(["calibrate", *map(str, thin["paths"]), "--trajectory", thin["sbet"], "--out",
                 str(tmp_path / "cmd.json"), *opts]) == 0
    got, cmd = CalibrationResult.load(out), CalibrationResult.load(tmp_path / "cmd.json")
    assert np.allclose(got.delta, cmd.delta, rtol=1e-9, atol=1e-12)
    assert np.allclose(got.delta, engine_cal[0].delta, rtol=1e-9, atol=1e-12)
    assert got.status == cmd.status and got.sigma0 == pytest.approx(cmd.sigma0, rel=1e-9)
    md = json.loads((tmp_path / "md.json").read_text())["stages"]["filters.python"]
    assert md["children"]["dX"] == pytest.approx(cmd.delta[0], rel=1e-9)        # PDAL keeps the children
    assert md["children"]["converged"] in ("true", "false")             # a valid JSON document


def test_user_reconstruct_and_intensity_pipelines_with_pdal_command(thin, engine_cal, tmp_path):
    """readers.las -> reconstruct -> writers.las and readers.las -> intensity -> writers.las, run
    with `pdal pipeline`, give the files of `lidarcal apply` / `lidarcal intensity` bit for bit
    (LAS records, Intensity and every extra dimension)."""
    import laspy

    from lidarcal.cli import main
    from lidarcal.radiometry.strips import EXTRA_DIMS

    _, cal_path = engine_cal
    src = thin["paths"][1]
    args = {"trajectory": thin["sbet"]}
    writer = {"type": "writers.las", "forward": "all", "extra_dims": "all"}
    _pdal_pipeline(tmp_path, "rec.json", [
        {"type": "readers.las", "filename": str(src)},
        _stage("reconstruct", dict(args, calibration=str(cal_path))),
        dict(writer, filename=str(tmp_path / "rec.laz"))])
    _pdal_pipeline(tmp_path, "int.json", [
        {"type": "readers.las", "filename": str(src)},
        _stage("intensity", args, add_dimension=[f"{k}={'uint16' if k == 'intensity_original' else 'uint8' if k == 'radiometric_flags' else 'float'}"
                                                 for k in EXTRA_DIMS]),
        dict(writer, filename=str(tmp_path / "int.laz"))])
    assert main(["apply", "--calibration", str(cal_path), "--trajectory", thin["sbet"], str(src),
                 str(tmp_path / "cmd_rec.laz")]) == 0
    assert main(["intensity", str(src), str(tmp_path / "cmd_int.laz"), "--trajectory", thin["sbet"],
                 "--no-progress"]) == 0
    for mine, cmd in (("rec.laz", "cmd_rec.laz"), ("int.laz", "cmd_int.laz")):
        a, b = laspy.read(str(tmp_path / mine)), laspy.read(str(tmp_path / cmd))
        assert np.array_equal(a.header.scales, b.header.scales) and np.array_equal(a.header.offsets, b.header.offsets)
        for dim in b.point_format.dimension_names:
            assert np.ascontiguousarray(a[dim]).tobytes() == np.ascontiguousarray(b[dim]).tobytes(), (mine, dim)
    assert np.abs(laspy.read(str(tmp_path / "rec.laz")).x - laspy.read(str(src)).x).max() > 0.01
