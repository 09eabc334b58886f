"""The embedded executor's readers.las -> writers.las (``forward: all``, ``extra_dims: all``)
against real PDAL 2.8.4 on a corpus of LAS variants built here with laspy's writer: LAS 1.0-1.4,
point formats 0-10, extra bytes (scalar, scaled, array types, undescribed "unregistered"
bytes, in 1.4 and in older files), user VLRs and EVLRs (small and > 64 KiB), waveform packet
fields (formats 4, 5, 9, 10), and COPC input (written by PDAL's writers.copc: laspy and lazrs
cannot write COPC).

Every dimension of both outputs is compared (the bytes laspy reads), and the headers
(version, format, scales, offsets, global encoding, forwarded VLRs). What PDAL itself drops
(extra bytes of LAS 1.0-1.3 files, unregistered bytes) the embedded executor drops too; what
PDAL cannot read (formats 4, 5, 9, 10) the embedded executor reads and preserves field by
field, and the test shows PDAL's refusal.
"""
from __future__ import annotations

import struct

import numpy as np
import pytest

from lidarcal.pipeline import run_pipeline
from lidarcal.pipeline.real_pdal import pdal_unavailable_reason

PDAL_REASON = pdal_unavailable_reason()
needs_pdal = pytest.mark.skipif(bool(PDAL_REASON), reason=f"real PDAL not available: {PDAL_REASON}")
N = 60
WAVEFORM = {4, 5, 9, 10}
#: (name, version, point format, extra bytes, vlrs/evlrs, unregistered)
EB_ALL = (("u2", "u2", None), ("f4", "f4", None), ("sc", "i4", (0.01, 5.0)), ("arr3", "3f8", None),
          ("pair", "2i2", None))
VARIANTS = [
    ("1.0-f0", "1.0", 0, (), False, False), ("1.0-f1", "1.0", 1, (), False, False),
    ("1.1-f1", "1.1", 1, (), True, False),
    ("1.2-f0", "1.2", 0, (), False, False), ("1.2-f2", "1.2", 2, (), False, False),
    ("1.2-f3-eb", "1.2", 3, EB_ALL[:2], True, False),
    ("1.3-f3", "1.3", 3, (), False, False), ("1.3-f4-wave", "1.3", 4, (), False, False),
    ("1.3-f5-wave", "1.3", 5, (), False, False),
] + [(f"1.4-f{f}", "1.4", f, (), False, False) for f in range(0, 11)] + [
    ("1.4-f6-eb", "1.4", 6, EB_ALL, True, False), ("1.4-f3-eb", "1.4", 3, EB_ALL, False, False),
    ("1.4-f8-eb-evlr", "1.4", 8, EB_ALL[:3], "large", False),
    ("1.4-f10-wave-eb", "1.4", 10, EB_ALL[3:], True, False),
    ("1.4-f6-unregistered", "1.4", 6, EB_ALL[:1], False, True),
    ("1.4-f1-unregistered", "1.4", 1, EB_ALL[:1], False, True),
    ("1.4-f7-eb-registry-names", "1.4", 7, (("Time", "u8", None), ("nx", "f8", None), ("height", "f4", None)),
     False, False),
]
#: extra-bytes names PDAL's dimension registry renames (alternate names, any case)
RENAMED = {"Time": "OffsetTime", "nx": "NormalX"}
IDS = [v[0] for v in VARIANTS]


def _build(path, version, fmt, extra, vlrs, unregistered, seed):
    """One LAS file with random values in every field (finite floats, valid scan angles)."""
    import laspy

    rng = np.random.default_rng(seed)
    write_version = "1.1" if version == "1.0" else version
    header = laspy.LasHeader(point_format=fmt, version=write_version)
    header.scales = np.array([0.01, 0.001, 0.0025])
    header.offsets = np.array([1000.0, -2000.0, 10.0])
    header.system_identifier = "corpus"
    header.generating_software = "laspy writer"
    header.add_extra_dims([laspy.ExtraBytesParams(name, typ, scales=None if so is None else [so[0]],
                                                  offsets=None if so is None else [so[1]])
                           for name, typ, so in extra])
    if vlrs:
        header.vlrs.append(laspy.VLR(user_id="corpus", record_id=42, description="a user VLR",
                                     record_data=bytes(rng.integers(0, 256, 300, dtype=np.uint8))))
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(N, header=header)
    arr = las.points.array
    arr.view(np.uint8)[:] = rng.integers(0, 256, arr.nbytes, dtype=np.uint8)   # every bit random
    names = set(las.point_format.dimension_names)
    for f in ("gps_time",):
        if f in names:
            las[f] = np.sort(rng.uniform(1e8, 4e8, N))
    for f in ("return_point_wave_location", "x_t", "y_t", "z_t"):
        if f in names:
            las[f] = rng.normal(size=N).astype(np.float32)
    if "scan_angle" in names:
        las["scan_angle"] = rng.integers(-30000, 30001, N).astype(np.int16)
    for name, typ, so in extra:
        if typ.endswith("f4") or typ.endswith("f8"):
            las[name] = rng.normal(size=las[name].shape)
        elif so is not None:
            las[name] = so[1] + so[0] * rng.integers(-10000, 10000, N)
    if vlrs == "large" or (vlrs and version == "1.4"):
        from laspy.vlrs.vlrlist import VLRList

        evs = [laspy.VLR(user_id="corpus", record_id=43, description="small EVLR", record_data=b"EVLR" * 20)]
        if vlrs == "large":
            evs.append(laspy.VLR(user_id="corpus", record_id=44, description="large EVLR",
                                 record_data=bytes(rng.integers(0, 256, 70000, dtype=np.uint8))))
        las.evlrs = VLRList(evs)
    las.write(str(path))
    if unregistered or version == "1.0":
        data = bytearray(path.read_bytes())
        if version == "1.0":
            data[25] = 0
        if unregistered:          # the extra-bytes VLR becomes an unknown record: the bytes stay
            i = data.find(b"LASF_Spec\0")
            assert struct.unpack("<H", data[i + 16:i + 18])[0] == 4
            data[i + 16:i + 18] = struct.pack("<H", 9999)
        path.write_bytes(bytes(data))
    return path


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    d = tmp_path_factory.mktemp("las-variants")
    return {v[0]: _build(d / f"{v[0]}.las", *v[1:], seed=i) for i, v in enumerate(VARIANTS)}


def _round_trip(src, out, backend):
    return run_pipeline([str(src), {"type": "writers.las", "filename": str(out), "forward": "all",
                                    "extra_dims": "all"}], backend=backend)


def _read(path):
    """laspy for every version (LAS 1.0 read with the 1.1 layout)."""
    import io

    import laspy

    data = bytearray(path.read_bytes())
    version = (data[24], data[25])
    if version == (1, 0):
        data[25] = 1
    return laspy.read(io.BytesIO(bytes(data))), version


def _dims(las):
    return {name: np.ascontiguousarray(las.points.array[name]) for name in las.points.array.dtype.names}


def _user_vlrs(las):
    skip = ("LASF_Spec", "LASF_Projection", "liblas")
    return sorted((v.user_id, v.record_id, bytes(v.record_data)) for v in
                  list(las.header.vlrs) + list(las.evlrs or []) if v.user_id not in skip)


def _expected_names(name, version, extra, unregistered):
    """The extra-bytes dimensions PDAL keeps: described ones of LAS 1.4, arrays split."""
    if version != "1.4" or unregistered:
        return {}
    out = {}
    for n, typ, _ in extra:
        count = int(typ[:-2]) if typ[:-2].isdigit() else 1
        pdal = RENAMED.get(n, n)
        out.update({f"{pdal}{i}": (n, i) for i in range(count)} if count > 1 else {pdal: (n, None)})
    return out


@pytest.mark.parametrize("variant", VARIANTS, ids=IDS)
def test_embedded_round_trip_keeps_what_pdal_keeps(corpus, tmp_path, variant):
    """Against the input: every standard field bit for bit (waveform fields too), the header
    forwarded, extra bytes as PDAL 2.8 reads them, user VLRs and EVLRs forwarded."""
    name, version, fmt, extra, vlrs, unregistered = variant
    src, out = corpus[name], tmp_path / "out.las"
    res = _round_trip(src, out, "embedded")
    assert res.count == N
    a, va = _read(src)
    b, vb = _read(out)
    assert vb == ((1, 4) if version == "1.0" else va)       # PDAL writes no LAS 1.0: 1.4 instead
    assert b.header.point_format.id == fmt
    assert np.array_equal(b.header.scales, a.header.scales) and np.array_equal(b.header.offsets, a.header.offsets)
    # forwarded; PDAL sets the WKT bit of every LAS 1.4 file it writes
    assert b.header.global_encoding.value == a.header.global_encoding.value | (16 if vb == (1, 4) else 0)
    assert b.header.system_identifier == "corpus"
    da, db = _dims(a), _dims(b)
    eb = set(a.point_format.extra_dimension_names)
    for key in da:                            # every raw field of the record, bit fields included
        if key not in eb:
            assert da[key].tobytes() == db[key].tobytes(), key
    want = _expected_names(name, version, extra, unregistered)
    assert set(b.point_format.extra_dimension_names) == set(want)
    for out_name, (in_name, i) in want.items():
        col = np.asarray(a[in_name]) if i is None else np.asarray(a[in_name])[:, i]
        assert np.array_equal(np.asarray(b[out_name]), col), out_name
    if vlrs:
        assert _user_vlrs(b) == _user_vlrs(a)
        if vlrs == "large":
            assert any(v.record_id == 44 for v in b.evlrs)        # > 64 KiB: stays an EVLR


@needs_pdal
@pytest.mark.parametrize("variant", VARIANTS, ids=IDS)
def test_embedded_round_trip_equals_pdal(corpus, tmp_path, variant):
    """Both runners on the same file write the same points: every dimension byte for byte, the
    same header values and forwarded VLRs; where PDAL refuses the file (waveform formats), it
    says so and the embedded executor keeps every field."""
    name, version, fmt, extra, vlrs, unregistered = variant
    src = corpus[name]
    emb = _round_trip(src, tmp_path / "emb.las", "embedded")
    if fmt in WAVEFORM:
        with pytest.raises(RuntimeError, match=f"Unsupported LAS input point format: {fmt}"):
            _round_trip(src, tmp_path / "pdal.las", "pdal")
        a, _ = _read(src)
        b, _ = _read(tmp_path / "emb.las")
        for f in ("wavepacket_index", "wavepacket_offset", "wavepacket_size", "return_point_wave_location",
                  "x_t", "y_t", "z_t"):
            assert np.asarray(b[f]).tobytes() == np.asarray(a[f]).tobytes(), f
        return
    real = _round_trip(src, tmp_path / "pdal.las", "pdal")
    assert real.count == emb.count == N
    assert set(real.views[0]) == set(emb.views[0])                     # the same dimensions ...
    for k, v in real.views[0].items():
        assert v.dtype == emb.views[0][k].dtype, k                      # ... of the same types ...
        assert v.tobytes() == np.ascontiguousarray(emb.views[0][k]).tobytes(), k   # ... and values
    p, vp = _read(tmp_path / "pdal.las")
    e, ve = _read(tmp_path / "emb.las")
    assert ve == vp and e.header.point_format.id == p.header.point_format.id
    assert np.array_equal(e.header.scales, p.header.scales) and np.array_equal(e.header.offsets, p.header.offsets)
    assert e.header.global_encoding.value == p.header.global_encoding.value
    dp, de = _dims(p), _dims(e)
    if fmt == 8:
        # PDAL 2.8.4 writes format 8's NIR twice: in the record and again as an extra-bytes
        # dimension 'Infrared' (extra_dims all); the embedded executor writes it once
        assert dp.pop("Infrared").tobytes() == dp["nir"].tobytes()
    assert list(de) == list(dp)
    for k in dp:
        assert dp[k].tobytes() == de[k].tobytes(), k
    assert [(d.name, d.dtype) for d in e.point_format.extra_dimensions] == \
        [(d.name, d.dtype) for d in p.point_format.extra_dimensions if not (fmt == 8 and d.name == "Infrared")]
    assert _user_vlrs(e) == _user_vlrs(p)


@needs_pdal
def test_copc_input_round_trip_equals_pdal(corpus, tmp_path):
    """COPC input (written by PDAL's writers.copc): both runners read it as the LAZ it is."""
    src = tmp_path / "in.copc.laz"
    run_pipeline([str(corpus["1.4-f6-eb"]), {"type": "writers.copc", "filename": str(src), "forward": "all",
                                             "extra_dims": "all"}], backend="pdal")
    import laspy

    assert any(v.user_id == "copc" for v in laspy.read(str(src)).header.vlrs)
    emb = _round_trip(src, tmp_path / "emb.laz", "embedded")
    real = _round_trip(src, tmp_path / "pdal.laz", "pdal")
    assert set(real.views[0]) == set(emb.views[0]) and real.count == emb.count == N
    e, p = laspy.read(str(tmp_path / "emb.laz")), laspy.read(str(tmp_path / "pdal.laz"))
    assert list(e.points.array.dtype.names) == list(p.points.array.dtype.names)
    for k in p.points.array.dtype.names:
        # COPC reorders the points (octree): compare after the same stable order
        order_e = np.lexsort((e.points.array["Z"], e.points.array["Y"], e.points.array["X"]))
        order_p = np.lexsort((p.points.array["Z"], p.points.array["Y"], p.points.array["X"]))
        assert np.array_equal(e.points.array[k][order_e], p.points.array[k][order_p]), k
    assert not any(v.user_id == "copc" for v in e.header.vlrs)          # not forwarded, as PDAL


@needs_pdal
@pytest.mark.parametrize("name", ["leeward/points.las", "ncalm-titan/112-one-scan-cycle.laz"])
def test_real_samples_round_trip_equals_pdal(real_data, tmp_path, name):
    """The real samples (LAS 1.2 format 3; LAS 1.4 format 6 with extra bytes): both runners
    hand the same dimensions and write the same records."""
    import laspy

    src = real_data / name
    ext = src.suffix
    emb = _round_trip(src, tmp_path / f"emb{ext}", "embedded")
    real = _round_trip(src, tmp_path / f"pdal{ext}", "pdal")
    assert set(real.views[0]) == set(emb.views[0]) and real.count == emb.count
    for k, v in real.views[0].items():
        assert v.dtype == emb.views[0][k].dtype and v.tobytes() == np.ascontiguousarray(emb.views[0][k]).tobytes(), k
    e, p = laspy.read(str(tmp_path / f"emb{ext}")), laspy.read(str(tmp_path / f"pdal{ext}"))
    assert e.header.version == p.header.version and e.header.point_format.id == p.header.point_format.id
    assert np.array_equal(e.header.scales, p.header.scales) and np.array_equal(e.header.offsets, p.header.offsets)
    assert list(e.points.array.dtype.names) == list(p.points.array.dtype.names)
    for k in p.points.array.dtype.names:
        assert np.asarray(e.points.array[k]).tobytes() == np.asarray(p.points.array[k]).tobytes(), k


@pytest.mark.parametrize("backend", ["embedded", pytest.param("pdal", marks=needs_pdal)])
def test_extra_dims_all_keeps_what_the_output_format_cannot_hold(tmp_path, backend):
    """Format 7 in, format 1 out with extra_dims all: ScanChannel and the colours become extra
    bytes (PDAL 2.8.4's rule), with their values; values format 1 cannot hold are refused."""
    import laspy

    from lidarcal.errors import InputError

    rng = np.random.default_rng(5)
    las = laspy.LasData(laspy.LasHeader(point_format=7, version="1.4"))
    las.x, las.y, las.z = rng.uniform(0, 100, (3, N))
    las.return_number = rng.integers(1, 6, N)
    las.number_of_returns = np.maximum(las.return_number, 5)
    las.scan_angle = np.round(rng.uniform(-30, 30, N) / 0.006)
    las.scanner_channel = rng.integers(0, 4, N)
    las.red, las.green, las.blue = rng.integers(0, 65536, (3, N))
    las.gps_time = rng.uniform(0, 1e5, N)
    src, out = tmp_path / "f7.las", tmp_path / "f1.las"
    las.write(str(src))
    run_pipeline([str(src), {"type": "writers.las", "filename": str(out), "dataformat_id": 1, "extra_dims": "all",
                             "forward": "scale,offset"}], backend=backend)
    a, b = laspy.read(str(src)), laspy.read(str(out))
    assert b.point_format.id == 1
    assert list(b.point_format.extra_dimension_names) == ["ScanChannel", "Red", "Green", "Blue"]
    for new, old in (("ScanChannel", "scanner_channel"), ("Red", "red"), ("Green", "green"), ("Blue", "blue")):
        assert np.array_equal(np.asarray(b[new]), np.asarray(a[old])), new
    assert np.array_equal(np.asarray(b.X), np.asarray(a.X))
    assert np.array_equal(np.asarray(b.scan_angle_rank), np.round(np.asarray(a.scan_angle) * 0.006))
    las.scan_angle = np.full(N, 150.0 / 0.006)              # 150 degrees: no int8 scan angle rank
    las.write(str(src))
    with pytest.raises((InputError, RuntimeError), match="ScanAngleRank"):
        run_pipeline([str(src), {"type": "writers.las", "filename": str(out), "dataformat_id": 1}], backend=backend)
