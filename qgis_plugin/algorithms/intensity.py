"""Processing algorithm: range / incidence / atmosphere intensity correction (Habib Eq. 35-36)."""
import os

from qgis.core import (QgsProcessingOutputMultipleLayers, QgsProcessingParameterBoolean,
                       QgsProcessingParameterFileDestination,
                       QgsProcessingParameterFolderDestination, QgsProcessingParameterNumber)

from .. import compat
from .. import engine as bridge
from .base import LidarcalAlgorithm, TRAJ_FILTER, tr

#: parameter, label, engine keyword, default, minimum, maximum (0 = "engine default" where noted)
OPTIONS = (
    ("RANGE_EXPONENT", "Range exponent (2 = extended target)", "range_exponent", 2.0, 0.1, 4.0),
    ("REFERENCE_RANGE", "Reference range (m, 0 = median range)", "reference_range", 0.0, 0.0, 1e5),
    ("MAX_INCIDENCE", "Largest incidence angle corrected (deg)", "max_incidence_deg", 80.0, 1.0, 89.0),
    ("VISIBILITY", "Visibility (km)", "visibility_km", 23.0, 0.1, 500.0),
    ("WAVELENGTH", "Laser wavelength (µm)", "wavelength_um", 1.064, 0.3, 2.0),
    ("TEMPERATURE", "Air temperature (°C)", "temperature_c", 15.0, -60.0, 60.0),
    ("PRESSURE", "Air pressure (kPa)", "pressure_kpa", 101.325, 30.0, 110.0),
)


def read_trajectory_for(strip, path):
    """The trajectory in the strip's CRS and time system (docs/engine-api.md)."""
    traj_mod = bridge.engine("trajectory")
    return traj_mod.read_trajectory(path, crs=strip.crs, time_system=strip.time_system)


class CorrectIntensity(LidarcalAlgorithm):
    NAME = "correct_intensity"
    DISPLAY = "Correct intensity"
    GROUP = "Radiometry"
    GROUP_ID = "radiometry"
    HELP = ("Normalises LiDAR intensity for range, incidence angle and atmospheric attenuation: "
            "I_corr = I (R/R_ref)^e / cos(theta) * eta(R_ref)/eta(R) (Habib et al. 2011 Eq. 35-36, "
            "extended Lambertian target). R comes from the trajectory, theta from local surface "
            "normals, the extinction from visibility, wavelength, temperature and pressure. Each "
            "strip is written again with the corrected Intensity and the extra dimensions "
            "intensity_original and radiometric_flags; 'Diagnostic dimensions' adds "
            "intensity_corrected, incidence_angle and range_m (about 2.6 times the file size). "
            "A strip corrected before is corrected from its original intensity, never twice.")

    def initAlgorithm(self, config=None):
        self.add_strips()
        self.add_file("TRAJECTORY", "Trajectory (SBET or text)", TRAJ_FILTER)
        for name, label, _kw, default, lo, hi in OPTIONS:
            self.addParameter(QgsProcessingParameterNumber(name, tr(label), compat.DOUBLE,
                                                           default, minValue=lo, maxValue=hi))
        self.addParameter(QgsProcessingParameterBoolean(
            "DIAGNOSTICS", tr("Diagnostic dimensions (unrounded value, incidence angle, range)"), defaultValue=False))
        self.addParameter(QgsProcessingParameterFolderDestination("OUTPUT", tr("Output folder")))
        self.addParameter(QgsProcessingParameterFileDestination("REPORT", tr("Correction report"),
                                                                "HTML files (*.html)", optional=True,
                                                                createByDefault=False))
        self.add_dask()
        self.addOutput(QgsProcessingOutputMultipleLayers("STRIPS_OUT", tr("Corrected strips")))

    def compute(self, parameters, context, feedback):
        paths = self.strips(parameters, context)
        traj_path = self.existing_file(parameters, "TRAJECTORY", context, "trajectory")
        out_dir = self.out_dir(self.parameterAsString(parameters, "OUTPUT", context))
        options = {}
        for name, _label, kw, _d, _lo, _hi in OPTIONS:
            v = self.parameterAsDouble(parameters, name, context)
            if kw == "reference_range" and v <= 0:
                continue
            options[kw] = v
        self.diagnostics = self.parameterAsBool(parameters, "DIAGNOSTICS", context)
        cancel = bridge.cancel_for(feedback)
        with self.dask_client(parameters, context, feedback) as client:
            if client is not None:
                outs, rows = self.compute_dask(client, paths, traj_path, out_dir, options, feedback)
            else:
                outs, rows = self.compute_local(paths, traj_path, out_dir, options, feedback, cancel)
        result = {"OUTPUT": out_dir, "STRIPS_OUT": outs}
        report_path = self.parameterAsFileOutput(parameters, "REPORT", context)
        if report_path:
            rep = bridge.engine("report").Report("Intensity correction")
            rep.table(rows, ["strip", "points", "R_ref (m)", "extinction (1/km)", "clipped", "no normal"],
                      caption="Per-strip correction (Habib Eq. 35-36)")
            self.write_output(report_path, rep.save)
            result["REPORT"] = report_path
        return result

    def compute_dask(self, client, paths, traj_path, out_dir, options, feedback):
        """One Dask task per file (lidarcal.distributed.run_files of the streamed correction, per
        flight line as ``lidarcal intensity``); the trajectory is read once per CRS and time system."""
        chunked = bridge.engine("io.chunked")
        streamed = bridge.engine("radiometry.streamed")
        dist = bridge.engine("distributed")
        groups = {}
        for path in paths:
            with chunked.open_chunks(path) as src:
                key = (str(src.crs), src.time_system)
                groups.setdefault(key, (src.crs, src.time_system, []))[2].append(path)
        done = {}
        for crs, time_system, group in groups.values():
            traj = bridge.engine("trajectory").read_trajectory(traj_path, crs=crs, time_system=time_system)
            pairs = [(p, os.path.join(out_dir, os.path.splitext(os.path.basename(p))[0] + "_icorr.laz"))
                     for p in group]

            def run(_folder, group=group, pairs=pairs, traj=traj):   # each worker writes its file atomically
                got = dist.run_files(client, streamed.correct_intensity_file, pairs, traj,
                                     diagnostics=self.diagnostics, **options)
                done.update({p: (b, s) for p, (_a, b), s in zip(group, pairs, got)})

            self.write_output(out_dir, run)
        outs, rows = [], []
        for path in paths:
            dst, s = done[path]
            stem = os.path.splitext(os.path.basename(path))[0]
            outs.append(dst)
            rows.append([stem, s["points"], s["reference_range"], s["extinction"] * 1000.0, s["n_clipped"],
                         s["n_no_normal"]])
            feedback.pushInfo(tr("%s: R_ref %.1f m, %d clipped, %d without normal") %
                              (stem, s["reference_range"], s["n_clipped"], s["n_no_normal"]))
        return outs, rows

    def compute_local(self, paths, traj_path, out_dir, options, feedback, cancel):
        las = bridge.engine("io.las")
        radiometry = bridge.engine("radiometry")
        outs, rows, traj, traj_key = [], [], None, None
        for i, path in enumerate(paths):
            cancel.check()
            strip = las.read_las(path)
            key = (str(strip.crs), strip.time_system)
            if traj is None or key != traj_key:
                traj, traj_key = read_trajectory_for(strip, traj_path), key
            res = radiometry.correct_strip(strip, traj, cancel=cancel,
                                           progress=bridge.progress_for(feedback, i / len(paths), (i + 0.9) / len(paths)),
                                           **options)
            stem = os.path.splitext(os.path.basename(path))[0]
            dst = os.path.join(out_dir, stem + "_icorr.laz")
            self.write_output(dst, radiometry.write_corrected_strip, strip, res, diagnostics=self.diagnostics)
            outs.append(dst)
            s = res.summary()
            rows.append([stem, s["points"], s["reference_range_m"], s["extinction_per_km"], s["n_clipped"],
                         s["n_no_normal"]])
            feedback.pushInfo(tr("%s: R_ref %.1f m, %d clipped, %d without normal") %
                              (stem, s["reference_range_m"], s["n_clipped"], s["n_no_normal"]))
        return outs, rows
