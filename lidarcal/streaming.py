"""Streamed per-point products: ``apply``, ``geometry``, ``tpu`` chunk by chunk (docs/scale.md).

A *product* is a per-point function of one chunk of a LAS/LAZ file and the (broadcast)
trajectory: :class:`Product` holds a module-level function ``func(chunk, trajectory, **params)``
returning ``(xyz or None, dims or None, extra or None)`` and the dtypes of the extra-bytes
dimensions it adds. :func:`map_file` streams a file through it with
:mod:`lidarcal.io.chunked` (peak memory ~ chunk size x bytes per point, whatever the file
size); :func:`map_files` runs the same products as Dask tasks.

Every product here is point-wise (Habib Eq. 13, docs/conventions.md Section 1, NGA Eq. A-3 depend on
one point, its time and the trajectory only), so the streamed output is the whole-file
output byte for byte (``tests/test_scale.py``). Whole-file steps stay on the whole-file
path: NGA pre-computed covariance sets (they group all the points' covariances).

Decision: the next chunk is read on a thread while the current one is computed and the
previous one compressed, a bounded pipeline of three chunks; ``pipeline=False`` runs it
sequentially. numpy releases the interpreter lock in its loops, but lazrs (0.8) holds it while
it codes with its own threads (docs/scale.md, section 1), so the overlap comes mostly from
lazrs's parallel coding, not from the threads.
"""
from __future__ import annotations

import concurrent.futures as cf
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict

import numpy as np

from .distributed import merge_stats
from .io.chunked import DEFAULT_CHUNK, ChunkWriter, OffsetOverflow, open_chunks, stream_bounds
from .progress import check, tick

log = logging.getLogger(__name__)

CORR_DTYPES = {"corr_x": "f4", "corr_y": "f4", "corr_z": "f4"}
GEOMETRY_DTYPES = {"qr_x": "f4", "qr_z": "f4", "qr_k": "f4", "qr_beta": "f4", "range": "f4"}


@dataclass
class Product:
    """A per-point product: ``func(chunk, trajectory, **params) -> (xyz, dims, extra)``."""

    name: str
    func: Callable
    params: dict = field(default_factory=dict)
    extra_dtypes: Dict[str, str] = field(default_factory=dict)

    def __call__(self, chunk, trajectory):
        t = chunk.gps_time
        if t is not None and not np.isfinite(t).all():   # no trajectory position: refuse, write nothing
            from .errors import InputError

            bad = int(np.count_nonzero(~np.isfinite(t)))
            raise InputError(f"{chunk.path or chunk.name or 'the strip'}: {bad} GPS times are not finite (NaN or "
                             "inf); repair the point times or drop those points first")
        return self.func(chunk, trajectory, **self.params)


# ------------------------------------------------------------------ the per-chunk kernels
def _apply_kernel(chunk, trajectory, result=None, extra_dims=False, trajectory_errors=False, workers=2,
                  names=tuple(CORR_DTYPES)):
    from .calibration import apply_calibration

    xyz, corr = apply_calibration(chunk, trajectory, result, trajectory_errors=trajectory_errors,
                                  workers=workers)
    extra = None
    if extra_dims:
        extra = {name: corr[:, j].astype("f4") for j, name in enumerate(names)}
    # column by column (an axis-0 sum of an (N, 3) array runs row by row in numpy, slowly)
    stats = {"corr_sum": np.array([corr[:, j].sum() for j in range(3)]),
             "corr_absmax": float(max(corr.max(), -corr.min())) if len(corr) else 0.0}
    return xyz, None, extra, stats


def _geometry_kernel(chunk, trajectory, dt=0.5):
    from .trajectory import strip_geometry

    g = strip_geometry(chunk, trajectory, dt=dt)
    extra = {"qr_x": g.x.astype(np.float32), "qr_z": g.z.astype(np.float32),
             "qr_k": g.k.astype(np.float32), "qr_beta": g.beta.astype(np.float32),
             "range": g.range.astype(np.float32)}
    return None, None, extra, {"range_min": float(g.range.min()), "range_max": float(g.range.max())}


def _tpu_kernel(chunk, trajectory, unc=None, dtype="float32"):
    from .csm.tpu import TPU_DIMS, point_tpu

    if chunk.gps_time is None:
        from .errors import InputError

        raise InputError(f"{chunk.path} has no GPS time: TPU needs each point's time to find the sensor")
    traj, nav = trajectory
    if hasattr(traj, "check_covers"):
        traj.check_covers(chunk.gps_time, what="points", time_system=chunk.time_system)
    sa = chunk.dims.get("scan_angle")
    r = point_tpu(chunk.xyz, chunk.gps_time, nav, unc, sa)
    extra = {TPU_DIMS[k]: np.asarray(v).astype(dtype) for k, v in r.items()}
    std_z = np.asarray(r["std_z"]).astype(dtype)
    std_h = np.hypot(np.asarray(r["std_x"]).astype(dtype), np.asarray(r["std_y"]).astype(dtype))
    return None, None, extra, {"std_z": std_z, "std_h": std_h}


def apply_product(result, extra_dims=False, trajectory_errors=False, workers=2,
                  extra_names=tuple(CORR_DTYPES)) -> Product:
    """Habib Eq. 13 (:func:`lidarcal.calibration.apply_calibration`) as a streamed product;
    ``extra_names``: the names of the three float32 correction dimensions (default corr_x,
    corr_y, corr_z, as ``lidarcal apply --extra-dims``; the QGIS plugin writes CalibDX, ...)."""
    names = tuple(extra_names)
    if len(names) != 3:
        from .errors import InputError

        raise InputError(f"extra_names: give three names (x, y, z), got {names!r}")
    return Product("apply", _apply_kernel, dict(result=result, extra_dims=extra_dims,
                                                trajectory_errors=trajectory_errors, workers=workers,
                                                names=names),
                   {name: "f4" for name in names} if extra_dims else {})


def geometry_product(dt=0.5) -> Product:
    """Per-point x, z, k, beta, range (docs/conventions.md Section 1) as a streamed product."""
    return Product("geometry", _geometry_kernel, dict(dt=dt), dict(GEOMETRY_DTYPES))


def tpu_product(unc, dtype="float32") -> Product:
    """NGA.SIG.0004 Eq. A-3 per point (:func:`lidarcal.csm.tpu.point_tpu`) as a streamed product.

    ``trajectory`` is then ``(Trajectory, Navigation)`` (:class:`lidarcal.csm.tpu.Navigation`)."""
    from .csm.tpu import TPU_DIMS

    return Product("tpu", _tpu_kernel, dict(unc=unc, dtype=dtype), {v: dtype for v in TPU_DIMS.values()})


# ------------------------------------------------------------------ the local stream
def map_file(in_path, out_path, product: Product, trajectory, chunk_size: int = DEFAULT_CHUNK,
             progress=None, cancel=None, pipeline: bool = True) -> dict:
    """Stream ``in_path`` through ``product`` into ``out_path`` (atomic); returns a summary.

    The summary holds ``points`` and the per-chunk ``stats`` of the product (lists, in file
    order). Raises what the product raises (e.g. :class:`lidarcal.errors.TimeSpanError`); a
    failure leaves no output file.
    """
    try:
        return _map_file(in_path, out_path, product, trajectory, chunk_size, progress, cancel, pipeline, None)
    except OffsetOverflow:
        # the new coordinates leave the int32 range of the header offset: as write_las does,
        # centre the offset on their bounds (a first pass for lo, hi; docs/scale.md)
        lo, hi = stream_bounds(in_path, lambda c: product(c, trajectory)[0], chunk_size)
        return _map_file(in_path, out_path, product, trajectory, chunk_size, progress, cancel, pipeline,
                         np.floor((lo + hi) / 2.0))


def _map_file(in_path, out_path, product, trajectory, chunk_size, progress, cancel, pipeline, offsets):
    stats: dict = {}
    with open_chunks(in_path) as src:
        n = src.n
        with ChunkWriter(out_path, src, product.extra_dtypes, offsets=offsets) as w:
            def compute(c):
                xyz, dims, extra, st = product(c, trajectory)
                return w.record(c, xyz, dims, extra, reuse=True), st     # c is not read again

            it = src.chunks(chunk_size)
            if not pipeline:
                for c in it:
                    check(cancel)
                    rec, st = compute(c)
                    w.write_record(rec)
                    merge_stats(stats, st)
                    tick(progress, w.n / n, product.name)
            else:
                with cf.ThreadPoolExecutor(max_workers=2) as ex:
                    nxt = ex.submit(next, it, None)
                    pending_write = None
                    while True:
                        c = nxt.result()
                        if c is None:
                            break
                        check(cancel)
                        nxt = ex.submit(next, it, None)
                        rec, st = compute(c)
                        if pending_write is not None:
                            pending_write.result()
                        pending_write = ex.submit(w.write_record, rec)
                        merge_stats(stats, st)
                        tick(progress, (w.n + len(rec)) / n, product.name)
                    if pending_write is not None:
                        pending_write.result()
    return {"points": n, "stats": stats}


# ------------------------------------------------------------------ engine entry points
def apply_calibration_file(in_path, out_path, trajectory, result, extra_dims: bool = False,
                           trajectory_errors: bool = False, chunk_size: int = DEFAULT_CHUNK,
                           workers: int = 2, progress=None, cancel=None, dask=None,
                           extra_names=tuple(CORR_DTYPES)) -> dict:
    """``lidarcal apply`` streamed: Habib Eq. 13 on every point of ``in_path``, written to
    ``out_path`` chunk by chunk (docs/scale.md); the same file as
    ``write_las(out, strip, xyz=apply_calibration(strip, ...)[0])`` of the whole strip.

    Returns ``{"points", "mean_correction", "max_correction"}`` (the largest absolute
    component, m). ``dask``: a ``dask.distributed.Client`` or a spec (``'local:2'``,
    ``'tcp://host:8786'``; :func:`lidarcal.distributed.get_client`): one task per chunk, the
    trajectory scattered once (:mod:`lidarcal.distributed`). ``extra_names``: see :func:`apply_product`.
    """
    prod = apply_product(result, extra_dims=extra_dims, trajectory_errors=trajectory_errors, workers=workers,
                         extra_names=extra_names)
    s = _run(in_path, out_path, prod, trajectory, chunk_size, progress, cancel, dask)
    total = np.sum(s["stats"].get("corr_sum", [np.zeros(3)]), axis=0)
    return {"points": s["points"], "mean_correction": (total / max(s["points"], 1)).tolist(),
            "max_correction": float(max(s["stats"].get("corr_absmax", [0.0])))}


def geometry_file(in_path, out_path, trajectory, dt: float = 0.5, chunk_size: int = DEFAULT_CHUNK,
                  progress=None, cancel=None, dask=None) -> dict:
    """``lidarcal geometry`` streamed: x, z, k, beta, range as extra dimensions. ``dask``: a
    client or a spec, as for :func:`apply_calibration_file`."""
    s = _run(in_path, out_path, geometry_product(dt), trajectory, chunk_size, progress, cancel, dask)
    st = s["stats"]
    return {"points": s["points"], "range_min": float(min(st["range_min"])),
            "range_max": float(max(st["range_max"]))}


def tpu_stream_file(in_path, out_path, trajectory_path, uncertainty_path, crs=None,
                    chunk_size: int = DEFAULT_CHUNK, progress=None, cancel=None, dtype="float32",
                    dask=None) -> dict:
    """``lidarcal tpu`` streamed (without covariance sets): the summary of
    :func:`lidarcal.csm.tpu.tpu_file` from the same per-point sigmas.

    ``dask``: a client or a spec, as for :func:`apply_calibration_file`.

    Decision: the median and 95th percentile of the summary need every point's std Z and
    horizontal std; these two float32 values (8 bytes a point) are the only per-point arrays
    kept for the whole file.
    """
    from .csm.tpu import Navigation, _crs_from_config, load_uncertainty
    from .trajectory import read_trajectory

    unc = load_uncertainty(uncertainty_path)
    with open_chunks(in_path) as src:
        crs = crs or src.crs or _crs_from_config(uncertainty_path)
        time_system = src.time_system
    traj = read_trajectory(trajectory_path, crs=crs, time_system=time_system)
    nav = Navigation.from_any(traj)
    s = _run(in_path, out_path, tpu_product(unc, dtype), (traj, nav), chunk_size, progress, cancel, dask)
    std_z = np.concatenate(s["stats"]["std_z"])
    std_h = np.concatenate(s["stats"]["std_h"])
    return {"points": s["points"], "uncertainty": unc, "median_std_z": float(np.median(std_z)),
            "p95_std_z": float(np.percentile(std_z, 95)), "median_std_h": float(np.median(std_h))}


def _run(in_path, out_path, prod, trajectory, chunk_size, progress, cancel, dask):
    if isinstance(dask, str):          # a spec: 'local[:N]' or a scheduler address
        if not dask.strip():
            dask = None
        else:
            from .distributed import get_client

            with get_client(dask) as client:
                return _run(in_path, out_path, prod, trajectory, chunk_size, progress, cancel, client)
    if dask is not None:
        from .distributed import map_file_dask

        return map_file_dask(dask, in_path, out_path, prod, trajectory, chunk_size=chunk_size,
                             progress=progress, cancel=cancel)
    return map_file(in_path, out_path, prod, trajectory, chunk_size=chunk_size, progress=progress,
                    cancel=cancel)


def _file_task(in_path, out_path, product, trajectory, chunk_size):
    return map_file(in_path, out_path, product, trajectory, chunk_size=chunk_size, pipeline=False)


def map_files(client, pairs, product, trajectory, chunk_size: int = DEFAULT_CHUNK) -> list:
    """One Dask task per file: ``pairs`` of (input, output) paths streamed through ``product``
    on the workers (each writes its own output; paths must be visible to every worker). The
    trajectory is scattered once. Returns the summaries in the order of ``pairs``. ``client``: a
    ``dask.distributed.Client`` or a spec (:func:`lidarcal.distributed.get_client`)."""
    if isinstance(client, str):
        from .distributed import get_client

        with get_client(client) as c:
            return map_files(c, pairs, product, trajectory, chunk_size=chunk_size)
    traj_f = client.scatter(trajectory, broadcast=True, hash=False)
    prod_f = client.scatter(product, broadcast=True, hash=False)
    futs = [client.submit(_file_task, str(Path(a).resolve()), str(Path(b).resolve()), prod_f, traj_f,
                          chunk_size, pure=False) for a, b in pairs]
    return client.gather(futs)
