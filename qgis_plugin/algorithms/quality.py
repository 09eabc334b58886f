"""Processing algorithm: strip quality report (lidarcal.quality.assess_quality, Habib Section 2.4).

Relative accuracy: the ICPatch rigid-body transformation between every pair of overlapping
strips and the RMS point-to-patch normal distance before/after it (Habib Table 3). Absolute
accuracy: check points against the strips' TIN surfaces (Habib Table 4). With a calibration
everything is reported before and after the Habib Eq. 13 reconstruction, plus a profile
across a building (Habib Figure 4). The numbers are the engine's; this module only maps
Processing parameters to :func:`lidarcal.quality.assess_quality` and its outputs.

Decision: while ``lidarcal.quality.assess_quality`` is not available (the module is being
written), a simpler report is made from public engine pieces: for each overlapping pair
(``overlap_fraction``) a subsample of the first strip is paired with TIN patches of the
second (``point_to_patch``, triangle normals as in Habib §2.3.1) and the RMS normal distance
is reported, before and after the calibration (Eq. 13, ``apply_calibration``); check points
are compared with the mean height of the strip points within 1 m. The ``METHOD`` output says
which one ran ('icpatch' or 'overlap').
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


def _overlap_rms(a, b, max_distance, sample, tin):
    corr = bridge.engine("correspondence")
    pa = a[::max(1, a.shape[0] // sample)]
    d = np.asarray(corr.point_to_patch(pa, b, max_distance=max_distance, tin=tin, normal="triangle").distance)
    return (float(np.sqrt(np.mean(d ** 2))) if d.size else float("nan")), int(d.size)


def _control_dz(xyz, control_xyz, radius=1.0):
    """Mean strip height within ``radius`` of each check point minus its height (NaN if none)."""
    from scipy.spatial import cKDTree
    ok = np.isfinite(control_xyz).all(axis=1)
    out = np.full(control_xyz.shape[0], np.nan)
    if not ok.any():
        return out
    hits = cKDTree(xyz[:, :2]).query_ball_point(control_xyz[ok, :2], r=radius)
    counts = np.array([len(h) for h in hits])
    flat = np.concatenate([np.asarray(h, int) for h in hits]) if counts.sum() else np.zeros(0, int)
    sums = np.bincount(np.repeat(np.arange(len(hits)), counts), weights=xyz[flat, 2], minlength=len(hits))
    out[np.flatnonzero(ok)] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan) - control_xyz[ok, 2]
    return out


def overlap_quality(alg, strips, traj, ctrl, cal, pairs_text, max_distance, max_points, feedback):
    """The simple report of the module docstring -> (Report, outputs dict)."""
    from scipy.spatial import Delaunay
    corr = bridge.engine("correspondence")
    cancel = bridge.cancel_for(feedback)
    states = [("before", [s.xyz for s in strips])]
    if cal:
        calib = bridge.engine("calibration")
        result = calib.CalibrationResult.load(cal)
        after = []
        for s in strips:
            cancel.check()
            after.append(calib.apply_calibration(s, traj, result)[0])
        states.append(("after", after))
    n = len(strips)
    if pairs_text.lower() == "auto":
        todo = [(i, j) for i in range(n) for j in range(i + 1, n)
                if corr.overlap_fraction(strips[i].xyz, strips[j].xyz) >= 0.05]
    else:
        try:
            todo = [tuple(int(v) - 1 for v in item.split("-")) for item in pairs_text.split(",") if item.strip()]
        except ValueError:
            raise alg.error("pairs must be 'auto' or like '1-2,3-4', got %r" % pairs_text)
    out, rows = {"N_PAIRS": len(todo), "METHOD": "overlap"}, []
    for state, clouds in states:
        rms_all, tins = [], {}
        for k, (i, j) in enumerate(todo):
            cancel.check()
            if j not in tins:
                tins[j] = Delaunay(clouds[j][:, :2])
            rms, m = _overlap_rms(clouds[i], clouds[j], max_distance, max_points, tins[j])
            rms_all.append(rms)
            rows.append(["%d-%d" % (i + 1, j + 1), state, m, rms])
            feedback.setProgress(90.0 * (len(rows)) / max(len(todo) * len(states), 1))
        out["RMS_" + state.upper()] = float(np.sqrt(np.nanmean(np.square(rms_all)))) if rms_all else float("nan")
        dz = np.concatenate([_control_dz(c, ctrl.xyz) for c in clouds]) if ctrl is not None else np.zeros(0)
        dz = dz[np.isfinite(dz)]
        out["CONTROL_RMSE_" + state.upper()] = float(np.sqrt(np.mean(dz ** 2))) if dz.size else float("nan")
    for key in ("RMS_AFTER", "CONTROL_RMSE_AFTER"):
        out.setdefault(key, float("nan"))
    page = bridge.engine("report").Report("Strip quality: overlap discrepancies")
    page.paragraph("RMS point-to-patch normal distance between overlapping strips (Habib Section 2.3.1) "
                   "and check-point height differences; before%s the calibration." % (" and after" if cal else ""))
    page.table(rows, ["pair", "state", "point-patch pairs", "RMS normal distance (m)"], caption="Strip pairs")
    page.table([[st, out["RMS_" + st.upper()], out["CONTROL_RMSE_" + st.upper()]] for st, _ in states],
               ["state", "pair RMS (m)", "check-point RMSE Z (m)"], caption="Summary")
    return page, out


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
        self.addOutput(QgsProcessingOutputString("METHOD", tr("Method ('icpatch' or 'overlap')")))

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
        if not hasattr(quality, "assess_quality"):
            feedback.pushInfo(tr("lidarcal.quality.assess_quality is not available: simple overlap statistics"))
            control = bridge.engine("io.control").read_control(ctrl) if ctrl else None
            page, res = overlap_quality(self, strips, traj, control, cal, pairs, maxd, maxp, feedback)
            self.write_output(out, page.save)
            return dict(res, OUTPUT=out)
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
