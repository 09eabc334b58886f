"""Shared pieces of the command line: progress bars, logging, argument helpers."""
from __future__ import annotations

import logging
import sys


def progress_bar(desc: str = "", enabled: bool = True):
    """A ``progress(fraction, message)`` callable drawing a tqdm bar on stderr.

    The bar closes itself when the fraction reaches 1. Disabled (returns None) when stderr is
    not a terminal and LIDARCAL_PROGRESS is unset, so logs stay clean in scripts and CI.
    """
    import os

    if not enabled or (not sys.stderr.isatty() and not os.environ.get("LIDARCAL_PROGRESS")):
        return None
    from tqdm import tqdm

    bar = tqdm(total=1000, desc=desc, unit="‰", leave=False, file=sys.stderr,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}")
    state = {"last": 0}

    def _progress(fraction: float, message: str = "") -> None:
        n = int(round(min(max(fraction, 0.0), 1.0) * 1000))
        if n > state["last"]:
            bar.update(n - state["last"])
            state["last"] = n
        if message:
            bar.set_postfix_str(message[:60], refresh=False)
        if n >= 1000:
            bar.close()

    return _progress


def setup_logging(verbosity: int = 0) -> None:
    level = logging.WARNING - 10 * verbosity
    logging.basicConfig(level=max(level, logging.DEBUG), format="%(levelname)s %(name)s: %(message)s")


def add_common(parser) -> None:
    """Options every sub-command takes."""
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    parser.add_argument("--no-progress", action="store_true", help="do not draw progress bars")


def add_trajectory(parser, required: bool = True) -> None:
    parser.add_argument("--trajectory", "-t", required=required,
                        help="trajectory: Applanix SBET or delimited text (GpsTime,X,Y,Z[,Roll,Pitch,Heading])")
    parser.add_argument("--crs", default=None,
                        help="CRS of the point cloud when the LAS has none (e.g. EPSG:32611); SBETs are projected to it")


def load_trajectory_for(args, strip_crs=None):
    """Read ``args.trajectory`` in the point cloud's CRS (``--crs`` wins)."""
    from ..trajectory import read_trajectory

    return read_trajectory(args.trajectory, crs=getattr(args, "crs", None) or strip_crs)


# -- the output guard and the option checks every command runs before any work ------------------
def check_numbers(args, *names) -> None:
    """Range-check numeric options of ``args`` with :mod:`lidarcal.options` (``--name`` in messages)."""
    from ..options import validate

    validated = validate({n: getattr(args, n, None) for n in names}, prefix="--")
    for n, v in validated.items():
        setattr(args, n, v)


def check_crs(args, name: str = "crs") -> None:
    """A ``--crs`` pyproj understands, or one ``InputError`` line."""
    text = getattr(args, name, None)
    if not text:
        return
    import pyproj

    from ..errors import InputError

    try:
        pyproj.CRS.from_user_input(text)
    except (pyproj.exceptions.CRSError, ValueError, TypeError) as exc:
        raise InputError(f"--crs {text!r} is not a coordinate reference system pyproj knows ({exc}); "
                         "give e.g. EPSG:32611") from None


def run_files(args=None, *, inputs=(), lists=(), outputs=(), folders=()):
    """Check a run's files with :class:`lidarcal.io.outputs.RunFiles` (before any work) and
    return it; ``with rf.transaction():`` then writes all outputs together.

    ``inputs``/``outputs``/``folders``: (label, path) pairs (None paths skipped); ``lists``:
    (label, paths) lists in which a file may not appear twice. The trajectory of ``args`` is
    added as an input when present."""
    from ..io.outputs import run_files as files

    if args is not None and getattr(args, "trajectory", None):
        inputs = list(inputs) + [("--trajectory", args.trajectory)]
    return files(inputs=inputs, lists=lists, outputs=outputs, folders=folders).check()


def sidecar_outputs(args) -> list:
    """The covariance-sets sidecar of ``args.output`` as an output of the run, when
    ``--covariance-sets`` asks for it (NGA Appendix B; :mod:`lidarcal.csm.precomputed`)."""
    from ..csm.precomputed import SIDECAR_SUFFIX

    return [("covariance sets sidecar", str(args.output) + SIDECAR_SUFFIX)] if args.covariance_sets else []


def dropped_control(control, strips, warn: bool = True) -> dict:
    """Control points the calibration cannot use: without a finite x, y and z, or farther than
    5 m from every strip point (outside the strips). Counted for the warning and calibration.json."""
    import numpy as np
    from scipy.spatial import cKDTree

    xyz = np.asarray(control.xyz, float)
    bad = ~np.all(np.isfinite(xyz), axis=1)
    outside = np.zeros(len(xyz), bool)
    ok = ~bad
    if ok.any():
        thin = np.vstack([s.xyz[:: max(1, s.n // 200_000), :2] for s in strips])
        d, _ = cKDTree(thin).query(xyz[ok, :2], k=1)
        outside[np.flatnonzero(ok)[d > 5.0]] = True
    ids = np.asarray(control.ids).astype(str)
    out = {"control_total": int(len(xyz)), "control_nan": int(bad.sum()),
            "control_outside": int(outside.sum()), "control_nan_ids": ids[bad].tolist(),
            "control_outside_ids": ids[outside].tolist()}
    n_drop = out["control_nan"] + out["control_outside"]
    if warn and n_drop:
        msg = (f"{n_drop} of {out['control_total']} control points are not used: {out['control_nan']} "
               f"without finite x, y, z ({', '.join(out['control_nan_ids'][:10]) or '-'}), "
               f"{out['control_outside']} outside the strips ({', '.join(out['control_outside_ids'][:10]) or '-'})")
        out["message"] = msg
        logging.getLogger("lidarcal").warning(msg)
    return out


def check_times(strips) -> None:
    """Refuse strips whose GPS times are not all finite (a NaN time has no trajectory position:
    the point would be written with garbage coordinates)."""
    import numpy as np

    from ..errors import InputError

    for s in strips:
        t = getattr(s, "gps_time", None)
        if t is None:
            continue
        bad = int(np.count_nonzero(~np.isfinite(t)))
        if bad:
            raise InputError(f"{s.path or s.name or 'a strip'}: {bad} of {s.n} GPS times are not finite (NaN or "
                             "inf); repair the point times or drop those points first")


class reading:
    """``with reading("raster", paths):`` turns a GDAL ``RuntimeError`` while reading into one
    :class:`InputError` naming the files (a truncated or corrupt GeoTIFF)."""

    def __init__(self, what: str, paths):
        self.what = what
        self.paths = [str(p) for p in (paths if isinstance(paths, (list, tuple)) else [paths])]

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if kind is not None and issubclass(kind, RuntimeError):
            from ..errors import InputError

            raise InputError(f"{self.what} {', '.join(self.paths)} could not be read ({str(exc).strip()}); check "
                             "that the file is complete and really a GeoTIFF") from None
        return False


def add_scale(parser) -> None:
    """--chunk-size and --dask of the streamed products (docs/scale.md)."""
    parser.add_argument("--chunk-size", type=int, default=500_000, metavar="N",
                        help="points read, processed and written at a time (default 500000, about "
                             "250 MB); peak memory depends on it, not on the file size")
    parser.add_argument("--dask", default=None, metavar="local[:N]|tcp://HOST:PORT",
                        help="run the chunks as Dask tasks: local[:N] starts a LocalCluster of N worker "
                             "processes, tcp://host:port uses a running scheduler (pip install "
                             "'lidarcal[dask]')")


def dask_client(args):
    """A context manager yielding the Dask client of ``args.dask`` (None without --dask)."""
    import contextlib

    spec = getattr(args, "dask", None)
    if not spec:
        return contextlib.nullcontext(None)
    from ..distributed import get_client

    return get_client(spec)
