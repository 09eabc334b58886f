"""Processing algorithm: rebuild the sensor trajectory from multiple-return pulses
(docs/trajectory-rebuild.md); a thin call of :func:`lidarcal.trajectory_rebuild.rebuild_to_file`."""
from qgis.core import (QgsProcessingOutputNumber, QgsProcessingParameterBoolean, QgsProcessingParameterEnum,
                       QgsProcessingParameterFileDestination, QgsProcessingParameterNumber)

from .. import engine as bridge
from .base import LidarcalAlgorithm, tr

#: parameter, label, engine keyword, default, minimum
OPTIONS = (("KNOT_SPACING", "Spline knot spacing (s)", "knot_spacing", 2.0, 0.05),
           ("RATE", "Output epoch spacing (s)", "rate", 0.1, 0.001),
           ("MIN_SEPARATION", "Shortest first-to-last return distance (m)", "min_separation", 3.0, 0.01),
           ("GAP", "Time gap that splits a flight line (s)", "gap", 5.0, 0.01))
ROBUST = ("tukey", "huber")          # the engine default first


class RebuildTrajectory(LidarcalAlgorithm):
    NAME = "rebuild_trajectory"
    DISPLAY = "Rebuild trajectory from multiple returns"
    GROUP = "Calibration"
    GROUP_ID = "calibration"
    HELP = ("Rebuilds the laser positions of strips delivered without their trajectory. The first and last "
            "returns of each multiple-return pulse lie on one beam through the sensor; per flight line (point "
            "source id, split at time gaps) a cubic smoothing spline in time is fitted to all beams by robust "
            "least squares (Karney & Kim; Gatziolis & McGaughey 2019). Writes a CSV GpsTime, X, Y, Z, "
            "Heading, Pitch (of the scan plane), SigmaX/Y/Z (from the least-squares covariance) and Pulses, "
            "which every lidarcal algorithm accepts as the trajectory. Fails with the number of "
            "multiple-return pulses found where there are too few (open terrain).")

    def initAlgorithm(self, config=None):
        self.add_strips()
        for name, label, _kw, default, lo in OPTIONS:
            self.addParameter(QgsProcessingParameterNumber(name, tr(label), QgsProcessingParameterNumber.Double,
                                                           default, minValue=lo))
        self.addParameter(QgsProcessingParameterNumber("MIN_PULSES", tr("Fewest usable pulses per flight line"),
                                                       QgsProcessingParameterNumber.Integer, 20, minValue=3))
        self.addParameter(QgsProcessingParameterEnum("ROBUST", tr("Robust weights"), options=list(ROBUST),
                                                     defaultValue=0))
        self.addParameter(QgsProcessingParameterBoolean("ATTITUDE", tr("Estimate heading and pitch"),
                                                        defaultValue=True))
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", tr("Rebuilt trajectory"),
                                                                "CSV files (*.csv)"))
        self.addOutput(QgsProcessingOutputNumber("PULSES", tr("Pulses used")))
        self.addOutput(QgsProcessingOutputNumber("SIGMA_3D", tr("Median 3-D position sigma (m)")))

    def compute(self, parameters, context, feedback):
        las = bridge.engine("io.las")
        rebuild = bridge.engine("trajectory_rebuild")
        strips = las.read_strips(self.strips(parameters, context))
        opts = {kw: self.parameterAsDouble(parameters, name, context) for name, _l, kw, _d, _lo in OPTIONS}
        opts["min_pulses"] = self.parameterAsInt(parameters, "MIN_PULSES", context)
        opts["robust"] = ROBUST[self.parameterAsEnum(parameters, "ROBUST", context)]
        opts["attitude"] = self.parameterAsBool(parameters, "ATTITUDE", context)
        out = self.parameterAsFileOutput(parameters, "OUTPUT", context)
        res = rebuild.rebuild_to_file(strips, out, progress=bridge.progress_for(feedback, 0.0, 1.0), **opts)
        for ln in res.lines:
            feedback.pushInfo(tr("%s: %d of %d multiple-return pulses used, median 3-D sigma %.3f m") %
                              (ln["name"], ln["pulses_used"], ln["multiple_return_pulses"], ln["sigma_3d_median_m"]))
        s = res.summary()
        return {"OUTPUT": out, "PULSES": s["pulses_used"], "SIGMA_3D": s["sigma_3d_median_m"]}
