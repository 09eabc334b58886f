"""Monte Carlo check of the calibration's accuracy and of the honesty of its sigmas.

``python benchmarks/montecarlo_calibration.py [--preset bcit] [--seeds 1-6] [--csv out.csv]
[--option key=value ...] [--override key=value ...]`` (``--override``: simulation settings of
:mod:`lidarcal.simulate.presets`, e.g. ``gnss_sigma_m=[0,0,0] ins_sigma_deg=[0,0,0]`` for a
mission without GNSS/INS errors)

For every seed the mission is simulated afresh (scene, flight wander, GNSS/INS errors, range
noise: everything is a new realisation; the injected biases stay those of Habib Table 2),
calibrated with the default options (plus ``--option``) and compared with the injected
biases. Printed per seed: error and reported sigma per parameter; then per parameter the
mean error (bias of the estimator), the RMS error, the mean reported sigma, the RMS of
error / sigma (about 1 when the sigmas are honest), how often the truth lies within 3
sigma and how often the issue-3 tolerance is met.

The issue-3 tolerances are 3" (roll dphi), 10" (pitch dw), 20" (heading dk), 5 cm (lever
arm), 2 cm (range bias) and 3e-5 (scale). Missions are simulated into a temporary folder
and deleted afterwards.
"""
from __future__ import annotations

import argparse
import ast
import csv
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import lidarcal  # noqa: F401  (sets PROJ_DATA)

TOL = {"dX": 0.05, "dY": 0.05, "dZ": 0.05, "dw": 10.0, "dphi": 3.0, "dk": 20.0, "dr": 0.02, "dS": 3e-5}


def _seeds(text):
    out = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def main(argv=None):
    from lidarcal.biasmodel import ANGLE_PARAMS, ARCSEC, PARAM_NAMES
    from lidarcal.calibration import calibrate
    from lidarcal.io.control import read_control
    from lidarcal.io.las import read_strips
    from lidarcal.simulate import simulate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="bcit")
    ap.add_argument("--seeds", default="1-6")
    ap.add_argument("--csv", default=None)
    ap.add_argument("--option", action="append", default=[], help="calibration option key=value")
    ap.add_argument("--override", action="append", default=[],
                    help="simulation setting key=value, e.g. ins_sigma_deg=[0,0,0]")
    a = ap.parse_args(argv)
    opts = {k: ast.literal_eval(v) for k, v in (o.split("=", 1) for o in a.option)}
    overrides = {k: ast.literal_eval(v) for k, v in (o.split("=", 1) for o in a.override)}
    rows = []
    work = Path(tempfile.mkdtemp(prefix="lidarcal_mc_"))
    f = {n: (1 / ARCSEC if n in ANGLE_PARAMS else 1.0) for n in PARAM_NAMES}
    unit = {n: ('"' if n in ANGLE_PARAMS else ("" if n == "dS" else "m")) for n in PARAM_NAMES}
    try:
        for seed in _seeds(a.seeds):
            t0 = time.perf_counter()
            m = simulate(a.preset, work / f"s{seed}", seed=seed, overrides=overrides or None)
            t_sim = time.perf_counter() - t0
            strips = read_strips(m.strip_paths)
            t0 = time.perf_counter()
            res = calibrate(strips, m.trajectory(), control=read_control(m.control_path), **opts)
            t_cal = time.perf_counter() - t0
            truth = np.array([m.biases[n] for n in PARAM_NAMES])
            row = {"seed": seed, "sim_s": round(t_sim, 1), "cal_s": round(t_cal, 1),
                   "iterations": res.iterations, "converged": res.converged}
            line = []
            for j, n in enumerate(PARAM_NAMES):
                if res.status[n] != "estimated":
                    continue
                e, s = (res.delta[j] - truth[j]) * f[n], res.sigmas[j] * f[n]
                row[f"{n}_err"], row[f"{n}_sigma"] = e, s
                line.append(f"{n} {e:+.3g}{unit[n]} ({e / s:+.1f}s)")
            rows.append(row)
            print(f"seed {seed}: sim {t_sim:.0f} s, calibrate {t_cal:.0f} s, {res.iterations} it | "
                  + ", ".join(line), flush=True)
            shutil.rmtree(work / f"s{seed}", ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print()
    print(f"{'param':6s} {'mean err':>10s} {'RMS err':>10s} {'mean sigma':>10s} {'RMS e/s':>8s} "
          f"{'<=3 sigma':>9s} {'in tol':>7s}  (tolerance)")
    for n in PARAM_NAMES:
        e = np.array([r[f"{n}_err"] for r in rows if f"{n}_err" in r])
        if e.size == 0:
            continue
        s = np.array([r[f"{n}_sigma"] for r in rows if f"{n}_err" in r])
        print(f"{n:6s} {e.mean():10.3g} {np.sqrt(np.mean(e ** 2)):10.3g} {s.mean():10.3g} "
              f"{np.sqrt(np.mean((e / s) ** 2)):8.2f} {np.mean(np.abs(e) <= 3 * s):9.0%} "
              f"{np.mean(np.abs(e) <= TOL[n]):7.0%}"
              f"  ({TOL[n]:g}{unit[n]})")
    if a.csv and rows:
        keys = sorted({k for r in rows for k in r}, key=lambda k: (k != "seed", k))
        with open(a.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
        print(f"wrote {a.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
