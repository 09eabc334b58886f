"""CSM-style sensor models (NGA.SIG.0004 Sections 6-7, Appendices A-C).

Public API: :class:`PointCloudModel` (ground-space model with the key functions of NGA 6.1),
:func:`point_tpu` / :func:`load_uncertainty` (per-point TPU), on-demand propagation
(:mod:`lidarcal.csm.propagation`, Appendix A), pre-computed covariance sets
(:mod:`lidarcal.csm.precomputed`, Appendix B), block adjustment (:mod:`lidarcal.csm.block`,
NGA 6.2), the calibration tie-in (:mod:`lidarcal.csm.caltie`), the frame-scanner model
(:class:`FrameSensorModel`, NGA Eq. 14-56) and CE/LE (:mod:`lidarcal.csm.accuracy`, NGA 6.3).
"""
from lidarcal.csm.pointcloud import PARAM_NAMES, Navigation, PointCloudModel, propagate, to_ecef
from lidarcal.csm.uncertainty import UNCERTAINTY_KEYS, load_uncertainty
from lidarcal.csm.tpu import covariance_matrices, point_tpu, tpu_file
from lidarcal.csm.propagation import OnDemandMetadata, ground_covariance, relative_covariance
from lidarcal.csm.precomputed import CovarianceSets, get_precomputed_covariance, read_sets, write_with_sets
from lidarcal.csm.block import BlockResult, TieObservations, block_adjust
from lidarcal.csm.caltie import corrected_covariance, covariance_sets_for_calibration

__all__ = ["PARAM_NAMES", "Navigation", "PointCloudModel", "propagate", "to_ecef",
           "UNCERTAINTY_KEYS", "covariance_matrices", "load_uncertainty", "point_tpu", "tpu_file",
           "OnDemandMetadata", "ground_covariance", "relative_covariance",
           "CovarianceSets", "get_precomputed_covariance", "read_sets", "write_with_sets",
           "BlockResult", "TieObservations", "block_adjust",
           "corrected_covariance", "covariance_sets_for_calibration"]

from lidarcal.csm.accuracy import ce, ce_le, ce_probability, empirical_ce, empirical_le, le
from lidarcal.csm.frame import FRAME_PARAM_NAMES, FrameSensorModel
from lidarcal.csm.frame_resection import ResectionResult, resect

__all__ += ["ce", "ce_le", "ce_probability", "empirical_ce", "empirical_le", "le",
            "FRAME_PARAM_NAMES", "FrameSensorModel", "ResectionResult", "resect"]
