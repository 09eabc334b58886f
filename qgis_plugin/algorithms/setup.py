"""Processing algorithm: install the packages QGIS does not ship (laspy, lazrs) into the profile.

Runs :func:`qgis_plugin.deps.install`: the QGIS Python's pip with ``--no-deps --target
<profile>/python/lidarcal-packages`` for the pinned versions in ``deps.PINS``; numpy, scipy,
GDAL and pyproj are never installed or upgraded (docs/qgis.md, "Dependencies").
"""
from qgis.core import (QgsProcessingException, QgsProcessingOutputString, QgsProcessingParameterBoolean,
                       QgsProcessingParameterFile)

from .. import compat
from .. import deps
from .base import LidarcalAlgorithm, tr


class InstallDependencies(LidarcalAlgorithm):
    GUARDED = False          # runs before laspy exists; deps.install swaps its folder atomically
    NAME = "install_dependencies"
    DISPLAY = "Install missing packages"
    GROUP = "Setup"
    GROUP_ID = "setup"
    HELP = ("Installs the two Python packages the lidarcal engine needs and QGIS does not ship - laspy "
            "(LAS reading and writing) and lazrs (LAZ compression), at versions pinned to work with "
            "numpy 1.21 to 2.x (%s) - into this QGIS profile's python/%s folder, with the pip of the "
            "Python that QGIS runs (pip install --no-deps --target). numpy, scipy, GDAL and pyproj "
            "are never installed or upgraded: they belong to QGIS. Needs internet access to PyPI, or "
            "a folder of the two downloaded wheels. Where this system has a wheel of it, the optional "
            "pythoncdt (%s: a faster triangulation for the calibration) is installed too; without "
            "it the calibration uses scipy's. Restart QGIS if a lidarcal algorithm had "
            "already failed on the missing packages." % (", ".join(deps.PINS), deps.PACKAGES_FOLDER,
                                                        ", ".join(deps.OPTIONAL_PINS)))

    def initAlgorithm(self, config=None):
        p = QgsProcessingParameterBoolean("FORCE", tr("Reinstall even if laspy and lazrs are found"),
                                          defaultValue=False)
        self.addParameter(p)
        p = QgsProcessingParameterFile("WHEELS", tr("Folder of downloaded wheels (offline install)"),
                                       compat.FOLDER, optional=True)
        p.setFlags(p.flags() | compat.ADVANCED)
        self.addParameter(p)
        self.addOutput(QgsProcessingOutputString("TARGET", tr("Installed into")))
        self.addOutput(QgsProcessingOutputString("INSTALLED", tr("Installed packages")))
        self.addOutput(QgsProcessingOutputString("VERSIONS", tr("numpy, scipy, GDAL versions after the install")))

    def compute(self, parameters, context, feedback):
        target = deps.packages_dir()
        deps.add_packages_dir()
        absent = deps.missing(deps.INSTALLABLE) + deps.optional_missing()
        if not absent and not self.parameterAsBool(parameters, "FORCE", context):
            import laspy
            feedback.pushInfo(tr("laspy %s and lazrs are already installed (%s); nothing to do") % (
                laspy.__version__, laspy.__file__))
            return {"TARGET": target, "INSTALLED": "", "VERSIONS": ""}
        wheels = self.parameterAsFile(parameters, "WHEELS", context) or None
        feedback.pushInfo(tr("installing %s into %s%s") % (", ".join(deps.PINS), target,
                                                          " from %s" % wheels if wheels else ""))

        def progress(fraction, message):
            feedback.setProgress(100.0 * fraction)
            feedback.setProgressText(message)

        try:
            res = deps.install(progress=progress, cancel=feedback.isCanceled,
                               log=lambda line: feedback.pushConsoleInfo(line), find_links=wheels,
                               target=target)
        except deps.DependencyError as exc:
            raise QgsProcessingException(str(exc))
        v = res["versions"]
        versions = "numpy %s, scipy %s, GDAL %s, pyproj %s, laspy %s" % (
            v.get("numpy"), v.get("scipy"), v.get("gdal"), v.get("pyproj"), v.get("laspy"))
        feedback.pushInfo(tr("installed with %s; %s import") % (res["python"], versions))
        return {"TARGET": res["target"], "INSTALLED": ",".join(res["pins"]), "VERSIONS": versions}
