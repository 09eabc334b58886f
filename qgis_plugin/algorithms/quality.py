"""Processing algorithm: strip quality report (lidarcal.quality.assess_quality, Habib Section 2.4).

Relative accuracy: the ICPatch rigid-body transformation between every pair of overlapping
strips and the RMS point-to-patch normal distance before/after it (Habib Table 3). Absolute
accuracy: check points against the strips' TIN surfaces (Habib Table 4). With a calibration
everything is reported before and after the Habib Eq. 13 reconstruction, plus a profile
across a building (Habib Figure 4). The numbers are the engine's; this module only maps
Processing parameters to :func:`lidarcal.quality.assess_quality` and its outputs.
"""
from qgis.core import (QgsProcessingException, QgsProcessingOutputNumber, QgsProcessingOutputString,
                       QgsProcessingParameterBoolean,
                       QgsProcessingParameterFileDestination, QgsProcessingParameterNumber,
                       QgsProcessingParameterString)

from .. import compat
from .. import engine as bridge
from ..deps import LazyModule
from .base import CALIB_FILTER, CONTROL_FILTER, LidarcalAlgorithm, TRAJ_FILTER, tr, warn

np = LazyModule("numpy")  # imported on first use, never at plugin load


def summary(result):
    """Mean pair RMS (m) before/after calibration and check-point RMSE Z before/after (NaN if absent)."""
    out = {}
    for state in ("before", "after"):
        rms = [p[state].rms_before for p in result.pairs if p.get(state) is not None]
        out["RMS_" + state.upper()] = float(np.sqrt(np.mean(np.square(rms)))) if rms else float("nan")
        ctrl = result.control_before if state == "before" else result.control_after
        z = ((ctrl or {}).get("axes") or {}).get("Z") or {}
        out["CONTROL_RMSE_" + state.upper()] = float(z["rmse"]) if z.get("rmse") is not None else float("nan")
    out["N_PAIRS"] = sum(1 for p in result.pairs if p.get("before") is not None)
    out["METHOD"] = "icpatch"
    return out


class StripQualityReport(LidarcalAlgorithm):
    NAME = "quality"
    DISPLAY = "Strip quality report"
    GROUP = "Calibration"
    GROUP_ID = "calibration"
    HELP = ("How well the strips fit together and the ground (Habib et al. 2011 Section 2.4). Relative "
            "accuracy: for every pair of overlapping strips, the rigid-body transformation (XT, YT, ZT, "
            "ω, φ, κ) that co-aligns them by iterative closest patch and the RMS point-to-patch normal "
            "distance at the identity (Table 3). Absolute accuracy: check points against the strips' TIN "
            "surfaces (Table 4). Give a calibration (and the trajectory) to get everything before and "
            "after the correction of Eq. 13, and a profile across a building (Figure 4). Output: an "
            "HTML report (and optionally the JSON).")

    def initAlgorithm(self, config=None):
        self.add_strips()
        self.add_file("TRAJECTORY", "Trajectory (needed with a calibration)", TRAJ_FILTER, optional=True)
        self.add_file("CONTROL", "Check points (id,x,y,z)", CONTROL_FILTER, optional=True)
        self.add_file("CALIBRATION", "Calibration result (before/after)", CALIB_FILTER, optional=True)
        self.addParameter(QgsProcessingParameterString("PAIRS", tr("Strip pairs"), defaultValue="auto"))
        self.addParameter(QgsProcessingParameterNumber("MAX_DISTANCE", tr("Point-patch distance threshold (m)"),
                                                       compat.DOUBLE, 1.5, minValue=0.01))
        self.addParameter(QgsProcessingParameterNumber("MAX_POINTS", tr("Points per pair (ICPatch)"),
                                                       compat.INTEGER, 20000, minValue=100))
        self.addParameter(QgsProcessingParameterBoolean("PROFILE", tr("Profile across a building (Figure 4)"),
                                                        defaultValue=True))
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", tr("Quality report"),
                                                                "HTML files (*.html)"))
        self.addParameter(QgsProcessingParameterFileDestination("JSON", tr("Quality results (JSON)"),
                                                                "JSON files (*.json)", optional=True,
                                                                createByDefault=False))
        for name, label in (("RMS_BEFORE", "Pair RMS normal distance (m)"),
                            ("RMS_AFTER", "Pair RMS normal distance after calibration (m)"),
                            ("CONTROL_RMSE_BEFORE", "Check-point RMSE Z (m)"),
                            ("CONTROL_RMSE_AFTER", "Check-point RMSE Z after calibration (m)"),
                            ("N_PAIRS", "Strip pairs assessed")):
            self.addOutput(QgsProcessingOutputNumber(name, tr(label)))
        self.addOutput(QgsProcessingOutputString("METHOD", tr("Method (ICPatch, Habib Section 2.4)")))

    @staticmethod
    def error(message):
        return QgsProcessingException(tr(message))

    def compute(self, parameters, context, feedback):
        las = bridge.engine("io.las")
        quality = bridge.engine("quality")
        strips = las.read_strips(self.strips(parameters, context))
        traj_path = self.existing_file(parameters, "TRAJECTORY", context, "trajectory", required=False)
        cal = self.existing_file(parameters, "CALIBRATION", context, "calibration", required=False)
        ctrl = self.existing_file(parameters, "CONTROL", context, "check point", required=False)
        if cal and not traj_path:
            raise QgsProcessingException(tr("a calibration needs the trajectory (Habib Eq. 13 uses each point's "
                                            "x, z, k, beta); give the trajectory file"))
        traj = None
        if traj_path:
            traj = bridge.engine("trajectory").read_trajectory(traj_path, crs=strips[0].crs,
                                                                 time_system=strips[0].time_system)
        pairs = self.parameterAsString(parameters, "PAIRS", context).strip() or "auto"
        maxd = self.parameterAsDouble(parameters, "MAX_DISTANCE", context)
        maxp = self.parameterAsInt(parameters, "MAX_POINTS", context)
        out = self.parameterAsFileOutput(parameters, "OUTPUT", context)
        result = quality.assess_quality(
            strips, traj, control=ctrl, calibration=cal, pairs=pairs,
            progress=bridge.progress_for(feedback, 0.0, 0.95), cancel=bridge.cancel_for(feedback),
            profile=self.parameterAsBool(parameters, "PROFILE", context),
            icpatch={"max_distance": maxd, "max_points": maxp})
        page = bridge.engine("report").Report("Strip quality: relative and absolute accuracy")
        result.report(page)
        self.write_output(out, page.save)
        res = dict(summary(result), OUTPUT=out)
        js = self.parameterAsFileOutput(parameters, "JSON", context)
        if js:
            self.write_output(js, result.save)
            res["JSON"] = js
        for p in result.pairs:
            for state in ("before", "after"):
                t = p.get(state)
                if t is not None:
                    feedback.pushInfo("pair %s %s: RMS %.3f m -> %.3f m after ICPatch (%d pairs)"
                                      % (p["pair"], state, t.rms_before, t.rms_after, t.n))
        for w in result.warnings:
            warn(feedback, w)
        return res
