"""``lidarcal raster`` streamed: DSM, intensity and nDSM GeoTIFFs from LAS/LAZ files read chunk
by chunk (writers.gdal bin mode; :mod:`lidarcal.raster`; docs/scale.md).

Memory holds the grid's running statistics and one chunk of points, not the points. The
grid (:meth:`lidarcal.raster.GridSpec.from_points`) needs the bounds of all the points: a
first pass reads only X and Y (LAZ layers skipped) unless ``bounds`` is given.

Every band is the whole-file band, bit for bit: counts are integers, min and max are exact,
and the per-cell sums of the mean are accumulated point by point in file order
(``np.add.at`` after the first chunk), the order of the whole-file ``np.bincount``
(``tests/test_scale.py``). The radius mode of writers.gdal stays on the whole-file path.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import numpy as np

from .arrays import col_max, col_min
from .errors import InputError
from .io.chunked import DEFAULT_CHUNK, open_chunks
from .raster import GridSpec, Raster, _finish, _ground_from_low, _window_fill, bin_points

log = logging.getLogger(__name__)


class _Acc:
    """Running statistics of one band (the ``stats`` of :func:`lidarcal.raster._finish`)."""

    def __init__(self, grid, types):
        size = grid.width * grid.height
        self.types = types
        self.stats = {"count": np.zeros(size)}
        if "max" in types:
            self.stats["max"] = np.full(size, -np.inf)
        if "min" in types:
            self.stats["min"] = np.full(size, np.inf)
        if "mean" in types:
            self.stats["sum"] = np.zeros(size)
        self.started = False
        self.size = size

    def add(self, flat, v):
        ok = np.isfinite(v)
        if not ok.all():
            flat, v = flat[ok], v[ok]
        st = self.stats
        st["count"] += np.bincount(flat, minlength=self.size)
        if "max" in st:
            np.maximum.at(st["max"], flat, v)
        if "min" in st:
            np.minimum.at(st["min"], flat, v)
        if "sum" in st:
            if not self.started:
                st["sum"] += np.bincount(flat, v, minlength=self.size)
            else:   # point by point, in file order: the sums of one whole-file bincount
                np.add.at(st["sum"], flat, v)
        self.started = True

    def band(self, grid, t, window_size):
        return _finish(self.stats, None, None, grid, self.types, 1.0, window_size, False)[t]


def stream_bounds_xy(paths, chunk_size=DEFAULT_CHUNK):
    """(minx, miny, maxx, maxy) of the points of ``paths`` (X and Y decoded only)."""
    import laspy

    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    crs = None
    for p in paths:
        with open_chunks(p, decompression_selection=laspy.DecompressionSelection.XY_RETURNS_CHANNEL) as src:
            crs = crs or src.crs
            for c in src.chunks(chunk_size):
                lo = np.minimum(lo, col_min(c.xyz, 2))
                hi = np.maximum(hi, col_max(c.xyz, 2))
    return (lo[0], lo[1], hi[0], hi[1]), crs


def rasters_from_files(paths, *, dsm=None, intensity=None, ndsm=None, intensity_dim=None,
                       resolution: float = 1.0, bounds=None, crs=None, window_size: int = 2,
                       ground_window: float = 25.0, nodata: float = -9999.0,
                       chunk_size: int = DEFAULT_CHUNK, progress=None) -> dict:
    """Write the DSM / intensity / nDSM GeoTIFFs asked for (paths) from ``paths`` streamed.

    The same rasters as ``lidarcal raster`` in bin mode (module docstring). ``intensity_dim``
    defaults to ``intensity_corrected`` when every input has it, else ``intensity``. Returns
    ``{"grid": GridSpec, "intensity_dim": ..., "ndsm_ground": 'class 2' | 'morphological'}``.
    """
    if not (dsm or intensity or ndsm):
        raise InputError("nothing to write: give --dsm, --intensity and/or --ndsm output paths")
    paths = [str(p) for p in paths]
    file_crs = None
    if bounds is None:
        bounds, file_crs = stream_bounds_xy(paths, chunk_size)
    else:
        with open_chunks(paths[0]) as src:
            file_crs = src.crs
    grid = GridSpec.from_bounds(*bounds, resolution, crs or file_crs)
    dims_of = []
    for p in paths:
        with open_chunks(p) as src:
            dims_of.append(set(src.header.point_format.dimension_names))
    if intensity:
        dim = intensity_dim or ("intensity_corrected" if all("intensity_corrected" in d for d in dims_of)
                                else "intensity")
        missing = [p for p, d in zip(paths, dims_of) if dim not in d]
        if missing:
            if dim == "intensity_corrected":
                raise InputError("some inputs have no intensity_corrected; run `lidarcal intensity` on them first")
            raise InputError(f"{missing[0]} has no dimension {dim}")
    else:
        dim = None
    have_cls = all("classification" in d for d in dims_of)
    acc_max = _Acc(grid, ("max",)) if (dsm or ndsm) else None
    acc_min = _Acc(grid, ("min",)) if ndsm else None
    acc_gnd = _Acc(grid, ("min",)) if (ndsm and have_cls) else None
    acc_int = _Acc(grid, ("mean",)) if intensity else None
    any_ground = False
    total = sum(open_chunks(p).n for p in paths)
    done = 0
    for p in paths:
        with open_chunks(p) as src:
            for c in src.chunks(chunk_size):
                bins = bin_points(c.xyz[:, 0], c.xyz[:, 1], grid)
                flat = bins.flat
                z = bins.select(c.xyz[:, 2])
                if acc_max is not None:
                    acc_max.add(flat, z)
                if acc_min is not None:
                    acc_min.add(flat, z)
                if acc_int is not None:
                    v = c.dims.get(dim, np.zeros(c.n)) if dim == "intensity" else c.dims[dim]
                    acc_int.add(flat, bins.select(np.asarray(v, float)))
                if acc_gnd is not None:
                    g = bins.select(np.asarray(c.dims["classification"])) == 2
                    if g.any():
                        any_ground = True
                        acc_gnd.add(flat[g], z[g])
                done += c.n
                if progress is not None:
                    progress(done / max(total, 1), "raster")
    out = {"grid": grid, "intensity_dim": dim}
    if dsm:
        Raster(acc_max.band(grid, "max", window_size), grid, "dsm").write(dsm, nodata=nodata)
    if intensity:
        Raster(acc_int.band(grid, "mean", window_size), grid, "intensity").write(intensity, nodata=nodata)
    if ndsm:
        if any_ground:     # LAS class 2: the minimum of the ground points, as make_ndsm with a mask
            top = acc_max.band(grid, "max", window_size)
            ground = _ground_from_low(acc_gnd.band(grid, "min", 0), grid, ground_window, False)
            out["ndsm_ground"] = "class 2"
        else:
            top = acc_max.band(grid, "max", 0)
            if window_size > 0:
                top = _window_fill(top, np.isfinite(top), int(window_size))
            ground = _ground_from_low(acc_min.band(grid, "min", 0), grid, ground_window, True)
            out["ndsm_ground"] = "morphological"
        Raster(np.maximum(top - ground, 0.0), grid, "ndsm").write(ndsm, nodata=nodata)
    return out


def dsm_files(paths, out, resolution: float = 1.0, window_size: int = 2, chunk_size: int = DEFAULT_CHUNK,
              bounds: Optional[tuple] = None, dask=None):
    """The DSM of ``paths`` streamed (:func:`rasters_from_files`).

    ``dask``: a ``dask.distributed.Client`` or a spec (:func:`lidarcal.distributed.get_client`):
    one task per file for the bounds, then one per file for its cell counts and maxima on the
    common grid, combined on the client. Counts are integers and maxima exact, so the DSM is the
    local one bit for bit, whatever the order (the mean of an intensity raster would not be:
    partial sums per file change the order of its sums, so it stays local). Returns
    ``{"grid", "valid_cells"}`` then."""
    if dask is None or (isinstance(dask, str) and not dask.strip()):
        return rasters_from_files(paths, dsm=out, resolution=resolution, window_size=window_size, bounds=bounds,
                                  chunk_size=chunk_size)
    if isinstance(dask, str):
        from .distributed import get_client

        with get_client(dask) as client:
            return dsm_files(paths, out, resolution, window_size, chunk_size, bounds, dask=client)
    paths = [str(Path(p).resolve()) for p in paths]
    client = dask
    crs = None
    if bounds is None:
        parts = client.gather([client.submit(stream_bounds_xy, [p], chunk_size, pure=False) for p in paths])
        lo = np.min([b[:2] for b, _ in parts], axis=0)
        hi = np.max([b[2:] for b, _ in parts], axis=0)
        bounds = (lo[0], lo[1], hi[0], hi[1])
        crs = next((c for _, c in parts if c is not None), None)
    else:
        with open_chunks(paths[0]) as src:
            crs = src.crs
    grid = GridSpec.from_bounds(*bounds, resolution, crs)
    acc = _Acc(grid, ("max",))
    grid_f = client.scatter(grid, broadcast=True, hash=False)
    for fut in [client.submit(_file_max_task, p, grid_f, chunk_size, pure=False) for p in paths]:
        count, top = fut.result()        # in file order (the result does not depend on it)
        acc.stats["count"] += count
        np.maximum(acc.stats["max"], top, out=acc.stats["max"])
    band = acc.band(grid, "max", window_size)
    Raster(band, grid, "dsm").write(out, nodata=-9999.0)
    return {"grid": grid, "valid_cells": int(np.isfinite(band).sum())}


def _file_max_task(path, grid, chunk_size):
    """Cell counts and maxima of the heights of one file on ``grid`` (a Dask task of :func:`dsm_files`)."""
    acc = _Acc(grid, ("max",))
    with open_chunks(path) as src:
        for c in src.chunks(chunk_size):
            bins = bin_points(c.xyz[:, 0], c.xyz[:, 1], grid)
            acc.add(bins.flat, bins.select(c.xyz[:, 2]))
    return acc.stats["count"], acc.stats["max"]
