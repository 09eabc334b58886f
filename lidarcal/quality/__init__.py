"""Strip and control quality assessment (Habib Section 2.4 and 5.2, Tables 3-4, Figure 4).

The package, one module per concept: :mod:`.icpatch` (strip-pair transforms),
:mod:`.checkpoints` (check points against TIN surfaces), :mod:`.profiles` (profile lines and
figures), :mod:`.assess` (the whole assessment, :class:`QualityResult`) and :mod:`.report` (its
HTML sections and the calibration report). Every public name is importable from
``lidarcal.quality``.

* **Relative accuracy** (Habib Section 2.4, Table 3): for a pair of overlapping strips, the
  3D rigid-body transformation ``(XT, YT, ZT, omega, phi, kappa)`` that co-aligns them,
  estimated by iterative closest patch (ICPatch): points of strip A are paired with TIN
  patches of strip B (:func:`lidarcal.correspondence.point_to_patch`, Habib Section 2.3.1),
  the six parameters are estimated by least squares on the normal distances, A is moved,
  the pairs are searched again, until the update is negligible (:func:`strip_pair_transform`).
* **Absolute accuracy** (Habib Table 4): check points against the strips' TIN surfaces
  (:func:`check_point_accuracy`): mean, standard deviation and RMSE per axis and in total.
* **Profiles** across a building through the overlapping strips, before and after (Habib
  Figure 4, :func:`profile_figure`).
* :func:`assess_quality` runs all of it for a set of strips, before and (given a
  calibration) after the Habib Eq. 13 reconstruction, and returns a :class:`QualityResult`.

Decisions where the paper is silent (also in docs/quality.md):

- The transformation maps strip A onto strip B:
  ``X_B = c + T + R(omega, phi, kappa) (X_A - c)``, ``c`` the centroid of A's overlap
  points, ``R = R_x(omega) R_y(phi) R_z(kappa)`` with right-handed, counter-clockwise
  positive rotations about the ground X, Y, Z axes (scipy ``from_euler('XYZ')``). A
  discrepancy "B lies 0.3 m east of A" is ``XT = +0.3``.
- Linearisation of one ICPatch step (about the current estimate, ``r = X_A' - c``):
  ``n . dT + (r x n) . dtheta = -d`` with ``d`` the signed normal distance of the moved A
  point to its B patch; the update is composed exactly (``R <- dR R``, ``T <- dT + dR T``).
- Parameters the overlap cannot determine (flat terrain gives no planimetric shift and no
  kappa) are held at zero, flagged ``'fixed'`` and given no sigma, never solved into noise.
- From the second iteration on the pairs get Tukey biweights (c = 4.685) on their normal
  distance, scale = 1.4826 MAD; ``Cov = sigma0^2 N^-1`` (Habib Eq. 26 / 28 analogue) with
  ``sigma0^2 = sum w e^2 / (q - m)``. Neighbouring points are correlated, so the sigmas are
  formal (optimistic).
- ``rms_before``/``rms_after``: RMS normal distance of the accepted pairs at the identity and
  at the final transformation (pairs within ``max_distance``; rough patches are rejected).
- Check-point residuals are LiDAR minus control. A TIN fixes a height at a given XY, not a
  planimetric position, so a check point on a surface measures dZ only; dX and dY are
  reported as not measurable (``None``), ``total`` is then the RMSE of dZ. For points with
  full 3D coordinates the normal distance to the TIN triangle is also reported (axis
  ``'N'``). The standard deviation uses ``ddof=1`` (Habib Table 4 reads that way).
"""
from .icpatch import (ARCSEC, TRANSFORM_NAMES, TRANSFORM_UNITS, PairTransform, apply_transform,
                      rotation_matrix, strip_pair_transform)
from .checkpoints import AXES, check_point_accuracy
from .profiles import (STRIP_COLOURS, auto_profile_line, auto_profile_lines, profile_figure,
                       profile_points)
from .assess import QualityResult, _calibration_delta, assess, assess_arrays, assess_quality
from .report import calibration_report, quality_report

__all__ = ["ARCSEC", "AXES", "TRANSFORM_NAMES", "TRANSFORM_UNITS", "PairTransform", "QualityResult",
           "STRIP_COLOURS", "apply_transform", "assess", "assess_arrays", "assess_quality",
           "auto_profile_line", "auto_profile_lines", "calibration_report", "check_point_accuracy",
           "profile_figure", "profile_points", "quality_report", "rotation_matrix",
           "strip_pair_transform"]
