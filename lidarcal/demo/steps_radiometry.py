"""Demo step: radiometric correction, rasters, ML classification and accuracy (Habib §5.3-5.4).

:func:`radiometric_experiment` does the work on a simulated mission (the bcit must-show test
calls it too); :func:`run` adds its tables and figures to the demo report.

1. Geometry: the calibrated strips of the calibration step (``ctx.products['corrected_strips']``)
   when present; otherwise :func:`true_geometric_correction` applies the *injected* biases with
   Habib Eq. 13 (clearly labelled in the report as "true correction").
2. Intensity correction of every strip (:func:`lidarcal.radiometry.correct_intensity`) with the
   mission's atmosphere; R^2 of raw and corrected intensity against the true reflectance over
   points whose true incidence is below 60 degrees (all returns, and single returns: the
   simulator gives partial canopy returns a share of the beam energy that no intensity model
   can know), within-class coefficients of variation (Table 5), and the variance-to-mean
   ratio against slope (Figure 5).
3. Rasters on one grid (1 m): nDSM and mean intensity, for the original data (biased
   geometry, raw intensity) and for the calibrated + corrected data.
4. The same training sites for both (blocks of cells of one true land cover), Gaussian maximum
   likelihood, check points drawn at random from the true land cover (outside the training
   sites): confusion matrices, overall accuracy and kappa (Tables 6-7).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ..progress import sub_progress, tick

log = logging.getLogger(__name__)

LAND_COVER = {5: "Tree", 6: "Built-up", 3: "Grass", 2: "Soil"}   # simulator codes, Habib's order
ORDER = [5, 6, 3, 2]


@dataclass
class ExperimentResult:
    r2: Dict[str, float] = field(default_factory=dict)
    class_stats_before: List[dict] = field(default_factory=list)
    class_stats_after: List[dict] = field(default_factory=list)
    vmr_before: dict = field(default_factory=dict)
    vmr_after: dict = field(default_factory=dict)
    acc_original: object = None
    acc_corrected: object = None
    geometry_source: str = ""
    n_points: int = 0
    n_clipped: int = 0
    n_no_normal: int = 0
    timings: Dict[str, float] = field(default_factory=dict)
    paths: Dict[str, str] = field(default_factory=dict)


def _truth(mission, n_strips):
    """Per-strip truth arrays (``Mission.truth()``, else truth.npz keys strip{i}_xyz, ...)."""
    if hasattr(mission, "truth"):
        return mission.truth()
    data = np.load(mission.truth_path)
    keys = set(data.files)
    first = 1 if "strip1_xyz" in keys and "strip0_xyz" not in keys else 0
    out = []
    for i in range(first, first + n_strips):
        d = {}
        for name in ("xyz", "reflectance", "incidence", "class"):
            k = f"strip{i}_{name}"
            if k in keys:
                d[name] = data[k]
        out.append(d)
    return out


def true_geometric_correction(strip, trajectory, biases: dict):
    """Stand-in for the calibration step: Habib Eq. 13 with the *injected* biases (truth).

    Used only when ``ctx.products['corrected_strips']`` is missing; the report says so.
    """
    from ..biasmodel import PARAM_NAMES, reconstruct
    from ..trajectory import point_geometry

    delta = np.array([float(biases.get(k, 0.0)) for k in PARAM_NAMES])
    geom = point_geometry(strip.xyz, strip.require_time(), trajectory, time_system=strip.time_system)
    return reconstruct(strip.xyz, geom, delta)


def _top_class_raster(xyz, cls, grid):
    """Class of the highest true point per cell (the land cover seen from above), 0 = none."""
    from ..raster import bin_points

    bins = bin_points(xyz[:, 0], xyz[:, 1], grid)
    z = bins.select(xyz[:, 2])
    c = np.asarray(cls)[bins.inside] if bins.inside is not None else np.asarray(cls)
    top = np.full(grid.width * grid.height, -np.inf)
    np.maximum.at(top, bins.flat, z)
    hit = z >= top[bins.flat]
    out = np.zeros(grid.width * grid.height, np.int64)
    out[bins.flat[hit]] = c[hit]
    return out.reshape(grid.shape)


def _training_sites(truth_map, rng, per_class=12, block=5):
    """Blocks of ``block`` x ``block`` cells entirely of one true class (same sites for both runs)."""
    from scipy import ndimage

    labels = np.zeros_like(truth_map)
    h, w = truth_map.shape
    for c in ORDER:
        pure = ndimage.minimum_filter((truth_map == c).astype(np.uint8), size=block) > 0
        # keep block centres away from each other and from the border
        pure[:block, :] = pure[-block:, :] = False
        pure[:, :block] = pure[:, -block:] = False
        cand = np.flatnonzero(pure)
        if cand.size == 0:
            continue
        pick = rng.choice(cand, size=min(per_class, cand.size), replace=False)
        r, k = np.unravel_index(pick, truth_map.shape)
        half = block // 2
        for rr, kk in zip(r, k):   # a dozen sites per class: a loop over sites, not points
            labels[rr - half:rr + half + 1, kk - half:kk + half + 1] = c
    return labels


def _write_vectors(out: Path, training, rows, cols, ref, grid):
    """Training sites (one square polygon per training cell) and check points as GeoPackages (field 'class'),
    so that ``lidarcal classify`` / ``lidarcal accuracy`` can be re-run on the demo's rasters."""
    from osgeo import ogr, osr

    from ..io.atomic import atomic_path

    ogr.UseExceptions()
    srs = None
    if grid.crs_wkt:
        srs = osr.SpatialReference()
        srs.ImportFromWkt(grid.crs_wkt)
    x0, ytop, res = grid.origin_x, grid.origin_y + grid.height * grid.resolution, grid.resolution
    paths = {}
    for name in ("training_sites", "check_points"):
        path = out / f"{name}.gpkg"
        with atomic_path(path) as tmp:
            ds = ogr.GetDriverByName("GPKG").CreateDataSource(str(tmp))
            lyr = ds.CreateLayer(name, srs, ogr.wkbPolygon if name == "training_sites" else ogr.wkbPoint)
            lyr.CreateField(ogr.FieldDefn("class", ogr.OFTInteger))
            if name == "training_sites":
                rr, cc = np.nonzero(training > 0)
                for r, c in zip(rr, cc):           # one square per training cell: exact footprint
                    ring = (f"POLYGON(({x0 + c * res} {ytop - r * res},{x0 + (c + 1) * res} {ytop - r * res},"
                            f"{x0 + (c + 1) * res} {ytop - (r + 1) * res},{x0 + c * res} {ytop - (r + 1) * res},"
                            f"{x0 + c * res} {ytop - r * res}))")
                    f = ogr.Feature(lyr.GetLayerDefn())
                    f.SetGeometry(ogr.CreateGeometryFromWkt(ring))
                    f.SetField("class", int(training[r, c]))
                    lyr.CreateFeature(f)
            else:
                xs = x0 + (cols + 0.5) * res
                ys = ytop - (rows + 0.5) * res
                for x, y, c in zip(xs, ys, ref):
                    f = ogr.Feature(lyr.GetLayerDefn())
                    f.SetGeometry(ogr.CreateGeometryFromWkt(f"POINT({x} {y})"))
                    f.SetField("class", int(c))
                    lyr.CreateFeature(f)
            ds = None
        paths[name] = str(path)
    return paths


def _check_points(truth_map, training, rng, n=1010):
    """Random cells with a true class, outside the training sites (row, col, reference)."""
    cand = np.flatnonzero((truth_map > 0) & (training == 0))
    pick = rng.choice(cand, size=min(n, cand.size), replace=False)
    r, c = np.unravel_index(pick, truth_map.shape)
    return r, c, truth_map[r, c]


def radiometric_experiment(mission, out: Path, corrected_strips: Optional[List] = None,
                           resolution: float = 1.0, seed: int = 11, write_strips: bool = True,
                           progress=None, strips=None, truth=None) -> ExperimentResult:
    """The whole radiometry/classification experiment on a simulated mission (module docstring).

    ``corrected_strips``: paths of the calibrated strips or their (n, 3) coordinates; ``strips``,
    ``truth``: the mission's strips and truth when already in memory (read from the mission
    otherwise)."""
    import time

    from ..classify import (MaximumLikelihoodClassifier, accuracy_report, classify_stack, confusion_matrix,
                            training_samples, write_class_raster)
    from ..io.las import read_las
    from ..radiometry import class_statistics, correct_strip, r_squared, variance_to_mean_by_slope, write_corrected_strip
    from ..raster import GridSpec, bin_points, make_intensity_raster, make_ndsm
    from ..trajectory import read_trajectory

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = ExperimentResult()
    settings = getattr(mission, "settings", {}) or {}
    traj_path = getattr(mission, "sbet_path", None) or getattr(mission, "csv_path", None)
    strips = list(strips) if strips is not None else [read_las(p) for p in mission.strip_paths]
    crs = strips[0].crs or getattr(mission, "crs", None)
    traj = mission.trajectory() if hasattr(mission, "trajectory") else read_trajectory(traj_path, crs=crs)
    truth = truth if truth is not None else _truth(mission, len(strips))
    t0 = time.perf_counter()
    if corrected_strips:
        geo = [c if isinstance(c, np.ndarray) else read_las(c).xyz for c in corrected_strips]
        res.geometry_source = "calibration step (estimated biases)"
    else:
        geo = [true_geometric_correction(s, traj, getattr(mission, "biases", {}) or {}) for s in strips]
        res.geometry_source = "true correction (injected biases; calibration step not available)"
    res.timings["geometry"] = time.perf_counter() - t0
    tick(progress, 0.2, "geometry")

    atmos = dict(visibility_km=settings.get("visibility_km", 23.0), wavelength_um=settings.get("wavelength_um", 1.064),
                 temperature_c=settings.get("temperature_c", 15.0), pressure_kpa=settings.get("pressure_kpa", 101.325),
                 humidity_pct=settings.get("humidity_pct", 40.0))
    raw_i, cor_i, slope, inc_true, rho, cls_true, single, xyz_true, frac = [], [], [], [], [], [], [], [], []
    t0 = time.perf_counter()
    written = []
    for k, (s, g) in enumerate(zip(strips, geo)):
        r = correct_strip(s, traj, xyz=g, **atmos)
        res.n_clipped += r.n_clipped
        res.n_no_normal += r.n_no_normal
        if write_strips:
            path = out / f"{Path(s.path).stem}_intensity.laz"
            write_corrected_strip(path, s, r, xyz=g, diagnostics=True)
            written.append(str(path))
        raw_i.append(np.asarray(s.dims["intensity"], float))
        cor_i.append(r.corrected.astype(float))
        slope.append(r.slope)
        tr = truth[k]
        inc_true.append(tr.get("incidence", np.full(s.n, np.nan)))
        rho.append(tr.get("reflectance", np.full(s.n, np.nan)))
        frac.append(tr.get("fraction", np.full(s.n, np.nan)))
        cls_true.append(tr.get("class", s.dims.get("classification")))
        xyz_true.append(tr.get("xyz", g))
        nr = s.dims.get("number_of_returns")
        single.append(np.ones(s.n, bool) if nr is None else np.asarray(nr) == 1)
        tick(progress, 0.2 + 0.3 * (k + 1) / len(strips), f"intensity strip {k + 1}")
    res.timings["intensity"] = time.perf_counter() - t0
    res.paths["intensity_strips"] = written
    raw_i, cor_i, slope = map(np.concatenate, (raw_i, cor_i, slope))
    inc_true, rho, cls_true, single, frac = map(np.concatenate, (inc_true, rho, cls_true, single, frac))
    res.n_points = int(raw_i.size)
    sel = inc_true < np.radians(60.0)
    res.r2 = {"raw_all": r_squared(raw_i[sel], rho[sel]), "corrected_all": r_squared(cor_i[sel], rho[sel]),
              "raw_single": r_squared(raw_i[sel & single], rho[sel & single]),
              "corrected_single": r_squared(cor_i[sel & single], rho[sel & single])}
    if np.isfinite(frac).all():
        # against the apparent reflectance (reflectance x the return's share of the beam energy)
        res.r2["raw_all_apparent"] = r_squared(raw_i[sel], (rho * frac)[sel])
        res.r2["corrected_all_apparent"] = r_squared(cor_i[sel], (rho * frac)[sel])
    res.class_stats_before = class_statistics(raw_i, cls_true, LAND_COVER)
    res.class_stats_after = class_statistics(cor_i, cls_true, LAND_COVER)
    # Figure 5 on a common scale (corrected values rescaled to the raw mean: VMR is scale-dependent)
    scale = raw_i.mean() / cor_i.mean()
    res.vmr_before = variance_to_mean_by_slope(raw_i, slope)
    res.vmr_after = variance_to_mean_by_slope(cor_i * scale, slope)

    # rasters on one grid
    t0 = time.perf_counter()
    xyz_o = np.vstack([s.xyz for s in strips])
    xyz_c = np.vstack(geo)
    xt = np.vstack(xyz_true)
    mn = xt[:, :2].min(axis=0)
    mx = xt[:, :2].max(axis=0)
    grid = GridSpec.from_bounds(mn[0], mn[1], mx[0], mx[1], resolution,
                                crs.to_wkt() if hasattr(crs, "to_wkt") else crs)
    ground_window = 45.0
    stacks = {}
    for name, xyz, inten in (("original", xyz_o, raw_i), ("corrected", xyz_c, cor_i)):
        bins = bin_points(xyz[:, 0], xyz[:, 1], grid)
        nd = make_ndsm(xyz, grid=grid, window_m=ground_window, bins=bins)
        ir = make_intensity_raster(xyz, inten, grid=grid, bins=bins)
        nd.write(out / f"ndsm_{name}.tif")
        ir.write(out / f"intensity_{name}.tif")
        stacks[name] = np.stack([nd.array, ir.array], axis=-1)
        res.paths[f"ndsm_{name}"] = str(out / f"ndsm_{name}.tif")
        res.paths[f"intensity_{name}"] = str(out / f"intensity_{name}.tif")
    res.timings["rasters"] = time.perf_counter() - t0
    tick(progress, 0.75, "rasters")

    truth_map = _top_class_raster(xt, cls_true, grid)
    rng = np.random.default_rng(seed)
    training = _training_sites(truth_map, rng)
    rows, cols, ref = _check_points(truth_map, training, rng)
    res.paths.update(_write_vectors(out, training, rows, cols, ref, grid))
    t0 = time.perf_counter()
    for name, stack in stacks.items():
        X, y = training_samples(stack, training)
        clf = MaximumLikelihoodClassifier().fit(X, y)
        classes = classify_stack(clf, stack)
        write_class_raster(out / f"classes_{name}.tif", classes, grid, names=LAND_COVER)
        res.paths[f"classes_{name}"] = str(out / f"classes_{name}.tif")
        cm = confusion_matrix(classes[rows, cols], ref, labels=ORDER)
        rep = accuracy_report(cm, labels=ORDER, names=[LAND_COVER[c] for c in ORDER])
        setattr(res, f"acc_{name}", rep)
    res.timings["classification"] = time.perf_counter() - t0
    tick(progress, 1.0, "classification")
    return res


def _class_maps(res):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    from ..classify import DEFAULT_COLORS
    from ..raster import read_geotiff

    codes = [0] + ORDER
    colours = [(1, 1, 1)] + [tuple(c / 255 for c in DEFAULT_COLORS[k]) for k in ORDER]
    lut = np.zeros(256, int)
    lut[codes] = np.arange(len(codes))
    fig, axes = plt.subplots(1, 2, figsize=(9, 5.2))
    for ax, name in zip(axes, ("original", "corrected")):
        a, _ = read_geotiff(res.paths[f"classes_{name}"])
        ax.imshow(lut[np.nan_to_num(a, nan=0).astype(int)], cmap=ListedColormap(colours),
                  vmin=0, vmax=len(codes) - 1, interpolation="nearest")
        acc = getattr(res, f"acc_{name}")
        ax.set_title(f"{name}: OA {100 * acc.overall_accuracy:.1f}%, kappa {acc.kappa:.3f}")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.legend(handles=[Patch(color=colours[i + 1], label=LAND_COVER[k]) for i, k in enumerate(ORDER)],
               loc="lower center", ncol=4)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return fig


def run(ctx, report) -> None:
    from ..radiometry import vmr_figure

    out = Path(ctx.out) / "radiometry"
    mem = ctx.products.pop("in_memory", {})       # the calibration step's strips, truth, corrected xyz
    res = radiometric_experiment(ctx.mission, out, mem.get("corrected_xyz") or ctx.products.get("corrected_strips"),
                                 progress=sub_progress(ctx.progress, 0.0, 1.0), strips=mem.get("strips"),
                                 truth=mem.get("truth"))
    for name, seconds in res.timings.items():
        ctx.record(name, seconds)
    ctx.products["intensity_strips"] = res.paths["intensity_strips"]
    ctx.products.setdefault("rasters", {}).update({k: v for k, v in res.paths.items() if k != "intensity_strips"})

    report.heading("Radiometric correction (Habib Section 3, 5.3)")
    report.paragraph(
        f"{res.n_points} points corrected for range, incidence (3x3-cell plane-fit normals) and atmosphere; "
        f"{res.n_clipped} incidence angles clipped at 80 deg, {res.n_no_normal} points without a normal "
        f"(range-only). Geometry: {res.geometry_source}.")
    r2_rows = [("all returns", f"{res.r2['raw_all']:.3f}", f"{res.r2['corrected_all']:.3f}"),
               ("single returns", f"{res.r2['raw_single']:.3f}", f"{res.r2['corrected_single']:.3f}")]
    if "corrected_all_apparent" in res.r2:
        r2_rows.append(("all returns, vs reflectance x beam-energy share",
                        f"{res.r2['raw_all_apparent']:.3f}", f"{res.r2['corrected_all_apparent']:.3f}"))
    report.table(r2_rows,
                 header=("points with true incidence < 60 deg", "R^2 raw", "R^2 corrected"),
                 caption="How well intensity explains the true reflectance")
    rows = []
    for b, a in zip(res.class_stats_before, res.class_stats_after):
        rows.append((b["name"], f"{b['mean']:.1f} +- {b['std']:.1f}", f"{b['cv']:.3f}",
                     f"{a['mean']:.1f} +- {a['std']:.1f}", f"{a['cv']:.3f}"))
    report.table(rows, header=("class", "before", "CV before", "after", "CV after"),
                 caption="Intensity per land-cover class before and after correction (as Habib Table 5)")
    report.figure(vmr_figure(res.vmr_before, res.vmr_after),
                  "Variance-to-mean ratio of intensity against surface slope (as Habib Figure 5)")

    report.heading("Land-cover classification (Habib Section 5.4)")
    report.paragraph("Gaussian maximum likelihood on nDSM + intensity (1 m), the same training sites for both "
                     "datasets, check points drawn from the true land cover.")
    report.figure(_class_maps(res), "Classification of the original (left) and the calibrated + corrected data "
                  "(right), as Habib Figure 6")
    for title, rep in (("Original data (as Habib Table 6)", res.acc_original),
                       ("Calibrated and radiometrically corrected data (as Habib Table 7)", res.acc_corrected)):
        header, rows = rep.table()
        report.table(rows, header=header,
                     caption=f"{title}: overall accuracy {100 * rep.overall_accuracy:.1f}%, kappa {rep.kappa:.3f}")
    report.paragraph(
        "The same from the command line: lidarcal classify ndsm_corrected.tif intensity_corrected.tif "
        "--training training_sites.gpkg --out classes.tif; lidarcal accuracy classes.tif --check check_points.gpkg "
        f"(files in {out}).")
