"""LAS/LAZ I/O: round trips on the real samples, extra dims, atomic writes, bad input."""
import os

import laspy
import numpy as np
import pytest

from lidarcal.errors import InputError
from lidarcal.io.atomic import atomic_path, atomic_write_json
from lidarcal.io.las import new_las, read_las, read_strips, write_las


def _same_points(a, b):
    assert a.n == b.n
    np.testing.assert_allclose(a.xyz, b.xyz, atol=1e-9)
    np.testing.assert_array_equal(a.gps_time, b.gps_time)
    for k, v in a.dims.items():
        np.testing.assert_array_equal(v, b.dims[k], err_msg=k)


@pytest.mark.parametrize("rel,ext", [("ncalm-titan/112-one-scan-cycle.laz", ".laz"),
                                     ("leeward/points.las", ".las"), ("leeward/points.las", ".laz")])
def test_real_round_trip_keeps_everything(real_data, tmp_path, rel, ext):
    src = real_data / rel
    before = src.read_bytes()
    s = read_las(src)
    out = write_las(tmp_path / f"copy{ext}", s)
    t = read_las(out)
    _same_points(s, t)
    assert src.read_bytes() == before  # input untouched
    hs, ht = s.las.header, t.las.header
    assert hs.version == ht.version and hs.point_format.id == ht.point_format.id
    np.testing.assert_array_equal(hs.scales, ht.scales)
    np.testing.assert_array_equal(hs.offsets, ht.offsets)
    assert sorted((v.user_id, v.record_id) for v in s.las.vlrs) == sorted((v.user_id, v.record_id) for v in t.las.vlrs)
    assert (s.crs is None) == (t.crs is None)
    if s.crs is not None:
        assert s.crs.equals(t.crs)
    assert s.time_system == t.time_system == "week"
    assert list(os.listdir(tmp_path)) == [out.name]  # no temporary left behind


def test_titan_extra_dims_and_new_extra_dims(real_data, tmp_path):
    s = read_las(real_data / "ncalm-titan/112-one-scan-cycle.laz")
    assert {"NormalX", "NormalY", "NormalZ"} <= set(s.dims)
    extra = {"corr_z": np.linspace(-1, 1, s.n).astype(np.float32), "flag": np.arange(s.n, dtype=np.uint8)}
    xyz = s.xyz + [0.5, -0.25, 0.125]
    t = read_las(write_las(tmp_path / "x.laz", s, xyz=xyz, extra_dims=extra))
    np.testing.assert_allclose(t.xyz, xyz, atol=0.006)  # scale 0.01
    np.testing.assert_array_equal(t.dims["corr_z"], extra["corr_z"])
    assert t.dims["corr_z"].dtype == np.float32 and t.dims["flag"].dtype == np.uint8
    np.testing.assert_array_equal(t.dims["NormalX"], s.dims["NormalX"])


def test_scan_angle_degrees_both_formats(real_data, tmp_path):
    s = read_las(real_data / "leeward/points.las")
    np.testing.assert_array_equal(s.scan_angle_deg, s.las.scan_angle_rank.astype(float))
    p = new_las(tmp_path / "n.laz", s.xyz, {"scan_angle": s.scan_angle_deg + 0.3, "intensity": s.dims["intensity"]},
                crs="EPSG:32611", gps_time=s.gps_time, gps_time_type="week", point_format=6)
    t = read_las(p)
    np.testing.assert_allclose(t.scan_angle_deg, s.scan_angle_deg + 0.3, atol=0.0031)
    assert t.time_system == "week" and t.crs.to_epsg() == 32611


def test_split_by_point_source(tmp_path):
    xyz = np.random.default_rng(0).uniform(0, 100, (300, 3))
    psid = np.repeat([3, 1, 2], 100).astype(np.uint16)
    p = new_las(tmp_path / "m.laz", xyz, {"point_source_id": psid}, crs="EPSG:32610", gps_time=np.arange(300.0))
    strips = read_strips([p])
    assert [s.name for s in strips] == ["m#1", "m#2", "m#3"]
    assert all(s.n == 100 for s in strips)
    np.testing.assert_allclose(strips[0].xyz, xyz[100:200], atol=6e-4)
    out = write_las(tmp_path / "one.laz", strips[2])
    assert read_las(out).n == 100


@pytest.mark.parametrize("content", [b"", b"LASF" + b"\0" * 50, b"not a las file at all" * 20])
def test_bad_files_give_one_clear_error(tmp_path, content):
    bad = tmp_path / "bad.las"
    bad.write_bytes(content)
    with pytest.raises(InputError) as ei:
        read_las(bad)
    msg = str(ei.value)
    assert "bad.las" in msg and "\n" not in msg


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_las(tmp_path / "nope.laz")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    atomic_write_json(target, {"a": np.float64(1.5), "b": np.arange(3)})
    assert target.read_text().startswith("{")
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_failed_las_write_keeps_old_file(tmp_path, real_data):
    s = read_las(real_data / "leeward/points.las")
    target = tmp_path / "o.las"
    target.write_bytes(b"old")
    with pytest.raises(InputError):
        write_las(target, s, dims={"intensity": np.zeros(3)})
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["o.las"]


def test_write_las_moves_the_offset_when_coordinates_would_overflow(tmp_path):
    """Corrected coordinates thousands of km from the template's offset: the offset moves and
    every coordinate is written to within half the scale (laspy's point record keeps its own
    offsets; writing with the old ones put the points 2,147 km off)."""
    n = 1000
    xyz = np.column_stack([np.linspace(500000, 500100, n), np.linspace(4e6, 4e6 + 100, n),
                           np.linspace(100, 120, n)])
    src = read_las(new_las(tmp_path / "a.laz", xyz, gps_time=np.linspace(0, 10, n)))
    moved = xyz + np.array([2_500_000.0, 11_000.0, 0.0])
    back = read_las(write_las(tmp_path / "b.laz", src, xyz=moved))
    assert np.abs(back.xyz - moved).max() <= 0.5 * 0.001 + 1e-9
    assert np.array_equal(back.gps_time, src.gps_time)
