"""Robustness matrix of the calibration (issue 11; docs/calibration.md *Robustness matrix*).

``python benchmarks/robustness_calibration.py [--list] [--only 1,3-5] [--variants default,plain]
[--work DIR] [--csv out.csv] [--workers 2]``

A seeded matrix of small missions (:func:`lidarcal.simulate.plans.span_settings`: flight plan,
height, line length, terrain, crab angle, pitch offset, GNSS/INS error magnitudes and
correlation times). Each mission is simulated twice with the same seed: with the default
biases (Habib Table 2 exp. II) and with zero biases; the zero-bias mission holds the same
GNSS/INS errors, so its RMSE of every point's 3D error against the truth is the strip's
*noise floor*. Per mission and calibration variant it prints

- ``after/floor``: the worst strip's RMSE after ``apply`` (biases only) over its floor;
- ``traj/floor``: the same with ``apply --trajectory-errors`` (the strip adjustment);
- ``mean traj/floor``: the mean over the strips of the latter;
- ``worst z``: the worst |estimate - truth| / reported sigma over the estimated biases;
- and at the end, over the matrix: the share of (mission, bias) cases within 3 sigma and,
  per bias, reported sigma RMS / actual error RMS.

Missions are cached in ``--work`` (default ``/tmp/lidarcal_robustness``), so a part can be
rerun without simulating again. Variants: ``default`` (the engine defaults), ``plain``
(``nuisance=False``), ``quasi`` (Habib Eq. 8 instead of the full attitude), ``quasi_plain``,
``estimate`` (the GNSS/INS error model estimated from the data, acting guard off), ``oracle``
(the row's simulated error model as prior, nodes tau/2 apart, acting guard off).
"""
from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

S, L = "short", "long"
#: (name, regime, span_settings keyword arguments); seed = row number
MATRIX = [
    ("A  habib short", S, dict(plan="habib", gnss_tau_s=2.0, ins_tau_s=1.0, gnss_sigma_m=(0.02, 0.03))),
    ("A' habib short crab5 pitch2", S, dict(plan="habib", crab_deg=5.0, pitch_offset_deg=2.0,
                                            gnss_tau_s=2.0, ins_tau_s=1.0)),
    ("C  habib long crab6", L, dict(plan="habib", crab_deg=6.0, gnss_tau_s=60.0, ins_tau_s=120.0)),
    ("B  diagonal long", L, dict(plan="diagonal", gnss_tau_s=60.0, ins_tau_s=120.0)),
    ("D  habib forest short", S, dict(plan="habib", terrain="forest", gnss_tau_s=3.0, ins_tau_s=0.5,
                                      gnss_sigma_m=(0.02, 0.02))),
    ("opposite hills", L, dict(plan="opposite", terrain="hills", height=1000, length=1000,
                               gnss_tau_s=30.0, density=0.25)),
    ("crossing buildings", L, dict(plan="crossing", height=600, length=600, gnss_tau_s=10.0,
                                   ins_tau_s=20.0)),
    ("one_height 300 m tau0.5", S, dict(plan="one_height", height=300, length=800, gnss_tau_s=0.5,
                                        ins_tau_s=0.5, gnss_sigma_m=(0.01, 0.015), ins_sigma_arcsec=(3, 6))),
    ("offset_opposite crab8", L, dict(plan="offset_opposite", crab_deg=8.0, gnss_tau_s=100.0,
                                      ins_tau_s=300.0)),
    ("habib 2500 m", L, dict(plan="habib", height=2500, length=500, gnss_tau_s=30.0, density=0.1,
                             gnss_sigma_m=(0.05, 0.05), ins_sigma_arcsec=(20, 20))),
    ("opposite 5 km lines", L, dict(plan="opposite", height=400, length=5000, gnss_tau_s=300.0,
                                    ins_tau_s=300.0, density=0.15)),
    ("habib pitch3 hills", S, dict(plan="habib", terrain="hills", pitch_offset_deg=3.0, gnss_tau_s=5.0,
                                   ins_tau_s=5.0)),
    ("opposite short 5 cm", S, dict(plan="opposite", gnss_tau_s=1.0, ins_tau_s=1.0,
                                    gnss_sigma_m=(0.05, 0.05), ins_sigma_arcsec=(20, 20))),
    ("crossing forest crab4", S, dict(plan="crossing", terrain="forest", crab_deg=4.0, gnss_tau_s=4.0,
                                      ins_tau_s=2.0)),
    ("diagonal hills pitch1", L, dict(plan="diagonal", terrain="hills", pitch_offset_deg=1.0,
                                      gnss_tau_s=30.0, ins_tau_s=60.0, height=1200, length=1200,
                                      density=0.15)),
    ("one_height crab3 long", L, dict(plan="one_height", crab_deg=3.0, gnss_tau_s=60.0, ins_tau_s=60.0)),
    ("habib default model", L, dict(plan="habib")),
    ("offset_opposite short", S, dict(plan="offset_opposite", gnss_tau_s=2.0, ins_tau_s=2.0)),
    ("A  habib short 1.5 km lines", S, dict(plan="habib", length=1500, density=0.25, gnss_tau_s=2.0,
                                           ins_tau_s=1.0)),
    ("C  habib long crab6 1.5 km", L, dict(plan="habib", length=1500, density=0.25, crab_deg=6.0,
                                          gnss_tau_s=60.0, ins_tau_s=120.0)),
]

VARIANTS = {"default": {}, "plain": {"nuisance": False}, "quasi": {"attitude_model": "quasi"},
            "quasi_plain": {"attitude_model": "quasi", "nuisance": False},
            "oracle": {},    # the row's true GNSS/INS error model as prior (oracle_options)
            "estimate": {"error_model": "estimate", "switch_to_plain": False},
            "prior": {"error_model": "prior", "switch_to_plain": True}}   # the defaults before auto


def parse_only(text, n):
    if not text:
        return list(range(1, n + 1))
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    return [i for i in out if 1 <= i <= n]


def mission(work: Path, row: int, zero: bool, workers: int):
    from lidarcal.simulate import Mission, simulate
    from lidarcal.simulate.plans import span_settings

    name, _, kw = MATRIX[row - 1]
    out = work / f"m{row:02d}{'_zero' if zero else ''}"
    if (out / "mission.json").is_file():
        return Mission.load(out)
    return simulate("small", out, seed=row, biases="zero" if zero else None,
                    overrides=span_settings(**kw), workers=workers)


def rmse(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def oracle_options(row: int, node_seconds: float = 0.0) -> dict:
    """The simulated (true) GNSS/INS error model of a row as calibration priors (the oracle
    experiment of docs/calibration.md *The error model*); nodes at most tau/2 apart."""
    from lidarcal.simulate.plans import span_settings

    st = span_settings(**MATRIX[row - 1][2])
    gt, it = float(st["gnss_tau_s"]), float(st["ins_tau_s"])
    rp, _, hd = st["ins_sigma_deg"]
    return {"position_sigma_m": tuple(st["gnss_sigma_m"]), "position_tau_s": gt,
            "attitude_sigma_deg": (rp, rp, hd), "attitude_tau_s": it,
            "nuisance_seconds": node_seconds or min(3.0, max(0.25, 0.5 * min(gt, it)))}


def variant_options(var: str, row: int) -> dict:
    if var == "oracle":
        return {**oracle_options(row), "switch_to_plain": False, "error_model": "prior"}
    return dict(VARIANTS[var])


def run_row(work: Path, row: int, variants, workers: int, extra=None):
    from lidarcal.biasmodel import PARAM_NAMES
    from lidarcal.calibration import apply_calibration, calibrate
    from lidarcal.io.control import read_control
    from lidarcal.io.las import read_strips

    t0 = time.perf_counter()
    m, z = mission(work, row, False, workers), mission(work, row, True, workers)
    t_sim = time.perf_counter() - t0
    strips, traj, ctrl = read_strips(m.strip_paths), m.trajectory(), read_control(m.control_path)
    truth, ztruth = m.truth(), z.truth()
    zstrips = read_strips(z.strip_paths)
    floor = [rmse(s.xyz, t["xyz"]) for s, t in zip(zstrips, ztruth)]
    rows = []
    for var in variants:
        t1 = time.perf_counter()
        res = calibrate(strips, traj, control=ctrl, workers=workers,
                        **{**variant_options(var, row), **(extra or {})})
        t_cal = time.perf_counter() - t1
        after, adj = [], []
        for s, t in zip(strips, truth):
            xyz, _ = apply_calibration(s, traj, res)
            after.append(rmse(xyz, t["xyz"]))
            if res.trajectory_errors:
                xa, _ = apply_calibration(s, traj, res, trajectory_errors=True)
                adj.append(rmse(xa, t["xyz"]))
        after_r = np.array(after) / np.array(floor)
        adj_r = np.array(adj) / np.array(floor) if adj else np.full(len(after), np.nan)
        err = res.delta - m.delta
        sig = res.sigmas
        est = [j for j, nm in enumerate(PARAM_NAMES) if res.status[nm] == "estimated"]
        zs = {PARAM_NAMES[j]: float(abs(err[j]) / sig[j]) for j in est if sig[j] > 0}
        rows.append({"row": row, "mission": MATRIX[row - 1][0], "regime": MATRIX[row - 1][1],
                     "variant": var, "points": int(sum(s.n for s in strips)),
                     "after_floor_worst": float(after_r.max()),
                     "traj_floor_worst": float(np.max(adj_r)) if adj else float("nan"),
                     "traj_floor_mean": float(np.mean(adj_r)) if adj else float("nan"),
                     "switched": "switched_from_nuisance" in res.estimability,
                     "bias_model": res.estimability.get("bias_model", {}).get("kind", ""),
                     "worst_z": max(zs.values()) if zs else float("nan"),
                     "worst_z_param": max(zs, key=zs.get) if zs else "",
                     "z": zs, "err": {PARAM_NAMES[j]: float(err[j]) for j in est},
                     "sigma": {PARAM_NAMES[j]: float(sig[j]) for j in est},
                     "warnings": len(res.warnings), "t_sim_s": round(t_sim, 1), "t_cal_s": round(t_cal, 1)})
        r = rows[-1]
        print(f"{row:2d} {r['mission']:<30s} {var:<8s} after/floor {r['after_floor_worst']:.2f}  "
              f"traj/floor {r['traj_floor_worst']:.2f} (mean {r['traj_floor_mean']:.2f})  worst z "
              f"{r['worst_z']:.1f} ({r['worst_z_param']})  {r['points']} pts, cal {t_cal:.0f} s"
              f"{'  [switched to plain]' if r['switched'] else ''}  {r['bias_model']}",
              flush=True)
    return rows


def summary(rows):
    from lidarcal.biasmodel import PARAM_NAMES

    for var in sorted({r["variant"] for r in rows}):
        rs = [r for r in rows if r["variant"] == var]
        zs = [z for r in rs for z in r["z"].values()]
        within = np.mean(np.array(zs) <= 3.0) if zs else float("nan")
        print(f"\n{var}: {len(rs)} missions; biases within 3 sigma in {100 * within:.0f} % of "
              f"{len(zs)} (mission, bias) cases")
        for regime in ("short", "long"):
            rr = [r for r in rs if r["regime"] == regime]
            if rr:
                print(f"  {regime}: worst after/floor {max(r['after_floor_worst'] for r in rr):.2f}, "
                      f"worst traj/floor {max(r['traj_floor_worst'] for r in rr):.2f}, "
                      f"mean traj/floor {np.mean([r['traj_floor_mean'] for r in rr]):.2f}")
        parts = []
        for nm in PARAM_NAMES:
            e = [r["err"][nm] for r in rs if nm in r["err"]]
            s = [r["sigma"][nm] for r in rs if nm in r["sigma"]]
            if len(e) >= 2:
                parts.append(f"{nm} {np.sqrt(np.mean(np.square(s))) / max(np.sqrt(np.mean(np.square(e))), 1e-15):.2f}")
        print("  reported sigma / actual error RMS: " + ", ".join(parts))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--list", action="store_true", help="list the missions and exit")
    ap.add_argument("--only", default="", help="missions to run, e.g. 1,3-5 (default: all)")
    ap.add_argument("--variants", default="default", help="comma list of: " + ", ".join(VARIANTS))
    ap.add_argument("--work", default="/tmp/lidarcal_robustness")
    ap.add_argument("--csv", default="")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--option", action="append", default=[],
                    help="KEY=VALUE calibration option added to every variant (Python literal)")
    a = ap.parse_args(argv)
    if a.list:
        for i, (name, regime, kw) in enumerate(MATRIX, 1):
            print(f"{i:2d} {name:<30s} {regime:<5s} {kw}")
        return 0
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    variants = [v for v in a.variants.split(",") if v]
    import ast
    extra = {}
    for kv in a.option:
        k, _, v = kv.partition("=")
        try:
            extra[k.strip()] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            extra[k.strip()] = v
    rows = []
    for row in parse_only(a.only, len(MATRIX)):
        rows.extend(run_row(work, row, variants, a.workers, extra))
    summary(rows)
    if a.csv:
        keys = [k for k in rows[0] if k not in ("z", "err", "sigma")]
        with open(a.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys + ["z"])
            w.writeheader()
            for r in rows:
                w.writerow({**{k: r[k] for k in keys}, "z": r["z"]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
