"""Demo step: NGA sensor model on the simulated mission (NGA.SIG.0004 Sections 6-7, App. A-B).

1. TPU of every strip (:func:`lidarcal.csm.point_tpu`) from the simulator's own error settings
   (GNSS, INS, range sigma, beam divergence), CE90 / LE90 per strip, and a check against the
   simulated truth: the actual point errors after removing the injected systematic biases
   (Habib Eq. 13 with the true biases) against the predicted sigmas.
2. A TPU map (std Z per point) and the number of NGA pre-computed covariance sets.
3. A block adjustment (NGA 6.2) of the strips: tie points taken from the simulated ground,
   observed in each strip at the time the strip saw them, with per-strip sensor offsets
   injected; solved with four control points and again without control (inner constraints).
"""
from __future__ import annotations

import logging
import math

import numpy as np

from ..progress import tick

log = logging.getLogger(__name__)


def mission_uncertainty(settings) -> dict:
    """TPU uncertainty dict from the simulator's error settings (metres, radians)."""
    g = settings.get("gnss_sigma_m", [0.02, 0.02, 0.03])
    ins = settings.get("ins_sigma_deg", [0.0025, 0.0025, 0.005])
    return {"sensor_x": g[0], "sensor_y": g[1], "sensor_z": g[2],
            "roll": math.radians(ins[0]), "pitch": math.radians(ins[1]), "yaw": math.radians(ins[2]),
            "range": settings.get("range_sigma_m", 0.02),
            "beam_divergence": settings.get("beam_divergence_mrad", 0.0) * 1e-3}


def _ce_le(cov, sz):
    from ..csm.accuracy import ce, le

    return np.asarray(ce(cov, p=0.9), float), np.asarray(le(sz, p=0.9), float)


def tpu_experiment(mission, max_points=200_000, seed=0):
    """Per-strip TPU summary rows and the arrays for a map; predicted vs simulated errors."""
    from ..biasmodel import correction
    from ..csm import covariance_matrices, point_tpu
    from ..csm.precomputed import group_covariances
    from ..io.las import read_las
    from ..trajectory import point_geometry

    unc = mission_uncertainty(mission.settings)
    traj = mission.trajectory("sbet")
    truth = mission.truth()
    delta = mission.delta
    rng = np.random.default_rng(seed)
    rows, maps = [], []
    for i, path in enumerate(mission.strip_paths):
        s = read_las(path)
        idx = np.arange(s.n) if s.n <= max_points else np.sort(rng.choice(s.n, max_points, replace=False))
        xyz, t = s.xyz[idx], s.gps_time[idx]
        r = point_tpu(xyz, t, traj, unc, scan_angle=s.dims.get("scan_angle", None)[idx]
                      if "scan_angle" in s.dims else None)
        C = covariance_matrices(r)
        ce90, le90 = _ce_le(C, r["std_z"])
        err = None
        if i < len(truth) and "xyz" in truth[i] and len(truth[i]["xyz"]) == s.n:
            geom = point_geometry(xyz, t, traj)
            err = xyz - correction(geom, delta) - truth[i]["xyz"][idx]
        _, ids, _ = group_covariances(C)
        row = {"strip": path.stem, "points": int(idx.size),
               "std_x": float(np.median(r["std_x"])), "std_y": float(np.median(r["std_y"])),
               "std_z": float(np.median(r["std_z"])), "ce90": float(np.median(ce90)),
               "le90": float(np.median(le90)), "sets": int(ids.size)}
        if err is not None:
            row.update(rms_x=float(np.sqrt(np.mean(err[:, 0] ** 2))), rms_y=float(np.sqrt(np.mean(err[:, 1] ** 2))),
                       rms_z=float(np.sqrt(np.mean(err[:, 2] ** 2))),
                       pred_rms_z=float(np.sqrt(np.mean(r["std_z"] ** 2))),
                       within_le90=float(np.mean(np.abs(err[:, 2]) <= le90)))
        rows.append(row)
        maps.append((xyz[:, 0], xyz[:, 1], r["std_z"]))
    return rows, maps, unc


def block_experiment(mission, n_ties=120, sigma=0.03, seed=3):
    """Block adjustment (NGA 6.2) of the mission's strips with injected per-strip offsets."""
    from scipy.spatial import cKDTree

    from ..csm import PointCloudModel
    from ..csm.block import DEFAULT_ADJUST, TieObservations, block_adjust
    from ..csm.pointcloud import PARAM_NAMES
    from ..io.las import read_las

    rng = np.random.default_rng(seed)
    traj = mission.trajectory("sbet")
    truth = mission.truth()
    strips = [read_las(p) for p in mission.strip_paths]
    m = len(strips)
    idx = [PARAM_NAMES.index(a) for a in DEFAULT_ADJUST]
    inj = np.zeros((m, 7))
    inj[:, :3] = rng.normal(0, 0.1, (m, 3))
    inj[:, 3:6] = rng.normal(0, 1e-4, (m, 3))
    # tie points: random simulated ground points of strip 0, seen by >= 2 strips
    G0 = truth[0]["xyz"][rng.choice(len(truth[0]["xyz"]), 4 * n_ties, replace=False)]
    trees = [cKDTree(tr["xyz"][:, :2]) for tr in truth]
    sw, pt, tim, G = [], [], [], []
    for j, g in enumerate(G0):
        hits = []
        for i in range(m):
            d, k = trees[i].query(g[:2])
            if d < 1.0:
                hits.append((i, strips[i].gps_time[k]))
        if len(hits) >= 2:
            jj = len(G)
            G.append(g)
            for i, t in hits:
                sw.append(i)
                pt.append(jj)
                tim.append(t)
        if len(G) >= n_ties:
            break
    G = np.array(G)
    sw, pt, tim = np.array(sw), np.array(pt), np.array(tim)
    true_models = [PointCloudModel(traj, params=inj[i]) for i in range(m)]
    obs = np.empty((sw.size, 3))
    for i in range(m):
        sel = sw == i
        obs[sel] = true_models[i].ground_to_model(G[pt[sel]], tim[sel]) + rng.normal(0, sigma, (sel.sum(), 3))
    ties = TieObservations(sw, pt, obs, tim, cov=sigma)
    prior = np.diag(np.square([1.0, 1.0, 1.0, 1e-2, 1e-2, 1e-2, 1.0]))
    ctrl = np.linspace(0, len(G) - 1, 4).astype(int)
    res_c = block_adjust([PointCloudModel(traj, param_cov=prior) for _ in range(m)], ties,
                         control=(ctrl, G[ctrl], 0.02), use_prior=False)
    res_f = block_adjust([PointCloudModel(traj, param_cov=prior) for _ in range(m)], ties, use_prior=False)
    return {"injected": inj[:, idx], "control": res_c, "free": res_f, "ties": ties, "n_points": len(G),
            "adjusted": DEFAULT_ADJUST}


def run(ctx, report):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mission = ctx.mission
    report.heading("NGA sensor model: TPU, CE90/LE90, block adjustment")
    with ctx.part("TPU of every point (NGA Appendix A)"):
        rows, maps, unc = tpu_experiment(mission)
    tick(ctx.progress, 0.5, "csm: TPU done")
    report.paragraph(
        "Per-point total propagated uncertainty (NGA Eq. A-2, A-3) from the simulator's own error "
        f"settings: GNSS {unc['sensor_x']:.3f}/{unc['sensor_y']:.3f}/{unc['sensor_z']:.3f} m, INS "
        f"{math.degrees(unc['roll']):.4f}/{math.degrees(unc['pitch']):.4f}/{math.degrees(unc['yaw']):.4f} deg, "
        f"range {unc['range']:.3f} m, beam divergence {unc['beam_divergence'] * 1e3:.2f} mrad. "
        "The 'actual' columns are the simulated point errors after removing the injected systematic "
        "biases with Habib Eq. 13 (true biases), i.e. what the TPU should predict; the simulator's "
        "footprint range jitter on slopes is not part of the TPU model.")
    report.table([(r["strip"], r["points"], f"{r['std_x']:.3f}", f"{r['std_y']:.3f}", f"{r['std_z']:.3f}",
                   f"{r['ce90']:.3f}", f"{r['le90']:.3f}", r["sets"],
                   f"{r.get('rms_z', float('nan')):.3f}", f"{r.get('pred_rms_z', float('nan')):.3f}",
                   f"{r.get('within_le90', float('nan')) * 100:.0f} %") for r in rows],
                 header=("strip", "points", "std X", "std Y", "std Z", "CE90", "LE90", "cov. sets",
                         "actual RMS Z", "predicted RMS Z", "|dZ| <= LE90"),
                 caption="TPU per strip (medians, metres)")
    fig, ax = plt.subplots(figsize=(6.5, 5))
    x = np.concatenate([m_[0] for m_ in maps])
    y = np.concatenate([m_[1] for m_ in maps])
    z = np.concatenate([m_[2] for m_ in maps])
    k = np.random.default_rng(0).choice(x.size, min(x.size, 60000), replace=False)
    sc = ax.scatter(x[k], y[k], c=z[k] * 100, s=1, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="std Z (cm)")
    ax.set_aspect("equal")
    ax.set_xlabel("E (m)")
    ax.set_ylabel("N (m)")
    report.figure(fig, "TPU map: vertical standard deviation of every point (all strips)")
    plt.close(fig)

    with ctx.part("block adjustment (NGA 6.2)"):
        b = block_experiment(mission)
    tick(ctx.progress, 0.9, "csm: block adjustment done")
    rc, rf = b["control"], b["free"]
    sig = rc.sigmas()
    from ..csm.pointcloud import PARAM_NAMES
    est = rc.params[:, [PARAM_NAMES.index(a) for a in b["adjusted"]]]
    rows_b = []
    for i in range(est.shape[0]):
        for k_, name in enumerate(b["adjusted"]):
            f = 1.0 if k_ < 3 else 180 / math.pi * 3600
            unit = "m" if k_ < 3 else "arcsec"
            rows_b.append((mission.strip_paths[i].stem, name, unit, f"{b['injected'][i, k_] * f:.3f}",
                           f"{est[i, k_] * f:.3f}", f"{sig[i, k_] * f:.3f}",
                           f"{abs(est[i, k_] - b['injected'][i, k_]) / sig[i, k_]:.1f}"))
    report.paragraph(
        f"Block adjustment (NGA 6.2, Eq. 57-62): {b['n_points']} tie points, {b['ties'].xyz.shape[0]} "
        f"observations (sigma 0.03 m) in {est.shape[0]} strips; datum: {rc.datum} (4 points, 0.02 m); "
        f"{rc.iterations} iterations, sigma0 = {rc.sigma0:.2f}. Without control the same block is solved "
        f"with {rf.datum} (datum defect {rf.defect}), sigma0 = {rf.sigma0:.2f}. Over gentle relief a pitch "
        "offset moves every point along track by about H*dphi, like an along-track position offset, so "
        "dphi and the along-track offset are nearly collinear: their sigmas are large, their sum is "
        "well determined, and the reported sigmas say so honestly.")
    report.table(rows_b, header=("strip", "parameter", "unit", "injected", "estimated", "sigma", "|error|/sigma"),
                 caption="Per-strip sensor offsets: injected vs block-adjusted (with control)")
    ctx.products["csm"] = {"tpu": rows, "block_sigma0": rc.sigma0, "block_datum_free": rf.datum}
