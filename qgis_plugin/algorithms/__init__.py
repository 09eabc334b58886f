"""The lidarcal Processing algorithms, in workflow order."""
from .calibrate import ApplyCalibration, CalibrateStrips
from .classify import AccuracyAssessment, MaximumLikelihood
from .intensity import CorrectIntensity
from .quality import StripQualityReport
from .rasters import MakeDsm, MakeIntensity
from .setup import InstallDependencies
from .simulate import SimulateMission
from .tpu import PropagatedUncertainty
from .trajectory import RebuildTrajectory

ALGORITHMS = [SimulateMission, RebuildTrajectory, CalibrateStrips, ApplyCalibration, StripQualityReport,
              CorrectIntensity, PropagatedUncertainty, MakeDsm, MakeIntensity, MaximumLikelihood, AccuracyAssessment,
              InstallDependencies]


def all_algorithms():
    return [cls() for cls in ALGORITHMS]
