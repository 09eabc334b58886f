"""Processing algorithm: per-point propagated uncertainty (TPU), NGA.SIG.0004 point-cloud model."""
import json
import math
import os
import tempfile

from qgis.core import (QgsProcessingOutputMultipleLayers, QgsProcessingOutputNumber,
                       QgsProcessingParameterFileDestination, QgsProcessingParameterFolderDestination,
                       QgsProcessingParameterCrs, QgsProcessingParameterNumber)

from .. import compat
from .. import engine as bridge
from ..deps import LazyModule
from .base import LidarcalAlgorithm, TRAJ_FILTER, tr

np = LazyModule("numpy")  # imported on first use, never at plugin load


DEG = math.pi / 180.0
#: parameter -> (label, canonical keys, factor to SI, default). Defaults: a typical survey-grade
#: system (GNSS 2/3 cm, IMU 0.005/0.008 deg, range 8 mm, beam divergence 0.3 mrad).
SIGMAS = (
    ("SENSOR_XY", "GNSS position, horizontal (m)", ("sensor_x", "sensor_y"), 1.0, 0.02),
    ("SENSOR_Z", "GNSS position, vertical (m)", ("sensor_z",), 1.0, 0.03),
    ("ROLL_PITCH", "IMU roll and pitch (deg)", ("roll", "pitch"), DEG, 0.005),
    ("YAW", "IMU heading (deg)", ("yaw",), DEG, 0.008),
    ("BORESIGHT", "Boresight roll/pitch/heading (deg)", ("boresight_roll", "boresight_pitch", "boresight_yaw"), DEG, 0.001),
    ("LEVER_ARM", "Lever arm, each axis (m)", ("lever_arm_x", "lever_arm_y", "lever_arm_z"), 1.0, 0.005),
    ("RANGE", "Range (m)", ("range",), 1.0, 0.008),
    ("SCAN_ANGLE", "Scan angle (deg)", ("scan_angle",), DEG, 0.001),
    ("BEAM_DIVERGENCE", "Beam divergence, 1/e² full angle (mrad)", ("beam_divergence",), 1e-3, 0.3),
)


class PropagatedUncertainty(LidarcalAlgorithm):
    NAME = "tpu"
    DISPLAY = "Propagated uncertainty (TPU)"
    GROUP = "Uncertainty"
    GROUP_ID = "uncertainty"
    HELP = ("Total propagated uncertainty of every point from the a-priori standard deviations of the "
            "GNSS/IMU trajectory, boresight, lever arm, range, scan angle and beam divergence, by "
            "linearising the direct-georeferencing equation (NGA.SIG.0004 Eq. 3, Appendix A). "
            "Writes a copy of each strip with the extra dimensions TpuStdX, TpuStdY, TpuStdZ (m) and "
            "TpuCovXY, TpuCovXZ, TpuCovYZ (m²), and an HTML summary. An uncertainty file (pdal-als-tpu "
            "JSON, leeward TOML or flat JSON in metres/radians) overrides the values typed here. "
            "A LAS without a CRS needs the CRS parameter (or a leeward config.toml that names its UTM zone).")

    def initAlgorithm(self, config=None):
        self.add_strips()
        self.add_file("TRAJECTORY", "Trajectory (SBET or text)", TRAJ_FILTER)
        self.add_file("UNCERTAINTY", "Uncertainty file (optional)", "Uncertainty (*.json *.toml)", optional=True)
        self.addParameter(QgsProcessingParameterCrs("CRS", tr("CRS of the points when the LAS has none"),
                                                    optional=True))
        for name, label, _keys, _f, default in SIGMAS:
            self.addParameter(QgsProcessingParameterNumber(name, tr(label), compat.DOUBLE,
                                                           default, minValue=0.0))
        self.add_dask()
        self.addParameter(QgsProcessingParameterFolderDestination("OUTPUT", tr("Output folder")))
        self.addParameter(QgsProcessingParameterFileDestination("REPORT", tr("TPU report"), "HTML files (*.html)",
                                                                optional=True, createByDefault=True))
        self.addOutput(QgsProcessingOutputMultipleLayers("STRIPS_OUT", tr("Strips with TPU")))
        self.addOutput(QgsProcessingOutputNumber("MEDIAN_STD_Z", tr("Median vertical sigma (m)")))
        self.addOutput(QgsProcessingOutputNumber("MEDIAN_STD_H", tr("Median horizontal sigma (m)")))

    def uncertainty(self, parameters, context):
        out = {}
        for name, _label, keys, factor, _d in SIGMAS:
            v = self.parameterAsDouble(parameters, name, context) * factor
            for k in keys:
                out[k] = v
        return out

    def compute(self, parameters, context, feedback):
        tpu = bridge.engine("csm.tpu")
        paths = self.strips(parameters, context)
        traj = self.existing_file(parameters, "TRAJECTORY", context, "trajectory")
        unc_path = self.existing_file(parameters, "UNCERTAINTY", context, "uncertainty", required=False)
        out_dir = self.out_dir(self.parameterAsString(parameters, "OUTPUT", context))
        tmp = None
        if unc_path is None:
            fd, tmp = tempfile.mkstemp(prefix="lidarcal-unc-", suffix=".json")
            with os.fdopen(fd, "w") as fh:
                json.dump(self.uncertainty(parameters, context), fh)
            unc_path = tmp
        crs = self.parameterAsCrs(parameters, "CRS", context)
        extra = {"crs": crs.toWkt()} if crs.isValid() else {}
        cancel = bridge.cancel_for(feedback)
        outs, rows, z, h = [], [], [], []
        try:
            with self.dask_client(parameters, context, feedback) as client:
                for i, path in enumerate(paths):
                    cancel.check()
                    stem = os.path.splitext(os.path.basename(path))[0]
                    dst = os.path.join(out_dir, stem + "_tpu.laz")
                    got = {}
                    progress = bridge.progress_for(feedback, i / len(paths), (i + 1) / len(paths))
                    if client is not None:    # the streamed engine (the same file), one Dask task per chunk
                        self.write_output(dst, lambda p: got.update(summary=bridge.engine("streaming").tpu_stream_file(
                            path, p, traj, unc_path, cancel=cancel, progress=progress, dask=client, **extra)))
                    else:
                        self.write_output(dst, lambda p: got.update(summary=tpu.tpu_file(
                            path, p, traj, unc_path, cancel=cancel, progress=progress, **extra)))
                    self._strip_done(got["summary"], stem, dst, outs, rows, z, h, feedback)
        finally:
            if tmp:
                os.unlink(tmp)
        return self._results(parameters, context, out_dir, outs, rows, z, h, tmp, unc_path, tpu)

    @staticmethod
    def _strip_done(summary, stem, dst, outs, rows, z, h, feedback):
        outs.append(dst)
        rows.append([stem, summary["points"], summary["median_std_h"], summary["median_std_z"],
                     summary["p95_std_z"]])
        z.append((summary["median_std_z"], summary["points"]))
        h.append((summary["median_std_h"], summary["points"]))
        feedback.pushInfo(tr("%s: median sigma_z %.3f m, sigma_h %.3f m") %
                          (stem, summary["median_std_z"], summary["median_std_h"]))

    def _results(self, parameters, context, out_dir, outs, rows, z, h, tmp, unc_path, tpu):
        wz = float(np.average([v for v, _ in z], weights=[max(n, 1) for _, n in z]))
        wh = float(np.average([v for v, _ in h], weights=[max(n, 1) for _, n in h]))
        result = {"OUTPUT": out_dir, "STRIPS_OUT": outs, "MEDIAN_STD_Z": wz, "MEDIAN_STD_H": wh}
        report_path = self.parameterAsFileOutput(parameters, "REPORT", context)
        if report_path:
            rep = bridge.engine("report").Report("Propagated uncertainty (TPU)")
            rep.paragraph("NGA.SIG.0004 point-cloud model; a-priori standard deviations below (m, rad).")
            rep.table(rows, ["strip", "points", "median σh (m)", "median σz (m)", "95th pct σz (m)"],
                      caption="Per-strip TPU")
            rep.table([[k, v] for k, v in sorted(tpu.load_uncertainty(unc_path).items())] if not tmp else
                      [[k, v] for k, v in sorted(self.uncertainty(parameters, context).items())],
                      ["source", "σ"], caption="A-priori uncertainties")
            self.write_output(report_path, rep.save)
            result["REPORT"] = report_path
        return result
