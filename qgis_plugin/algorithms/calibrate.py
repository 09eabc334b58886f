"""Processing algorithms: calibrate strips (Habib 2011) and apply a calibration (Habib Eq. 13)."""
import os

from qgis.core import (QgsProcessingException, QgsProcessingOutputMultipleLayers, QgsProcessingOutputNumber,
                       QgsProcessingOutputString, QgsProcessingParameterBoolean,
                       QgsProcessingParameterEnum,
                       QgsProcessingParameterFileDestination, QgsProcessingParameterFolderDestination,
                       QgsProcessingParameterNumber, QgsProcessingParameterString)

from .. import compat
from .. import calibration_view, plots
from .. import engine as bridge
from .base import CALIB_FILTER, CONTROL_FILTER, LidarcalAlgorithm, TRAJ_FILTER, tr, warn

NAMES = calibration_view.NAMES

# (parameter, label, default, minimum) of the trajectory error model (engine options in
# lidarcal.calibration.DEFAULTS: position_sigma_m, position_tau_s, attitude_sigma_deg, attitude_tau_s)
GNSS_INS = (("GNSS_SIGMA_H", "GNSS horizontal error, 1 sigma (m)", 0.02, 0.0),
            ("GNSS_SIGMA_V", "GNSS vertical error, 1 sigma (m)", 0.03, 0.0),
            ("GNSS_TAU", "GNSS error correlation time (s)", 30.0, 0.1),
            ("INS_SIGMA_RP", "INS roll/pitch error, 1 sigma (arc-seconds)", 9.0, 0.01),
            ("INS_SIGMA_H", "INS heading error, 1 sigma (arc-seconds)", 18.0, 0.01),
            ("INS_TAU", "INS error correlation time (s)", 60.0, 0.1))


def gnss_ins_options(alg, parameters, context):
    """Engine options of the GNSS/INS error model from the algorithm's advanced parameters."""
    v = {k: alg.parameterAsDouble(parameters, k, context) for k, _l, _d, _m in GNSS_INS}
    return bridge.engine("calibration").error_model_options(
        v["GNSS_SIGMA_H"], v["GNSS_SIGMA_V"], v["GNSS_TAU"], v["INS_SIGMA_RP"], v["INS_SIGMA_H"],
        v["INS_TAU"])


#: the engine's ``error_model`` choices, in the order of the ERROR_MODEL enum (docs/calibration.md)
ERROR_MODELS = ("auto", "prior", "estimate")


def model_options(alg, parameters, context):
    """Engine options of the advanced ERROR_MODEL and STRIP_ADJUSTMENT parameters: which GNSS/INS
    error model the nuisances use (auto: the prior unless the data reject it) and whether the
    strips of the flight are adjusted for *Apply calibration*'s trajectory errors."""
    out = {"error_model": ERROR_MODELS[alg.parameterAsEnum(parameters, "ERROR_MODEL", context)]}
    if alg.parameterAsBool(parameters, "STRIP_ADJUSTMENT", context):
        out["strip_adjustment_seconds"] = 1.0
    return out


def read_inputs(alg, parameters, context, with_control=True, split=True):
    """(strips, trajectory, control) read through the engine; trajectory in the strips' CRS/time."""
    las = bridge.engine("io.las")
    traj_mod = bridge.engine("trajectory")
    paths = alg.strips(parameters, context)
    traj_path = alg.existing_file(parameters, "TRAJECTORY", context, "trajectory")
    strips = las.read_strips(paths, split_by_source=split)
    first = strips[0]
    traj = traj_mod.read_trajectory(traj_path, crs=first.crs, time_system=first.time_system)
    control = None
    if with_control:
        cpath = alg.existing_file(parameters, "CONTROL", context, "control", required=False)
        if cpath:
            control = bridge.engine("io.control").read_control(cpath)
    return strips, traj, control


def calibration_report(data, png_path=None):
    """HTML report of a calibration: the engine's report sections (values with sigmas in
    arc-seconds, sources of the sigmas, pairs, bias and error model, warnings) and the plots."""
    res = bridge.engine("calibration").CalibrationResult.from_dict(data)
    rep = bridge.engine("quality").calibration_report(res, bridge.engine("report").Report("LiDAR system calibration"))
    if png_path and os.path.isfile(png_path):
        rep.figure(png_path, "Strip-pair discrepancies before/after, and the estimates per iteration")
    return rep


class CalibrateStrips(LidarcalAlgorithm):
    NAME = "calibrate"
    DISPLAY = "Calibrate strips"
    GROUP = "Calibration"
    GROUP_ID = "calibration"
    HELP = ("Estimates the LiDAR system biases - lever arm dX dY dZ (m), boresight dω dφ dκ (shown in "
            "arc-seconds), range dr (m) and mirror-angle scale dS - from overlapping strips with the "
            "quasi-rigorous point-to-patch method of Habib et al. (2011): Eq. 8 bias model, Eq. 11 "
            "strip-to-strip and Eq. 12 strip-to-control observations, Eq. 25-28 adjustment, iterated. "
            "Parameters the flight configuration cannot determine are held fixed and reported. "
            "Needs the trajectory (SBET or text) covering the strips' GPS times. Writes "
            "calibration.json (values, sigmas, correlations, per-pair statistics), an HTML report and "
            "a PNG of the quality plots.\n\nPairs: 'auto' or e.g. '1-2,3-4' (1-based strip order). "
            "Parameters: leave empty to let the estimability analysis choose.")

    def initAlgorithm(self, config=None):
        self.add_strips()
        self.add_file("TRAJECTORY", "Trajectory (SBET or text)", TRAJ_FILTER)
        self.add_file("CONTROL", "Control points (id,x,y,z)", CONTROL_FILTER, optional=True)
        self.addParameter(QgsProcessingParameterString("PAIRS", tr("Strip pairs"), defaultValue="auto"))
        self.addParameter(QgsProcessingParameterEnum("PARAMS", tr("Parameters to solve (empty = automatic)"),
                                                     options=list(NAMES), allowMultiple=True, optional=True))
        self.addParameter(QgsProcessingParameterNumber("MAX_DISTANCE", tr("Point-patch distance threshold (m)"),
                                                       compat.DOUBLE, 1.5, minValue=0.01))
        self.addParameter(QgsProcessingParameterNumber("ITERATIONS", tr("Maximum iterations"),
                                                       compat.INTEGER, 10, minValue=1,
                                                       maxValue=50))
        self.addParameter(QgsProcessingParameterNumber("MAX_POINTS", tr("Points per strip pair (0 = engine default)"),
                                                       compat.INTEGER, 0, minValue=0))
        # the GNSS/INS error model behind the honest sigmas (advanced: defaults of a POS AV 610 class
        # post-processed trajectory; take them from the trajectory's processing report)
        for key, label, default, lo in GNSS_INS:
            p = QgsProcessingParameterNumber(key, tr(label), compat.DOUBLE, default,
                                             minValue=lo)
            p.setFlags(p.flags() | compat.ADVANCED)
            self.addParameter(p)
        p = QgsProcessingParameterEnum("ERROR_MODEL", tr("GNSS/INS error model: auto (the figures above unless the "
                                                         "data reject them), prior (as given), estimate (from "
                                                         "the data)"), options=list(ERROR_MODELS),
                                       defaultValue=0)
        p.setFlags(p.flags() | compat.ADVANCED)
        self.addParameter(p)
        p = QgsProcessingParameterBoolean("STRIP_ADJUSTMENT", tr("Also adjust the strips of this flight (for "
                                                                 "removing their GNSS/INS errors when applying)"),
                                          defaultValue=False)
        p.setFlags(p.flags() | compat.ADVANCED)
        self.addParameter(p)
        self.addParameter(QgsProcessingParameterFileDestination("OUTPUT", tr("Calibration result"), CALIB_FILTER))
        self.addParameter(QgsProcessingParameterFileDestination("REPORT", tr("Calibration report"),
                                                                "HTML files (*.html)", optional=True))
        self.addParameter(QgsProcessingParameterFileDestination("PLOT", tr("Quality plots"), "PNG images (*.png)",
                                                                optional=True))
        self.addOutput(QgsProcessingOutputNumber("SIGMA0", tr("sigma0 (m)")))
        self.addOutput(QgsProcessingOutputString("ESTIMATED", tr("Estimated parameters")))

    def solve_list(self, parameters, context):
        """Names of the parameters to solve, or None for the engine's estimability analysis.

        (``parameterAsEnums`` answers [0], i.e. dX alone, for a missing optional multiple enum;
        a missing or empty PARAMS must mean "automatic".)
        """
        raw = parameters.get("PARAMS")
        if raw is None or raw == "" or (isinstance(raw, (list, tuple)) and not raw):
            return None
        chosen = self.parameterAsEnums(parameters, "PARAMS", context)
        return [NAMES[i] for i in chosen] or None

    def compute(self, parameters, context, feedback):
        cal = bridge.engine("calibration")
        strips, traj, control = read_inputs(self, parameters, context)
        feedback.pushInfo(tr("%d strips%s") % (len(strips), ", %d control points" % len(control.ids)
                                                if control is not None else ""))
        params = self.solve_list(parameters, context)
        pairs = self.parameterAsString(parameters, "PAIRS", context).strip() or "auto"
        options = {"max_distance": self.parameterAsDouble(parameters, "MAX_DISTANCE", context),
                   "iterations": self.parameterAsInt(parameters, "ITERATIONS", context)}
        if self.parameterAsInt(parameters, "MAX_POINTS", context) > 0:
            options["max_points_per_pair"] = self.parameterAsInt(parameters, "MAX_POINTS", context)
        options.update(gnss_ins_options(self, parameters, context))
        options.update(model_options(self, parameters, context))
        # threads, not forked processes: QGIS is a GUI process (docs/scale.md, Local worker processes)
        options["engine"] = "threads"
        result = cal.calibrate(strips, traj, control=control, pairs=pairs, params=params,
                               progress=bridge.progress_for(feedback, 0.0, 0.95), cancel=bridge.cancel_for(feedback),
                               **options)
        out = self.parameterAsFileOutput(parameters, "OUTPUT", context)
        self.write_output(out, result.save)
        data = result.to_dict()
        for name, _label, v, s, unit, st in calibration_view.rows(data):
            feedback.pushInfo("%-5s %12s ± %-10s %-2s %s" % (name, calibration_view.fmt(v, unit),
                                                          calibration_view.fmt(s, unit), unit, st))
        for w in result.warnings:
            warn(feedback, w)
        res = {"OUTPUT": out, "SIGMA0": float(result.sigma0), "ESTIMATED": ",".join(result.solved)}
        png = self.parameterAsFileOutput(parameters, "PLOT", context)
        if png:
            self.write_output(png, lambda p: plots.save_png(plots.calibration_figure(data), p))
            res["PLOT"] = png
        html = self.parameterAsFileOutput(parameters, "REPORT", context)
        if html:
            self.write_output(html, calibration_report(data, png).save)
            res["REPORT"] = html
        return res


class ApplyCalibration(LidarcalAlgorithm):
    NAME = "apply"
    DISPLAY = "Apply calibration"
    GROUP = "Calibration"
    GROUP_ID = "calibration"
    HELP = ("Corrects every point of the strips with a calibration result: X_corrected = X - A(x, z, k, β) δ "
            "(Habib et al. 2011 Eq. 13), with each point's lateral distance x, height below the sensor z, "
            "heading k and scan angle β from the trajectory. Writes a copy of each strip (all dimensions, "
            "header and point order kept) to the output folder; optionally the applied correction as the "
            "extra dimensions CalibDX, CalibDY, CalibDZ (m). The inputs are never modified.")

    def initAlgorithm(self, config=None):
        self.add_strips()
        self.add_file("TRAJECTORY", "Trajectory (SBET or text)", TRAJ_FILTER)
        self.add_file("CALIBRATION", "Calibration result (calibration.json)", CALIB_FILTER)
        self.addParameter(QgsProcessingParameterBoolean("WRITE_CORRECTION", tr("Store the correction as extra "
                                                                              "dimensions"), defaultValue=False))
        self.addParameter(QgsProcessingParameterBoolean(
            "TRAJECTORY_ERRORS", tr("Also remove the GNSS/INS errors estimated for these strips (strip "
                                    "adjustment of the same flight)"), defaultValue=False))
        self.add_dask()
        self.addParameter(QgsProcessingParameterFolderDestination("OUTPUT", tr("Output folder")))
        self.addOutput(QgsProcessingOutputMultipleLayers("STRIPS_OUT", tr("Calibrated strips")))
        self.addOutput(QgsProcessingOutputNumber("MAX_CORRECTION", tr("Largest correction (m)")))

    def compute(self, parameters, context, feedback):
        import numpy as np
        cal = bridge.engine("calibration")
        las = bridge.engine("io.las")
        traj_mod = bridge.engine("trajectory")
        paths = self.strips(parameters, context)
        traj_path = self.existing_file(parameters, "TRAJECTORY", context, "trajectory")
        result = cal.CalibrationResult.load(self.existing_file(parameters, "CALIBRATION", context, "calibration"))
        out_dir = self.out_dir(self.parameterAsString(parameters, "OUTPUT", context))
        extra = self.parameterAsBool(parameters, "WRITE_CORRECTION", context)
        with_traj = self.parameterAsBool(parameters, "TRAJECTORY_ERRORS", context)
        cancel = bridge.cancel_for(feedback)
        outs, biggest, traj, key = [], 0.0, None, None
        with self.dask_client(parameters, context, feedback) as client:
            for i, path in enumerate(paths):
                cancel.check()
                stem = os.path.splitext(os.path.basename(path))[0]
                ext = os.path.splitext(path)[1].lower() or ".laz"
                dst = os.path.join(out_dir, stem + "_calibrated" + ext)
                if os.path.abspath(dst) == os.path.abspath(path):
                    raise QgsProcessingException(tr("the output %s would overwrite its input; choose another "
                                                    "output folder") % dst)
                if client is not None:      # the streamed engine, one Dask task per chunk
                    with bridge.engine("io.chunked").open_chunks(path) as src:
                        k = (str(src.crs), src.time_system)
                        if traj is None or key != k:
                            key = k
                            traj = traj_mod.read_trajectory(traj_path, crs=src.crs, time_system=src.time_system)
                    got = {}
                    self.write_output(dst, lambda p: got.update(bridge.engine("streaming").apply_calibration_file(
                        path, p, traj, result, extra_dims=extra, trajectory_errors=with_traj, dask=client,
                        extra_names=("CalibDX", "CalibDY", "CalibDZ"), cancel=cancel)))
                    n, big = got["points"], got["max_correction"]
                else:
                    strip = las.read_las(path)
                    if traj is None or key != (str(strip.crs), strip.time_system):
                        key = (str(strip.crs), strip.time_system)
                        traj = traj_mod.read_trajectory(traj_path, crs=strip.crs, time_system=strip.time_system)
                    xyz, corr = cal.apply_calibration(strip, traj, result, trajectory_errors=with_traj)
                    dims = ({"CalibDX": corr[:, 0].astype("float32"), "CalibDY": corr[:, 1].astype("float32"),
                             "CalibDZ": corr[:, 2].astype("float32")} if extra else None)
                    self.write_output(dst, las.write_las, strip, xyz=xyz, extra_dims=dims)
                    n, big = strip.n, (float(np.abs(corr).max()) if len(corr) else 0.0)
                biggest = max(biggest, big)
                outs.append(dst)
                feedback.setProgress(100.0 * (i + 1) / len(paths))
                feedback.pushInfo(tr("%s: %d points, largest correction %.3f m") % (stem, n, big))
        return {"OUTPUT": out_dir, "STRIPS_OUT": outs, "MAX_CORRECTION": biggest}
