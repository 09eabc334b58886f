"""On-demand error propagation (NGA.SIG.0004 Section 6.3.1, Section 7.2.3, Appendix A).

The sensor covariance at a point's time (NGA Eq. A-1) is interpolated from the modelled
uncertainty metadata: sensor position covariance along the trajectory (Table 6 item 4),
line-of-sight covariance (Table 7 item 2, omega/phi/kappa = the attitude offsets of
:class:`lidarcal.csm.pointcloud.PointCloudModel`) and the range variance (Table 5 item 5).
Between two times the parameters decorrelate as ``rho = exp(-beta |t2 - t1|)`` (Table 8,
Eq. A-5), summarised per group (Eq. A-7), and the cross covariance is formed from SVD
square roots (Eq. A-8 to A-11), so every matrix returned is symmetric positive
semi-definite: the full sensor matrix is ``L (K (x) I) L^T`` with ``L`` block-diagonal
square roots and ``K`` an average of exponential (Ornstein-Uhlenbeck) kernels, which are
positive definite.

Decisions where the spec is silent:
- covariances are interpolated linearly element-wise in time (a convex combination of
  PSD matrices stays PSD); times outside the tables take the end values;
- the seven parameters are ordered as NGA Eq. A-2 (X_S, Y_S, Z_S, omega, phi, kappa, R_S),
  the order of ``lidarcal.csm.pointcloud.PARAM_NAMES``;
- default decorrelation rates (when a file gives none): position 1/60 s^-1 (GNSS/INS
  position errors wander over minutes), line of sight 1/10 s^-1, range 1e3 s^-1 (range noise
  is white).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from lidarcal.csm.accuracy import relative_covariance  # noqa: F401  (re-exported)
from lidarcal.errors import InputError

log = logging.getLogger(__name__)

DEFAULT_BETA_POS = 1.0 / 60.0
DEFAULT_BETA_LOS = 1.0 / 10.0
DEFAULT_BETA_RANGE = 1.0e3


def _sym_stack(cov, n_expected=None, what="covariance"):
    cov = np.asarray(cov, float)
    if cov.ndim == 2:
        cov = cov[None]
    if cov.ndim != 3 or cov.shape[1:] != (3, 3):
        raise InputError(f"{what} has shape {cov.shape}: give (3,3) or (M,3,3)")
    if n_expected is not None and cov.shape[0] not in (1, n_expected):
        raise InputError(f"{what} has {cov.shape[0]} matrices for {n_expected} times")
    if not np.allclose(cov, np.swapaxes(cov, 1, 2), rtol=1e-9, atol=1e-20):
        raise InputError(f"{what} is not symmetric")
    if np.linalg.eigvalsh(cov).min() < -1e-12 * max(np.abs(cov).max(), 1e-30):
        raise InputError(f"{what} is not positive semi-definite")
    return cov


@dataclass
class OnDemandMetadata:
    """Modelled uncertainty metadata of NGA Tables 6, 7, 8 (+ Table 5 range uncertainty).

    pos_time (M,), pos_cov (M,3,3) or (3,3) [m^2, ground frame]; los_time (K,),
    los_cov (K,3,3) or (3,3) [rad^2, omega phi kappa]; range_var [m^2];
    beta_pos, beta_los (3,) or scalar and beta_range [1/s].
    """

    pos_time: np.ndarray
    pos_cov: np.ndarray
    los_time: np.ndarray
    los_cov: np.ndarray
    range_var: float
    beta_pos: np.ndarray = field(default_factory=lambda: np.full(3, DEFAULT_BETA_POS))
    beta_los: np.ndarray = field(default_factory=lambda: np.full(3, DEFAULT_BETA_LOS))
    beta_range: float = DEFAULT_BETA_RANGE

    def __post_init__(self):
        self.pos_time = np.atleast_1d(np.asarray(self.pos_time, float))
        self.los_time = np.atleast_1d(np.asarray(self.los_time, float))
        self.pos_cov = _sym_stack(self.pos_cov, self.pos_time.size, "sensor position covariance")
        self.los_cov = _sym_stack(self.los_cov, self.los_time.size, "line-of-sight covariance")
        self.beta_pos = np.broadcast_to(np.asarray(self.beta_pos, float), (3,)).copy()
        self.beta_los = np.broadcast_to(np.asarray(self.beta_los, float), (3,)).copy()
        self.range_var = float(self.range_var)
        self.beta_range = float(self.beta_range)
        if (np.any(self.beta_pos < 0) or np.any(self.beta_los < 0) or self.beta_range < 0
                or self.range_var < 0):
            raise InputError("decorrelation rates beta and the range variance must be >= 0")
        for t, what in ((self.pos_time, "position"), (self.los_time, "line-of-sight")):
            if t.size > 1 and np.any(np.diff(t) <= 0):
                raise InputError(f"{what} covariance times must increase strictly")

    @classmethod
    def from_uncertainty(cls, unc: dict, time_span=(0.0, 1.0), **betas):
        """Constant metadata from a TPU uncertainty dict (:func:`lidarcal.csm.uncertainty.load_uncertainty`).

        Position: GNSS sigmas plus lever-arm sigmas (taken isotropic, ground frame);
        line of sight: IMU + boresight (+ scan angle on omega, beam divergence / 4 on omega, phi).
        """
        from lidarcal.csm.uncertainty import normalise_uncertainty
        u = normalise_uncertainty(unc)
        lever = max(u["lever_arm_x"], u["lever_arm_y"], u["lever_arm_z"]) ** 2
        pos = np.diag([u["sensor_x"] ** 2 + lever, u["sensor_y"] ** 2 + lever, u["sensor_z"] ** 2 + lever])
        bd = (u["beam_divergence"] / 4) ** 2
        los = np.diag([u["roll"] ** 2 + u["boresight_roll"] ** 2 + u["scan_angle"] ** 2 + bd,
                       u["pitch"] ** 2 + u["boresight_pitch"] ** 2 + bd,
                       u["yaw"] ** 2 + u["boresight_yaw"] ** 2])
        t = np.asarray(time_span, float)
        return cls(t, np.stack([pos] * t.size), t, np.stack([los] * t.size), u["range"] ** 2, **betas)

    def to_dict(self):
        return {"pos_time": self.pos_time.tolist(), "pos_cov": self.pos_cov.tolist(),
                "los_time": self.los_time.tolist(), "los_cov": self.los_cov.tolist(),
                "range_var": self.range_var, "beta_pos": self.beta_pos.tolist(),
                "beta_los": self.beta_los.tolist(), "beta_range": self.beta_range}

    @classmethod
    def from_dict(cls, d):
        try:
            return cls(d["pos_time"], d["pos_cov"], d["los_time"], d["los_cov"], d["range_var"],
                       d.get("beta_pos", DEFAULT_BETA_POS), d.get("beta_los", DEFAULT_BETA_LOS),
                       d.get("beta_range", DEFAULT_BETA_RANGE))
        except KeyError as exc:
            raise InputError(f"on-demand metadata lacks {exc}: give pos_time, pos_cov, los_time, los_cov, "
                             "range_var") from None

    # ---- NGA Eq. A-1
    def blocks_at(self, t):
        """Interpolated position (N,3,3), LOS (N,3,3) covariance and range variance (N,) at times t."""
        t = np.atleast_1d(np.asarray(t, float))

        def interp(tt, cov):
            if cov.shape[0] == 1:
                return np.broadcast_to(cov, (t.size, 3, 3)).copy()
            flat = cov.reshape(cov.shape[0], 9)
            return np.stack([np.interp(t, tt, flat[:, k]) for k in range(9)], -1).reshape(-1, 3, 3)

        return interp(self.pos_time, self.pos_cov), interp(self.los_time, self.los_cov), \
            np.full(t.size, self.range_var)

    def sensor_covariance(self, t):
        """NGA Eq. A-1: the 7x7 sensor covariance at each time, (N,7,7)."""
        P, L, r = self.blocks_at(t)
        C = np.zeros((P.shape[0], 7, 7))
        C[:, :3, :3] = P
        C[:, 3:6, 3:6] = L
        C[:, 6, 6] = r
        return C

    def summary_decorrelation(self, t1, t2):
        """NGA Eq. A-5 and A-7: (rho_pos, rho_orien, rho_range) for time pairs (broadcast)."""
        dt = np.abs(np.asarray(t2, float) - np.asarray(t1, float))[..., None]
        rho_pos = np.exp(-self.beta_pos * dt).mean(-1)
        rho_orien = np.exp(-self.beta_los * dt).mean(-1)
        rho_range = np.exp(-self.beta_range * dt[..., 0])
        return rho_pos, rho_orien, rho_range


def sqrtm_psd(C):
    """Matrix square root of symmetric PSD matrices by SVD (NGA Eq. A-9, A-10): U D^1/2 U^T."""
    C = np.asarray(C, float)
    U, d, _ = np.linalg.svd(0.5 * (C + np.swapaxes(C, -1, -2)))
    return (U * np.sqrt(np.clip(d, 0, None))[..., None, :]) @ np.swapaxes(U, -1, -2)


def cross_sensor_covariance(meta: OnDemandMetadata, t1, t2):
    """NGA Eq. A-11: 7x7 sensor covariance between times t1 and t2."""
    P, L, r = meta.blocks_at([t1, t2])
    rp, ro, rr = meta.summary_decorrelation(t1, t2)
    sp, so = sqrtm_psd(P), sqrtm_psd(L)
    C = np.zeros((7, 7))
    C[:3, :3] = rp * sp[0] @ sp[1].T
    C[3:6, 3:6] = ro * so[0] @ so[1].T
    C[6, 6] = rr * np.sqrt(r[0] * r[1])
    return C


def full_sensor_covariance(meta: OnDemandMetadata, times):
    """NGA Eq. A-4: the (7n, 7n) sensor covariance of n points (diagonal blocks Eq. A-1,
    off-diagonal blocks Eq. A-11). Vectorised: block (i,j) = rho_ij * R_i R_j^T."""
    t = np.atleast_1d(np.asarray(times, float))
    n = t.size
    P, L, r = meta.blocks_at(t)
    sp, so = sqrtm_psd(P), sqrtm_psd(L)
    rp, ro, rr = meta.summary_decorrelation(t[:, None], t[None, :])
    out = np.zeros((n, 7, n, 7))
    out[:, :3, :, :3] = rp[:, None, :, None] * np.einsum("iab,jcb->iajc", sp, sp)
    out[:, 3:6, :, 3:6] = ro[:, None, :, None] * np.einsum("iab,jcb->iajc", so, so)
    sr = np.sqrt(r)
    out[:, 6, :, 6] = rr * sr[:, None] * sr[None, :]
    out = out.reshape(7 * n, 7 * n)
    return 0.5 * (out + out.T)


def ground_covariance(model, xyz, times, meta: OnDemandMetadata, meas_cov=None, adjustment_cov=None):
    """NGA Eq. A-12, A-13 (and Eq. 65): the full (3n, 3n) ground covariance of n model points.

    ``A`` are the ModelToGround partials of ``model`` (NGA Eq. A-2) at each point,
    ``Sigma`` the on-demand sensor covariance (Eq. A-4). ``meas_cov`` ((3,3), (n,3,3) or
    (3n,3n)) is the mensuration covariance Sigma_meas. ``adjustment_cov`` (7,7) adds the
    covariance of the swath's adjusted parameters (one set for all points, so fully
    correlated between points), e.g. after a block adjustment.
    """
    xyz = np.atleast_2d(np.asarray(xyz, float))
    t = np.atleast_1d(np.asarray(times, float))
    n = xyz.shape[0]
    A = model.model_to_ground_partials(xyz, t)  # (n,3,7)
    S = full_sensor_covariance(meta, t).reshape(n, 7, n, 7)
    G = np.einsum("iak,ikjl,jbl->iajb", A, S, A).reshape(3 * n, 3 * n)
    if adjustment_cov is not None:
        Af = A.reshape(3 * n, 7)
        G = G + Af @ np.asarray(adjustment_cov, float) @ Af.T
    if meas_cov is not None:
        G = G + _meas_matrix(meas_cov, n)
    return 0.5 * (G + G.T)


def _meas_matrix(meas, n):
    meas = np.asarray(meas, float)
    if meas.shape == (3 * n, 3 * n):
        return meas
    meas = np.broadcast_to(meas, (n, 3, 3))
    out = np.zeros((3 * n, 3 * n))
    for i in range(n):  # n is the (small) number of mensurated points, not the cloud size
        out[3 * i:3 * i + 3, 3 * i:3 * i + 3] = meas[i]
    return out


def point_covariances(model, xyz, times, meta: OnDemandMetadata):
    """NGA Eq. A-3 at many points at once: (N,3,3) absolute covariances (no cross terms)."""
    A = model.model_to_ground_partials(xyz, times)
    C = meta.sensor_covariance(times)
    out = A @ C @ np.swapaxes(A, -1, -2)
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def relative_point_covariance(model, p1, t1, p2, t2, meta: OnDemandMetadata, meas_cov=None):
    """NGA Eq. A-14, A-15: relative error covariance (3,3) of two model points."""
    full = ground_covariance(model, np.stack([p1, p2]), [t1, t2], meta, meas_cov)
    return relative_covariance(full, 0, 1)
