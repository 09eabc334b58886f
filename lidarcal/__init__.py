"""lidarcal: geometric and radiometric calibration of airborne LiDAR, and how right it is.

The engine. It implements Habib, Kersting, Shaker & Yan (2011), *LiDAR system calibration and
radiometric correction* ("Habib Eq. N") and NGA.SIG.0004 v1.1, the LIDAR sensor model for
precise geopositioning ("NGA Eq. N"), with the sign and frame conventions of
``docs/conventions.md``. It never imports QGIS or PDAL: the adapters in
``pdal_filters/``, ``qgis_plugin/`` and :mod:`lidarcal.cli` call it.
"""
import os as _os

__version__ = "0.1.0"

# Debian's pyproj inside a virtual environment looks for PROJ's data under the venv and fails
# ("Valid PROJ data directory not found"). Point it at the system copy when nobody chose one.
if not _os.environ.get("PROJ_DATA") and not _os.environ.get("PROJ_LIB"):
    for _candidate in ("/usr/share/proj", "/usr/local/share/proj"):
        if _os.path.isfile(_os.path.join(_candidate, "proj.db")):
            _os.environ["PROJ_DATA"] = _candidate
            break

__all__ = ["__version__"]
