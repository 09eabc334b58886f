"""Calibration tie-in: the covariance of a calibrated (corrected) point cloud.

The corrected coordinates are ``X_corr = X_biased - A(x, z, k, beta) delta`` (Habib Eq. 13,
docs/conventions.md Section 2) with ``A`` the 3x8 design block of Habib Eq. 8
(:func:`lidarcal.biasmodel.design_matrix`). A calibration's parameter covariance
``C_delta`` (8x8, order dX, dY, dZ, dw, dphi, dk, dr, dS; Habib Eq. 26) therefore gives each
corrected point the covariance ``A C_delta A^T`` (NGA Eq. A-3 with the calibration as the
sensor parameters), computed element-wise without building (N,3,8) stacks for long
clouds. The points are then grouped into NGA pre-computed covariance sets (Appendix B), so
``apply`` can store a ``CovarianceSetID`` per point and the set table.

Decisions where the spec is silent: parameters held fixed by the calibration have zero
rows/columns in ``C_delta`` and so add nothing; an optional per-point ``extra_cov`` (e.g.
the TPU of :func:`lidarcal.csm.point_tpu`) is added as independent; the calibration errors
are common to all points of the calibrated strips, so the sets are given beta = 0 (no
decorrelation with distance) unless the caller says otherwise.
"""
from __future__ import annotations

import numpy as np

from lidarcal.biasmodel import design_matrix
from lidarcal.csm.precomputed import CovarianceSets, group_covariances
from lidarcal.errors import InputError


def _check_cov(cov_delta):
    C = np.asarray(cov_delta, float)
    if C.shape != (8, 8):
        raise InputError(f"calibration covariance has shape {C.shape}: give the 8x8 matrix in the order "
                         "dX, dY, dZ, dw, dphi, dk, dr, dS (CalibrationResult covariance)")
    if not np.all(np.isfinite(C)):
        raise InputError("calibration covariance holds NaN/inf: set parameters that were not solved to 0")
    if not np.allclose(C, C.T, rtol=1e-8, atol=1e-20):
        raise InputError("calibration covariance is not symmetric")
    if np.linalg.eigvalsh(C).min() < -1e-10 * max(np.abs(C).max(), 1e-30):
        raise InputError("calibration covariance is not positive semi-definite")
    return 0.5 * (C + C.T)


def corrected_covariance(geom, cov_delta, S=1.0, chunk=1_000_000):
    """Per-point (N,3,3) covariance of Habib Eq. 13 corrected points: ``A C_delta A^T``."""
    C = _check_cov(cov_delta)
    x = np.atleast_1d(np.asarray(geom.x, float))
    n = x.size
    out = np.empty((n, 3, 3))
    for s in range(0, n, chunk):   # chunks bound the (chunk,3,8) temporary
        e = min(n, s + chunk)
        A = design_matrix(geom.x[s:e], geom.z[s:e], geom.k[s:e], geom.beta[s:e], S)
        out[s:e] = np.einsum("nai,ij,nbj->nab", A, C, A, optimize=True)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def covariance_sets_for_calibration(geom, cov_delta, S=1.0, extra_cov=None, rel_step=0.05,
                                    corr_step=0.05, beta=(0.0, 0.0, 0.0), angles=(0.0, 0.0, 0.0),
                                    metadata=None):
    """Group the corrected cloud's per-point covariances into NGA covariance sets.

    Returns ``(set_ids (N,) uint32, sets: CovarianceSets)``; write them with
    :func:`lidarcal.csm.precomputed.write_with_sets` (extra dimension + VLR + sidecar).
    """
    cov = corrected_covariance(geom, cov_delta, S)
    if extra_cov is not None:
        cov = cov + np.broadcast_to(np.asarray(extra_cov, float), cov.shape)
    set_ids, ids, set_cov = group_covariances(cov, rel_step=rel_step, corr_step=corr_step)
    md = {"source": "lidarcal calibration (Habib Eq. 13, 26)"}
    md.update(metadata or {})
    return set_ids, CovarianceSets(ids, set_cov, beta=beta, angles=angles, metadata=md)
