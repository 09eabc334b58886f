"""Habib et al. (2011) experiments I-IV (Table 1) on the simulated ``bcit`` mission.

Prints Table 2 (estimated biases next to the injected truth, with sigmas), Table 3 (the
co-alignment transformation of each pair before and after, through lidarcal.quality when
available) and Table 4 (check points before and after) style tables.

``python benchmarks/experiments_table1.py [MISSION_DIR] [--quick]`` (default: simulate bcit).
Experiment I: pairs 1&2, 3&4, 4&5, 5&6, no control. II: same pairs, 37 vertical control points.
III: same pairs, 1 control point. IV: pairs 1&2, 4&5, 5&6, 37 control points.
"""
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import lidarcal  # noqa: F401

EXPERIMENTS = {"I": ("1-2,3-4,4-5,5-6", 0), "II": ("1-2,3-4,4-5,5-6", 37),
               "III": ("1-2,3-4,4-5,5-6", 1), "IV": ("1-2,4-5,5-6", 37)}


def main(mission_dir=None, quick=False):
    from lidarcal.biasmodel import ANGLE_PARAMS, ARCSEC, PARAM_NAMES
    from lidarcal.calibration import calibrate
    from lidarcal.io.control import read_control
    from lidarcal.io.las import read_strips
    from lidarcal.simulate import Mission, simulate

    if mission_dir is None:
        mission_dir = Path(tempfile.mkdtemp(prefix="table1_")) / "bcit"
        simulate("bcit", mission_dir, seed=1)
    m = Mission.load(mission_dir)
    strips = read_strips(m.strip_paths)
    traj = m.trajectory()
    ctrl = read_control(m.control_path)
    results = {}
    for name, (pairs, n_ctrl) in EXPERIMENTS.items():
        c = None
        if n_ctrl:
            # experiment III: the control point seen by most strips (Habib: "visible in 5 strips")
            c = ctrl if n_ctrl >= len(ctrl) else ctrl.subset(_most_seen(ctrl, strips, n_ctrl))
        t0 = time.perf_counter()
        results[name] = calibrate(strips, traj, control=c, pairs=pairs,
                                  **({"iterations": 4} if quick else {}))
        print(f"experiment {name}: pairs {pairs}, {n_ctrl} control points, "
              f"{time.perf_counter() - t0:.1f} s, q={results[name].q}", flush=True)
    truth = m.delta
    print("\nTable 2: estimated biases (value +- reported sigma; angles in arc-seconds) and the injected truth")
    print(f"{'':6s}{'truth':>11s}" + "".join(f"{k:>24s}" for k in results))
    for j, p in enumerate(PARAM_NAMES):
        sc = 1 / ARCSEC if p in ANGLE_PARAMS else 1.0
        row = f"{p:6s}{truth[j] * sc:11.4g}"
        for r in results.values():
            if r.status[p] == "estimated":
                row += f"{r.delta[j] * sc:12.4g} +-{r.sigmas[j] * sc:8.2g}  "
            else:
                row += f"{'fixed':>24s}"
        print(row)
    print("\nError of the estimate in reported sigmas (|e| <= 3 is honest)")
    for j, p in enumerate(PARAM_NAMES):
        cells = [(f"{(r.delta[j] - truth[j]) / r.sigmas[j]:+.1f}" if r.status[p] == "estimated" else "-")
                 for r in results.values()]
        print(f"{p:6s}" + "".join(f"{c:>10s}" for c in cells))

    # 3D RMSE against the simulator's true coordinates (what Tables 3-4 approximate)
    from lidarcal.biasmodel import reconstruct
    from lidarcal.trajectory import point_geometry

    tr = m.truth()
    geoms = [point_geometry(s.xyz, s.gps_time, traj, check=False) for s in strips]
    print("\n3D RMSE of each strip against the true coordinates (m)")
    print(f"{'strip':8s}{'before':>9s}" + "".join(f"{k:>9s}" for k in results))
    for i, s in enumerate(strips):
        before = float(np.sqrt(np.mean(np.sum((s.xyz - tr[i]["xyz"]) ** 2, axis=1))))
        cells = []
        for r in results.values():
            xyz = reconstruct(s.xyz, geoms[i], r.delta)
            cells.append(float(np.sqrt(np.mean(np.sum((xyz - tr[i]["xyz"]) ** 2, axis=1)))))
        print(f"{s.name or i + 1!s:8s}{before:9.3f}" + "".join(f"{v:9.3f}" for v in cells))
    try:
        from lidarcal.quality import assess_quality
    except ImportError:
        print("\n(lidarcal.quality not available: Tables 3-4 skipped)")
        return results
    pairs_all = "1-2,3-4,4-5,5-6"
    table3, table4 = [], []
    for name, r in results.items():
        q = assess_quality(strips, traj, control=ctrl, calibration=r, pairs=pairs_all, profile=False)
        for p in q.pairs:
            for state in ("before", "after"):
                t = p.get(state)
                if t is None or (state == "before" and name != "I"):
                    continue
                label = "before" if state == "before" else f"after {name}"
                v = [t.params[k] * (1 / ARCSEC if k >= 3 else 1.0) for k in range(6)]
                table3.append(f"  {p['pair']:5s} {label:9s}" + "".join(f"{x:9.3f}" for x in v)
                              + f"   rms {t.rms_after:.3f}")
        for state, c in (("before", q.control_before), (f"after {name}", q.control_after)):
            if c is None or (state == "before" and name != "I"):
                continue
            z = c["axes"]["Z"]
            table4.append(f"  {state:9s} mean {z['mean']:+.3f} std {z['std']:.3f} rmse {z['rmse']:.3f} "
                          f"(n {z['n']})")
    print("\nTable 3: co-alignment transformation of the pairs (XT, YT, ZT in m; omega, phi, kappa in "
          "arc-seconds) and RMS normal distance")
    print(f"  {'pair':5s} {'':9s}" + "".join(f"{k:>9s}" for k in ("XT", "YT", "ZT", "omega", "phi", "kappa")))
    print("\n".join(sorted(table3, key=lambda x: x.split()[0])))
    print("\nTable 4: the 37 vertical control points against the strips' TINs, dZ = LiDAR - control (m)")
    print("\n".join(table4))
    return results


def _most_seen(ctrl, strips, n):
    """Indices of the ``n`` control points covered by the most strips (points within 2 m)."""
    from scipy.spatial import cKDTree

    seen = np.zeros(len(ctrl), int)
    for s in strips:
        d, _ = cKDTree(s.xyz[::4, :2]).query(ctrl.xyz[:, :2], distance_upper_bound=2.0)
        seen += np.isfinite(d)
    return np.sort(np.argsort(-seen, kind="stable")[:n])


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(args[0] if args else None, quick="--quick" in sys.argv)
