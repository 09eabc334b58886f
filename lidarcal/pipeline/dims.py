"""PDAL dimension names and types, and their laspy counterparts.

PDAL names dimensions in CamelCase (``X``, ``Intensity``, ``PointSourceId``, ``GpsTime``) with
fixed types (PDAL ``Dimension.json``); laspy uses snake_case record fields. The embedded
executor keeps point views in PDAL names and PDAL types so that a ``filters.python`` stage sees
exactly what real PDAL would hand it.

Decision (PDAL is silent on nothing here, but on one thing it is lenient): a dimension that is
not in the table and is declared without a type (``"add_dimension": "Foo"``) is ``double``, as
in PDAL.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

#: PDAL dimension name -> numpy dtype (PDAL Dimension.json, the ones LAS can carry)
PDAL_TYPES = {
    "X": np.float64, "Y": np.float64, "Z": np.float64,
    "Intensity": np.uint16,
    "ReturnNumber": np.uint8, "NumberOfReturns": np.uint8,
    "ScanDirectionFlag": np.uint8, "EdgeOfFlightLine": np.uint8,
    "Classification": np.uint8,
    "Synthetic": np.uint8, "KeyPoint": np.uint8, "Withheld": np.uint8, "Overlap": np.uint8,
    "ScanAngleRank": np.float32,
    "UserData": np.uint8, "PointSourceId": np.uint16,
    "GpsTime": np.float64,
    "ScanChannel": np.uint8,
    "Red": np.uint16, "Green": np.uint16, "Blue": np.uint16, "Infrared": np.uint16,
    # waveform packets (formats 4, 5, 9, 10; LAS 1.4 R15 Table 14): PDAL 2.8 does not read
    # these formats; the embedded executor keeps the fields under these names
    "WavePacketDescriptorIndex": np.uint8, "WaveformDataOffset": np.uint64,
    "WaveformPacketSize": np.uint32, "ReturnPointWaveformLocation": np.float32,
    "WaveformXt": np.float32, "WaveformYt": np.float32, "WaveformZt": np.float32,
}

#: laspy field name -> PDAL name (scan angle is handled apart: it is scaled by format)
LASPY_TO_PDAL = {
    "intensity": "Intensity",
    "return_number": "ReturnNumber", "number_of_returns": "NumberOfReturns",
    "scan_direction_flag": "ScanDirectionFlag", "edge_of_flight_line": "EdgeOfFlightLine",
    "classification": "Classification",
    "synthetic": "Synthetic", "key_point": "KeyPoint", "withheld": "Withheld", "overlap": "Overlap",
    "user_data": "UserData", "point_source_id": "PointSourceId",
    "gps_time": "GpsTime", "scanner_channel": "ScanChannel",
    "red": "Red", "green": "Green", "blue": "Blue", "nir": "Infrared",
    "wavepacket_index": "WavePacketDescriptorIndex", "wavepacket_offset": "WaveformDataOffset",
    "wavepacket_size": "WaveformPacketSize", "return_point_wave_location": "ReturnPointWaveformLocation",
    "x_t": "WaveformXt", "y_t": "WaveformYt", "z_t": "WaveformZt",
}
PDAL_TO_LASPY = {v: k for k, v in LASPY_TO_PDAL.items()}

#: scan angle: LAS 1.4 formats 6-10 store int16 in units of 0.006 degree (LAS 1.4 R15 Table 15)
SCAN_ANGLE_UNIT_NEW = 0.006

#: PDAL type names accepted by ``add_dimension`` / ``extra_dims`` -> numpy dtype
TYPE_NAMES = {
    "int8": np.int8, "int16": np.int16, "int32": np.int32, "int64": np.int64,
    "uint8": np.uint8, "uint16": np.uint16, "uint32": np.uint32, "uint64": np.uint64,
    "float": np.float32, "float32": np.float32, "double": np.float64, "float64": np.float64,
    "signed8": np.int8, "signed16": np.int16, "signed32": np.int32, "signed64": np.int64,
    "unsigned8": np.uint8, "unsigned16": np.uint16, "unsigned32": np.uint32,
    "unsigned64": np.uint64,
}


def parse_type(name: str, where: str) -> np.dtype:
    """numpy dtype of a PDAL type name (``uint8``, ``float``, ``double``, ...)."""
    key = str(name).strip().lower()
    if key not in TYPE_NAMES:
        raise InputError(
            f"{where}: unknown dimension type '{name}'; use one of "
            + ", ".join(sorted(k for k in TYPE_NAMES if not k.startswith(("signed", "unsigned")))))
    return np.dtype(TYPE_NAMES[key])


def parse_dimension_list(value, where: str) -> dict:
    """``"A=uint8, B"`` or ``["A=uint8", "B"]`` -> {name: dtype} (untyped: table type or double)."""
    if value is None or value == "":
        return {}
    items = value if isinstance(value, (list, tuple)) else str(value).split(",")
    out = {}
    for item in items:
        item = str(item).strip()
        if not item:
            continue
        name, _, typ = item.partition("=")
        name = name.strip()
        if not name:
            raise InputError(f"{where}: empty dimension name in '{item}'; write Name or Name=type")
        if typ.strip():
            out[name] = parse_type(typ, where)
        else:
            out[name] = np.dtype(PDAL_TYPES.get(name, np.float64))
    return out


def type_name(dtype) -> str:
    """PDAL type name of a numpy dtype (``float32`` -> ``float``)."""
    dtype = np.dtype(dtype)
    if dtype == np.float32:
        return "float"
    if dtype == np.float64:
        return "double"
    return dtype.name


def schema_of(arrays: dict) -> dict:
    """The ``schema`` global PDAL gives filters.python: {"schema": {"dimensions": [...]}}."""
    dims = []
    for name, arr in arrays.items():
        dt = np.dtype(arr.dtype)
        kind = "floating" if dt.kind == "f" else ("signed" if dt.kind == "i" else "unsigned")
        dims.append({"name": name, "type": kind, "size": int(dt.itemsize)})
    return {"schema": {"dimensions": dims}}


#: PDAL's dimension registry (names, and the alternate names that resolve to them): an
#: extra-bytes dimension whose name matches one, ignoring case, takes the registered name
#: (e.g. "Time" -> "OffsetTime", "nx" -> "NormalX"); its type stays the file's.
_REGISTRY = ("X Y Z Intensity Amplitude Reflectance ReturnNumber NumberOfReturns ScanDirectionFlag "
             "EdgeOfFlightLine Classification ScanAngleRank UserData PointSourceId Red Green Blue GpsTime "
             "InternalTime OffsetTime IsPpsLocked StartPulse ReflectedPulse Pdop Pitch Roll PulseWidth "
             "Deviation PassiveSignal BackgroundRadiation PassiveX PassiveY PassiveZ XVelocity YVelocity "
             "ZVelocity Azimuth WanderAngle XBodyAccel YBodyAccel ZBodyAccel XBodyAngRate YBodyAngRate "
             "ZBodyAngRate Flag Mark Alpha EchoRange ScanChannel Infrared HeightAboveGround ClassFlags "
             "LvisLfid ShotNumber LongitudeCentroid LatitudeCentroid ElevationCentroid LongitudeLow "
             "LatitudeLow ElevationLow LongitudeHigh LatitudeHigh ElevationHigh PointId OriginId NormalX "
             "NormalY NormalZ Curvature Density").split()
_ALT_NAMES = {"ScanAngle": "ScanAngleRank", "Time": "OffsetTime", "PlatformHeading": "Azimuth",
              "NearInfrared": "Infrared", "Lvis_Lfid": "LvisLfid", "Longitude_Centroid": "LongitudeCentroid",
              "Latitude_Centroid": "LatitudeCentroid", "Elevation_Centroid": "ElevationCentroid",
              "Longitude_Low": "LongitudeLow", "Latitude_Low": "LatitudeLow", "Elevation_Low": "ElevationLow",
              "Longitude_High": "LongitudeHigh", "Latitude_High": "LatitudeHigh",
              "Elevation_High": "ElevationHigh", "nx": "NormalX", "ny": "NormalY", "nz": "NormalZ"}
_BY_UPPER = {n.upper(): n for n in _REGISTRY} | {k.upper(): v for k, v in _ALT_NAMES.items()}


def pdal_name(name: str) -> str:
    """The name PDAL gives a dimension read from a file (registered name, else as written)."""
    return _BY_UPPER.get(str(name).upper(), str(name))
