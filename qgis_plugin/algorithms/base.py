"""Shared machinery of the lidarcal Processing algorithms.

Each algorithm subclasses :class:`LidarcalAlgorithm`, declares typed parameters in
``initAlgorithm`` and implements ``compute(parameters, context, feedback)``; ``processAlgorithm``
wraps it so engine errors (``LidarcalError``) and missing packages surface as
``QgsProcessingException`` with the engine's message.
"""
import os

from qgis.PyQt.QtCore import QCoreApplication
from qgis.PyQt.QtGui import QIcon
from qgis.core import (QgsProcessingAlgorithm, QgsProcessingContext, QgsProcessingException,
                       QgsProcessingParameterFile, QgsProcessingParameterMultipleLayers,
                       QgsProcessingParameterString,
                       QgsProcessingUtils)

from .. import compat
from .. import engine as bridge
from ..styles import StylePostProcessor

ICON = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "icons", "lidarcal.svg")

LAS_FILTER = "LAS/LAZ point clouds (*.las *.laz *.LAS *.LAZ)"
TRAJ_FILTER = ("Trajectories (*.out *.sbet *.sbt *.txt *.csv *.pos *.OUT *.SBET *.TXT *.CSV);;"
               "SBET binary (*.out *.sbet *.sbt);;Text trajectory (*.txt *.csv *.pos);;All files (*.*)")
CONTROL_FILTER = "Control points (*.csv *.txt);;All files (*.*)"
CALIB_FILTER = "Calibration result (*.json)"


DASK = "DASK"


def _use_real_python_for_workers():
    """Worker processes of a LocalCluster are started with ``sys.executable``; inside QGIS that
    is the QGIS binary, so point multiprocessing at the Python QGIS embeds (deps.find_python)."""
    import multiprocessing
    import sys

    if os.path.basename(sys.executable).lower().startswith("python"):
        return
    try:
        from .. import deps

        multiprocessing.set_executable(deps.find_python())
    except Exception:  # noqa: BLE001 - a remote scheduler needs no local workers
        pass


def tr(text):
    return QCoreApplication.translate("lidarcal", text)


def warn(feedback, message):
    """A warning as QGIS users expect it: ``pushWarning`` (QGIS >= 3.16, so every supported
    version; shown as ``WARNING:`` by qgis_process and in orange in the Processing log), else
    ``pushInfo`` with a ``Warning:`` prefix. Never ``reportError`` (qgis_process prints it as ERROR:).
    """
    if feedback is None:
        return
    if hasattr(feedback, "pushWarning"):
        feedback.pushWarning(message)
    else:  # pragma: no cover - QGIS < 3.16
        feedback.pushInfo("Warning: " + message)


class LidarcalAlgorithm(QgsProcessingAlgorithm):
    """Base class: naming, grouping, help, error translation and file helpers."""

    NAME = ""
    DISPLAY = ""
    GROUP = ""
    GROUP_ID = ""
    HELP = ""

    def name(self):
        return self.NAME

    def displayName(self):
        return tr(self.DISPLAY)

    def group(self):
        return tr(self.GROUP)

    def groupId(self):
        return self.GROUP_ID

    def shortHelpString(self):
        return tr(self.HELP)

    def icon(self):
        return QIcon(ICON)

    def createInstance(self):
        return type(self)()

    def flags(self):
        # the engine is thread-safe per call; Processing may run it in a background task
        return super().flags() & ~compat.NO_THREADING

    # -- running -------------------------------------------------------------------------------
    #: run inside the engine's output guard and transaction; False for the dependency installer,
    #: which runs before the engine's packages (laspy) can be imported and replaces its folder itself
    GUARDED = True

    def processAlgorithm(self, parameters, context, feedback):
        bridge.ensure_engine_path()
        if not self.GUARDED:
            return bridge.engine_call(self.compute, parameters, context, feedback)
        bridge.engine_call(self.guard_parameters, parameters, context)   # before any work
        with bridge.engine("io.atomic").output_transaction():            # outputs renamed together
            result = bridge.engine_call(self.compute, parameters, context, feedback)
            if feedback is not None and feedback.isCanceled():
                raise QgsProcessingException(tr("cancelled by the user; nothing was written"))
        return result

    def guard_parameters(self, parameters, context):
        """The engine's output guard and option checks (lidarcal.io.outputs, lidarcal.options)
        on this algorithm's file, folder and number parameters (docs/inputs-outputs.md)."""
        files = {"inputs": [], "lists": [], "outputs": [], "folders": [], "numbers": {}}
        for p in self.parameterDefinitions():
            name, kind = p.name(), p.type()
            if parameters.get(name) in (None, ""):
                continue
            if kind == "file":
                files["inputs"].append((name, self.parameterAsFile(parameters, name, context)))
            elif kind == "raster" and self.parameterAsRasterLayer(parameters, name, context) is not None:
                files["inputs"].append((name, self.parameterAsRasterLayer(parameters, name, context).source()))
            elif kind == "multilayer":
                files["lists"].append((name, [str(v) for v in self.parameterAsFileList(parameters, name, context)]))
            elif kind in ("fileDestination", "rasterDestination", "vectorDestination"):
                files["outputs"].append((name, self.parameterAsFileOutput(parameters, name, context)))
            elif kind == "folderDestination":
                files["folders"].append((name, self.parameterAsString(parameters, name, context)))
            elif kind == "number":
                files["numbers"][name] = (self.parameterAsDouble(parameters, name, context), p.defaultValue())
        bridge.engine("io.outputs").check_parameters(**files)

    def compute(self, parameters, context, feedback):  # pragma: no cover - abstract
        raise NotImplementedError

    # -- parameter helpers ---------------------------------------------------------------------
    def add_strips(self, name="STRIPS", description="LAS/LAZ strips", optional=False):
        p = QgsProcessingParameterMultipleLayers(name, tr(description), compat.SOURCE_FILE,
                                                 optional=optional)
        p.setHelp(tr("One or more LAS/LAZ files (" + LAS_FILTER + "). A file holding several "
                     "point source ids is split into one strip per id."))
        self.addParameter(p)

    def add_file(self, name, description, file_filter, optional=False, extension=None):
        p = QgsProcessingParameterFile(name, tr(description), compat.FILE,
                                       extension or "", optional=optional, fileFilter=file_filter)
        self.addParameter(p)
        return p

    def add_dask(self):
        """The optional advanced "Dask scheduler" parameter of the algorithms that process whole
        files (apply, intensity, tpu): empty = this machine, ``local:N`` a LocalCluster of N
        worker processes, ``tcp://host:8786`` a running scheduler (docs/scale.md Section 2)."""
        p = QgsProcessingParameterString(DASK, tr("Dask scheduler (empty = this machine; local:N or "
                                                  "tcp://host:port)"), defaultValue="", optional=True)
        p.setFlags(p.flags() | compat.ADVANCED)
        p.setHelp(tr("Run the strips through the lidarcal engine on a Dask cluster (pip install "
                     "'lidarcal[dask]' in QGIS's Python): local:N starts N worker processes on this "
                     "machine, tcp://host:port uses a running scheduler whose workers see the same "
                     "paths. The files written are those of a local run."))
        self.addParameter(p)

    def dask_client(self, parameters, context, feedback=None):
        """A context manager yielding the engine's Dask client for the DASK parameter, or None
        when it is empty (lidarcal.distributed.get_client)."""
        import contextlib

        spec = (self.parameterAsString(parameters, DASK, context) or "").strip()
        if not spec:
            return contextlib.nullcontext(None)
        if feedback is not None:
            feedback.pushInfo(tr("Dask scheduler: %s") % spec)
        _use_real_python_for_workers()
        return bridge.engine("distributed").get_client(spec)

    def strips(self, parameters, context, name="STRIPS", required=True):
        """Checked list of LAS/LAZ paths from a multiple-file parameter."""
        paths = self.parameterAsFileList(parameters, name, context) or []
        paths = [str(p) for p in paths if str(p).strip()]
        if required and not paths:
            raise QgsProcessingException(tr("no LAS/LAZ strips were given for %s; choose one or more "
                                            ".las/.laz files") % name)
        for path in paths:
            if not os.path.splitext(path)[1].lower() in (".las", ".laz"):
                raise QgsProcessingException(tr("%s is not a .las or .laz file; choose LAS/LAZ point "
                                                "clouds for %s") % (path, name))
            if not os.path.isfile(path):
                raise QgsProcessingException(tr("strip file %s does not exist; check the path") % path)
        return paths

    def existing_file(self, parameters, name, context, what, required=True):
        path = self.parameterAsFile(parameters, name, context)
        if not path:
            if required:
                raise QgsProcessingException(tr("no %s file was given; choose one") % what)
            return None
        if not os.path.isfile(path):
            raise QgsProcessingException(tr("%s file %s does not exist; check the path") % (what, path))
        return path

    # -- outputs -------------------------------------------------------------------------------
    def write_output(self, path, write, *args, **kwargs):
        """Every output file of the algorithms is written here: ``write(path, *args, **kwargs)``.

        The one place where output checks (no overwriting an input, a temporary name renamed
        when complete) hook in; returns ``path``.
        """
        write(path, *args, **kwargs)
        return path

    @staticmethod
    def load_on_completion(context, path, layer_name, output_name, style=None, vector=False):
        """Ask Processing to add ``path`` to the project when the run ends, styled by ``style``."""
        if context.willLoadLayerOnCompletion(path):  # the Processing dialog scheduled it already
            details = context.layerToLoadOnCompletionDetails(path)
            if style:
                details.setPostProcessor(StylePostProcessor.create(style))
            return
        if context.project() is None:
            return
        details = QgsProcessingContext.LayerDetails(layer_name, context.project(), output_name)
        if vector:
            details.layerTypeHint = QgsProcessingUtils.LayerHint.Vector
        if style:
            details.setPostProcessor(StylePostProcessor.create(style))
        context.addLayerToLoadOnCompletion(path, details)

    @staticmethod
    def out_dir(path):
        if not path:
            raise QgsProcessingException(tr("no output folder was given; choose one"))
        os.makedirs(path, exist_ok=True)
        return path
