"""The embedded PDAL executor and the runner: PDAL's JSON semantics, stage by stage, against
answers worked out by hand; the same pipelines through real PDAL when it imports."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from lidarcal.errors import InputError
from lidarcal.io.las import new_las
from lidarcal.pipeline import (StageError, apply_overrides, parse_pipeline, pipeline_nodes,
                               run_pipeline)
from lidarcal.pipeline.real_pdal import pdal_unavailable_reason
from lidarcal.pipeline.stage_range import parse_limits

PDAL_REASON = pdal_unavailable_reason()
BACKENDS = ["embedded", pytest.param("pdal", marks=pytest.mark.skipif(
    bool(PDAL_REASON), reason=f"real PDAL not available: {PDAL_REASON}"))]


def _sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _cloud(path, n=200, seed=0, psid=1, fmt=6, offset=(1000.0, 2000.0, 0.0)):
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([offset[0] + rng.uniform(0, 10, n), offset[1] + rng.uniform(0, 10, n),
                           rng.uniform(0, 50, n)])
    dims = {"intensity": rng.integers(0, 65535, n).astype(np.uint16),
            "classification": rng.integers(1, 8, n).astype(np.uint8),
            "point_source_id": np.full(n, psid, np.uint16),
            "return_number": np.ones(n, np.uint8), "number_of_returns": np.ones(n, np.uint8),
            "scan_angle": np.round(rng.uniform(-20, 20, n) / 0.006) * 0.006}
    new_las(path, xyz, dims, crs="EPSG:32610", gps_time=4e8 + np.sort(rng.uniform(0, 10, n)),
            point_format=fmt, extra_dims={"Echo": rng.normal(size=n).astype(np.float32)})
    return path


@pytest.fixture
def two_clouds(tmp_path):
    a = _cloud(tmp_path / "a.laz", seed=1, psid=1)
    b = _cloud(tmp_path / "b.laz", seed=2, psid=2)
    return a, b


# ---------------------------------------------------------------- parsing (PipelineReaderJSON)
def test_implicit_chaining_and_inference():
    st = parse_pipeline(["a.las", "b.laz", {"type": "filters.merge"}, {"type": "filters.range", "limits": "Z[0:1]"},
                         "out.laz"])
    assert [s.type for s in st] == ["readers.las", "readers.las", "filters.merge", "filters.range", "writers.las"]
    assert [i.index for i in st[2].inputs] == [0, 1]          # filter takes all pending readers
    assert [i.index for i in st[3].inputs] == [2]             # then becomes the only pending one
    assert [i.index for i in st[4].inputs] == [3]
    assert st[4].options["filename"] == "out.laz"
    # a single string is a reader; a last string after a reader is a writer
    assert parse_pipeline(["only.las"])[0].type == "readers.las"
    assert parse_pipeline(["in.las", "dsm.tif"])[1].type == "writers.gdal"


def test_tags_inputs_and_errors():
    st = parse_pipeline([{"type": "readers.las", "filename": "a.las", "tag": "A"},
                         {"type": "readers.las", "filename": "b.las", "tag": "B"},
                         {"type": "filters.range", "limits": "Z[0:1]", "inputs": ["B"], "tag": "R"},
                         {"type": "writers.las", "filename": "o.las", "inputs": ["A", "R"]}])
    assert [i.tag for i in st[2].inputs] == ["B"]
    assert [i.tag for i in st[3].inputs] == ["A", "R"]
    with pytest.raises(InputError, match="duplicate tag 'A'"):
        parse_pipeline([{"filename": "a.las", "tag": "A"}, {"filename": "b.las", "tag": "A"}, "o.las"])
    with pytest.raises(InputError, match="undefined stage tag 'X'"):
        parse_pipeline(["a.las", {"type": "filters.merge", "inputs": "X"}])
    with pytest.raises(InputError, match="inputs not permitted for reader"):
        parse_pipeline([{"filename": "a.las", "tag": "A"}, {"type": "readers.las", "filename": "b.las", "inputs": "A"}])
    with pytest.raises(InputError, match="install PDAL"):
        parse_pipeline(["a.xyz", "o.las"])


def test_glob_expands_into_readers(tmp_path, two_clouds):
    import glob

    st = parse_pipeline([str(tmp_path / "*.laz"), {"type": "filters.merge"}])
    # directory order, not sorted: PDAL 2.8's glob does not sort either
    assert [s.options["filename"] for s in st[:2]] == glob.glob(str(tmp_path / "*.laz"))
    assert {Path(s.options["filename"]).name for s in st[:2]} == {"a.laz", "b.laz"}
    assert len(st[2].inputs) == 2


def test_object_options_become_json_text():
    st = parse_pipeline(["a.las", {"type": "filters.python", "pdalargs": {"k": 1}, "add_dimension": ["A", "B=uint8"],
                                   "module": "m", "function": "f", "source": "x"}])
    assert json.loads(st[1].options["pdalargs"]) == {"k": 1}
    assert json.loads(st[1].options["add_dimension"]) == ["A", "B=uint8"]


def test_overrides_pdal_way():
    nodes = ["a.las", {"type": "filters.python", "tag": "cal", "pdalargs": {"trajectory": "t.out"},
                       "module": "m", "function": "f", "source": "x"}, "o.laz"]
    out = apply_overrides(nodes, ["--readers.las.filename=new.las", "--stage.cal.function=g",
                                  "cal.pdalargs.trajectory=sbet.out", "cal.pdalargs.max_iter=3",
                                  "writers.las.filename=x.laz"])
    assert out[0]["filename"] == "new.las" and out[0]["type"] == "readers.las"
    assert out[1]["function"] == "g"
    assert out[1]["pdalargs"] == {"trajectory": "sbet.out", "max_iter": 3}
    assert out[2]["filename"] == "x.laz"
    assert nodes[0] == "a.las" and nodes[1]["pdalargs"] == {"trajectory": "t.out"}   # input untouched
    with pytest.raises(InputError, match="no stage has tag or type 'nope'"):
        apply_overrides(nodes, {"nope.option": "1"})
    with pytest.raises(InputError, match="has no '='"):
        apply_overrides(nodes, ["cal.function"])


# ---------------------------------------------------------------- LAS in, LAS out
@pytest.mark.parametrize("backend", BACKENDS)
def test_las_round_trip_forward_all(tmp_path, two_clouds, backend):
    import laspy

    a, _ = two_clouds
    before = _sha(a)
    out = tmp_path / "out.laz"
    res = run_pipeline([str(a), {"type": "writers.las", "filename": str(out), "forward": "all",
                                 "extra_dims": "all"}], backend=backend)
    assert res.count == 200 and res.backend == backend
    src, dst = laspy.read(str(a)), laspy.read(str(out))
    assert dst.header.point_format.id == 6 and np.allclose(dst.header.scales, src.header.scales)
    assert np.array_equal(dst.header.offsets, src.header.offsets)
    for f in ("X", "Y", "Z", "intensity", "classification", "point_source_id", "scan_angle", "gps_time", "Echo"):
        assert np.array_equal(np.asarray(dst[f]), np.asarray(src[f])), f
    assert dst.header.global_encoding.gps_time_type == src.header.global_encoding.gps_time_type
    assert dst.header.parse_crs().to_epsg() == 32610
    assert _sha(a) == before                                   # input never modified


def test_reader_gives_pdal_names_and_types(two_clouds):
    res = run_pipeline([str(two_clouds[0])], backend="embedded")
    v = res.views[0]
    assert v["X"].dtype == np.float64 and v["Intensity"].dtype == np.uint16
    assert v["Classification"].dtype == np.uint8 and v["PointSourceId"].dtype == np.uint16
    assert v["GpsTime"].dtype == np.float64 and v["ScanAngleRank"].dtype == np.float32
    assert np.all(np.abs(v["ScanAngleRank"]) <= 20.01)        # degrees, not 0.006 units
    assert "Echo" in v and v["Echo"].dtype == np.float32


def test_writer_defaults_are_pdal_defaults(tmp_path, two_clouds):
    import laspy

    out = tmp_path / "d.las"
    run_pipeline([str(two_clouds[0]), str(out)], backend="embedded")
    las = laspy.read(str(out))
    assert las.header.point_format.id == 3 and las.header.version.minor == 4
    assert np.allclose(las.header.scales, 0.01) and not out.with_suffix(".laz").exists()
    src = laspy.read(str(two_clouds[0]))
    assert np.max(np.abs(las.x - src.x)) <= 0.005 + 1e-9       # scale 0.01 quantisation
    assert "Echo" not in las.point_format.dimension_names      # extra dims only when asked


def test_writer_scale_offset_auto_and_per_view_files(tmp_path, two_clouds):
    import laspy

    a, b = two_clouds
    run_pipeline([str(a), str(b), {"type": "writers.las", "filename": str(tmp_path / "v#.las"),
                                   "scale_x": "0.001", "scale_y": "0.001", "scale_z": "auto",
                                   "offset_x": "auto"}], backend="embedded")
    v1, v2 = laspy.read(str(tmp_path / "v1.las")), laspy.read(str(tmp_path / "v2.las"))
    assert set(np.unique(v1.point_source_id)) == {1} and set(np.unique(v2.point_source_id)) == {2}
    src = laspy.read(str(a))
    # PDAL's auto offset is the mid-range of the values written
    assert v1.header.scales[0] == 0.001 and v1.header.offsets[0] == (np.min(src.x) + np.max(src.x)) / 2


# ---------------------------------------------------------------- merge and range
def test_merge_concatenates_in_order(two_clouds):
    a, b = two_clouds
    res = run_pipeline([str(a), str(b), {"type": "filters.merge"}], backend="embedded")
    assert len(res.views) == 1 and res.count == 400
    assert np.array_equal(res.views[0]["PointSourceId"], np.r_[np.full(200, 1), np.full(200, 2)])
    # without merge the views stay apart (PDAL carries them separately)
    res = run_pipeline([str(a), str(b), {"type": "filters.range", "limits": "Z[0:50]"}], backend="embedded")
    assert len(res.views) == 2


def test_range_limits_semantics(two_clouds):
    a = two_clouds[0]
    full = run_pipeline([str(a)], backend="embedded").views[0]
    cls, z = full["Classification"], full["Z"]

    def kept(limits):
        return run_pipeline([str(a), {"type": "filters.range", "limits": limits}], backend="embedded").views[0]

    assert np.array_equal(kept("Classification[2:2]")["Z"], z[cls == 2])
    assert np.array_equal(kept("Classification![7:7]")["Z"], z[cls != 7])
    assert np.array_equal(kept("!Classification[7:7]")["Z"], z[cls != 7])
    assert np.array_equal(kept("Z(10:20]")["Z"], z[(z > 10) & (z <= 20)])
    assert np.array_equal(kept("Z[:20)")["Z"], z[z < 20])
    # same dimension: OR; different dimensions: AND
    assert np.array_equal(kept("Classification[2:2],Classification[5:5],Z[10:]")["Z"],
                          z[((cls == 2) | (cls == 5)) & (z >= 10)])
    with pytest.raises(InputError, match="not in the points"):
        kept("Nope[0:1]")
    with pytest.raises(InputError, match="cannot read"):
        parse_limits("Z[0:1")
    with pytest.raises(InputError, match="not numbers"):
        parse_limits("Z[a:1]")


# ---------------------------------------------------------------- filters.python
STAGE = """
import numpy as np
def scale_z(ins, outs):
    outs['Z'] = ins['Z'] * float(pdalargs['factor'])
    outs['Flag'] = (ins['Classification'] == 2).astype(np.uint8)
    return True
def keep_ground(ins, outs):
    outs['Mask'] = ins['Classification'] == 2
    return True
def bad_false(ins, outs):
    return False
def bad_length(ins, outs):
    outs['Z'] = ins['Z'][:3]
    return True
def bad_dim(ins, outs):
    outs['Nope'] = ins['Z']
    return True
def boom(ins, outs):
    raise ValueError('trajectory missing')
def as_double(ins, outs):
    outs['Intensity'] = ins['Intensity'] * 0.5
    return True
def in_place(ins, outs):
    ins['Z'] *= 2
    outs['Z'] = ins['Z']
    return True
def meta(ins, outs):
    global out_metadata
    out_metadata = {'name': 'n', 'value': int(len(ins['X'])), 'type': 'integer'}
    return True
"""


def _py(function, **kw):
    return dict({"type": "filters.python", "module": "t", "function": function, "source": STAGE}, **kw)


def test_python_stage_writes_and_adds_dimension(two_clouds):
    a = two_clouds[0]
    full = run_pipeline([str(a)], backend="embedded").views[0]
    v = run_pipeline([str(a), _py("scale_z", pdalargs={"factor": 2}, add_dimension="Flag=uint8")],
                     backend="embedded").views[0]
    assert np.allclose(v["Z"], 2 * full["Z"]) and v["Flag"].dtype == np.uint8
    assert np.array_equal(v["Flag"], (full["Classification"] == 2).astype(np.uint8))
    # pdalargs as JSON text, as PDAL's own docs write it
    v2 = run_pipeline([str(a), _py("scale_z", pdalargs='{"factor": 3}', add_dimension=["Flag=uint8"])],
                      backend="embedded").views[0]
    assert np.allclose(v2["Z"], 3 * full["Z"])


def test_python_mask_and_metadata(two_clouds):
    a = two_clouds[0]
    full = run_pipeline([str(a)], backend="embedded").views[0]
    res = run_pipeline([str(a), _py("keep_ground")], backend="embedded")
    assert res.count == int(np.sum(full["Classification"] == 2))
    res = run_pipeline([str(a), dict(_py("meta"), tag="m")], backend="embedded")
    assert res.metadata["m"] == [{"name": "n", "value": 200, "type": "integer"}]


@pytest.mark.parametrize("function,message", [
    ("bad_false", "returned False, not True"), ("bad_length", r"shape \(3,\), expected \(200,\)"),
    ("bad_dim", "declare it with"), ("boom", "ValueError: trajectory missing")])
def test_python_contract_violations_raise(two_clouds, function, message):
    with pytest.raises(StageError, match=message):
        run_pipeline([str(two_clouds[0]), _py(function)], backend="embedded")


def test_python_dtype_cast_like_pdal_unless_strict(two_clouds, caplog):
    full = run_pipeline([str(two_clouds[0])], backend="embedded").views[0]
    v = run_pipeline([str(two_clouds[0]), _py("as_double")], backend="embedded").views[0]
    assert v["Intensity"].dtype == np.uint16
    assert np.array_equal(v["Intensity"], (full["Intensity"] * 0.5).astype(np.uint16))
    assert "casting 'Intensity' from float64 to uint16" in caplog.text
    with pytest.raises(StageError, match="'Intensity' is float64, the dimension is uint16"):
        run_pipeline([str(two_clouds[0]), _py("as_double")], backend="embedded", strict=True)
    # PDAL hands out copies, so modifying ins works there too; strict mode flags it
    v = run_pipeline([str(two_clouds[0]), _py("in_place")], backend="embedded").views[0]
    assert np.allclose(v["Z"], 2 * full["Z"])
    with pytest.raises(StageError, match="modified the input array 'Z' in place"):
        run_pipeline([str(two_clouds[0]), _py("in_place")], backend="embedded", strict=True)


def test_python_required_options(two_clouds):
    with pytest.raises(InputError, match="'module' is required"):
        run_pipeline([str(two_clouds[0]), {"type": "filters.python", "function": "f", "source": "x"}],
                     backend="embedded")
    with pytest.raises(InputError, match="script 'nowhere.py' not found"):
        run_pipeline([str(two_clouds[0]), _py("f", source=None, script="nowhere.py")], backend="embedded")


# ---------------------------------------------------------------- writers.gdal
def _grid_cloud(path):
    # 4 points in cell (0,0), 1 in cell (2,1) of a 1 m grid with origin (1000, 2000)
    xyz = np.array([[1000.2, 2000.2, 1.0], [1000.8, 2000.3, 3.0], [1000.5, 2000.7, 2.0],
                    [1000.5, 2000.5, 6.0], [1002.5, 2001.5, 10.0]])
    new_las(path, xyz, {"intensity": np.array([10, 20, 30, 40, 50], np.uint16)}, crs="EPSG:32610",
            gps_time=np.arange(5.0), point_format=6, scale=0.001)
    return path


def test_gdal_binmode_known_answer(tmp_path):
    from osgeo import gdal

    src = _grid_cloud(tmp_path / "g.las")
    out = tmp_path / "g.tif"
    run_pipeline([str(src), {"type": "writers.gdal", "filename": str(out), "resolution": 1.0, "binmode": True,
                             "output_type": "min,max,mean,count,stdev"}], backend="embedded")
    ds = gdal.Open(str(out))
    assert (ds.RasterXSize, ds.RasterYSize, ds.RasterCount) == (3, 2, 5)   # int(2.3/1)+1, int(1.3/1)+1
    assert ds.GetGeoTransform() == pytest.approx((1000.2, 1.0, 0.0, 2002.2, 0.0, -1.0))
    b = [ds.GetRasterBand(i + 1).ReadAsArray() for i in range(5)]
    # row 1 (south) col 0 has z = 1, 3, 2, 6 (the cell origin is (1000.2, 2000.2))
    zs = np.array([1.0, 3.0, 2.0, 6.0])
    assert b[0][1, 0] == 1.0 and b[1][1, 0] == 6.0 and b[2][1, 0] == pytest.approx(3.0)
    assert b[3][1, 0] == 4 and b[4][1, 0] == pytest.approx(zs.std())
    assert b[1][0, 2] == 10.0 and b[1][0, 0] == -9999.0 and b[3][0, 0] == 0
    assert ds.GetRasterBand(2).GetDescription() == "max"


def test_gdal_all_bounds_dimension_and_radius(tmp_path):
    from osgeo import gdal

    src = _grid_cloud(tmp_path / "g.las")
    out = tmp_path / "i.tif"
    run_pipeline([str(src), {"type": "writers.gdal", "filename": str(out), "resolution": 1.0, "radius": 0.5,
                             "dimension": "Intensity", "bounds": "([1000, 1003],[2000, 2002])",
                             "data_type": "float", "nodata": -1}], backend="embedded")
    ds = gdal.Open(str(out))
    assert ds.RasterCount == 6 and (ds.RasterXSize, ds.RasterYSize) == (4, 3)
    assert ds.GetGeoTransform()[0] == 1000.0 and ds.GetGeoTransform()[3] == 2003.0
    mx = ds.GetRasterBand(2).ReadAsArray()
    # cell centre (1000.5, 2000.5): within 0.5 m are the points of intensity 10,20,30,40 -> max 40
    assert mx[2, 0] == 40 and mx[1, 2] == 50 and mx[0, 0] == -1
    assert gdal.GetDataTypeName(ds.GetRasterBand(1).DataType) == "Float32"


# ---------------------------------------------------------------- scope and safety
def test_unsupported_stage_and_option_refused(two_clouds):
    with pytest.raises(InputError, match="'filters.smrf' is not supported.*install PDAL"):
        run_pipeline([str(two_clouds[0]), {"type": "filters.smrf"}], backend="embedded")
    with pytest.raises(InputError, match="option\\(s\\) frobnicate not supported"):
        run_pipeline([str(two_clouds[0]), {"type": "filters.range", "limits": "Z[0:1]", "frobnicate": 1}],
                     backend="embedded")
    with pytest.raises(InputError, match="GTiff only"):
        run_pipeline([str(two_clouds[0]), {"type": "writers.gdal", "filename": "x.png", "resolution": 1,
                                           "gdaldriver": "PNG"}], backend="embedded")


def test_failed_run_leaves_no_output(tmp_path, two_clouds):
    out = tmp_path / "never.laz"
    with pytest.raises(StageError):
        run_pipeline([str(two_clouds[0]), _py("boom"), str(out)], backend="embedded")
    assert not out.exists() and not list(tmp_path.glob(".never*"))


def test_missing_input_and_bad_json(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        run_pipeline([str(tmp_path / "none.las")], backend="embedded")
    bad = tmp_path / "bad.json"
    bad.write_text("{\"pipeline\": [")
    with pytest.raises(InputError, match="not valid JSON"):
        run_pipeline(bad, backend="embedded")
    with pytest.raises(InputError, match="root element is not a pipeline"):
        pipeline_nodes({"stages": []})
    if PDAL_REASON:
        with pytest.raises(InputError, match="backend 'pdal' asked for"):
            run_pipeline([str(tmp_path / "none.las")], backend="pdal")


# ---------------------------------------------------------------- the command line
def test_cli_run_check_and_stages(tmp_path, two_clouds, capsys):
    from lidarcal.cli import main

    pipe = tmp_path / "p.json"
    pipe.write_text(json.dumps({"pipeline": [
        {"type": "readers.las", "filename": "nothing-yet.laz", "tag": "in"},
        {"type": "filters.range", "limits": "Classification[2:2]", "tag": "ground"},
        {"type": "writers.las", "filename": "x.laz", "tag": "out"}]}))
    out = tmp_path / "ground.laz"
    rc = main(["pipeline", "run", str(pipe), "--set", f"in.filename={two_clouds[0]}",
               "--set", f"stage.out.filename={out}", "--backend", "embedded", "--json",
               "--metadata", str(tmp_path / "md.json")])
    summary = json.loads(capsys.readouterr().out)
    full = run_pipeline([str(two_clouds[0])], backend="embedded").views[0]
    assert rc == 0 and summary["backend"] == "embedded"
    assert summary["points"] == int(np.sum(full["Classification"] == 2)) and out.exists()
    assert json.loads((tmp_path / "md.json").read_text()) == {}
    assert main(["pipeline", "check", str(pipe)]) == 0
    assert "filters.range" in capsys.readouterr().out
    assert main(["pipeline", "stages"]) == 0
    assert (Path(capsys.readouterr().out.strip()) / "calibrate.py").is_file()


def test_cli_refuses_unsupported_stage(tmp_path, two_clouds, capsys):
    from lidarcal.cli import main

    pipe = tmp_path / "p.json"
    pipe.write_text(json.dumps([str(two_clouds[0]), {"type": "filters.outlier"}]))
    assert main(["pipeline", "run", str(pipe), "--backend", "embedded"]) == 2
    err = capsys.readouterr().err
    assert "lidarcal: error:" in err and "filters.outlier" in err and "install PDAL" in err


def test_bundled_pipelines_parse_and_are_supported():
    from lidarcal.pipeline.executor import check_supported

    pipes = sorted((Path(__file__).resolve().parents[1] / "pipelines").glob("*.json"))
    assert len(pipes) >= 6
    for p in pipes:
        stages = parse_pipeline(pipeline_nodes(p))
        check_supported(stages)
        assert any(s.type == "readers.las" for s in stages), p.name


def test_auto_backend_and_cancel(tmp_path, two_clouds):
    from lidarcal.errors import CancelledError
    from lidarcal.progress import Cancel

    res = run_pipeline([str(two_clouds[0])], backend="auto")
    assert res.backend == ("embedded" if PDAL_REASON else "pdal")
    token = Cancel()
    token.cancel()
    out = tmp_path / "c.laz"
    with pytest.raises(CancelledError):
        run_pipeline([str(two_clouds[0]), str(out)], backend="embedded", cancel=token)
    assert not out.exists()
    seen = []
    run_pipeline([str(two_clouds[0]), str(out)], backend="embedded", progress=lambda f, m: seen.append(f))
    assert seen[-1] == 1.0 and seen == sorted(seen)
    with pytest.raises(InputError, match="unknown backend"):
        run_pipeline([str(two_clouds[0])], backend="gdal")
