"""Quasi-rigorous LiDAR system calibration (Habib Section 2, steps 1-7) and reconstruction (Eq. 13).

The package, step by step (docs/calibration.md): :mod:`.options` (``DEFAULTS``), :mod:`.steps`
(plan pairs and tiles, geometry, estimability, one iteration's sums, covariance, result),
:mod:`.nuisance` (the GNSS/INS error nuisances), :mod:`.observations` (Habib Eq. 11, 12 per
tile / control point), :mod:`.core` (``calibrate``), :mod:`.result` (``CalibrationResult``),
:mod:`.apply` (Eq. 13, ``apply_calibration``).

``calibrate`` ties together :mod:`lidarcal.trajectory` (x, z, k, beta per point, conventions
Section 1), :mod:`lidarcal.correspondence` (point-to-TIN-patch pairs, Habib Section 2.3.1),
:mod:`lidarcal.biasmodel` (Habib Eq. 8 design blocks) and :mod:`lidarcal.adjustment` (the
modified least squares of Habib Eq. 25, 26, 28):

1. per strip pair and per tile, pairs of S1 points with S2 TIN patches; Habib Eq. 11
   observation ``X_A - X_B = (A_A - A_B) delta`` reduced along the patch normal;
2. per control point and strip covering it, Habib Eq. 12 ``X_c - X_B = -A_B delta``;
3. the tiles' partial normal equations are added (threads), the estimable parameters are
   chosen (Habib Section 2.2 rules, then the normal matrix), the system is solved;
4. the strips are reconstructed with the estimate (Habib Eq. 13), correspondences are found
   again, and the estimate refined until the change is below ``tol`` standard deviations.

Decisions where the paper is silent are listed in docs/calibration.md; the important ones:
observations use the *biased* coordinates while correspondences are searched on the
*corrected* ones (so the estimate is always the total bias); from the second iteration on,
pairs get Tukey biweights on their normal distance (robust scale from the previous
iteration) so vegetation and changed ground fall out; the GNSS/INS trajectory errors are
nuisance parameters (``nuisance=True``): per strip six error series sampled every
``nuisance_seconds`` and interpolated linearly, with the exact precision of a first-order
Gauss-Markov process as prior (:func:`gauss_markov_precision`), so the bias sigmas include
them; each reported sigma is the larger of the augmented model's and a cluster-robust one over
blocks of ``cluster_seconds``, plus the "consider" effect of parameters held fixed
(``consider_sigma``); the range bias is estimated from the control only
(``dr_from_strips=False``) but its effect on the strip pairs is carried at the current
estimate, never dropped.
"""
from __future__ import annotations

from .apply import apply_calibration, fast_geometry, trajectory_error_at
from .core import build_result, calibrate
from .nuisance import NUISANCE_NAMES, gauss_markov_precision
from .observations import (_NUI_COLS, _choose_tiles, _control_field, _control_task, _eligible,
                           _nuisance_block, _Pair, _pair_tile_task, _search_opts,
                           _StripData, _TileCache, _with_nuisances)
from .options import DEFAULTS, M, _options, _select_params, error_model_options
from .result import CalibrationResult

__all__ = ["calibrate", "CalibrationResult", "apply_calibration", "trajectory_error_at",
           "fast_geometry", "error_model_options", "gauss_markov_precision", "DEFAULTS",
           "NUISANCE_NAMES", "M"]
