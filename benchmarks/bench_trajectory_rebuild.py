"""Trajectory rebuilt from multiple returns (docs/trajectory-rebuild.md): the numbers of issue 17.

``python benchmarks/bench_trajectory_rebuild.py [--shared DIR]`` prints

1. the real NCALM Titan scan cycle: pulses used, 3-D RMS against the delivered trajectory,
   the reported sigma, heading/pitch against the delivered attitude (target 0.25 m);
2. simulated canopy missions at 800, 1100 and 1400 m: 3-D RMS of the rebuilt laser positions
   against the simulator's (target 0.10 m), with the simulator's beams and with 3 mm of
   scatter across the beam (as the Titan sample shows);
3. calibrate + apply on a canopy block (800 and 1400 m) with the delivered and with the
   rebuilt trajectory: the worst strip's RMSE after calibration over its noise floor (the
   same mission without biases), target rebuilt <= 1.05 x delivered; and the run times.
"""
import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

import lidarcal  # noqa: F401  (sets PROJ_DATA)


def _rms3(d):
    return float(np.sqrt(np.mean(np.sum(np.asarray(d) ** 2, axis=1))))


def ncalm(shared: Path):
    from lidarcal.io.las import read_las
    from lidarcal.trajectory import read_trajectory
    from lidarcal.trajectory_rebuild import rebuild_trajectory

    d = shared / "data" / "real" / "ncalm-titan"
    s = read_las(d / "112-one-scan-cycle.laz")
    ref = read_trajectory(d / "112-trajectory.txt", crs=s.crs)
    for robust in ("tukey", "huber"):
        t0 = time.perf_counter()
        r = rebuild_trajectory([s], rate=0.01, robust=robust)
        dt = time.perf_counter() - t0
        f = r.fits[0]
        e = f.position(f.beams.time) - ref.position(f.beams.time)
        _, p, h = ref.attitude(r.time)
        dh = np.degrees(np.abs((r.heading - h + np.pi) % (2 * np.pi) - np.pi)).max()
        print(f"NCALM Titan ({robust}): {r.lines[0]['pulses_used']} of {r.lines[0]['multiple_return_pulses']} "
              f"multiple-return pulses, 3-D RMS {_rms3(e):.3f} m (mean {np.round(e.mean(0), 3)}), median sigma "
              f"{r.summary()['sigma_3d_median_m']:.3f} m, heading {dh:.3f} deg, pitch "
              f"{np.degrees(np.abs(r.pitch - p)).max():.3f} deg off; lateral scatter "
              f"{r.lines[0]['sigma_lateral_m'] * 1000:.1f} mm; {dt * 1000:.0f} ms")


def canopy_heights(tmp: Path):
    from lidarcal.io.las import read_strips
    from lidarcal.simulate import simulate
    from lidarcal.simulate.laser_truth import beam_scatter, canopy_overrides, laser_positions
    from lidarcal.trajectory_rebuild import rebuild_trajectory

    ov = canopy_overrides(heights=(800.0, 1100.0, 1400.0))
    m = simulate("small", tmp / "heights", seed=11, overrides=ov)
    strips = read_strips(m.strip_paths)
    for label, ss in (("simulator beams", strips),
                      ("3 mm scatter", [beam_scatter(m, s, 0.003, np.random.default_rng(k))
                                        for k, s in enumerate(strips)])):
        t0 = time.perf_counter()
        r = rebuild_trajectory(ss)
        dt = time.perf_counter() - t0
        for f, ln, spec in zip(r.fits, r.lines, m.settings["strips"]):
            t = f.beams.time
            print(f"  {label:16s} {ln['name']:10s} {spec['height']:6.0f} m: {ln['pulses_used']:6d} pulses, "
                  f"3-D RMS {_rms3(f.position(t) - laser_positions(m, t)):.3f} m, sigma "
                  f"{ln['sigma_3d_median_m']:.3f} m")
        print(f"  ({label}: rebuild {dt:.1f} s)")


def calibrate_block(tmp: Path):
    from lidarcal.biasmodel import PARAM_NAMES
    from lidarcal.calibration import apply_calibration, calibrate
    from lidarcal.io.control import read_control
    from lidarcal.io.las import read_strips
    from lidarcal.simulate import simulate
    from lidarcal.simulate.laser_truth import canopy_overrides
    from lidarcal.trajectory import read_trajectory
    from lidarcal.trajectory_rebuild import rebuild_to_file

    ov = canopy_overrides()
    m = simulate("small", tmp / "block", seed=5, overrides=ov)
    z = simulate("small", tmp / "block0", seed=5, overrides=ov, biases={k: 0.0 for k in PARAM_NAMES})
    strips = read_strips(m.strip_paths)
    t0 = time.perf_counter()
    rebuild_to_file(strips, tmp / "rebuilt.csv")
    print(f"  rebuild of {sum(s.n for s in strips):,} points: {time.perf_counter() - t0:.1f} s")
    trajs = {"delivered": m.trajectory("csv"), "rebuilt": read_trajectory(tmp / "rebuilt.csv", crs=m.crs)}
    truth, ztruth, zero = m.truth(), z.truth(), read_strips(z.strip_paths)
    ctrl = read_control(m.control_path)
    worst = {}
    for name, traj in trajs.items():
        t0 = time.perf_counter()
        res = calibrate(strips, traj, control=ctrl)
        ratios = []
        for i, s in enumerate(strips):
            xyz, _ = apply_calibration(s, traj, res)
            ratios.append(_rms3(xyz - truth[i]["xyz"]) / _rms3(zero[i].xyz - ztruth[i]["xyz"]))
        worst[name] = max(ratios)
        print(f"  {name:9s}: worst after/floor {worst[name]:.4f} (per strip {np.round(ratios, 3)}), "
              f"{time.perf_counter() - t0:.1f} s")
    print(f"  rebuilt / delivered = {worst['rebuilt'] / worst['delivered']:.4f} (target <= 1.05)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=os.environ.get("LIDARCAL_SHARED", "../shared"))
    a = ap.parse_args()
    ncalm(Path(a.shared))
    with tempfile.TemporaryDirectory(prefix="bench_traj_") as tmp:
        print("simulated canopy missions (laser positions against the simulator's):")
        canopy_heights(Path(tmp))
        print("calibrate + apply on a canopy block:")
        calibrate_block(Path(tmp))


if __name__ == "__main__":
    main()
