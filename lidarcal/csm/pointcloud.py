"""Ground-space point-cloud sensor model (NGA.SIG.0004 Section 6.1, CSM 3.0.3 ``PointCloudGM``).

The model follows NGA Section 6.1: the *model* coordinates are the point cloud as delivered
(projected coordinates of the cloud CRS), the *ground* coordinates are the model coordinates
corrected with the current values of the adjustable sensor parameters (NGA 6.1.5
ModelToGround, 6.1.6 GroundToModel).

Adjustable parameters (NGA 6.1.3), in this order::

    dX, dY, dZ        sensor position offsets, ground frame (m)
    domega, dphi, dkappa  attitude offsets: small roll, pitch, yaw rotations about the
                      platform x (forward), y (right wing), z (down) axes (rad)
    dR                range bias (m)

Replacement sensor equation (a generic form of NGA Eq. 3 for ground-space data: the point is
re-pointed from the sensor position at its time, the firing geometry being recovered from
the point and the trajectory)::

    r      = X_model - S(t)                                  line of sight, ground frame
    X_gnd  = S(t) + dS + Q(t) R(d) Q(t)^T r (1 + dR/|r|)     model_to_ground
    v      = Q(t) R(d)^T Q(t)^T (X_gnd - S(t) - dS)
    X_mod  = S(t) + v (1 - dR/|v|)                           ground_to_model (exact inverse)

with ``Q(t)`` the platform-to-ground rotation (NED attitude roll/pitch/heading, then NED to
the local east-north-up frame of the projected CRS) and ``R(d) = Rz(dkappa) Ry(dphi)
Rx(domega)`` (NGA Eq. 49 sequence in the platform frame).

Decisions where the spec is silent:
- ground coordinates stay in the cloud's projected CRS (east, north, up); the ECEF step of
  NGA 6.1.5 is a pure change of frame that ``to_ecef`` applies on request;
- grid convergence is neglected when the heading is turned into a grid azimuth (it only
  mixes the roll and pitch axes by the convergence angle, < 2 deg inside a UTM zone);
- a trajectory without roll/pitch uses 0; without heading, the azimuth of the velocity.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass

import numpy as np

from lidarcal.errors import InputError
from lidarcal.sensor.rotations import euler_zyx, euler_zyx_derivatives

log = logging.getLogger(__name__)

PARAM_NAMES = ("dX", "dY", "dZ", "domega", "dphi", "dkappa", "dR")
NPARAM = len(PARAM_NAMES)
#: a-priori standard deviations used when the caller gives none (m, rad, m)
DEFAULT_SIGMAS = (0.05, 0.05, 0.10, 5e-5, 5e-5, 7e-5, 0.02)

# NED -> ENU (east = NED y, north = NED x, up = -NED z)
_NED2ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


# --------------------------------------------------------------------------- rotations
def rot_xyz(omega, phi, kappa):
    """Rz(kappa) Ry(phi) Rx(omega) -> (..., 3, 3): :func:`lidarcal.sensor.rotations.euler_zyx`
    with roll ``omega``, pitch ``phi``, yaw ``kappa`` (docs/conventions.md Section 4)."""
    return euler_zyx(omega, phi, kappa)


def rot_xyz_derivatives(omega, phi, kappa):
    """Analytic d/domega, d/dphi, d/dkappa of :func:`rot_xyz` -> three (..., 3, 3) arrays
    (:func:`lidarcal.sensor.rotations.euler_zyx_derivatives`)."""
    return euler_zyx_derivatives(omega, phi, kappa)


def platform_to_ground(roll, pitch, heading):
    """Platform (x fwd, y right, z down) to local ENU rotation Q (..., 3, 3).

    NED attitude ``Rz(heading) Ry(pitch) Rx(roll)`` (docs/conventions.md Section 4, M_VER of NGA Eq. 3)
    followed by NED -> ENU. Heading is the navigation azimuth, clockwise from north.
    """
    return _NED2ENU @ rot_xyz(roll, pitch, heading)


# --------------------------------------------------------------------------- navigation
@dataclass
class Navigation:
    """Trajectory samples the model interpolates (NGA Table 6): time, position, attitude.

    Built from anything with ``time``, ``xyz`` and optional ``roll``, ``pitch``, ``heading``
    attributes (``lidarcal.trajectory.Trajectory``) or keys (dict).
    """

    time: np.ndarray
    xyz: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray  # unwrapped, radians, clockwise from grid north

    @classmethod
    def from_any(cls, traj) -> "Navigation":
        if isinstance(traj, Navigation):
            return traj
        get = (lambda k: traj.get(k)) if isinstance(traj, dict) else (lambda k: getattr(traj, k, None))
        t = get("time")
        xyz = get("xyz")
        if t is None or xyz is None:
            raise InputError("trajectory has no 'time' or 'xyz': give a lidarcal.trajectory.Trajectory "
                             "or a dict with time (M,), xyz (M,3) and optional roll/pitch/heading (rad)")
        t = np.asarray(t, float)
        xyz = np.asarray(xyz, float)
        if t.ndim != 1 or xyz.shape != (t.size, 3) or t.size < 2:
            raise InputError(f"trajectory arrays have shapes time {t.shape}, xyz {xyz.shape}: need (M,) and "
                             "(M, 3) with M >= 2")
        order = np.argsort(t, kind="stable")
        t, xyz = t[order], xyz[order]
        if np.any(np.diff(t) <= 0):
            keep = np.concatenate([[True], np.diff(t) > 0])
            t, xyz, order = t[keep], xyz[keep], order[keep]

        def ang(k):
            a = get(k)
            return None if a is None else np.asarray(a, float)[order]

        roll, pitch, heading = ang("roll"), ang("pitch"), ang("heading")
        conv = ang("convergence")
        if heading is not None and conv is not None:
            heading = heading - conv  # true heading -> grid azimuth (Trajectory.grid_heading)
        zeros = np.zeros_like(t)
        if heading is None:
            v = np.gradient(xyz[:, :2], t, axis=0)
            heading = np.arctan2(v[:, 0], v[:, 1])
            log.info("trajectory has no heading: using the azimuth of the velocity")
        return cls(t, xyz, zeros if roll is None else roll, zeros if pitch is None else pitch,
                   np.unwrap(heading))

    def check_covers(self, t, what="points", tol=None):
        """TimeSpanError when a time lies beyond the trajectory by more than ``tol``
        (default half a sample interval, as :meth:`lidarcal.trajectory.Trajectory.check_covers`)."""
        t = np.asarray(t, float)
        if tol is None:
            tol = 0.5 * float(np.median(np.diff(self.time)))
        if t.size and (t.min() < self.time[0] - tol or t.max() > self.time[-1] + tol):
            from lidarcal.errors import TimeSpanError
            raise TimeSpanError(
                f"{what} times {t.min():.3f}..{t.max():.3f} s are outside the trajectory "
                f"{self.time[0]:.3f}..{self.time[-1]:.3f} s: give the trajectory of this flight and the "
                "same GPS time system (week seconds vs adjusted standard time)")

    def position(self, t):
        t = np.asarray(t, float)
        return np.stack([np.interp(t, self.time, self.xyz[:, i]) for i in range(3)], -1)

    def attitude(self, t):
        t = np.asarray(t, float)
        return tuple(np.interp(t, self.time, a) for a in (self.roll, self.pitch, self.heading))

    def rotation(self, t):
        return platform_to_ground(*self.attitude(t))

    def to_dict(self):
        return {"time": self.time.tolist(), "xyz": self.xyz.tolist(), "roll": self.roll.tolist(),
                "pitch": self.pitch.tolist(), "heading": self.heading.tolist()}


# --------------------------------------------------------------------------- the model
def _as_points(xyz, t):
    xyz = np.asarray(xyz, float)
    single = xyz.ndim == 1
    xyz = np.atleast_2d(xyz)
    if xyz.shape[-1] != 3:
        raise InputError(f"points have shape {xyz.shape}: give (3,) or (N, 3) coordinates")
    t = np.broadcast_to(np.asarray(t, float), (xyz.shape[0],))
    if not np.all(np.isfinite(xyz)) or not np.all(np.isfinite(t)):
        raise InputError("points or times contain NaN/inf: drop those points first")
    return xyz, t, single


class PointCloudModel:
    """NGA point-cloud (ground-space) sensor model with CSM ``PointCloudGM`` key functions.

    Parameters
    ----------
    trajectory : Trajectory-like (see :class:`Navigation`)
    params : (7,) current adjustable parameter values (default zeros), order ``PARAM_NAMES``
    param_cov : (7, 7) a-priori / adjusted parameter covariance (default diag(DEFAULT_SIGMAS^2))
    crs : optional CRS (pyproj.CRS, WKT or EPSG string) of the model coordinates
    name : swath name
    """

    PARAM_NAMES = PARAM_NAMES

    def __init__(self, trajectory, params=None, param_cov=None, crs=None, name="swath"):
        self.nav = Navigation.from_any(trajectory)
        self.params = np.zeros(NPARAM) if params is None else np.array(params, float).reshape(NPARAM)
        if param_cov is None:
            param_cov = np.diag(np.square(DEFAULT_SIGMAS))
        self.set_parameter_covariance(param_cov)
        self.crs = crs
        self.name = name
        self.precomputed = None  # optional lidarcal.csm.precomputed.CovarianceSets
        self.on_demand = None    # optional lidarcal.csm.propagation.OnDemandMetadata (Appendix A)

    # ---- CSM parameter access
    def get_num_parameters(self):
        return NPARAM

    def get_parameter_name(self, index):
        return PARAM_NAMES[index]

    def get_parameter_value(self, index):
        return float(self.params[index])

    def set_parameter_value(self, index, value):
        self.params[index] = float(value)

    def get_parameter_covariance(self, index1=None, index2=None):
        """Covariance of two parameters (CSM getParameterCovariance) or the whole 7x7 matrix."""
        if index1 is None:
            return self.param_cov.copy()
        return float(self.param_cov[index1, index1 if index2 is None else index2])

    def set_parameter_covariance(self, cov, index2=None, value=None):
        """Set the whole 7x7 matrix, or one element with ``(index1, index2, value)``."""
        if index2 is not None:
            i = int(cov)
            self.param_cov[i, index2] = self.param_cov[index2, i] = float(value)
            return
        cov = np.array(cov, float)
        if cov.shape != (NPARAM, NPARAM) or not np.allclose(cov, cov.T, atol=1e-18, rtol=1e-9):
            raise InputError(f"parameter covariance has shape {cov.shape} or is not symmetric: give a "
                             f"symmetric {NPARAM}x{NPARAM} matrix in the order {PARAM_NAMES}")
        if np.linalg.eigvalsh(cov).min() < -1e-12 * max(np.abs(cov).max(), 1e-30):
            raise InputError("parameter covariance is not positive semi-definite: check the sigmas/correlations")
        self.param_cov = 0.5 * (cov + cov.T)

    # ---- geometry helpers
    def _geom(self, t):
        self.nav.check_covers(t)
        return self.nav.position(t), self.nav.rotation(t)

    def _rot(self):
        return rot_xyz(*self.params[3:6])

    # ---- NGA 6.1.5 / 6.1.6
    def model_to_ground(self, xyz, t, param_cov=None, full=False, with_cov=False):
        """NGA 6.1.5 ModelToGround: model (N,3) at times t -> ground (N,3).

        With ``with_cov`` (or a ``param_cov`` given) also returns the propagated covariance
        ``A Sigma_S A^T`` (NGA Eq. A-3; Eq. 65): per point (N,3,3), or the full (3N,3N)
        matrix with ``full=True`` (one parameter set shared by all points of the swath).
        When ``self.on_demand`` holds on-demand metadata (:class:`OnDemandMetadata`), the
        time-varying sensor covariance of NGA Appendix A is added (Eq. A-3 / A-13).
        """
        xm, t, single = _as_points(xyz, t)
        S, Q = self._geom(t)
        r = xm - S
        rho = np.linalg.norm(r, axis=1)
        M = Q @ self._rot() @ np.swapaxes(Q, -1, -2)
        xg = S + self.params[:3] + np.einsum("nij,nj->ni", M, r) * (1 + self.params[6] / rho)[:, None]
        if param_cov is None and not with_cov:
            return xg[0] if single else xg
        C = self.param_cov if param_cov is None else np.asarray(param_cov, float)
        A = self._m2g_partials(r, rho, Q, M)
        cov = propagate(A, C, full=full)
        if self.on_demand is not None:
            # time-varying sensor errors of the on-demand metadata (NGA Appendix A, Eq. A-13)
            from lidarcal.csm.propagation import ground_covariance, point_covariances
            cov = cov + (ground_covariance(self, xm, t, self.on_demand) if full
                         else point_covariances(self, xm, t, self.on_demand))
        return (xg[0], cov[0]) if single and not full else (xg, cov)

    def ground_to_model(self, xyz, t, ground_cov=None, with_cov=False):
        """NGA 6.1.6 GroundToModel (exact inverse of model_to_ground).

        With ``ground_cov`` ((3,3), (N,3,3)) or ``with_cov``, also returns the model covariance
        ``G Sigma_g G^T + B Sigma_S B^T`` per point (N,3,3) (G = ground partials, B = sensor
        partials).
        """
        xg, t, single = _as_points(xyz, t)
        S, Q = self._geom(t)
        v, M = self._v(xg, S, Q)
        nv = np.linalg.norm(v, axis=1)
        xm = S + v * (1 - self.params[6] / nv)[:, None]
        if ground_cov is None and not with_cov:
            return xm[0] if single else xm
        B, G = self._g2m_partials(xg, S, Q, v, nv, M)
        cov = propagate(B, self.param_cov)
        if ground_cov is not None:
            gc = np.broadcast_to(np.asarray(ground_cov, float), (xg.shape[0], 3, 3))
            cov = cov + G @ gc @ np.swapaxes(G, -1, -2)
        return (xm[0], cov[0]) if single else (xm, cov)

    def _v(self, xg, S, Q):
        M = Q @ np.swapaxes(self._rot(), -1, -2) @ np.swapaxes(Q, -1, -2)
        return np.einsum("nij,nj->ni", M, xg - S - self.params[:3]), M

    # ---- partials
    def _m2g_partials(self, r, rho, Q, M):
        """d ground / d parameters of model_to_ground (NGA Eq. A-2), (N,3,7)."""
        n = r.shape[0]
        A = np.zeros((n, 3, NPARAM))
        A[:, :, :3] = np.eye(3)
        scale = (1 + self.params[6] / rho)[:, None]
        Qt = np.swapaxes(Q, -1, -2)
        w = np.einsum("nij,nj->ni", Qt, r)  # LOS in the platform frame
        for k, dR in enumerate(rot_xyz_derivatives(*self.params[3:6])):
            A[:, :, 3 + k] = np.einsum("nij,jk,nk->ni", Q, dR, w) * scale
        A[:, :, 6] = np.einsum("nij,nj->ni", M, r) / rho[:, None]
        return A

    def model_to_ground_partials(self, xyz, t):
        """Partials of ModelToGround ground XYZ wrt the 7 parameters (NGA Eq. A-2), (N,3,7)."""
        xm, t, _ = _as_points(xyz, t)
        S, Q = self._geom(t)
        r = xm - S
        rho = np.linalg.norm(r, axis=1)
        M = Q @ self._rot() @ np.swapaxes(Q, -1, -2)
        return self._m2g_partials(r, rho, Q, M)

    def _g2m_partials(self, xg, S, Q, v, nv, M):
        dR = self.params[6]
        f = (1 - dR / nv)[:, None, None] * np.eye(3) + dR * np.einsum("ni,nj->nij", v, v) / nv[:, None, None] ** 3
        B = np.empty((xg.shape[0], 3, NPARAM))
        G = f @ M
        B[:, :, :3] = -G
        d = xg - S - self.params[:3]
        w = np.einsum("nji,nj->ni", Q, d)  # Q^T d
        for k, dRk in enumerate(rot_xyz_derivatives(*self.params[3:6])):
            B[:, :, 3 + k] = np.einsum("nij,nj->ni", f, np.einsum("nij,kj,nk->ni", Q, dRk, w))
        B[:, :, 6] = -v / nv[:, None]
        return B, G

    def _ground_to_model_partials(self, xyz, t):
        """(sensor partials B, ground partials G, single-point flag) of GroundToModel."""
        xg, t, single = _as_points(xyz, t)
        S, Q = self._geom(t)
        v, M = self._v(xg, S, Q)
        B, G = self._g2m_partials(xg, S, Q, v, np.linalg.norm(v, axis=1), M)
        return B, G, single

    def compute_all_sensor_partials(self, xyz, t):
        """CSM computeAllSensorPartials (NGA 6.1.3, Eq. 59): d GroundToModel / d parameters, (N,3,7)."""
        B, _, single = self._ground_to_model_partials(xyz, t)
        return B[0] if single else B

    def compute_sensor_partials(self, index, xyz, t):
        """CSM computeSensorPartials for one parameter ``index``: (N,3) (or (3,) for one point)."""
        if not 0 <= int(index) < NPARAM:
            raise InputError(f"parameter index {index} out of range 0..{NPARAM - 1} ({PARAM_NAMES})")
        return self.compute_all_sensor_partials(xyz, t)[..., int(index)]

    def compute_ground_partials(self, xyz, t):
        """CSM computeGroundPartials (NGA 6.1.4, Eq. 60): d model / d ground, 9 values, (N,3,3)."""
        _, G, single = self._ground_to_model_partials(xyz, t)
        return G[0] if single else G

    # ---- NGA 6.1.7
    def get_precomputed_covariance(self, xyz, set_ids):
        """NGA 6.1.7 / Eq. 66 via the attached pre-computed covariance sets (Appendix B)."""
        if self.precomputed is None:
            raise InputError("this model has no pre-computed covariance sets: attach "
                             "lidarcal.csm.precomputed.CovarianceSets to model.precomputed, or use "
                             "model_to_ground(..., with_cov=True) (on-demand model)")
        return self.precomputed.full_covariance(xyz, set_ids)

    # ---- state
    def to_state(self, embed_trajectory=True):
        crs = self.crs
        if crs is not None and not isinstance(crs, str):
            crs = crs.to_wkt()
        state = {"model": "lidarcal.csm.PointCloudModel", "version": 1, "name": self.name,
                 "parameter_names": list(PARAM_NAMES), "parameters": self.params.tolist(),
                 "parameter_covariance": self.param_cov.tolist(), "crs": crs}
        if embed_trajectory:
            state["trajectory"] = self.nav.to_dict()
        if self.on_demand is not None:
            state["on_demand"] = self.on_demand.to_dict()
        if self.precomputed is not None:
            state["precomputed"] = self.precomputed.to_dict()
        return state

    def save(self, path, embed_trajectory=True):
        """Write the model state as JSON (atomic)."""
        from lidarcal.io.atomic import atomic_write_json
        return atomic_write_json(path, self.to_state(embed_trajectory))

    @classmethod
    def from_state(cls, state, trajectory=None):
        if state.get("model") != "lidarcal.csm.PointCloudModel":
            raise InputError("not a lidarcal PointCloudModel state (key 'model' missing or different)")
        if list(state.get("parameter_names", [])) != list(PARAM_NAMES):
            raise InputError(f"state parameters {state.get('parameter_names')} differ from {PARAM_NAMES}")
        traj = trajectory if trajectory is not None else state.get("trajectory")
        if traj is None:
            raise InputError("state has no embedded trajectory: pass trajectory=...")
        nav = Navigation(*(np.asarray(traj[k], float) for k in ("time", "xyz", "roll", "pitch", "heading"))) \
            if isinstance(traj, dict) else traj
        model = cls(nav, state["parameters"], state["parameter_covariance"], state.get("crs"),
                    state.get("name", "swath"))
        if state.get("on_demand") is not None:
            from lidarcal.csm.propagation import OnDemandMetadata
            model.on_demand = OnDemandMetadata.from_dict(state["on_demand"])
        if state.get("precomputed") is not None:
            from lidarcal.csm.precomputed import CovarianceSets
            model.precomputed = CovarianceSets.from_dict(state["precomputed"])
        return model

    @classmethod
    def load(cls, path, trajectory=None):
        try:
            with open(path, encoding="utf-8") as fh:
                state = json.load(fh)
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read model state {path}: {exc}; give a JSON written by "
                             "PointCloudModel.save") from exc
        return cls.from_state(state, trajectory)


# --------------------------------------------------------------------------- helpers
def propagate(A, C, full=False):
    """Covariance propagation ``A C A^T`` (NGA Eq. A-3 / A-13).

    A (N,3,u), C (u,u) shared by all points (or (N,u,u) per point, then no cross terms).
    ``full=True`` with a shared C returns the (3N,3N) matrix of all points (they share the
    one parameter set, so their errors are fully correlated).
    """
    C = np.asarray(C, float)
    if full:
        if C.ndim != 2:
            raise InputError("full covariance needs one shared parameter covariance (u,u)")
        Af = A.reshape(-1, A.shape[-1])
        out = Af @ C @ Af.T
    else:
        out = A @ C @ np.swapaxes(A, -1, -2)
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def to_ecef(xyz, crs, cov=None):
    """Model/ground coordinates of a projected CRS to ECEF (EPSG:4978), covariances rotated.

    The covariance is mapped with the Jacobian of the CRS transformation (central
    differences over 1 m, exact to < 1e-9 relative for map projections at that scale).
    """
    from pyproj import CRS, Transformer
    if crs is None:
        raise InputError("the model has no CRS: set crs= to convert to ECEF")
    tr = Transformer.from_crs(CRS.from_user_input(crs), CRS.from_epsg(4978), always_xy=True)
    xyz = np.atleast_2d(np.asarray(xyz, float))
    out = np.stack(tr.transform(xyz[:, 0], xyz[:, 1], xyz[:, 2]), -1)
    if cov is None:
        return out
    J = np.empty((xyz.shape[0], 3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = 0.5
        p = np.stack(tr.transform(*(xyz + d).T), -1)
        m = np.stack(tr.transform(*(xyz - d).T), -1)
        J[:, :, k] = p - m
    return out, J @ np.asarray(cov, float) @ np.swapaxes(J, -1, -2)
