"""Benchmark: the same PDAL pipelines through real PDAL and through lidarcal's embedded executor.

Times (s) and throughput (M points/s) of readers.las -> writers.las (``forward: all``,
``extra_dims: all``) on each strip, and of apply.json (reconstruct, Habib Eq. 13) on each strip,
for both backends, and says whether their outputs hold the same LAS records (docs/pdal.md).
Real PDAL is used when ``import pdal`` works (``make bench`` sets it up from
``../shared/tools/pdal-env``); otherwise only the embedded executor is timed, and the reason
is printed.

Usage: python benchmarks/bench_pipeline_backends.py [--mission DIR] [--preset small|bcit]
Without --mission the preset is simulated first into a temporary folder (not timed).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _records(path):
    import laspy
    import numpy as np

    las = laspy.read(str(path))
    return {k: np.asarray(las.points.array[k]).tobytes() for k in las.points.array.dtype.names}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--mission", default=None, help="a simulated mission folder (default: simulate one)")
    ap.add_argument("--preset", default="small", choices=("bcit", "small"))
    args = ap.parse_args(argv)

    from lidarcal.calibration import CalibrationResult
    from lidarcal.io.las import read_las
    from lidarcal.pipeline import run_pipeline
    from lidarcal.pipeline.real_pdal import pdal_unavailable_reason
    from lidarcal.simulate import Mission, simulate

    reason = pdal_unavailable_reason()
    backends = ["embedded"] + ([] if reason else ["pdal"])
    if reason:
        print(f"real PDAL not available ({reason}): timing the embedded executor only")
    repo = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        m = Mission.load(args.mission) if args.mission else simulate(args.preset, tmp / "mission", seed=1)
        import numpy as np

        cal = tmp / "calibration.json"
        from lidarcal.biasmodel import PARAM_NAMES

        CalibrationResult(delta=np.array([0.1, -0.1, 0.05, 1e-4, -1e-4, 2e-4, 0.02, 1e-4]),
                          covariance=np.eye(8) * 1e-8, status={k: "estimated" for k in PARAM_NAMES}).save(cal)
        total = sum(read_las(p).n for p in m.strip_paths)
        print(f"{len(m.strip_paths)} strips, {total} points")
        for what in ("round trip", "apply.json"):
            times, outs = {}, {}
            for be in backends:
                t0 = time.perf_counter()
                for i, p in enumerate(m.strip_paths, start=1):
                    out = tmp / f"{be}_{what[:5]}_{i}.laz"
                    if what == "round trip":
                        run_pipeline([str(p), {"type": "writers.las", "filename": str(out), "forward": "all",
                                               "extra_dims": "all"}], backend=be)
                    else:
                        run_pipeline(repo / "pipelines" / "apply.json",
                                     [f"readers.las.filename={p}", f"reconstruct.pdalargs.trajectory={m.sbet_path}",
                                      f"reconstruct.pdalargs.calibration={cal}", f"corrected.filename={out}"],
                                     backend=be)
                    outs.setdefault(be, []).append(out)
                times[be] = time.perf_counter() - t0
            line = "  ".join(f"{be} {times[be]:6.2f} s ({total / times[be] / 1e6:5.2f} M points/s)" for be in backends)
            same = ""
            if len(backends) == 2:
                same = "  same LAS records: " + str(all(_records(a) == _records(b) for a, b in zip(outs["embedded"],
                                                                                                outs["pdal"])))
            print(f"  {what:11s} {line}{same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
