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
