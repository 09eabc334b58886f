"""Processing algorithm: simulate a demo mission (strips, SBET, control, truth)."""
import math
import os

from qgis.core import (QgsProcessingException, QgsProcessingOutputFile,
                       QgsProcessingOutputMultipleLayers, QgsProcessingOutputNumber,
                       QgsProcessingParameterEnum, QgsProcessingParameterFolderDestination,
                       QgsProcessingParameterNumber, QgsProcessingParameterString)

from .. import compat
from .. import engine as bridge
from .. import samples
from .base import LidarcalAlgorithm, tr

PRESETS = ("small", "bcit")
ANGLES = ("dw", "dphi", "dk")
ARCSEC = math.pi / (180.0 * 3600.0)


def parse_biases(text):
    """'dX=0.1, dw=20' -> {'dX': 0.1, 'dw': 20 arc-seconds in rad}; '' -> None (preset defaults).

    Decision: the dialog speaks arc-seconds for the boresight angles (docs/conventions.md Section 7) and
    metres / unitless for the others; the engine gets radians.
    """
    text = (text or "").strip()
    if not text:
        return None
    from lidarcal.biasmodel import PARAM_NAMES
    out = {}
    for item in text.replace(";", ",").split(","):
        if not item.strip():
            continue
        if "=" not in item:
            raise QgsProcessingException(tr("bias '%s' is not name=value; write e.g. dX=0.1, dw=20") % item.strip())
        name, value = (s.strip() for s in item.split("=", 1))
        if name not in PARAM_NAMES:
            raise QgsProcessingException(tr("unknown bias name '%s'; use one of %s") % (name, ", ".join(PARAM_NAMES)))
        try:
            v = float(value)
        except ValueError:
            raise QgsProcessingException(tr("bias %s=%s is not a number") % (name, value))
        out[name] = v * ARCSEC if name in ANGLES else v
    return out


class SimulateMission(LidarcalAlgorithm):
    NAME = "simulate"
    DISPLAY = "Simulate mission (demo data)"
    GROUP = "Demo data"
    GROUP_ID = "demo"
    HELP = ("Simulates an airborne LiDAR mission with known system biases: overlapping LAZ strips, "
            "an SBET trajectory (and a CSV copy), ground control points and the truth. Use it to "
            "try the workflow or to check calibration against known answers.\n\n"
            "Preset: 'small' (a few strips, seconds) or 'bcit' (the Habib 2011 test-field layout).\n"
            "Biases: empty for the preset's biases, or e.g. 'dX=0.1, dw=20, dphi=-15' with lever "
            "arms and range in metres, boresight angles in arc-seconds, dS unitless.\n\n"
            "For the classification demo it also writes land-cover training and check points "
            "(GeoPackage, field 'class': 2 soil, 3 grass, 5 tree, 6 built-up) taken from cells of a "
            "single class in the strips' LAS classification.")

    def initAlgorithm(self, config=None):
        self.addParameter(QgsProcessingParameterEnum("PRESET", tr("Preset"), options=list(PRESETS), defaultValue=0))
        self.addParameter(QgsProcessingParameterNumber("SEED", tr("Random seed"),
                                                       compat.INTEGER, 1, minValue=0))
        self.addParameter(QgsProcessingParameterString("BIASES", tr("Biases (empty = preset)"),
                                                       optional=True, defaultValue=""))
        self.addParameter(QgsProcessingParameterFolderDestination("OUTPUT", tr("Output folder")))
        self.addOutput(QgsProcessingOutputMultipleLayers("STRIPS", tr("Strips")))
        self.addOutput(QgsProcessingOutputFile("TRAJECTORY", tr("SBET trajectory")))
        self.addOutput(QgsProcessingOutputFile("TRAJECTORY_CSV", tr("Trajectory (CSV)")))
        self.addOutput(QgsProcessingOutputFile("CONTROL", tr("Control points")))
        self.addOutput(QgsProcessingOutputFile("TRUTH", tr("Truth (npz)")))
        self.addOutput(QgsProcessingOutputFile("TRAINING", tr("Land-cover training points")))
        self.addOutput(QgsProcessingOutputFile("CHECK", tr("Land-cover check points")))
        self.addOutput(QgsProcessingOutputNumber("N_STRIPS", tr("Number of strips")))

    def compute(self, parameters, context, feedback):
        sim = bridge.engine("simulate")
        preset = PRESETS[self.parameterAsEnum(parameters, "PRESET", context)]
        seed = self.parameterAsInt(parameters, "SEED", context)
        biases = parse_biases(self.parameterAsString(parameters, "BIASES", context))
        out = self.out_dir(self.parameterAsString(parameters, "OUTPUT", context))
        feedback.pushInfo(tr("simulating the %s mission into %s") % (preset, out))
        mission = sim.simulate(preset, out, seed=seed, biases=biases, progress=bridge.progress_for(feedback))
        strips = [str(p) for p in mission.strip_paths]
        feedback.pushInfo(tr("%d strips, trajectory %s") % (len(strips), mission.sbet_path))
        training, check = os.path.join(out, "landcover_training.gpkg"), os.path.join(out, "landcover_check.gpkg")
        n_t, n_c = samples.class_samples(strips, training, check, seed=seed)
        feedback.pushInfo(tr("land-cover samples from the LAS classification: %d training, %d check points")
                          % (n_t, n_c))
        self.load_on_completion(context, training, "training points", "TRAINING", vector=True)
        self.load_on_completion(context, check, "check points", "CHECK", vector=True)
        return {"TRAINING": training, "CHECK": check, "OUTPUT": out, "STRIPS": strips, "TRAJECTORY": str(mission.sbet_path),
                "TRAJECTORY_CSV": str(mission.csv_path or ""), "CONTROL": str(mission.control_path or ""),
                "TRUTH": str(getattr(mission, "truth_path", "") or ""), "N_STRIPS": len(strips)}
