"""Time of the quality assessment (ICPatch, check points, profiles) with the ``lidarcal quality``
defaults and with the demo's ICPatch options (``lidarcal.demo.steps_calibration.DEMO_ICPATCH``),
and how much larger the ICPatch sigmas become.

``python benchmarks/bench_demo_quality.py [MISSION_DIR]`` (default: simulate the small mission
into a temporary folder). CPU time is printed beside the wall time: on a shared machine the wall
time is the CPU time stretched by the load.
"""
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import lidarcal  # noqa: F401  (sets PROJ_DATA)


def _run(strips, traj, control, delta, icpatch):
    from lidarcal.quality import assess_quality

    w0, c0 = time.perf_counter(), time.process_time()
    q = assess_quality(strips, traj, control=control, calibration=delta, icpatch=icpatch, profile=False)
    return q, time.perf_counter() - w0, time.process_time() - c0


def main(mission_dir=None):
    from lidarcal.demo.steps_calibration import DEMO_ICPATCH
    from lidarcal.io.control import read_control
    from lidarcal.io.las import read_strips
    from lidarcal.simulate import Mission, simulate

    with tempfile.TemporaryDirectory() as tmp:
        m = Mission.load(mission_dir) if mission_dir else simulate(preset="small", out_dir=Path(tmp) / "m", seed=1)
        strips, traj, control = read_strips(m.strip_paths), m.trajectory(), read_control(m.control_path)
        delta = m.delta                      # the injected biases: "after" is the true correction
        q0, w0, c0 = _run(strips, traj, control, delta, None)
        q1, w1, c1 = _run(strips, traj, control, delta, DEMO_ICPATCH)
    print(f"pairs: {len(q0.pairs)} (before and after each)")
    print(f"defaults      : wall {w0:7.1f} s  cpu {c0:7.1f} s")
    print(f"demo {DEMO_ICPATCH}: wall {w1:7.1f} s  cpu {c1:7.1f} s  ({c1 / c0:.2f} of the CPU time)")
    ratios, diffs = [], []
    for p0, p1 in zip(q0.pairs, q1.pairs):
        for state in ("before", "after"):
            t0, t1 = p0.get(state), p1.get(state)
            if t0 is None or t1 is None:
                continue
            ok = np.isfinite(t0.sigmas) & np.isfinite(t1.sigmas) & (t0.sigmas > 0)
            ratios += list(t1.sigmas[ok] / t0.sigmas[ok])
            diffs.append(np.abs(t1.params[:3] - t0.params[:3]).max())
    print(f"ICPatch sigma ratio demo/defaults: median {np.median(ratios):.2f} "
          f"(range {min(ratios):.2f}-{max(ratios):.2f}); largest translation difference {max(diffs) * 1000:.1f} mm")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
