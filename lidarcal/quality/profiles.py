"""Profiles across buildings through overlapping strips, before and after (Habib Figure 4).

Only the strips that have points on a profile line are drawn and named in its legend.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from ..errors import InputError


STRIP_COLOURS = ("tab:blue", "tab:red", "tab:green", "m", "tab:orange", "tab:cyan", "tab:brown", "k")


def auto_profile_line(strips_xyz: Sequence, **options):
    """The first line of :func:`auto_profile_lines`: ``(start_xy, end_xy)`` across the largest
    building seen by the overlapping strips."""
    return auto_profile_lines(strips_xyz, n=1, **options)[0]


def auto_profile_lines(strips_xyz: Sequence, n: int = 3, cell: float = 2.0, min_height: float = 2.5,
                       max_spread: float = 2.5, margin: float = 10.0, ground_window: float = 50.0,
                       min_cells: int = 10):
    """Pick up to ``n`` profile lines across buildings seen by overlapping strips (Habib Figure 4).

    Decision (the paper picks its building by hand): on a ``cell`` grid of all points, a cell
    is *solid and raised* when its height above the local ground (grey opening of the cell
    minima with a ``ground_window`` square, which follows sloping terrain and removes objects
    narrower than the window) exceeds ``min_height`` and its points spread less than
    ``max_spread`` in height (a roof slope of 45 deg spreads ``cell``; a tree cell with
    ground returns spreads by the tree height). Connected clusters of such cells covered by
    at least two strips are ranked by size (the first always counts; further ones need
    ``min_cells``); each line runs along X (as in Habib Figure 4) through the cluster centroid,
    ``margin`` beyond its extent. Returns a list of ``(start_xy, end_xy)``; without any such
    cluster, one line across the centre of the common area, 60 m long.
    """
    from scipy import ndimage

    strips = [np.asarray(s, float) for s in strips_xyz if len(s)]
    if not strips:
        raise InputError("no points to choose a profile line from")
    allp = np.concatenate(strips)
    origin = allp[:, :2].min(axis=0)
    ij_all = np.floor((allp[:, :2] - origin) / cell).astype(np.int64)
    shape = tuple(ij_all.max(axis=0) + 1)
    flat = np.ravel_multi_index((ij_all[:, 0], ij_all[:, 1]), shape)
    zmax = np.full(int(np.prod(shape)), -np.inf)
    zmin = np.full(int(np.prod(shape)), np.inf)
    np.maximum.at(zmax, flat, allp[:, 2])
    np.minimum.at(zmin, flat, allp[:, 2])
    cover = np.zeros(int(np.prod(shape)), np.int64)
    for s in strips:
        ij = np.floor((s[:, :2] - origin) / cell).astype(np.int64)
        ij = np.clip(ij, 0, np.array(shape) - 1)
        f = np.unique(np.ravel_multi_index((ij[:, 0], ij[:, 1]), shape))
        cover[f] += 1
    zmax, zmin, cover = zmax.reshape(shape), zmin.reshape(shape), cover.reshape(shape)
    has = np.isfinite(zmax)
    lowest = np.where(has, zmin, np.nanmax(np.where(has, zmin, np.nan)))
    win = max(3, int(round(ground_window / cell)) | 1)
    ground = ndimage.grey_opening(lowest, size=(win, win), mode="nearest")
    solid = has & (zmax - ground > min_height) & (zmax - zmin < max_spread) & (cover >= min(2, len(strips)))
    labels, nlab = ndimage.label(solid)
    if nlab:
        sizes = ndimage.sum(solid, labels, index=np.arange(1, nlab + 1))
        order = np.argsort(-sizes, kind="stable")
        lines = []
        for rank, k in enumerate(order[:max(1, n)]):
            if rank > 0 and sizes[k] < min_cells:
                break
            ii, jj = np.nonzero(labels == k + 1)
            cy = origin[1] + (jj.mean() + 0.5) * cell
            x0 = origin[0] + ii.min() * cell - margin
            x1 = origin[0] + (ii.max() + 1) * cell + margin
            lines.append((np.array([x0, cy]), np.array([x1, cy])))
        return lines
    common = cover >= min(2, len(strips))
    ii, jj = np.nonzero(common if common.any() else has)
    cx = origin[0] + (ii.mean() + 0.5) * cell
    cy = origin[1] + (jj.mean() + 0.5) * cell
    return [(np.array([cx - 30.0, cy]), np.array([cx + 30.0, cy]))]


def profile_points(xyz, start_xy, end_xy, width: float = 2.0):
    """Points of ``xyz`` within ``width / 2`` of the segment start-end: (distance along, Z)."""
    xyz = np.asarray(xyz, float)
    p0 = np.asarray(start_xy, float)[:2]
    d = np.asarray(end_xy, float)[:2] - p0
    length = float(np.hypot(*d))
    if length <= 0:
        raise InputError("the profile line needs two different end points")
    u = d / length
    rel = xyz[:, :2] - p0
    s = rel @ u
    t = rel @ np.array([-u[1], u[0]])
    m = (np.abs(t) <= width / 2.0) & (s >= 0) & (s <= length)
    return s[m], xyz[m, 2]


def _steepest_step(d: np.ndarray, z: np.ndarray, step: float = 0.5):
    """(distance, z low, z high) of the largest jump of the upper profile between neighbouring
    ``step`` bins (a building wall), or None when the profile is too short."""
    if d.size < 4:
        return None
    b = np.floor((d - d.min()) / step).astype(np.int64)
    top = np.full(b.max() + 1, -np.inf)
    np.maximum.at(top, b, z)
    ok = np.flatnonzero(np.isfinite(top))
    if ok.size < 2:
        return None
    jump = np.abs(np.diff(top[ok]))
    k = int(np.argmax(jump))
    lo, hi = sorted((top[ok[k]], top[ok[k + 1]]))
    return (d.min() + (ok[k] + ok[k + 1] + 1) * step / 2.0, lo, hi)


def profile_figure(strips_before, strips_after=None, start_xy=None, end_xy=None, width: float = 2.0,
                   names: Optional[Sequence[str]] = None, title: Optional[str] = None):
    """Habib Figure 4: profile through the overlapping strips before (and after) calibration.

    ``strips_before`` / ``strips_after``: lists of (n, 3) arrays (same strips, same order).
    Without ``start_xy``/``end_xy`` the line is chosen by :func:`auto_profile_line`. Points
    within ``width / 2`` of the line are drawn, one colour per strip; the legend names only the
    strips that have points on the line. Returns a matplotlib
    ``Figure`` (Agg, not registered with pyplot); raises :class:`InputError` when the line
    holds no point.
    """
    from matplotlib.figure import Figure

    before = [np.asarray(s, float) for s in strips_before]
    after = [np.asarray(s, float) for s in strips_after] if strips_after is not None else None
    if start_xy is None or end_xy is None:
        start_xy, end_xy = auto_profile_line(before)
    names = list(names) if names is not None else [f"strip {i + 1}" for i in range(len(before))]
    panels = [("before calibration", before)] + ([("after calibration", after)] if after is not None else [])
    prof = [[profile_points(s, start_xy, end_xy, width) for s in strips] for _, strips in panels]
    total = sum(d.size for row in prof for d, _ in row)
    if total == 0:
        raise InputError(f"no point lies within {width / 2:g} m of the profile line {tuple(np.round(start_xy, 2))} "
                         f"- {tuple(np.round(end_xy, 2))}; choose a line inside the strips")
    wall = _steepest_step(np.concatenate([d for d, _ in prof[0]]), np.concatenate([z for _, z in prof[0]]))
    fig = Figure(figsize=(11, 3.2 * len(panels)))
    grid = fig.subplots(len(panels), 2, squeeze=False, gridspec_kw={"width_ratios": [3, 1]})
    for r, (label, _) in enumerate(panels):
        for col, ax in enumerate(grid[r]):
            for i, (d, z) in enumerate(prof[r]):
                if d.size == 0:         # a strip without points on the line is neither drawn nor named
                    continue
                ax.scatter(d, z, s=6 if col == 0 else 12, color=STRIP_COLOURS[i % len(STRIP_COLOURS)],
                           label=names[i], alpha=0.8, linewidths=0)
            ax.grid(True, alpha=0.3)
        grid[r, 0].set_ylabel("Z (m)")
        grid[r, 0].set_title(label, fontsize=10)
        grid[r, 1].set_title("detail at the steepest step" if wall is not None else "detail", fontsize=9)
        if wall is not None:
            grid[r, 1].set_xlim(wall[0] - 3.0, wall[0] + 3.0)
            grid[r, 1].set_ylim(wall[1] - 1.0, wall[2] + 1.0)
    for c in range(2):
        for r in range(1, len(panels)):
            grid[r, c].sharex(grid[0, c])
            grid[r, c].sharey(grid[0, c])
    grid[0, 0].legend(loc="upper right", fontsize=8, markerscale=2)
    grid[-1, 0].set_xlabel(f"distance along the profile (m) from ({start_xy[0]:.1f}, {start_xy[1]:.1f}) "
                           f"to ({end_xy[0]:.1f}, {end_xy[1]:.1f}), width {width:g} m")
    grid[-1, 1].set_xlabel("distance (m)")
    fig.suptitle(title or "Profile across overlapping strips (Habib Figure 4)", fontsize=11)
    fig.tight_layout()
    return fig

