"""Benchmark: time and peak memory against points for apply, intensity, raster, geometry, tpu
and calibrate, whole-file (today's path) and streamed (docs/scale.md).

Usage:
  python benchmarks/scale.py [--sizes 1,4,16] [--ops read,readwrite,apply,...] [--chunk 500000]
                             [--heading DEG] [--whole-max 4] [--rounds N] [--dir DIR] [--keep] [--json FILE]

For each size (millions of points) a synthetic LAZ strip pair is written (two opposite flight
lines over a smooth terrain, 200 kHz, point format 6, EPSG:32611; the trajectory as text; flown
to grid north and south, or at ``--heading`` degrees to the grid):
``line1.laz`` holds the first line (the size asked for), ``line2.laz`` the second (for
calibrate). Each operation runs in its own subprocess; its wall time and peak resident set
(``os.wait4`` rusage of that child: the largest resident set of the child and its worker
processes) are printed; for the calibrations, which fork worker processes, also the peak
proportional set size of the whole process tree (``tree PSS``: the memory the run takes with its
workers, sampled every 50 ms in a second run, since sampling slows the run), and the ratio to the laspy read+write of the same strip (``readwrite``: ``laspy.read`` then
``LasData.write`` of the same file, the floor of any product that rewrites the file).

Operations: read (laspy read, coordinates and times), readwrite, apply_whole, apply
(streamed), intensity_whole, intensity (streamed), raster_whole, raster (streamed),
geometry, tpu (streamed), calibrate (the two lines, whole-file engine as today); read6 and
calibrate6: the 6-strip mission of the calibration (the ``bcit`` preset of the simulator at 0.35
of its density, about 3.6 M points, simulated once into ``--dir``/mission6): ``read6`` is the laspy
read of X, Y, Z and gps_time of its six strips, ``calibrate6`` the ``lidarcal calibrate`` command
as a user runs it (``calibrate6_dask``: the same with ``--dask local:2``).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

RATE = 200_000.0     # pulses per second
SPEED = 60.0         # m/s
ALT = 1000.0         # m above the datum
SCAN_HZ = 80.0
HALF_FOV = 25.0      # degrees
T0 = 306_600_000.0   # adjusted standard GPS time
X0, Y0 = 500_000.0, 5_450_000.0
SEP = 600.0          # m between the two lines
GAP = 20.0           # s between the lines


def terrain(x, y):
    return 100.0 + 6.0 * np.sin(x / 53.0) + 4.0 * np.cos(y / 71.0) + 0.5 * np.sin((x + y) / 7.0)


def _line(i, duration):
    """Start time, start (x, y), direction (+1 north / -1 south) of line i (0 or 1)."""
    if i == 0:
        return T0, (X0, Y0), 1.0
    t1 = T0 + duration + GAP
    return t1, (X0 + SEP, Y0 + SPEED * duration), -1.0


def _turn(x, y, heading):
    """(x, y) turned about (X0, Y0) so that a line flown to grid north flies ``heading`` degrees
    (clockwise from grid north): the lines at an angle to the grid, as most real flights are."""
    if not heading:
        return x, y
    a = np.radians(heading)
    dx, dy = np.asarray(x, float) - X0, np.asarray(y, float) - Y0
    return X0 + dx * np.cos(a) + dy * np.sin(a), Y0 - dx * np.sin(a) + dy * np.cos(a)


def write_trajectory(path, duration, heading=0.0):
    rows = []
    for i in (0, 1):
        ts, (xs, ys), d = _line(i, duration)
        t = ts - 1.0 + np.arange(0, duration + 2.0, 0.005)
        y = ys + d * SPEED * (t - ts)
        hd = 0.0 if d > 0 else 180.0
        rows.append(np.column_stack([t, np.full_like(t, xs), y, np.full_like(t, ALT),
                                     np.zeros_like(t), np.zeros_like(t), np.full_like(t, hd)]))
    # the turn between the lines: a straight join (no points fall there)
    a, b = rows[0][-1], rows[1][0]
    tj = np.arange(a[0] + 0.5, b[0] - 0.25, 0.5)
    f = (tj - a[0]) / (b[0] - a[0])
    join = np.column_stack([tj, a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]), np.full_like(tj, ALT),
                            np.zeros_like(tj), np.zeros_like(tj), a[6] + f * (b[6] - a[6])])
    allr = np.vstack([rows[0], join, rows[1]])
    allr[:, 1], allr[:, 2] = _turn(allr[:, 1], allr[:, 2], heading)
    allr[:, 6] = (allr[:, 6] + heading) % 360.0
    with open(path, "w") as fh:
        fh.write("GpsTime,X,Y,Z,Roll,Pitch,Heading\n")
        np.savetxt(fh, allr, fmt=["%.6f", "%.4f", "%.4f", "%.4f", "%.7f", "%.7f", "%.7f"], delimiter=",")


def write_line(path, i, n, duration, seed, chunk=1_000_000, heading=0.0):
    """A LAZ flight line of ``n`` points written chunk by chunk (laspy's writer), turned to
    ``heading`` (:func:`_turn`)."""
    import laspy
    import pyproj

    rng = np.random.default_rng(seed + i)
    ts, (xs, ys), d = _line(i, duration)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([np.floor(X0 - 1000), np.floor(Y0 - 1000), 0.0])
    header.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    header.add_crs(pyproj.CRS.from_epsg(32611))
    with laspy.open(str(path), mode="w", header=header) as w:
        for a in range(0, n, chunk):
            m = min(chunk, n - a)
            t = ts + (a + np.arange(m)) / RATE
            phase = ((t - ts) * SCAN_HZ) % 1.0
            ang = np.radians(HALF_FOV) * (4.0 * np.abs(phase - 0.5) - 1.0)
            ys_t = ys + d * SPEED * (t - ts)
            z = terrain(xs, ys_t)
            for _ in range(3):   # ray / terrain intersection (fixed point)
                x = xs + d * (ALT - z) * np.tan(ang)
                z = terrain(x, ys_t)
            z = z + rng.normal(0, 0.02, m)
            rec = laspy.ScaleAwarePointRecord.zeros(m, header=header)
            rec.x, rec.y = _turn(x, ys_t, heading)
            rec.z = z
            rec.gps_time = t
            rec.intensity = np.clip(rng.normal(1200, 150, m) * (1 + 0.3 * np.cos(x / 40.0)), 0, 65535).astype(np.uint16)
            rec.return_number = np.ones(m, np.uint8)
            rec.number_of_returns = np.ones(m, np.uint8)
            rec.classification = np.where(rng.random(m) < 0.7, 2, 1).astype(np.uint8)
            rec.point_source_id = np.full(m, i + 1, np.uint16)
            rec.scan_angle = np.round(np.degrees(-d * ang) / 0.006).astype(np.int16)
            w.write_points(rec)


def make_data(folder: Path, n: int, seed: int = 1, heading: float = 0.0):
    folder.mkdir(parents=True, exist_ok=True)
    duration = n / RATE
    if not (folder / ".complete").exists():
        write_trajectory(folder / "trajectory.csv", duration, heading)
        write_line(folder / "line1.laz", 0, n, duration, seed, heading=heading)
        (folder / ".complete").write_text("1")
    return folder


def make_line2(folder: Path, n: int, seed: int = 1, heading: float = 0.0):
    if not (folder / "line2.laz").exists():
        write_line(folder / "line2.laz", 1, n, n / RATE, seed, heading=heading)


def make_calibration(path):
    from lidarcal.calibration import CalibrationResult

    delta = np.array([0.05, -0.03, 0.08, np.radians(0.01), np.radians(-0.02), np.radians(0.015), 0.02, 1e-4])
    CalibrationResult(delta=delta, covariance=np.eye(8) * 1e-8).save(path)


MISSION6_DENSITY = 0.35   # of the bcit preset's densities: about 3.6 M points over the six strips


def make_mission6(root: Path) -> Path:
    """The 6-strip calibration mission (module docstring), simulated once and cached."""
    folder = root / "mission6"
    if not (folder / ".complete").exists():
        from lidarcal.simulate import simulate
        from lidarcal.simulate.presets import preset

        strips = [dict(s, density=s["density"] * MISSION6_DENSITY) for s in preset("bcit")["strips"]]
        simulate("bcit", folder, seed=1, overrides={"strips": strips})
        (folder / ".complete").write_text("1")
    return folder


UNC = {"sensor_x": 0.02, "sensor_y": 0.02, "sensor_z": 0.03, "roll": 1e-5, "pitch": 1e-5, "yaw": 2e-5,
       "range": 0.02, "scan_angle": 1e-5, "beam_divergence": 2.5e-4}


# ------------------------------------------------------------------ one operation (child)
def run_op(op: str, folder: Path, out: Path, chunk: int) -> dict:
    import laspy

    line = folder / "line1.laz"
    tj = folder / "trajectory.csv"
    info = {}
    if op == "noop":          # the imports alone: the CPU time the other operations subtract
        pass
    elif op == "read":
        las = laspy.read(str(line))
        _ = np.asarray(las.x), np.asarray(las.y), np.asarray(las.z), np.asarray(las.gps_time)
    elif op == "readwrite":
        las = laspy.read(str(line))
        las.write(str(out / "rw.laz"))
    elif op in ("apply_whole", "apply"):
        from lidarcal.calibration import CalibrationResult, apply_calibration
        from lidarcal.io.las import read_las, write_las
        from lidarcal.streaming import apply_calibration_file
        from lidarcal.trajectory import read_trajectory

        res = CalibrationResult.load(folder / "calibration.json")
        traj = read_trajectory(tj, crs="EPSG:32611")
        if op == "apply_whole":
            s = read_las(line)
            xyz, _ = apply_calibration(s, traj, res)
            write_las(out / "apply.laz", s, xyz=xyz)
        else:
            apply_calibration_file(line, out / "apply.laz", traj, res, chunk_size=chunk)
    elif op in ("intensity_whole", "intensity"):
        from lidarcal.io.las import read_las
        from lidarcal.trajectory import read_trajectory

        traj = read_trajectory(tj, crs="EPSG:32611")
        if op == "intensity_whole":
            from lidarcal.radiometry import correct_by_source, write_corrected_strip

            s = read_las(line)
            r = correct_by_source(s, traj)
            write_corrected_strip(out / "int.laz", s, r)
        else:
            from lidarcal.radiometry.streamed import correct_intensity_file

            correct_intensity_file(line, out / "int.laz", traj, chunk_size=chunk)
    elif op in ("raster_whole", "raster"):
        from lidarcal.raster import GridSpec, make_dsm
        if op == "raster_whole":
            from lidarcal.io.las import read_las

            s = read_las(line)
            grid = GridSpec.from_points(s.xyz, 1.0, s.crs)
            make_dsm(s.xyz, grid=grid, window_size=2).write(out / "dsm.tif")
        else:
            from lidarcal.raster_stream import dsm_files

            dsm_files([line], out / "dsm.tif", resolution=1.0, window_size=2, chunk_size=chunk)
    elif op == "geometry":
        from lidarcal.streaming import geometry_file
        from lidarcal.trajectory import read_trajectory

        geometry_file(line, out / "geom.laz", read_trajectory(tj, crs="EPSG:32611"), chunk_size=chunk)
    elif op == "tpu":
        from lidarcal.streaming import tpu_stream_file

        (out / "unc.json").write_text(json.dumps(UNC))
        tpu_stream_file(line, out / "tpu.laz", tj, out / "unc.json", crs="EPSG:32611", chunk_size=chunk)
    elif op == "calibrate":
        from lidarcal.calibration import calibrate
        from lidarcal.io.las import read_strips
        from lidarcal.trajectory import read_trajectory

        strips = read_strips([line, folder / "line2.laz"])
        res = calibrate(strips, read_trajectory(tj, crs="EPSG:32611"))
        info.update(sigma0=float(res.sigma0), iterations=int(res.iterations),
                    tiles=int(sum(p["tiles"] for p in res.pairs)), pairs_used=int(sum(p["n_after"] for p in res.pairs)),
                    timings={k: v for k, v in res.timings.items() if isinstance(v, (int, float))})
    elif op == "read6":
        for p in sorted((folder.parent / "mission6").glob("strip*.laz")):
            las = laspy.read(str(p))
            _ = np.asarray(las.x), np.asarray(las.y), np.asarray(las.z), np.asarray(las.gps_time)
    elif op in ("calibrate6", "calibrate6_dask"):
        from lidarcal.calibration import CalibrationResult
        from lidarcal.cli import main as cli_main

        m6 = folder.parent / "mission6"
        argv = ["calibrate", *[str(p) for p in sorted(m6.glob("strip*.laz"))], "--trajectory",
                str(m6 / "trajectory_sbet.out"), "--out", str(out / "cal6.json"), "--no-progress"]
        if op == "calibrate6_dask":
            argv += ["--dask", "local:2"]
        with open(os.devnull, "w") as devnull:
            import contextlib

            with contextlib.redirect_stdout(devnull):
                rc = cli_main(argv)
        if rc:
            raise SystemExit(f"calibrate exited {rc}")
        res = CalibrationResult.load(out / "cal6.json")
        info.update(delta=[float(v) for v in res.delta], sigmas=[float(v) for v in res.sigmas],
                    iterations=int(res.iterations), q=int(res.q),
                    timings={k: v for k, v in (res.timings or {}).items()})
    elif op == "read2":
        for p in (line, folder / "line2.laz"):
            las = laspy.read(str(p))
            _ = np.asarray(las.x), np.asarray(las.y), np.asarray(las.z), np.asarray(las.gps_time)
    else:
        raise SystemExit(f"unknown operation {op}")
    return info


def _tree(pid: int) -> list:
    """``pid`` and its descendants (Linux /proc)."""
    out, todo = [], [pid]
    while todo:
        q = todo.pop()
        out.append(q)
        try:
            for task in os.listdir(f"/proc/{q}/task"):
                with open(f"/proc/{q}/task/{task}/children") as fh:
                    todo.extend(int(c) for c in fh.read().split())
        except OSError:
            pass
    return out


def _tree_pss_mb(pid: int) -> float:
    """The proportional set size of ``pid`` and its descendants (MB): shared pages (a forked
    worker's view of its parent's arrays) are split between the processes that map them, so the
    sum is the memory the process tree takes (its peak resident set counts one process only)."""
    total = 0
    for q in _tree(pid):
        try:
            with open(f"/proc/{q}/smaps_rollup") as fh:
                for line in fh:
                    if line.startswith("Pss:"):
                        total += int(line.split()[1])
                        break
        except OSError:
            pass
    return total / 1024.0


def _child_cmd(op: str, folder: Path, out: Path, chunk: int) -> list:
    """The command that runs ``op`` in a child process of its own."""
    return [sys.executable, __file__, "--child", op, "--dir", str(folder), "--out", str(out), "--chunk", str(chunk)]


#: operations whose command forks worker processes: their memory is the process tree's PSS
TREE_OPS = ("calibrate", "calibrate6", "calibrate6_dask")


def tree_peak(op: str, folder: Path, out: Path, chunk: int) -> Optional[float]:
    """The peak PSS of the process tree of ``op`` (MB), sampled every 50 ms in a run of its own:
    sampling slowed the calibration by about 1 s in 9, so the timed run is not sampled."""
    import threading

    if not os.path.exists(f"/proc/{os.getpid()}/smaps_rollup"):
        return None
    cmd = _child_cmd(op, folder, out, chunk)
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ))
    peak, done = [0.0], threading.Event()

    def sample():
        while not done.wait(0.05):
            peak[0] = max(peak[0], _tree_pss_mb(p.pid))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    p.wait()
    done.set()
    sampler.join()
    return peak[0] if p.returncode == 0 and peak[0] > 0 else None


def measure(op: str, folder: Path, out: Path, chunk: int):
    cmd = _child_cmd(op, folder, out, chunk)
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ))
    _, status, ru = os.wait4(p.pid, 0)
    dt = time.perf_counter() - t0
    stdout, stderr = p.stdout.read().decode(), p.stderr.read().decode()
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        return None, None, stderr.strip().splitlines()[-1] if stderr.strip() else f"exit {p.returncode}"
    measure.tree_mb = tree_peak(op, folder, out, chunk) if op in TREE_OPS else None
    child = json.loads(stdout.strip().splitlines()[-1]) if stdout.strip() else {}
    # the work alone: the child reports its own time after the imports
    measure.info = child
    measure.cpu = ru.ru_utime + ru.ru_stime
    measure.load = os.getloadavg()[0]      # the machine's 1-minute load at the end (it is shared)
    return child.get("seconds", dt), ru.ru_maxrss / 1024.0, None


def _in_child(func, *args) -> None:
    """Run ``func(*args)`` in a fresh interpreter (multiprocessing's spawn) and wait for it."""
    import multiprocessing as mp

    p = mp.get_context("spawn").Process(target=func, args=args)
    p.start()
    p.join()
    if p.exitcode:
        raise SystemExit(f"{func.__name__}{args} failed (exit {p.exitcode})")


def _round(ops, size, n, folder, out, args, cpu0, results, round_no=1) -> dict:
    """One run of every operation (printed as it ends, appended to ``results`` with its round
    number); returns ``{op: (x baseline, CPU x rw)}``."""
    base, cpu, ratios = {}, {}, {}
    for op in ops:
        if (op.endswith("_whole") or op == "calibrate") and size > args.whole_max:
            print(f"{size:5g} {op:16s} skipped (--whole-max {args.whole_max:g})")
            continue
        sec, mb, err = measure(op, folder, out, args.chunk)
        if err:
            print(f"{size:5g} {op:16s} failed: {err}")
            continue
        base[op] = sec
        cpu[op] = max(measure.cpu - cpu0, 1e-9)
        crw = cpu.get("readwrite")
        rw = base.get("readwrite")
        rd = base.get({"calibrate": "read2", "calibrate6": "read6", "calibrate6_dask": "read6"}.get(op, "read"))
        ratios[op] = ((sec / rd) if op.startswith("calibrate") and rd else (sec / rw) if rw else None,
                      (cpu[op] / crw) if crw else None)
        print(f"{size:5g} {op:16s} {sec:8.2f} {mb:8.0f} "
              f"{(sec / rw) if rw else float('nan'):11.2f} {(sec / rd) if rd else float('nan'):7.2f} "
              f"{mb * 2**20 / n:6.0f} {cpu[op]:7.2f} {(cpu[op] / crw) if crw else float('nan'):8.2f}"
              f" load {measure.load:4.1f}"
              + (f" tree PSS {measure.tree_mb:.0f} MB" if measure.tree_mb else ""), flush=True)
        extra = {k: v for k, v in getattr(measure, "info", {}).items() if k != "seconds"}
        if extra:
            print(f"{'':5s} {'':16s} {json.dumps(extra)}", flush=True)
        results.append({"mpoints": size, "op": op, "round": round_no, "seconds": sec, "peak_mb": mb,
                        "x_readwrite": sec / rw if rw else None, "x_read": sec / rd if rd else None,
                        "cpu_s": cpu[op], "cpu_x_readwrite": cpu[op] / crw if crw else None,
                        "load": measure.load, "tree_pss_mb": measure.tree_mb, **extra})
    return ratios


def _medians(size, ops, rounds) -> None:
    """The median and range over the rounds of each operation's ratio to its baseline (readwrite;
    read6 or read2 for the calibrations) and of its CPU ratio to readwrite."""
    print(f"{size:5g} median of {len(rounds)} rounds (min to max): x baseline (readwrite; read6/read2 for "
          "calibrations), CPU x readwrite")
    for op in ops:
        got = [r[op] for r in rounds if op in r]
        wall = [w for w, _ in got if w is not None]
        cpux = [c for _, c in got if c is not None]
        if not wall or op in ("readwrite", "read", "read6", "read2", "noop"):
            continue
        line = f"{size:5g} {op:16s} x {np.median(wall):5.2f} ({min(wall):.2f} to {max(wall):.2f})"
        if cpux and not op.startswith("calibrate"):
            line += f"   CPU x {np.median(cpux):5.2f} ({min(cpux):.2f} to {max(cpux):.2f})"
        print(line, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1,4,16", help="millions of points, comma-separated (default 1,4,16)")
    ap.add_argument("--ops", default="read,readwrite,apply_whole,apply,intensity_whole,intensity,"
                                     "raster_whole,raster,geometry,tpu",
                    help="operations (add calibrate, read2, or read6, calibrate6, calibrate6_dask for the "
                         "calibration ratio on the 6-strip mission)")
    ap.add_argument("--chunk", type=int, default=500_000, help="points per chunk of the streamed runs")
    ap.add_argument("--heading", type=float, default=0.0,
                    help="the lines' heading from grid north, degrees (default 0: along the grid; most real "
                         "flights are at an angle to it, e.g. 37)")
    ap.add_argument("--whole-max", type=float, default=4.0,
                    help="run the whole-file operations (*_whole, calibrate) only up to this many million "
                         "points (default 4: they need ~250-400 bytes a point)")
    ap.add_argument("--dir", default=None, help="data folder (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the data folder")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", default=None, help="also write the results as JSON here")
    ap.add_argument("--rounds", type=int, default=1,
                    help="run the operations this many times, in turn (each round's ratios use that round's "
                         "baseline), and print the median ratio of the rounds: the host's load drifts")
    args = ap.parse_args(argv)

    if args.child:
        # the import of the engine is not timed: the operation alone is
        import laspy  # noqa: F401
        import lidarcal.calibration  # noqa: F401
        import lidarcal.radiometry.streamed  # noqa: F401
        import lidarcal.raster_stream  # noqa: F401
        import lidarcal.streaming  # noqa: F401

        t0 = time.perf_counter()
        info = run_op(args.child, Path(args.dir), Path(args.out), args.chunk)
        info["seconds"] = time.perf_counter() - t0
        print(json.dumps(info))
        return 0

    sizes = [float(s) for s in args.sizes.split(",") if s]
    ops = [o for o in args.ops.split(",") if o]
    root = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="lidarcal-scale-"))
    results = []
    print(f"chunk {args.chunk} points; data in {root}")
    print(f"{'Mpts':>5s} {'operation':16s} {'seconds':>8s} {'peak MB':>8s} {'x readwrite':>11s} {'x read':>7s} "
          f"{'B/pt':>6s} {'CPU s':>7s} {'CPU x rw':>8s}")
    for size in sizes:
        n = int(round(size * 1e6))
        folder = root / (f"{size:g}M" + (f"_h{args.heading:g}" if args.heading else ""))
        # the data are made in a child process: a child inherits its parent's peak resident
        # set (Linux keeps ru_maxrss across fork and exec), so a mission simulated here would
        # set the floor of every measured peak
        _in_child(make_data, folder, n, 1, args.heading)
        if any(o in ("calibrate", "read2") for o in ops):
            _in_child(make_line2, folder, n, 1, args.heading)
        if any(o in ("read6", "calibrate6", "calibrate6_dask") for o in ops):
            _in_child(make_mission6, root)
        make_calibration(folder / "calibration.json")
        with tempfile.TemporaryDirectory(dir=root) as out:
            measure("noop", folder, Path(out), args.chunk)
            cpu0 = measure.cpu
            rounds = []
            for r in range(max(1, args.rounds)):
                if args.rounds > 1:
                    print(f"{'':5s} round {r + 1} of {args.rounds}", flush=True)
                rounds.append(_round(ops, size, n, folder, Path(out), args, cpu0, results, r + 1))
        if args.rounds > 1:
            _medians(size, ops, rounds)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    if not args.dir and not args.keep:
        import shutil

        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
