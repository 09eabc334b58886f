"""Calibration time, peak memory and points used on the simulated ``bcit`` mission; ``apply``
throughput against a plain laspy read-and-write of the same file.

``python benchmarks/bench_calibration.py [MISSION_DIR]`` (default: simulate bcit into a
temporary folder). Targets (issue 3): calibration under 60 s and 4 GB on this machine;
``apply`` at no less than half the speed of laspy read+write. Wall and CPU times are both
printed: on a machine shared with other jobs the wall time is the CPU time stretched by the load.
"""
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import lidarcal  # noqa: F401  (sets PROJ_DATA)


def _peak_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(mission_dir=None):
    import laspy

    from lidarcal.calibration import apply_calibration, calibrate
    from lidarcal.io.control import read_control
    from lidarcal.io.las import read_las, read_strips, write_las
    from lidarcal.simulate import Mission, simulate

    if mission_dir is None:
        mission_dir = Path(tempfile.mkdtemp(prefix="bench_cal_")) / "bcit"
        simulate("bcit", mission_dir, seed=1)
    m = Mission.load(mission_dir)
    t0 = time.perf_counter()
    strips = read_strips(m.strip_paths)
    traj = m.trajectory()
    ctrl = read_control(m.control_path)
    print(f"read {sum(s.n for s in strips):,} points in {len(strips)} strips: {time.perf_counter() - t0:.1f} s")
    mem0 = _peak_mb()
    w0, c0 = time.perf_counter(), time.process_time()
    res = calibrate(strips, traj, control=ctrl)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    used = sum(res.inputs["points_used"])
    print(f"calibrate: wall {wall:.1f} s, CPU {cpu:.1f} s, peak RSS {_peak_mb():.0f} MB "
          f"(after reading {mem0:.0f} MB), points used {used:,} of {sum(s.n for s in strips):,}, "
          f"point-patch pairs {res.q:,}, iterations {res.iterations}, load {os.getloadavg()[0]:.1f}")
    # apply vs laspy read + write of the same file (best of three runs each: the machine's
    # other jobs and the page cache make single runs vary by 30 %)
    path = m.strip_paths[0]
    out = Path(tempfile.mkdtemp(prefix="bench_apply_"))
    t_plain, t_apply = [], []
    for _ in range(3):
        w0 = time.perf_counter()
        las = laspy.read(path)
        las.write(out / "plain.laz")
        t_plain.append(time.perf_counter() - w0)
        w0 = time.perf_counter()
        s = read_las(path)
        xyz, corr = apply_calibration(s, traj, res)
        write_las(out / "applied.laz", s, xyz=xyz)
        t_apply.append(time.perf_counter() - w0)
    print(f"apply {s.n:,} points: {min(t_apply):.2f} s; laspy read+write {min(t_plain):.2f} s; "
          f"speed ratio {min(t_plain) / min(t_apply):.2f} (target >= 0.5; best of 3 runs each)")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
