"""readers.las and writers.las of the embedded executor (laspy + lazrs).

Semantics follow PDAL's LAS driver: dimensions in PDAL names and types
(:mod:`lidarcal.pipeline.dims`), ``ScanAngleRank`` in degrees (float) for every point format,
extra bytes as dimensions of their own name; a writer writes all its input views into one file
(or one file per view when the filename contains ``#``), LAZ when the extension is ``.laz``.

writers.las defaults are PDAL's: point format 3, LAS 1.4 (``minor_version`` 4), scale 0.01,
offset 0, global encoding 0 (the WKT bit set in LAS 1.4). ``forward`` (``all``, or a comma list
of ``header``, ``scale``, ``offset``, ``vlr``, ``major_version``, ``minor_version``,
``dataformat_id``, ``global_encoding``, ``filesource_id``, ``system_id``, ``software_id``)
copies those values from the input file headers when all inputs agree on them (an explicit
option wins over a forwarded value); ``vlr`` (in ``all``) copies the user VLRs and EVLRs.
``scale_x``/``offset_x`` (and y, z) may be numbers or ``auto`` (offset: PDAL's mid-range).
The LAS variants and what PDAL 2.8.4 does with each are in docs/pdal.md (tests:
tests/test_las_variants.py).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_path
from . import dims as D
from .view import PointView, merge_views

log = logging.getLogger(__name__)

READER_OPTIONS = {"filename", "spatialreference", "override_srs", "default_srs", "count",
                  "extra_dims", "use_eb_vlr", "nosrs", "user_data"}
WRITER_OPTIONS = {"filename", "forward", "extra_dims", "compression", "minor_version",
                  "major_version", "dataformat_id", "a_srs", "software_id", "system_id",
                  "filesource_id", "global_encoding", "scale_x", "scale_y", "scale_z",
                  "offset_x", "offset_y", "offset_z", "creation_doy", "creation_year",
                  "user_data"}
FORWARDABLE = ("major_version", "minor_version", "dataformat_id", "global_encoding",
               "filesource_id", "system_id", "software_id", "scale_x", "scale_y", "scale_z",
               "offset_x", "offset_y", "offset_z")


def _srs_option(value) -> str:
    if not value:
        return ""
    import pyproj
    try:
        return pyproj.CRS.from_user_input(value).to_wkt()
    except pyproj.exceptions.CRSError as exc:
        raise InputError(f"spatial reference '{value}' is not understood ({exc}); give EPSG:nnnn or WKT") from None


def read_las_view(options: dict) -> PointView:
    """readers.las: one file -> one point view."""
    import laspy

    path = Path(options["filename"])
    if not path.is_file():
        what = "matches no file" if any(c in str(path) for c in "*?[") else "does not exist"
        raise InputError(f"readers.las: file '{path}' {what}; check the filename (or override it: "
                         "lidarcal pipeline run --set readers.las.filename=... / pdal pipeline "
                         "--readers.las.filename=...)")
    if options.get("extra_dims") not in (None, ""):
        raise InputError("readers.las: the 'extra_dims' option (reading undescribed extra bytes) is not "
                         "supported by the embedded executor; install PDAL")
    las, minor = _read_las(path)
    fmt = las.point_format
    arrays = {"X": np.asarray(las.x, dtype=np.float64), "Y": np.asarray(las.y, dtype=np.float64),
              "Z": np.asarray(las.z, dtype=np.float64)}
    for lname in fmt.standard_dimension_names:
        if lname in D.LASPY_TO_PDAL:
            pname = D.LASPY_TO_PDAL[lname]
            arrays[pname] = np.asarray(las[lname]).astype(D.PDAL_TYPES[pname])
        elif lname == "scan_angle":          # formats 6-10: int16 in 0.006 degree
            arrays["ScanAngleRank"] = (np.asarray(las[lname], np.float64) * D.SCAN_ANGLE_UNIT_NEW).astype(np.float32)
        elif lname == "scan_angle_rank":
            arrays["ScanAngleRank"] = np.asarray(las[lname]).astype(np.float32)
    if fmt.id < 6 and "Classification" in arrays:
        # PDAL 2.8: formats 0-5 carry the overlap flag as class 12 (LAS 1.4 R15 Table 17):
        # read as Overlap = 1 with Classification 0, written back as class 12
        overlap = arrays["Classification"] == 12
        arrays["Classification"] = np.where(overlap, 0, arrays["Classification"]).astype(np.uint8)
        arrays["Overlap"] = overlap.astype(np.uint8)
    # extra bytes as PDAL 2.8's LasReader: described ones only in LAS 1.4 files (1.0-1.3: with
    # use_eb_vlr), scaled ones as double (scale and offset applied), an array type as one
    # dimension per element named name0, name1, ...; undescribed ("unregistered") bytes dropped
    # undocumented ones (data type 0) dropped too; a name PDAL's dimension registry knows
    # (ignoring case, alternate names included) takes the registered name
    use_eb = minor >= 4 or _as_bool(options.get("use_eb_vlr"))
    untyped = _untyped_extra_bytes(las)
    for dim in fmt.extra_dimensions:
        if not use_eb or getattr(dim, "description", "") == "Un-registered ExtraBytes" or dim.name in untyped:
            continue
        arr = np.array(las[dim.name])
        name = D.pdal_name(dim.name)
        if arr.ndim == 2:
            for i in range(arr.shape[1]):
                arrays[f"{name}{i}"] = np.ascontiguousarray(arr[:, i])
        else:
            arrays[name] = arr
    if options.get("count") not in (None, ""):
        k = int(options["count"])
        arrays = {k2: v[:k] for k2, v in arrays.items()}
    srs = ""
    if options.get("override_srs") or options.get("spatialreference"):
        srs = _srs_option(options.get("override_srs") or options.get("spatialreference"))
    else:
        try:
            crs = las.header.parse_crs()
        except Exception:  # unreadable CRS VLR: PDAL warns and goes on
            crs = None
            log.warning("readers.las: the CRS of %s cannot be read; no spatial reference", path)
        srs = crs.to_wkt() if crs is not None else _srs_option(options.get("default_srs"))
    h = las.header
    header = {
        "major_version": int(h.version.major), "minor_version": int(minor),
        "dataformat_id": int(fmt.id), "global_encoding": int(h.global_encoding.value),
        "filesource_id": int(h.file_source_id), "system_id": str(h.system_identifier),
        "software_id": str(h.generating_software),
        "scale_x": float(h.scales[0]), "scale_y": float(h.scales[1]), "scale_z": float(h.scales[2]),
        "offset_x": float(h.offsets[0]), "offset_y": float(h.offsets[1]), "offset_z": float(h.offsets[2]),
        "source": str(path),
        "vlrs": _forwardable_vlrs(las),
    }
    return PointView(arrays, srs, header)


#: VLRs PDAL's writers.las never forwards: it writes its own spatial reference and extra-bytes
#: description, and the LAZ / COPC / other LASF_Spec records describe the input file itself
_NOT_FORWARDED = ("LASF_Spec", "LASF_Projection", "liblas", "laszip encoded", "copc")


def _forwardable_vlrs(las) -> tuple:
    out = []
    for v in list(las.header.vlrs) + list(getattr(las, "evlrs", None) or []):
        if str(v.user_id).strip("\0") in _NOT_FORWARDED:
            continue
        data = getattr(v, "record_data", None)
        if data is None:
            data = v.record_data_bytes()
        out.append((str(v.user_id), int(v.record_id), str(v.description), bytes(data)))
    return tuple(out)


def _untyped_extra_bytes(las) -> set:
    """Names of the extra bytes described with data type 0 ("undocumented extra bytes")."""
    out = set()
    for v in las.header.vlrs:
        for st in getattr(v, "extra_bytes_structs", ()) or ():
            if int(st.data_type) == 0:
                out.add(bytes(st.name).rstrip(b"\0").decode("ascii", "replace"))
    return out


def _as_bool(v) -> bool:
    if isinstance(v, str):
        return v.strip().lower() in ("1", "true", "yes", "on")
    return bool(v)


def _read_las(path: Path):
    """(LasData, minor version). LAS 1.0 (which laspy does not read) has the 1.1 layout: it is
    read as 1.1 from memory and reported as 1.0."""
    import io

    import laspy

    try:
        las = laspy.read(str(path))
        return las, int(las.header.version.minor)
    except Exception as exc:  # laspy raises many types on corrupt files
        raw = path.read_bytes()
        if raw[:4] == b"LASF" and raw[24:26] == b"\x01\x00":
            try:
                patched = bytearray(raw)
                patched[25] = 1
                return laspy.read(io.BytesIO(bytes(patched))), 0
            except Exception:
                pass
        raise InputError(f"readers.las: cannot read '{path}' as LAS/LAZ ({exc}); check the file") from None


def _auto_scale(lo, hi) -> float:
    span = max(abs(lo), abs(hi), 1e-9)
    # smallest power of ten that keeps span / scale inside int32 with a factor 2 margin
    return float(10.0 ** np.ceil(np.log10(span / 2.0 ** 30)))


def write_las_views(views: list, options: dict) -> list:
    """writers.las: write the views (merged, or one file per view with '#'); return them."""
    filename = str(options.get("filename", ""))
    if not filename:
        raise InputError("writers.las: no 'filename'; give the output .las/.laz path")
    # as PDAL's LasWriter: a header value is forwarded only when every input view agrees on
    # it, also when '#' writes one file per view
    common = _common_header(views)
    if "#" in filename:
        for i, v in enumerate(views, start=1):
            _write_one(v, dict(options, filename=filename.replace("#", str(i))), common)
    else:
        _write_one(merge_views(views) if len(views) != 1 else views[0], options, common)
    return views


def _common_header(views: list) -> dict:
    """The header facts every view agrees on (what ``forward`` may copy)."""
    if not views:
        return {}
    header = dict(views[0].header)
    for v in views[1:]:
        for k in list(header):
            if v.header.get(k) != header[k]:
                del header[k]
    return header


def _forward_set(value) -> set:
    if not value:
        return set()
    items = {s.strip() for s in str(value).split(",") if s.strip()}
    out = set()
    for it in items:
        if it == "all":
            out |= set(FORWARDABLE) | {"vlr"}
        elif it == "vlr":
            out.add("vlr")
        elif it == "header":
            out |= {"major_version", "minor_version", "dataformat_id", "global_encoding",
                    "filesource_id", "system_id", "software_id"}
        elif it == "scale":
            out |= {"scale_x", "scale_y", "scale_z"}
        elif it == "offset":
            out |= {"offset_x", "offset_y", "offset_z"}
        elif it in FORWARDABLE:
            out.add(it)
        else:
            raise InputError(f"writers.las: unknown forward item '{it}'; use all, header, scale, offset, vlr or a header field")
    return out


def _write_one(view: PointView, options: dict, common=None) -> None:
    import laspy
    import pyproj

    path = Path(options["filename"])
    fwd = _forward_set(options.get("forward"))
    common = view.header if common is None else common

    def pick(name, default):
        if options.get(name) not in (None, ""):
            return options[name]
        if name in fwd and name in common:
            return common[name]
        return default

    fmt_id = int(pick("dataformat_id", 3))
    minor = int(pick("minor_version", 4))
    if minor < 1 and options.get("minor_version") in (None, ""):
        minor = 4                         # PDAL does not write LAS 1.0: a forwarded 1.0 becomes 1.4
    if minor < 1:
        raise InputError("writers.las: minor_version must be 1 to 4 (PDAL does not write LAS 1.0)")
    if fmt_id >= 6 and minor < 4:
        raise InputError(f"writers.las: point format {fmt_id} needs LAS 1.4; set minor_version=4")
    header = laspy.LasHeader(point_format=fmt_id, version=f"1.{minor}")
    n = view.n
    xyz = {a: view.arrays.get(a, np.zeros(n)) for a in "XYZ"}
    scales, offsets = [], []
    for a in "xyz":
        arr = xyz[a.upper()]
        lo, hi = (float(arr.min()), float(arr.max())) if n else (0.0, 0.0)
        off = pick(f"offset_{a}", 0.0)
        off = (lo + hi) / 2.0 if str(off) == "auto" else float(off)     # PDAL: the mid-range
        sc = pick(f"scale_{a}", 0.01)
        sc = _auto_scale(lo - off, hi - off) if str(sc) == "auto" else float(sc)
        if sc <= 0:
            raise InputError(f"writers.las: scale_{a} must be positive, got {sc}")
        if n and max(abs(lo - off), abs(hi - off)) / sc >= 2 ** 31 - 1:
            raise InputError(f"writers.las: {a.upper()} values do not fit the LAS integers with "
                             f"scale {sc} and offset {off}; set scale_{a}=auto and offset_{a}=auto")
        scales.append(sc)
        offsets.append(off)
    header.scales = np.array(scales)
    header.offsets = np.array(offsets)
    # PDAL writes the spatial reference of LAS 1.4 files as WKT and always sets the WKT bit
    header.global_encoding.value = int(pick("global_encoding", 0)) | (0x10 if minor >= 4 else 0)
    header.file_source_id = int(pick("filesource_id", 0))
    header.system_identifier = str(pick("system_id", "PDAL"))[:32]
    header.generating_software = str(pick("software_id", "lidarcal embedded PDAL executor"))[:32]

    std = set(header.point_format.standard_dimension_names)
    wanted_extra = _extra_dims(view, options.get("extra_dims"), std)
    if wanted_extra:
        header.add_extra_dims([laspy.ExtraBytesParams(name=k, type=dt) for k, dt in wanted_extra.items()])
    srs = _srs_option(options.get("a_srs")) if options.get("a_srs") else view.srs
    if srs:
        try:
            header.add_crs(pyproj.CRS.from_wkt(srs))
        except Exception as exc:
            log.warning("writers.las: could not store the spatial reference (%s)", exc)
    evlrs = []
    if "vlr" in fwd:                      # PDAL: a record too large for a VLR becomes an EVLR (1.4)
        for user_id, record_id, description, data in common.get("vlrs", ()):
            vlr = laspy.VLR(user_id=user_id, record_id=record_id, description=description, record_data=data)
            if len(data) > 65535:
                if minor < 4:
                    log.warning("writers.las: VLR %s/%s too large for LAS 1.%d; not written", user_id, record_id, minor)
                    continue
                evlrs.append(vlr)
            else:
                header.vlrs.append(vlr)
    las = laspy.LasData(header)
    if evlrs:
        from laspy.vlrs.vlrlist import VLRList

        las.evlrs = VLRList(evlrs)
    las.x, las.y, las.z = xyz["X"], xyz["Y"], xyz["Z"]
    arrays = dict(view.arrays)
    if header.point_format.id < 6 and "Overlap" in arrays and "Classification" in arrays:
        arrays["Classification"] = np.where(arrays["Overlap"] != 0, 12, arrays["Classification"])
    for pname, arr in arrays.items():
        lname = D.PDAL_TO_LASPY.get(pname)
        if lname and lname in std:
            try:
                las[lname] = arr.astype(las[lname].dtype) if hasattr(las[lname], "dtype") else arr
            except OverflowError as exc:       # a bit field too narrow (e.g. return 9 in format 1)
                raise InputError(f"writers.las: {pname} does not fit point format {header.point_format.id} "
                                 f"({exc}); write point format 6-10 (dataformat_id)") from None
        elif pname == "ScanAngleRank":
            if "scan_angle" in std:
                las["scan_angle"] = np.round(arr.astype(np.float64) / D.SCAN_ANGLE_UNIT_NEW).astype(np.int16)
            else:
                deg = np.round(arr.astype(np.float64))
                if deg.size and (deg.min() < -128 or deg.max() > 127):
                    raise InputError(f"writers.las: ScanAngleRank {float(np.abs(arr).max()):g} does not fit point "
                                     f"format {header.point_format.id} (whole degrees -128..127, as PDAL refuses "
                                     "too); write point format 6-10 (dataformat_id)")
                las["scan_angle_rank"] = deg.astype(np.int8)
        elif pname in wanted_extra:
            las[pname] = arr.astype(wanted_extra[pname])
    with atomic_path(path) as tmp:
        las.write(str(tmp), do_compress=path.suffix.lower() == ".laz")   # LAZ by extension (lazrs)
    log.info("writers.las: wrote %d points to %s", n, path)


def _extra_dims(view: PointView, value, std: set) -> dict:
    if not value:
        return {}
    if str(value).strip() == "all":
        # as PDAL: every dimension the output point format cannot hold (Overlap it always can:
        # the flag of formats 6-10, class 12 in formats 0-5)
        mapped = {D.LASPY_TO_PDAL[k] for k in std if k in D.LASPY_TO_PDAL} | {"X", "Y", "Z", "ScanAngleRank",
                                                                            "Overlap"}
        return {k: a.dtype for k, a in view.arrays.items() if k not in mapped}
    out = D.parse_dimension_list(value, "writers.las extra_dims")
    for k in out:
        if k not in view.arrays:
            raise InputError(f"writers.las: extra_dims names '{k}', which is not a dimension of the points; "
                             f"dimensions: {', '.join(view.arrays)}")
    return out
