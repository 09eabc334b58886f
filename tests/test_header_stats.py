"""lidarcal.io.header_stats: the header statistics of a chunked write, laspy's numbers faster."""
from __future__ import annotations

import copy

import laspy
import numpy as np
import pytest

from lidarcal.io import header_stats
from lidarcal.io.chunked import ChunkWriter, open_chunks


def _records(header, rng, n=5000, chunks=4):
    out = []
    for k in range(chunks):
        r = laspy.ScaleAwarePointRecord.zeros(n, header=header)
        for name in "XYZ":
            r.array[name] = rng.integers(-2**31, 2**31 - 1, n, dtype=np.int64).astype(np.int32)
        r.return_number = rng.integers(0, 8, n)
        if "gps_time" in r.array.dtype.names:
            r.gps_time = rng.normal(3e8, 100.0, n)
        r["extra"] = rng.normal(0, 1, n).astype(np.float32)
        out.append(r)
    return out


@pytest.mark.parametrize("fmt,version", [(6, "1.4"), (7, "1.4"), (0, "1.2"), (1, "1.2"), (3, "1.3")])
def test_grow_equals_laspys_on_random_chunks(fmt, version):
    rng = np.random.default_rng(fmt)
    h = laspy.LasHeader(point_format=fmt, version=version)
    h.add_extra_dims([laspy.ExtraBytesParams("extra", np.float32)])
    h.scales, h.offsets = np.array([0.001, 0.002, 0.0005]), np.array([4.0e5, 5.4e6, -10.0])
    h.partial_reset()
    theirs, ours = copy.deepcopy(h), copy.deepcopy(h)
    for r in _records(h, rng):
        theirs.grow(r)
        header_stats.grow(ours, r)
    assert header_stats._stats(ours) == header_stats._stats(theirs)
    assert ours.point_count == 4 * 5000
    if fmt >= 6:       # return numbers up to 7 counted, 0 skipped
        assert ours.number_of_points_by_return[:7].sum() < ours.point_count


def test_grow_equals_laspys_with_nan_times_and_one_return_number():
    h = laspy.LasHeader(point_format=6, version="1.4")
    h.add_extra_dims([laspy.ExtraBytesParams("extra", np.float32)])
    h.partial_reset()
    rng = np.random.default_rng(3)
    recs = _records(h, rng, n=300, chunks=3)
    recs[1].gps_time[7] = np.nan
    for r in recs:
        r.return_number = np.full(len(r), 2)
    theirs, ours = copy.deepcopy(h), copy.deepcopy(h)
    for r in recs:
        theirs.grow(r)
        header_stats.grow(ours, r)
    assert header_stats._stats(ours) == header_stats._stats(theirs)


def test_install_is_per_header_and_probed():
    h = laspy.LasHeader(point_format=6, version="1.4")
    other = laspy.LasHeader(point_format=6, version="1.4")
    assert header_stats._agrees()           # the installed laspy grows as this module does
    assert header_stats.install(h)
    assert h.grow.__func__ is header_stats.grow
    assert "grow" not in vars(other)        # the class is not changed


def test_chunked_copy_of_real_samples_has_laspys_header(real_data, tmp_path):
    """A chunked copy (grow installed) has the header bytes of laspy's own chunked write."""
    for src in (real_data / "leeward" / "points.las", real_data / "ncalm-titan" / "112-one-scan-cycle.laz"):
        outs = []
        for fast in (True, False):
            out = tmp_path / f"{fast}{src.suffix}"
            saved = header_stats._AGREES
            header_stats._AGREES = None if fast else False
            try:
                with open_chunks(src) as s, ChunkWriter(out, s, {"flag": "u1"}) as w:
                    for c in s.chunks(7_000):
                        w.write(c, extra={"flag": np.ones(c.n, np.uint8)})
            finally:
                header_stats._AGREES = saved
            outs.append(out.read_bytes())
        assert outs[0] == outs[1], src.name
        with laspy.open(tmp_path / f"True{src.suffix}") as r, laspy.open(src) as s0:
            assert r.header.point_count == s0.header.point_count
            assert np.allclose(r.header.mins, s0.header.mins) and np.allclose(r.header.maxs, s0.header.maxs)
