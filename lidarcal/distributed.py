"""Dask as the distributed engine of the per-file products (docs/scale.md).

``--dask local[:N]`` starts a ``dask.distributed.LocalCluster`` of N worker processes (one
thread each); ``--dask tcp://host:port`` connects to a running scheduler
(:func:`get_client`). Dask is an optional dependency (``pip install lidarcal[dask]``).

Per-file products (:mod:`lidarcal.streaming`) run one task per chunk of a file
(:func:`map_file_dask`) or per file (:func:`lidarcal.streaming.map_files`): the trajectory and the product's
parameters are scattered to every worker once (``client.scatter(..., broadcast=True)``); a
chunk task opens the file, seeks to its first point (LAZ: through the chunk table), computes
the output point record and returns its raw array; the client writes the records in file
order with :class:`lidarcal.io.chunked.ChunkWriter`, keeping at most ``window`` chunks in
flight, so the client holds a few chunks whatever the file size. The output is the file the
local stream writes, byte for byte (``tests/test_scale.py``).
"""
from __future__ import annotations

import contextlib
import logging
from collections import deque
from pathlib import Path

import numpy as np

from .errors import InputError
from .io.chunked import DEFAULT_CHUNK, ChunkWriter, OffsetOverflow, open_chunks, output_header, output_record
from .progress import check, tick


def merge_stats(acc: dict, s: dict) -> dict:
    """Append each per-chunk statistic of ``s`` to its list in ``acc`` (in chunk order)."""
    for k, v in (s or {}).items():
        acc.setdefault(k, []).append(v)
    return acc

log = logging.getLogger(__name__)


def _need_dask():
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise InputError("--dask needs dask.distributed: pip install 'lidarcal[dask]' "
                         "(or pip install 'dask[distributed]')") from None


def parse_spec(spec: str):
    """``'local'`` / ``'local:N'`` -> ('local', N or None); ``'tcp://host:port'`` -> ('tcp', address)."""
    spec = (spec or "").strip()
    if spec == "local" or spec.startswith("local:"):
        n = None
        if ":" in spec:
            try:
                n = int(spec.split(":", 1)[1])
            except ValueError:
                n = 0
            if n < 1:
                raise InputError(f"--dask {spec!r}: give the number of workers, e.g. --dask local:2")
        return "local", n
    if spec.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
        return "remote", spec
    raise InputError(f"--dask {spec!r}: use local, local:N (N worker processes) or the scheduler's "
                     "address tcp://host:port")


@contextlib.contextmanager
def get_client(spec: str):
    """A ``dask.distributed.Client`` for ``spec`` (:func:`parse_spec`), closed on exit (with the
    LocalCluster it started)."""
    _need_dask()
    from distributed import Client, LocalCluster

    kind, arg = parse_spec(spec)
    if kind == "local":
        import os

        n = arg or max(1, os.cpu_count() or 1)
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
            cluster.close()
    else:
        try:
            client = Client(arg, timeout=30)
        except OSError as exc:
            raise InputError(f"--dask {arg}: cannot reach the Dask scheduler ({exc}); start it "
                             "(dask scheduler) or check the address") from None
        try:
            yield client
        finally:
            client.close()


# ------------------------------------------------------------------ tasks (run on workers)
def _chunk_task(path, first, count, product, trajectory, extra_dtypes, offsets):
    """One chunk of one file: the output point record's raw array and the product's stats."""
    with open_chunks(path) as src:
        c = src.chunk_at(first, count)
        header = output_header(src.header, extra_dtypes, offsets)
    xyz, dims, extra, stats = product(c, trajectory)
    try:
        rec = output_record(header, c, xyz, dims, extra)
    except OffsetOverflow:
        return None, stats
    return rec.array, stats


def _bounds_task(path, first, count, product, trajectory):
    with open_chunks(path) as src:
        c = src.chunk_at(first, count)
    xyz = product(c, trajectory)[0]
    return xyz.min(axis=0), xyz.max(axis=0)


def map_file_dask(client, in_path, out_path, product, trajectory, chunk_size: int = DEFAULT_CHUNK,
                  progress=None, cancel=None, window: int = None, trajectory_future=None) -> dict:
    """:func:`lidarcal.streaming.map_file` with one Dask task per chunk (module docstring).

    ``trajectory_future``: the trajectory already scattered (by :func:`lidarcal.streaming.map_files`), else it is
    scattered here, once. Returns the same summary as the local stream.
    """
    in_path = str(Path(in_path).resolve())
    traj_f = (trajectory_future if trajectory_future is not None
              else client.scatter(trajectory, broadcast=True, hash=False))
    prod_f = client.scatter(product, broadcast=True, hash=False)
    if window is None:
        window = 2 * max(1, len(client.scheduler_info().get("workers", {})) or 1)
    try:
        return _map_dask(client, in_path, out_path, product, prod_f, traj_f, chunk_size, progress, cancel,
                         window, None)
    except OffsetOverflow:
        with open_chunks(in_path) as src:
            ranges = src.ranges(chunk_size)
        futs = [client.submit(_bounds_task, in_path, a, m, prod_f, traj_f, pure=False) for a, m in ranges]
        parts = client.gather(futs)
        lo = np.min([p[0] for p in parts], axis=0)
        hi = np.max([p[1] for p in parts], axis=0)
        return _map_dask(client, in_path, out_path, product, prod_f, traj_f, chunk_size, progress, cancel,
                         window, np.floor((lo + hi) / 2.0))


def _map_dask(client, in_path, out_path, product, prod_f, traj_f, chunk_size, progress, cancel, window,
              offsets):
    import laspy


    stats: dict = {}
    with open_chunks(in_path) as src:
        n = src.n
        ranges = src.ranges(chunk_size)
        with ChunkWriter(out_path, src, product.extra_dtypes, offsets=offsets) as w:
            h = w.header
            todo = deque(ranges)
            inflight = deque()

            def submit():
                a, m = todo.popleft()
                inflight.append(client.submit(_chunk_task, in_path, a, m, prod_f, traj_f,
                                              product.extra_dtypes, offsets, pure=False))

            while todo and len(inflight) < window:
                submit()
            while inflight:
                check(cancel)
                f = inflight.popleft()
                arr, st = f.result()
                if arr is None:
                    for g in inflight:
                        g.cancel()
                    raise OffsetOverflow("xyz")
                if todo:
                    submit()
                w.write_record(laspy.ScaleAwarePointRecord(arr, h.point_format, scales=h.scales,
                                                           offsets=h.offsets))
                merge_stats(stats, st)
                tick(progress, w.n / n, product.name)
    return {"points": n, "stats": stats}


def _call_task(func, in_path, out_path, trajectory, kwargs):
    return func(in_path, out_path, trajectory, **kwargs)


def run_files(client, func, pairs, trajectory, **kwargs) -> list:
    """One Dask task per file for any streamed engine function of the form
    ``func(in_path, out_path, trajectory, **kwargs)`` (e.g.
    :func:`lidarcal.radiometry.streamed.correct_intensity_file`,
    :func:`lidarcal.streaming.apply_calibration_file`); the trajectory is scattered once.
    Returns the functions' results in the order of ``pairs``. ``client``: a
    ``dask.distributed.Client`` or a spec for :func:`get_client` (``'local:2'``, ``'tcp://host:8786'``)."""
    if isinstance(client, str):
        with get_client(client) as c:
            return run_files(c, func, pairs, trajectory, **kwargs)
    traj_f = client.scatter(trajectory, broadcast=True, hash=False)
    futs = [client.submit(_call_task, func, str(Path(a).resolve()), str(Path(b).resolve()), traj_f, kwargs,
                          pure=False) for a, b in pairs]
    return client.gather(futs)


# ------------------------------------------------------------------ calibration tile tasks
#: per worker process: the TIN caches of the tiles it holds, by (calibration token, task index)
_TILE_CACHES: dict = {}


def _tile_task(token, inps, delta, scale, iteration, opts, P, xfull):
    """A batch of calibration tile tasks on a worker
    (:func:`lidarcal.calibration.observations.batch_tile_sums`); their TINs and kd-trees stay
    in this worker process for the next iterations."""
    from .calibration.observations import _TileCache, batch_tile_sums
    from .calibration.reduce import single_blas_thread

    caches = []
    for inp in inps:
        key = (token, inp.index)
        if key not in _TILE_CACHES:
            _TILE_CACHES[key] = _TileCache()
        caches.append(_TILE_CACHES[key])
    with single_blas_thread():        # as the local run (calibration/reduce.py)
        return batch_tile_sums(inps, caches, delta, scale, iteration, opts, P, xfull)


def _drop_tile_caches(token):
    for key in [k for k in _TILE_CACHES if k[0] == token]:
        del _TILE_CACHES[key]


class CalibrationTiles:
    """The calibration's (pair, tile) tasks on a Dask cluster (docs/scale.md *Calibration on Dask*).

    Once per calibration each task's input (:class:`lidarcal.calibration.observations.TileInput`:
    its points of the two strips, their geometry and nuisance nodes) is scattered to one worker
    and the options are broadcast. The tiles go in batches of consecutive tasks
    (:func:`lidarcal.calibration.reduce.tile_batches`, one vectorised patch search each); each
    iteration submits one task per batch with ``delta``, the scale and the nuisance vector
    (kilobytes). Tasks run where their input lives, so a tile's TIN built in the first iteration is reused by the next ones. :meth:`results` yields the tasks'
    :class:`~lidarcal.calibration.observations.TileSums` in task-index order, which the caller
    adds in the fixed tree of :mod:`lidarcal.calibration.reduce` (the local run's tree)."""

    def __init__(self, client, inputs, opts, P):
        import uuid

        self.client = client
        self.token = uuid.uuid4().hex
        self.P = int(P)
        from .calibration.reduce import tile_batches

        inputs = list(inputs)
        try:
            workers = max(1, sum(client.nthreads().values()))
        except Exception:   # a client without workers yet
            workers = 1
        self.inputs = client.scatter([[inputs[k] for k in ks] for ks in tile_batches(len(inputs), workers)],
                                     hash=False)
        self.opts = client.scatter(dict(opts), broadcast=True, hash=False)

    def results(self, delta, scale, iteration, xfull, cancel=None):
        delta = np.asarray(delta, float)
        xfull = np.asarray(xfull, float)
        from .calibration.reduce import in_index_order

        futs = [self.client.submit(_tile_task, self.token, f, delta, float(scale), int(iteration), self.opts,
                                   self.P, xfull, pure=False) for f in self.inputs]
        k = 0
        for _, outs in in_index_order(futs, cancel):
            for out in outs:
                yield k, out
                k += 1

    def close(self) -> None:
        try:
            self.client.run(_drop_tile_caches, self.token)
        except Exception as exc:   # a worker gone: its caches went with it
            log.debug("dropping the tile caches: %s", exc)
        self.inputs = None
        self.opts = None
