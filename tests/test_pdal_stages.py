"""Contract tests of the PDAL filters.python stages in pdal_filters/, on a synthetic flight
whose answers are known in closed form (and, when PDAL imports, the same through real PDAL).

The contract (PDAL filters.python): each stage reads only the documented module globals,
returns True, writes arrays of exactly the dimension's dtype and the view's length, never
modifies ``ins``, and raises a clear exception on bad pdalargs.
"""
from __future__ import annotations

import json
import symtable
from pathlib import Path

import numpy as np
import pytest

from lidarcal.io.las import new_las, read_las
from lidarcal.pipeline import StageError, call_stage, load_module, run_pipeline, stages_dir
from lidarcal.pipeline.real_pdal import pdal_unavailable_reason
from lidarcal.trajectory import Trajectory, write_trajectory_csv

STAGES = {"calibrate": "calibrate", "reconstruct": "reconstruct", "intensity": "intensity",
          "covariance": "covariance"}
PDAL_GLOBALS = {"pdalargs", "schema", "metadata", "spatialreference", "out_metadata"}
PDAL_REASON = pdal_unavailable_reason()
T0 = 4.0e8          # adjusted standard GPS time
X0, Y0, H = 500000.0, 5000000.0, 1000.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A northbound line at 1000 m over flat ground z = 0 (heading k = 0: u = east)."""
    d = tmp_path_factory.mktemp("flight")
    t = T0 + np.arange(0.0, 20.0, 0.01)
    traj = Trajectory(time=t, xyz=np.column_stack([np.full(t.size, X0), Y0 + 50.0 * (t - T0), np.full(t.size, H)]),
                      roll=np.zeros(t.size), pitch=np.zeros(t.size), heading=np.zeros(t.size),
                      time_system="adjusted")
    write_trajectory_csv(d / "traj.csv", traj)
    rng = np.random.default_rng(3)
    n = 3000
    tp = np.sort(T0 + rng.uniform(2.0, 18.0, n))
    beta = rng.uniform(-np.radians(20), np.radians(20), n)
    xyz = np.column_stack([X0 + H * np.tan(beta), Y0 + 50.0 * (tp - T0), rng.normal(0, 0.02, n)])
    psid = np.where(np.arange(n) % 2 == 0, 7, 3).astype(np.uint16)   # two interleaved "strips"
    dims = {"intensity": rng.integers(100, 2000, n).astype(np.uint16), "point_source_id": psid,
            "classification": np.full(n, 2, np.uint8), "scan_angle": np.degrees(beta),
            "return_number": np.ones(n, np.uint8), "number_of_returns": np.ones(n, np.uint8)}
    new_las(d / "line.laz", xyz, dims, crs="EPSG:32610", gps_time=tp, point_format=6)
    return d


def _ins(las_path, extra=None):
    view = run_pipeline([str(las_path)], backend="embedded").views[0]
    for name, dt in (extra or {}).items():
        view[name] = np.zeros(len(view["X"]), dt)
    return view


def _load(stage):
    mod = load_module(script=stages_dir() / f"{stage}.py", module=f"lidarcal_{stage}")
    return mod, getattr(mod, STAGES[stage])


def _srs():
    import pyproj

    return pyproj.CRS.from_epsg(32610).to_wkt()


def _calibration_file(path, delta):
    from lidarcal.calibration import CalibrationResult

    res = CalibrationResult(delta=np.asarray(delta, float), covariance=np.eye(8) * 1e-6,
                            status={k: "estimated" for k in ("dX", "dY", "dZ")})
    res.save(path)
    return path


# ---------------------------------------------------------------- the contract, statically
def _stray_globals(path: Path, function: str):
    """Globals ``function`` reads that are neither PDAL's documented ones, nor names of its
    module, nor builtins; and whether it reads any of PDAL's."""
    import builtins

    top = symtable.symtable(path.read_text(), str(path), "exec")
    module_names = {s.get_name() for s in top.get_symbols() if s.is_assigned() or s.is_imported()}
    func = next(c for c in top.get_children() if c.get_name() == function)
    used, todo = set(), [func]
    while todo:                                   # nested functions / comprehensions too
        t = todo.pop()
        used |= set(t.get_globals())
        todo.extend(t.get_children())
    return used - PDAL_GLOBALS - module_names - set(dir(builtins)), used & PDAL_GLOBALS


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_stage_reads_only_documented_globals(stage):
    stray, pdal_used = _stray_globals(stages_dir() / f"{stage}.py", STAGES[stage])
    assert not stray, f"{stage} reads undocumented globals {stray}"
    assert "pdalargs" in pdal_used


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_stage_script_is_a_thin_shim(stage):
    """One import (the engine function of lidarcal.pipeline.stages), no path bootstrap (PDAL
    compiles the script under its module name: no __file__), a function of a few statements."""
    import ast

    text = (stages_dir() / f"{stage}.py").read_text()
    tree = ast.parse(text)
    imports = [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert [(i.module, [a.name for a in i.names]) for i in imports] == [("lidarcal.pipeline.stages", [stage])]
    assert "__file__" not in text and "sys.path" not in text
    func = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == STAGES[stage])
    assert len(func.body) <= 5


def test_globals_checker_catches_a_stray_global(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f(ins, outs):\n    outs['Z'] = ins['Z'] * options['k']\n    return pdalargs\n")
    assert _stray_globals(bad, "f") == ({"options"}, {"pdalargs"})


# ---------------------------------------------------------------- reconstruct: closed form
def test_reconstruct_known_answer_and_dtypes(flight, tmp_path):
    """Northbound (k = 0): Habib Eq. 8 gives dXG = dX, dYG = dY, dZG = dZ for lever-arm
    biases, so Eq. 13 subtracts exactly (dX, dY, dZ)."""
    cal = _calibration_file(tmp_path / "cal.json", [0.10, -0.20, 0.30, 0, 0, 0, 0, 0])
    ins = _ins(flight / "line.laz", {"CorrectionX": np.float32, "CorrectionY": np.float32,
                                     "CorrectionZ": np.float32})
    mod, fn = _load("reconstruct")
    outs, _ = call_stage(fn, mod, ins, {"trajectory": str(flight / "traj.csv"), "calibration": str(cal)},
                         _srs(), strict=True)
    n = len(ins["X"])
    assert set(outs) == {"X", "Y", "Z", "CorrectionX", "CorrectionY", "CorrectionZ"}
    for k, v in outs.items():
        assert v.dtype == ins[k].dtype and v.shape == (n,)
    assert np.allclose(ins["X"] - outs["X"], 0.10, atol=1e-9)
    assert np.allclose(ins["Y"] - outs["Y"], -0.20, atol=1e-9)
    assert np.allclose(ins["Z"] - outs["Z"], 0.30, atol=1e-9)
    assert np.allclose(outs["CorrectionZ"], 0.30, atol=1e-6)


def test_reconstruct_boresight_known_answer(flight, tmp_path):
    """dk only (heading bias): dXG = -s*x*dk, dYG = c*x*dk -> with k = 0, Y shifts by x*dk."""
    dk = 1e-4
    cal = _calibration_file(tmp_path / "cal.json", [0, 0, 0, 0, 0, dk, 0, 0])
    ins = _ins(flight / "line.laz")
    mod, fn = _load("reconstruct")
    outs, _ = call_stage(fn, mod, ins, {"trajectory": str(flight / "traj.csv"), "calibration": str(cal)},
                         _srs(), strict=True)
    x_lat = ins["X"] - X0          # lateral distance along u = east
    assert np.allclose(ins["Y"] - outs["Y"], x_lat * dk, atol=2e-4)
    assert np.allclose(outs["X"], ins["X"], atol=2e-4)


# ---------------------------------------------------------------- intensity: engine equivalence
def test_intensity_matches_engine_per_strip(flight):
    from lidarcal.radiometry import correct_strip
    from lidarcal.trajectory import read_trajectory

    extra = {"intensity_corrected": np.float32, "intensity_original": np.uint16, "incidence_angle": np.float32,
             "range_m": np.float32, "radiometric_flags": np.uint8}
    ins = _ins(flight / "line.laz", extra)
    mod, fn = _load("intensity")
    outs, md = call_stage(fn, mod, ins, {"trajectory": str(flight / "traj.csv")}, _srs(), strict=True)
    assert set(outs) == {"Intensity"} | set(extra)
    assert outs["Intensity"].dtype == np.uint16
    strip = read_las(flight / "line.laz")
    traj = read_trajectory(flight / "traj.csv", crs=strip.crs, time_system=strip.time_system)
    for pid in (3, 7):                                   # per PointSourceId, as lidarcal does per file
        m = strip.dims["point_source_id"] == pid
        ref = correct_strip(strip.subset(m), traj)
        assert np.array_equal(outs["Intensity"][m], ref.intensity_u16)
        assert np.allclose(outs["intensity_corrected"][m], ref.corrected, rtol=1e-6)
        assert np.allclose(outs["range_m"][m], ref.range, rtol=1e-6)
    # closed form where the normal is vertical: range^2/R_ref^2 / cos(theta) grows off nadir
    assert np.allclose(outs["range_m"], np.hypot(ins["X"] - X0, H - ins["Z"]), rtol=1e-5)
    assert np.array_equal(outs["intensity_original"], ins["Intensity"])
    assert md["name"] == "lidarcal_intensity" and json.loads(md["value"])["strips"] == 2


# ---------------------------------------------------------------- covariance: engine equivalence
def test_covariance_matches_point_tpu_and_set_ids(flight, tmp_path):
    """TPU = point_tpu; CovarianceSetID and its table = the engine's group_covariances of the
    stored values (as `lidarcal tpu --covariance-sets`), the table in CovarianceSets.to_dict form."""
    from lidarcal.csm.precomputed import CovarianceSets, group_covariances
    from lidarcal.csm.tpu import covariance_matrices, point_tpu
    from lidarcal.trajectory import read_trajectory

    unc = {"sensor_x": 0.05, "sensor_y": 0.05, "sensor_z": 0.08, "range": 0.02, "roll": 1e-4,
           "pitch": 1e-4, "yaw": 2e-4}
    extra = {"TpuStdX": np.float32, "TpuStdY": np.float32, "TpuStdZ": np.float64, "TpuCovXY": np.float32,
             "CovarianceSetID": np.uint32}
    ins = _ins(flight / "line.laz", extra)
    mod, fn = _load("covariance")
    outs, md = call_stage(fn, mod, ins, {"trajectory": str(flight / "traj.csv"), "uncertainty": unc,
                                         "set_step": 0.1, "sets_output": str(tmp_path / "sets_#.json")},
                          _srs(), strict=True)
    assert {k: v.dtype for k, v in outs.items()} == {k: np.dtype(v) for k, v in extra.items()}
    strip = read_las(flight / "line.laz")
    traj = read_trajectory(flight / "traj.csv", crs=strip.crs, time_system=strip.time_system)
    ref = point_tpu(strip.xyz, strip.gps_time, traj, unc)
    assert np.allclose(outs["TpuStdZ"], ref["std_z"], rtol=1e-12)
    assert np.allclose(outs["TpuStdX"], ref["std_x"], rtol=1e-6)
    stored = dict(ref, std_x=outs["TpuStdX"].astype(float), std_y=outs["TpuStdY"].astype(float),
                  cov_xy=outs["TpuCovXY"].astype(float))
    want_ids, want_set_ids, want_cov = group_covariances(covariance_matrices(stored), rel_step=0.1)
    ids = outs["CovarianceSetID"]
    assert np.array_equal(ids, want_ids) and 1 < ids.max() < len(ids)
    sets = CovarianceSets.from_dict(json.loads((tmp_path / "sets_1.json").read_text()))   # '#' = call 1
    assert np.array_equal(sets.ids, want_set_ids) and np.allclose(sets.cov, want_cov, rtol=1e-12)
    assert json.loads(md["value"])["covariance_sets"] == want_set_ids.size
    with pytest.raises(StageError, match="declare the dimensions"):
        call_stage(fn, mod, _ins(flight / "line.laz"), {"trajectory": str(flight / "traj.csv"),
                                                        "uncertainty": unc}, _srs())
    with pytest.raises(StageError, match="not CovarianceSetId"):
        call_stage(fn, mod, _ins(flight / "line.laz", {"CovarianceSetId": np.uint32}),
                   {"trajectory": str(flight / "traj.csv"), "uncertainty": unc}, _srs())


# ---------------------------------------------------------------- bad pdalargs
@pytest.mark.parametrize("stage,args,message", [
    ("calibrate", {"trajectory": "t.csv", "colour": 1}, "unknown pdalargs key\\(s\\) colour"),
    ("calibrate", {}, "pdalargs must give trajectory"),
    ("reconstruct", {"trajectory": "t.csv"}, "pdalargs must give calibration"),
    ("intensity", {"trajectory": "t.csv", "visiblity_km": 5}, "unknown pdalargs key\\(s\\) visiblity_km"),
    ("intensity", {"trajectory": "t.csv", "time_system": "utc"}, "time_system must be"),
    ("covariance", {"trajectory": "t.csv"}, "pdalargs must give uncertainty"),
])
def test_bad_pdalargs_raise_clearly(flight, stage, args, message):
    ins = _ins(flight / "line.laz")
    mod, fn = _load(stage)
    with pytest.raises(StageError, match=message):
        call_stage(fn, mod, ins, args, _srs())


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_missing_trajectory_file(flight, tmp_path, stage):
    args = {"trajectory": str(tmp_path / "no-such-sbet.out"), "calibration": str(tmp_path / "c.json"),
            "uncertainty": {"range": 0.02}}
    if stage == "reconstruct":
        _calibration_file(tmp_path / "c.json", np.zeros(8))
    args = {k: v for k, v in args.items() if k == "trajectory" or
            (k == "calibration" and stage == "reconstruct") or (k == "uncertainty" and stage == "covariance")}
    ins = _ins(flight / "line.laz", {"TpuStdZ": np.float32} if stage == "covariance" else None)
    mod, fn = _load(stage)
    with pytest.raises(StageError, match="no-such-sbet.out does not exist"):
        call_stage(fn, mod, ins, args, _srs())


def test_calibrate_one_strip_is_degenerate(flight, tmp_path):
    """One flight line and no control: the engine's DegenerateError comes out as a stage error."""
    ins = _ins(flight / "line.laz")
    ins["PointSourceId"] = np.full(len(ins["X"]), 1, np.uint16)
    mod, fn = _load("calibrate")
    with pytest.raises(StageError, match="only one strip"):
        call_stage(fn, mod, ins, {"trajectory": str(flight / "traj.csv"), "output": str(tmp_path / "c.json")},
                   _srs())
    assert not (tmp_path / "c.json").exists()


# ---------------------------------------------------------------- the same through a pipeline
def test_reconstruct_in_pipeline(flight, tmp_path):
    cal = _calibration_file(tmp_path / "cal.json", [0.10, -0.20, 0.30, 0, 0, 0, 0, 0])
    out = tmp_path / "fixed.laz"
    run_pipeline([str(flight / "line.laz"),
                  {"type": "filters.python", "script": str(stages_dir() / "reconstruct.py"), "module": "m",
                   "function": "reconstruct",
                   "pdalargs": {"trajectory": str(flight / "traj.csv"), "calibration": str(cal)}},
                  {"type": "writers.las", "filename": str(out), "forward": "all"}], backend="embedded")
    a, b = read_las(flight / "line.laz"), read_las(out)
    assert np.allclose(a.xyz - b.xyz, [0.10, -0.20, 0.30], atol=1e-6)   # LAS scale 0.001: exact in units
    assert np.array_equal(a.dims["intensity"], b.dims["intensity"])


@pytest.mark.skipif(bool(PDAL_REASON), reason=f"real PDAL not available: {PDAL_REASON}")
@pytest.mark.parametrize("stage", ["reconstruct", "intensity", "covariance"])
def test_stage_gives_the_same_arrays_under_both_runners(flight, tmp_path, stage):
    """Each stage through real PDAL and through the embedded executor: every dimension of the
    resulting view identical (same engine call on the same arrays), metadata of the same name."""
    unc = {"sensor_x": 0.05, "sensor_y": 0.05, "sensor_z": 0.08, "range": 0.02, "roll": 1e-4, "pitch": 1e-4,
           "yaw": 2e-4}
    args = {"trajectory": str(flight / "traj.csv")}
    add = []
    if stage == "reconstruct":
        args["calibration"] = str(_calibration_file(tmp_path / "cal.json", [0.1, -0.2, 0.3, 1e-4, 0, 2e-4, 0, 0]))
        add = ["CorrectionX=double", "CorrectionY=double", "CorrectionZ=double"]
    elif stage == "intensity":
        add = ["intensity_corrected=float", "intensity_original=uint16", "incidence_angle=float", "range_m=float",
               "radiometric_flags=uint8"]
    else:
        args.update(uncertainty=unc, sets_output=str(tmp_path / "sets_BACKEND.json"))
        add = ["TpuStdX=float", "TpuStdY=float", "TpuStdZ=float", "TpuCovXY=float", "CovarianceSetID=uint32"]
    views = {}
    for backend in ("embedded", "pdal"):
        a = dict(args)
        if "sets_output" in a:
            a["sets_output"] = a["sets_output"].replace("BACKEND", backend)
        nodes = [str(flight / "line.laz"),
                 {"type": "filters.python", "script": str(stages_dir() / f"{stage}.py"), "module": f"lc_{stage}",
                  "function": stage, "pdalargs": a, "add_dimension": add}]
        views[backend] = run_pipeline(nodes, backend=backend).views[0]
    emb, real = views["embedded"], views["pdal"]
    assert set(emb) == set(real)
    for k in real:
        assert real[k].dtype == emb[k].dtype, k
        assert np.ascontiguousarray(real[k]).tobytes() == np.ascontiguousarray(emb[k]).tobytes(), k
    if stage == "covariance":
        assert json.loads((tmp_path / "sets_pdal.json").read_text())["covariance"] == \
            json.loads((tmp_path / "sets_embedded.json").read_text())["covariance"]


@pytest.mark.skipif(bool(PDAL_REASON), reason=f"real PDAL not available: {PDAL_REASON}")
def test_reconstruct_through_real_pdal(flight, tmp_path):
    cal = _calibration_file(tmp_path / "cal.json", [0.10, -0.20, 0.30, 0, 0, 0, 0, 0])
    nodes = [str(flight / "line.laz"),
             {"type": "filters.python", "script": str(stages_dir() / "reconstruct.py"), "module": "m",
              "function": "reconstruct", "pdalargs": {"trajectory": str(flight / "traj.csv"), "calibration": str(cal)}}]
    emb = run_pipeline(nodes, backend="embedded")
    real = run_pipeline(nodes, backend="pdal")
    for k in ("X", "Y", "Z"):
        assert np.allclose(np.sort(real.views[0][k]), np.sort(emb.views[0][k]), atol=1e-9)


# ---------------------------------------------------------------- spatialreference, every form
def test_spatialreference_every_form_parses_to_one_crs():
    """WKT2, WKT1, PROJJSON (text and object), python plugins 1.6.7's {"srs": {...}} (object and
    JSON text), and the empty forms (no CRS; pdalargs crs as fallback) through one function."""
    import pyproj

    from lidarcal.errors import InputError
    from lidarcal.pipeline.stages import parse_spatialreference, pdal_spatialreference

    crs = pyproj.CRS.from_epsg(32610)
    forms = [crs.to_wkt(), crs.to_wkt("WKT1_GDAL"), crs.to_json(), crs.to_json_dict(), "EPSG:32610",
             pdal_spatialreference(crs.to_wkt()), json.dumps(pdal_spatialreference(crs.to_wkt())),
             {"srs": {"wkt": crs.to_wkt("WKT1_GDAL"), "compoundwkt": "", "json": ""}}]
    for form in forms:
        assert parse_spatialreference(form).to_epsg() == 32610, str(form)[:60]
    empty = pdal_spatialreference("")
    for form in ("", None, "   ", empty, json.dumps(empty), {}):
        assert parse_spatialreference(form) is None, form
        assert parse_spatialreference(form, "EPSG:32610").to_epsg() == 32610
    with pytest.raises(InputError, match="spatial reference not understood"):
        parse_spatialreference("not a CRS at all")
    # a compound CRS keeps its vertical part
    comp = pyproj.CRS("EPSG:32610+5703")
    got = parse_spatialreference(json.dumps(pdal_spatialreference(comp.to_wkt())))
    assert got.is_compound and got == comp


_PROBE = ("import json\n"
          "def probe(ins, outs):\n"
          "    with open(pdalargs['out'], 'w') as fh:\n"
          "        json.dump({'srs': spatialreference, 'pdalargs_type': type(pdalargs).__name__}, fh)\n"
          "    return True\n")


@pytest.mark.parametrize("backend", ["embedded", pytest.param("pdal", marks=pytest.mark.skipif(
    bool(PDAL_REASON), reason=f"real PDAL not available: {PDAL_REASON}"))])
def test_spatialreference_as_the_runner_hands_it(flight, tmp_path, backend):
    """What each runner really hands a stage parses to the file's CRS; no CRS gives None; the
    embedded runner hands the same keys as python plugins 1.6.7."""
    from lidarcal.pipeline.stages import parse_spatialreference

    nocrs = tmp_path / "nocrs.las"
    new_las(nocrs, np.zeros((3, 3)) + [1.0, 2.0, 3.0], {"intensity": np.ones(3, np.uint16)}, point_format=3)
    seen = {}
    for name, src in (("crs", flight / "line.laz"), ("none", nocrs)):
        out = tmp_path / f"{name}.json"
        run_pipeline([str(src), {"type": "filters.python", "source": _PROBE, "module": "probe", "function": "probe",
                                 "pdalargs": {"out": str(out)}}], backend=backend)
        seen[name] = json.loads(out.read_text())
    assert parse_spatialreference(seen["crs"]["srs"]).to_epsg() == 32610
    assert parse_spatialreference(seen["none"]["srs"]) is None
    assert seen["crs"]["pdalargs_type"] == "dict"
    from lidarcal.pipeline.stages import pdal_spatialreference

    assert set(seen["crs"]["srs"]["srs"]) == set(pdal_spatialreference("EPSG:32610")["srs"])   # PDAL's keys
    assert set(seen["none"]["srs"]["srs"]) == set(pdal_spatialreference("")["srs"])
