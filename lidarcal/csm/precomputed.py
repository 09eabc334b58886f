"""Pre-computed error model (NGA.SIG.0004 Section 6.3.2, 7.2.4, Appendices B and C).

Points share 3x3 ground covariances through a *Covariance Set ID* stored per point (NGA
Table 5 item 7) that refers to a table of covariance sets (Table 9) with the ground
uncertainty decorrelation (Table 10: beta_U, beta_V, beta_W and the three angles that
rotate X, Y, Z into U, V, W, Appendix C). GetPrecomputedCovariance (NGA 6.1.7, Eq. 66)
returns the full covariance of several points (Eq. B-2): diagonal blocks from the sets
(Eq. B-1), off-diagonal blocks ``rho_12 sqrt(Sigma_1) sqrt(Sigma_2)^T`` (Eq. B-4, SVD square
roots as in Appendix A) with ``rho_12 = exp(-bU |dU|) exp(-bV |dV|) exp(-bW |dW|)`` (Eq.
B-3), and the relative covariance of two points (Eq. B-5).

Storage: the per-point id as a LAS extra dimension ``CovarianceSetID`` (uint32); the set
table with the dataset metadata (Table 4: sensor type, collection start time, scale
factors and offsets; Tables 9 and 10) as UTF-8 JSON in a VLR ``user_id='lidarcal',
record_id=COVSET_RECORD_ID`` and in a sidecar ``<file>.covsets.json``.

Decisions where the spec is silent: Eq. B-3 uses absolute separations, so rho stays in
[0, 1] as the text requires; "sqrt(Sigma_1 Sigma_2)" of Eq. B-4 is read as the product of
the two SVD square roots (as Eq. A-11), which keeps the full matrix PSD (a product of
exponential kernels of |dU|, |dV|, |dW| is a positive-definite kernel); sets are formed by
quantising each point's standard deviations on a logarithmic grid (relative step
``rel_step``) and its correlation coefficients on a linear grid (``corr_step``), the set
covariance being the mean of its members (PSD as a mean of PSD matrices).
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidarcal.csm.accuracy import relative_covariance
from lidarcal.csm.propagation import sqrtm_psd
from lidarcal.errors import InputError
from lidarcal.sensor.rotations import opk_matrix

log = logging.getLogger(__name__)

COVSET_USER_ID = "lidarcal"
COVSET_RECORD_ID = 4009          # 40xx: lidarcal, 09: NGA Table 9
COVSET_DIM = "CovarianceSetID"
SIDECAR_SUFFIX = ".covsets.json"


def uvw_rotation(theta1, theta2, theta3):
    """NGA Appendix C: M = M3(theta3) M2(theta2) M1(theta1), the sequential rotations about
    x, the once-rotated y and the twice-rotated z (Eq. 49 form); ``uvw = M @ xyz``: the
    omega-phi-kappa matrix :func:`lidarcal.sensor.rotations.opk_matrix`."""
    return opk_matrix(theta1, theta2, theta3)


@dataclass
class CovarianceSets:
    """Table 9 covariance sets plus Table 10 decorrelation; ``metadata`` holds Table 4 items."""

    ids: np.ndarray                       # (K,) int
    cov: np.ndarray                       # (K,3,3) m^2
    beta: np.ndarray = field(default_factory=lambda: np.zeros(3))    # beta_U, beta_V, beta_W (1/m)
    angles: np.ndarray = field(default_factory=lambda: np.zeros(3))  # theta1..3 (rad)
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.ids = np.asarray(self.ids, np.int64).ravel()
        self.cov = np.asarray(self.cov, float).reshape(-1, 3, 3)
        self.beta = np.broadcast_to(np.asarray(self.beta, float), (3,)).copy()
        self.angles = np.broadcast_to(np.asarray(self.angles, float), (3,)).copy()
        if self.ids.size != self.cov.shape[0]:
            raise InputError("covariance sets: as many ids as matrices are needed")
        if np.unique(self.ids).size != self.ids.size:
            raise InputError("covariance set ids must be unique")
        if np.any(self.beta < 0):
            raise InputError("decorrelation coefficients beta_U, beta_V, beta_W must be >= 0")
        if not np.allclose(self.cov, np.swapaxes(self.cov, 1, 2), rtol=1e-9, atol=1e-20):
            raise InputError("covariance sets hold non-symmetric matrices")
        if self.cov.size and np.linalg.eigvalsh(self.cov).min() < -1e-12 * np.abs(self.cov).max():
            raise InputError("covariance sets hold matrices that are not positive semi-definite")

    # ---- lookups
    def lookup(self, set_ids):
        """Eq. B-1: the (N,3,3) covariance of each point's set."""
        set_ids = np.asarray(set_ids, np.int64).ravel()
        order = np.argsort(self.ids)
        pos = np.searchsorted(self.ids[order], set_ids)
        pos = np.clip(pos, 0, self.ids.size - 1)
        found = self.ids[order][pos] == set_ids
        if not np.all(found):
            raise InputError(f"covariance set ids {np.unique(set_ids[~found])[:5].tolist()} are not in the "
                             "set table: the file's CovarianceSetID and its table do not match")
        return self.cov[order][pos]

    def correlation(self, xyz1, xyz2):
        """Eq. B-3 with the U,V,W frame of Appendix C: rho between point pairs (broadcast)."""
        M = uvw_rotation(*self.angles)
        d = (np.asarray(xyz2, float) - np.asarray(xyz1, float)) @ M.T
        return np.exp(-(np.abs(d) * self.beta).sum(-1))

    def full_covariance(self, xyz, set_ids):
        """NGA Eq. 66 / B-2 with Eq. B-4 off-diagonal blocks: (3n,3n)."""
        xyz = np.atleast_2d(np.asarray(xyz, float))
        C = self.lookup(set_ids)
        n = xyz.shape[0]
        if C.shape[0] != n:
            raise InputError(f"{n} points but {C.shape[0]} covariance set ids")
        R = sqrtm_psd(C)
        rho = self.correlation(xyz[:, None, :], xyz[None, :, :])
        out = rho[:, None, :, None] * np.einsum("iab,jcb->iajc", R, R)
        out = out.reshape(3 * n, 3 * n)
        return 0.5 * (out + out.T)

    def relative_covariance(self, p1, id1, p2, id2):
        """Eq. B-5: relative covariance of two points."""
        return relative_covariance(self.full_covariance(np.stack([p1, p2]), [id1, id2]), 0, 1)

    # ---- serialisation
    def to_dict(self):
        return {"format": "lidarcal.covariance_sets", "version": 1,
                "ids": self.ids.tolist(),
                "covariance": self.cov[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]].tolist(),
                "covariance_layout": "xx xy xz yy yz zz (m^2)",
                "decorrelation_beta_uvw": self.beta.tolist(),
                "decorrelation_angles": self.angles.tolist(), "metadata": self.metadata}

    @classmethod
    def from_dict(cls, d):
        if d.get("format") != "lidarcal.covariance_sets":
            raise InputError("not a lidarcal covariance-set table (key 'format' missing or different)")
        v = np.asarray(d["covariance"], float).reshape(-1, 6)
        C = np.empty((v.shape[0], 3, 3))
        C[:, 0, 0], C[:, 0, 1], C[:, 0, 2], C[:, 1, 1], C[:, 1, 2], C[:, 2, 2] = v.T
        C[:, 1, 0], C[:, 2, 0], C[:, 2, 1] = C[:, 0, 1], C[:, 0, 2], C[:, 1, 2]
        return cls(d["ids"], C, d.get("decorrelation_beta_uvw", [0, 0, 0]), d.get("decorrelation_angles", [0, 0, 0]),
                   d.get("metadata", {}))


def group_covariances(cov, rel_step=0.05, corr_step=0.05, first_id=1):
    """Group per-point covariances (N,3,3) into sets -> (set_ids (N,) uint32, ids (K,), cov (K,3,3)).

    Each point's sigmas are rounded on a log grid of ratio (1 + rel_step) and its correlations
    on a grid of ``corr_step``; points with the same rounded values share a set, whose matrix
    is the mean of its members.
    """
    cov = np.asarray(cov, float).reshape(-1, 3, 3)
    n = cov.shape[0]
    if n == 0:
        return np.zeros(0, np.uint32), np.zeros(0, np.int64), np.zeros((0, 3, 3))
    if rel_step <= 0 or corr_step <= 0:
        raise InputError("rel_step and corr_step must be > 0")
    sd = np.sqrt(np.clip(np.einsum("nii->ni", cov), 0, None))
    tiny = 1e-12
    key_sd = np.round(np.log(np.maximum(sd, tiny)) / np.log1p(rel_step)).astype(np.int64)
    den = np.maximum(sd[:, [0, 0, 1]] * sd[:, [1, 2, 2]], tiny ** 2)
    corr = np.stack([cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]], -1) / den
    key_c = np.round(corr / corr_step).astype(np.int64)
    keys = np.concatenate([key_sd, key_c], 1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    k = uniq.shape[0]
    sums = np.zeros((k, 9))
    np.add.at(sums, inverse, cov.reshape(n, 9))
    counts = np.bincount(inverse, minlength=k)
    set_cov = (sums / counts[:, None]).reshape(k, 3, 3)
    ids = np.arange(first_id, first_id + k, dtype=np.int64)
    return ids[inverse].astype(np.uint32), ids, 0.5 * (set_cov + np.swapaxes(set_cov, 1, 2))


def dataset_metadata(strip, sensor_type="LIDAR LINESCAN"):
    """NGA Table 4 dataset-common information of a :class:`lidarcal.io.las.Strip`."""
    md = {"sensor_type": sensor_type,
          # NGA Table 5: where the point record items live in this file
          "point_record": {"xyz": "X, Y, Z (scaled records)", "time": "gps_time",
                           "intensity": "intensity", "covariance_set_id": COVSET_DIM}}
    if strip.gps_time is not None and strip.n:
        md["collection_start_time"] = float(np.min(strip.gps_time))
        md["time_system"] = strip.time_system
    las = getattr(strip, "las", None)
    if las is not None:
        md["scale"] = [float(s) for s in las.header.scales]
        md["offset"] = [float(o) for o in las.header.offsets]
    if strip.crs is not None:
        md["crs"] = strip.crs.to_wkt()
    return md


def write_with_sets(out_path, template, set_ids, sets: CovarianceSets, extra_dims=None, sidecar=True,
                    xyz=None):
    """Copy ``template`` (Strip) to ``out_path`` with the CovarianceSetID dimension and the set
    table as VLR (and sidecar JSON). ``xyz`` replaces the coordinates (e.g. the corrected
    cloud of ``apply``). Atomic; the input is not modified."""
    import laspy

    from lidarcal.io.atomic import atomic_path, atomic_write_json
    from lidarcal.io.las import write_las

    out_path = Path(out_path)
    dims = dict(extra_dims or {})
    dims[COVSET_DIM] = np.asarray(set_ids, np.uint32)
    payload = json.dumps(sets.to_dict()).encode("utf-8")
    with atomic_path(out_path) as tmp:
        write_las(tmp, template, xyz=xyz, extra_dims=dims)
        las = laspy.read(str(tmp))
        las.vlrs = [v for v in las.vlrs if not (v.user_id == COVSET_USER_ID and v.record_id == COVSET_RECORD_ID)]
        if len(payload) > 65535:
            # too large for a VLR: an EVLR (LAS 1.4), else the sidecar JSON alone carries it
            if (las.header.version.major, las.header.version.minor) >= (1, 4):
                from laspy.vlrs.vlrlist import VLRList

                evlrs = VLRList(list(getattr(las, "evlrs", None) or []))
                evlrs.append(laspy.VLR(user_id=COVSET_USER_ID, record_id=COVSET_RECORD_ID,
                                       description="NGA covariance sets", record_data=payload))
                las.evlrs = evlrs
            else:
                sidecar = True
        else:
            las.vlrs.append(laspy.VLR(user_id=COVSET_USER_ID, record_id=COVSET_RECORD_ID,
                                      description="NGA covariance sets", record_data=payload))
        las.write(str(tmp), do_compress=out_path.suffix.lower() == ".laz")
    if sidecar:
        atomic_write_json(str(out_path) + SIDECAR_SUFFIX, sets.to_dict())
    return out_path


def read_sets(path):
    """(set_ids (N,), CovarianceSets) of a file written by :func:`write_with_sets`.

    The VLR wins; the sidecar ``<file>.covsets.json`` is used when the VLR is absent.
    """
    import laspy

    try:
        las = laspy.read(str(path))
    except Exception as exc:
        raise InputError(f"{path} is not a readable LAS/LAZ file ({exc})") from None
    if COVSET_DIM not in las.point_format.dimension_names:
        raise InputError(f"{path} has no {COVSET_DIM} dimension: write it with lidarcal (tpu --covariance-sets)")
    ids = np.asarray(las[COVSET_DIM]).astype(np.int64)
    for v in list(las.vlrs) + list(getattr(las, "evlrs", None) or []):
        if v.user_id == COVSET_USER_ID and v.record_id == COVSET_RECORD_ID:
            data = v.record_data
            return ids, CovarianceSets.from_dict(json.loads(bytes(data).rstrip(b"\0").decode("utf-8")))
    side = Path(str(path) + SIDECAR_SUFFIX)
    if side.exists():
        return ids, CovarianceSets.from_dict(json.loads(side.read_text(encoding="utf-8")))
    raise InputError(f"{path} has set ids but no set table (VLR {COVSET_USER_ID}/{COVSET_RECORD_ID} "
                     f"or {side.name}): copy the sidecar next to the file")


def get_precomputed_covariance(xyz, set_ids, sets: CovarianceSets):
    """NGA 6.1.7 GetPrecomputedCovariance (Eq. 66): full (3n,3n) covariance of n points."""
    return sets.full_covariance(xyz, set_ids)
