"""``lidarcal intensity | raster | classify | accuracy``: radiometric correction, rasters,
maximum-likelihood classification and its accuracy (Habib Sections 3 and 5.3-5.4)."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import add_trajectory, check_crs, check_numbers, load_trajectory_for, progress_bar, reading, run_files

log = logging.getLogger(__name__)


def _pairs(text, cast):
    """'1=tree,2=grass' -> {1: 'tree', 2: 'grass'}."""
    if not text:
        return None
    out = {}
    for item in text.split(","):
        if "=" not in item:
            raise InputError(f"expected CLASS=VALUE pairs separated by commas, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[int(k)] = cast(v)
        except ValueError:
            raise InputError(f"bad pair {item!r}: the class must be an integer"
                             + (" and the value a number" if cast is float else "")) from None
        if cast is float:
            from ..options import check

            check(f"prior of class {k}", out[int(k)], "prior")
    return out


def register(sub) -> None:
    p = sub.add_parser("intensity", help="range/incidence/atmosphere correction of intensity (Habib Section 3)",
                       description="Correct LiDAR intensity for range, incidence angle and atmosphere "
                                   "(docs/conventions.md Section 5). Writes the corrected Intensity (uint16) and the extra "
                                   "dimensions intensity_original and radiometric_flags (plus intensity_corrected "
                                   "when Intensity had to be rescaled); --diagnostics adds intensity_corrected, "
                                   "incidence_angle and range_m (docs/radiometry.md).")
    p.add_argument("input", help="input LAS/LAZ (with GPS time)")
    p.add_argument("output", help="output LAS/LAZ")
    add_trajectory(p)
    p.add_argument("--visibility", type=float, default=23.0, help="visibility, km (default 23)")
    p.add_argument("--temperature", type=float, default=15.0, help="air temperature, deg C (default 15)")
    p.add_argument("--pressure", type=float, default=101.325, help="air pressure, kPa (default 101.325)")
    p.add_argument("--humidity", type=float, default=40.0, help="relative humidity, %% (default 40)")
    p.add_argument("--wavelength", type=float, default=1.064, help="laser wavelength, um (default 1.064)")
    p.add_argument("--reference-range", type=float, default=None, help="R_ref, m (default 1000: one scale for all strips)")
    p.add_argument("--range-exponent", type=float, default=2.0, help="range exponent (default 2)")
    p.add_argument("--max-incidence", type=float, default=80.0, help="clip incidence beyond this, deg (default 80)")
    p.add_argument("--prf", type=float, default=None, help="pulse repetition frequency, Hz (P_t ~ 1/PRF)")
    p.add_argument("--prf-reference", type=float, default=None, help="reference PRF, Hz (default: --prf)")
    p.add_argument("--normal-cell", type=float, default=None, help="cell of the normal plane fit, m (default: auto)")
    p.add_argument("--diagnostics", action="store_true",
                   help="also write intensity_corrected (float), incidence_angle and range_m per point "
                        "(the file grows about 2.6 times: noisy floats compress badly)")
    p.add_argument("--evaluate", action="store_true",
                   help="also write OUTPUT_vmr.png (Habib Figure 5) and OUTPUT_radiometry.json (Table 5 per class)")
    p.add_argument("--chunk-size", type=int, default=500_000, metavar="N",
                   help="points read, corrected and written at a time (default 500000); peak memory "
                        "depends on it, not on the file size (docs/scale.md); --evaluate reads the whole file")
    p.set_defaults(func=cmd_intensity)

    r = sub.add_parser("raster", help="DSM / intensity / nDSM GeoTIFFs (writers.gdal conventions)")
    r.add_argument("inputs", nargs="+", help="LAS/LAZ files (merged)")
    r.add_argument("--dsm", help="output DSM GeoTIFF (highest return per cell)")
    r.add_argument("--intensity", help="output intensity GeoTIFF (mean per cell)")
    r.add_argument("--ndsm", help="output nDSM GeoTIFF (DSM minus ground)")
    r.add_argument("--intensity-dim", default=None,
                   help="dimension for the intensity raster (default: intensity_corrected if present, else intensity)")
    r.add_argument("--resolution", type=float, default=1.0, help="cell size, m (default 1)")
    r.add_argument("--bounds", type=float, nargs=4, metavar=("MINX", "MINY", "MAXX", "MAXY"), default=None)
    r.add_argument("--fill", type=int, default=2, help="fill gaps within this many cells (0 = none; default 2)")
    r.add_argument("--radius", type=float, default=None,
                   help="writers.gdal radius mode (m); default: bin mode, each point in its own cell")
    r.add_argument("--ground-window", type=float, default=25.0, help="ground filter window for --ndsm, m")
    r.add_argument("--nodata", type=float, default=-9999.0)
    r.add_argument("--crs", default=None, help="CRS when the LAS has none (e.g. EPSG:26910)")
    r.add_argument("--chunk-size", type=int, default=500_000, metavar="N",
                   help="points read at a time in bin mode (default 500000): memory holds the grid and "
                        "one chunk, not the points (docs/scale.md); --radius reads every point")
    r.set_defaults(func=cmd_raster)

    c = sub.add_parser("classify", help="Gaussian maximum-likelihood classification of a raster stack")
    c.add_argument("rasters", nargs="+", help="rasters on one grid (e.g. nDSM and intensity)")
    c.add_argument("--training", required=True, help="training polygons (OGR vector) or a class raster")
    c.add_argument("--field", default="class", help="class field of the training vector (default 'class')")
    c.add_argument("--out", required=True, help="output class GeoTIFF")
    c.add_argument("--priors", default=None, help="priors, e.g. 1=0.3,2=0.5,3=0.2 (default equal)")
    c.add_argument("--reject", type=float, default=None, help="chi-square rejection probability, e.g. 0.99")
    c.add_argument("--names", default=None, help="class names, e.g. 1=tree,2=built-up")
    c.add_argument("--signatures", default=None, help="write signature statistics JSON here")
    c.set_defaults(func=cmd_classify)

    a = sub.add_parser("accuracy", help="confusion matrix, overall accuracy, kappa from check points")
    a.add_argument("classes", help="class GeoTIFF")
    a.add_argument("--check", required=True, help="check points (OGR vector) with the reference class")
    a.add_argument("--field", default="class", help="reference class field (default 'class')")
    a.add_argument("--names", default=None, help="class names, e.g. 1=tree,2=built-up")
    a.add_argument("--json", default=None, help="write the figures as JSON here")
    a.set_defaults(func=cmd_accuracy)


def cmd_intensity(args) -> int:
    from ..io.las import read_las

    out = Path(args.output)
    extra_out = []
    if args.evaluate:
        extra_out = [("--evaluate figure", out.with_name(out.stem + "_vmr.png")),
                     ("--evaluate summary", out.with_name(out.stem + "_radiometry.json"))]
    rf = run_files(args, inputs=[("input", args.input)], outputs=[("output", args.output)] + extra_out)
    check_crs(args)
    check_numbers(args, "visibility", "temperature", "pressure", "humidity", "wavelength", "reference_range",
                  "range_exponent", "max_incidence", "prf", "prf_reference", "normal_cell",
                  "chunk_size")
    options = dict(visibility_km=args.visibility, wavelength_um=args.wavelength,
                   temperature_c=args.temperature, pressure_kpa=args.pressure, humidity_pct=args.humidity,
                   reference_range=args.reference_range, range_exponent=args.range_exponent,
                   max_incidence_deg=args.max_incidence, prf=args.prf, prf_reference=args.prf_reference,
                   normal_cell=args.normal_cell)
    if not args.evaluate:
        # streamed, chunk by chunk with a halo for the normals (docs/scale.md)
        from ..io.chunked import open_chunks
        from ..radiometry.streamed import correct_intensity_file

        with open_chunks(args.input) as src:
            crs = src.crs
        traj = load_trajectory_for(args, crs)
        with rf.transaction():
            s = correct_intensity_file(args.input, args.output, traj, chunk_size=args.chunk_size,
                                       progress=None if args.no_progress else progress_bar("intensity"),
                                       diagnostics=args.diagnostics, **options)
        print(f"{args.output}: {s['points']} points, R_ref = {s['reference_range']:.1f} m, "
              f"extinction = {s['extinction'] * 1000:.4f} /km, {s['n_clipped']} incidence clipped, "
              f"{s['n_no_normal']} without normal (range-only)")
        return 0
    strip = read_las(args.input)
    traj = load_trajectory_for(args, strip.crs)
    with rf.transaction():
        _intensity(args, strip, traj)
    return 0


def _intensity(args, strip, traj) -> None:
    from ..io.atomic import atomic_write_json
    from ..radiometry import correct_by_source, write_corrected_strip

    res = correct_by_source(strip, traj, progress=None if args.no_progress else progress_bar("intensity"),
                        visibility_km=args.visibility, wavelength_um=args.wavelength,
                        temperature_c=args.temperature, pressure_kpa=args.pressure, humidity_pct=args.humidity,
                        reference_range=args.reference_range, range_exponent=args.range_exponent,
                        max_incidence_deg=args.max_incidence, prf=args.prf, prf_reference=args.prf_reference,
                        normal_cell=args.normal_cell)
    write_corrected_strip(args.output, strip, res, diagnostics=args.diagnostics)
    print(f"{args.output}: {res.range.size} points, R_ref = {res.reference_range:.1f} m, "
          f"extinction = {res.extinction * 1000:.4f} /km, {res.n_clipped} incidence clipped, "
          f"{res.n_no_normal} without normal (range-only)")
    if args.evaluate:
        from ..radiometry import class_statistics, variance_to_mean_by_slope, vmr_figure

        out = Path(args.output)
        orig = strip.dims.get("intensity_original", strip.dims["intensity"])
        before = variance_to_mean_by_slope(orig, res.slope)
        after = variance_to_mean_by_slope(res.corrected, res.slope)
        fig = vmr_figure(before, after)
        from ..io.atomic import atomic_path

        with atomic_path(out.with_name(out.stem + "_vmr.png")) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
        summary = {"summary": res.summary(),
                   "vmr": {"slope_deg": before["centres_deg"], "before": before["vmr"], "after": after["vmr"]}}
        cls = strip.dims.get("classification")
        if cls is not None and np.unique(cls).size > 1:
            summary["classes_before"] = class_statistics(orig, cls)
            summary["classes_after"] = class_statistics(res.corrected, cls)
            for b, a in zip(summary["classes_before"], summary["classes_after"]):
                print(f"  class {b['class']}: {b['mean']:.1f} +- {b['std']:.1f}  ->  {a['mean']:.1f} +- {a['std']:.1f}")
        atomic_write_json(out.with_name(out.stem + "_radiometry.json"), summary)


def _load_points(paths, crs=None):
    from ..io.las import read_las

    xyz, inten, inten_c, cls, crs_out = [], [], [], [], None
    for p in paths:
        s = read_las(p)
        xyz.append(s.xyz)
        inten.append(np.asarray(s.dims.get("intensity", np.zeros(s.n)), float))
        inten_c.append(s.dims.get("intensity_corrected"))
        cls.append(s.dims.get("classification"))
        crs_out = crs_out or s.crs
    return np.vstack(xyz), inten, inten_c, cls, (crs or crs_out)


def cmd_raster(args) -> int:
    if not (args.dsm or args.intensity or args.ndsm):
        raise InputError("nothing to write: give --dsm, --intensity and/or --ndsm output paths")
    rf = run_files(lists=[("input", args.inputs)],
                   outputs=[("--dsm", args.dsm), ("--intensity", args.intensity), ("--ndsm", args.ndsm)])
    check_crs(args)
    check_numbers(args, "resolution", "fill", "radius", "ground_window", "nodata", "chunk_size")
    if args.bounds:
        from ..options import check

        for v in args.bounds:
            check("--bounds", v, "nodata")
        if not (args.bounds[2] > args.bounds[0] and args.bounds[3] > args.bounds[1]):
            raise InputError(f"--bounds {' '.join(map(str, args.bounds))}: give MINX MINY MAXX MAXY with "
                             "MAXX > MINX and MAXY > MINY")
    if args.intensity_dim is not None and not args.intensity:
        raise InputError("--intensity-dim needs --intensity (the intensity raster to write)")
    if args.radius is None:
        # bin mode, streamed: the grid's statistics and one chunk in memory (docs/scale.md)
        from ..raster_stream import rasters_from_files

        with rf.transaction():
            s = rasters_from_files(args.inputs, dsm=args.dsm, intensity=args.intensity, ndsm=args.ndsm,
                                   intensity_dim=args.intensity_dim, resolution=args.resolution,
                                   bounds=args.bounds, crs=args.crs, window_size=args.fill,
                                   ground_window=args.ground_window, nodata=args.nodata,
                                   chunk_size=args.chunk_size)
        grid = s["grid"]
        if args.dsm:
            print(f"{args.dsm}: DSM {grid.width} x {grid.height} cells of {grid.resolution} m")
        if args.intensity:
            print(f"{args.intensity}: mean {s['intensity_dim']} per cell")
        if args.ndsm:
            print(f"{args.ndsm}: nDSM ({'LAS class 2' if s['ndsm_ground'] == 'class 2' else 'morphological ground filter'})")
        return 0
    xyz, inten, inten_c, cls, crs = _load_points(args.inputs, args.crs)
    with rf.transaction():
        _raster(args, xyz, inten, inten_c, cls, crs)
    return 0


def _raster(args, xyz, inten, inten_c, cls, crs) -> None:
    from ..raster import GridSpec, bin_points, make_dsm, make_intensity_raster, make_ndsm

    if args.bounds:
        grid = GridSpec.from_bounds(*args.bounds, args.resolution, crs)
    else:
        grid = GridSpec.from_points(xyz, args.resolution, crs)
    bins = bin_points(xyz[:, 0], xyz[:, 1], grid) if args.radius is None else None
    if args.dsm:
        make_dsm(xyz, grid=grid, window_size=args.fill, radius=args.radius, bins=bins).write(args.dsm, nodata=args.nodata)
        print(f"{args.dsm}: DSM {grid.width} x {grid.height} cells of {grid.resolution} m")
    if args.intensity:
        dim = args.intensity_dim
        if dim is None:
            dim = "intensity_corrected" if all(v is not None for v in inten_c) else "intensity"
        if dim == "intensity":
            vals = np.concatenate(inten)
        elif dim == "intensity_corrected":
            if any(v is None for v in inten_c):
                raise InputError("some inputs have no intensity_corrected; run `lidarcal intensity` on them first")
            vals = np.concatenate([np.asarray(v, float) for v in inten_c])
        else:
            from ..io.las import read_las

            parts = []
            for p in args.inputs:
                dims = read_las(p).dims
                if dim not in dims:
                    raise InputError(f"--intensity-dim {dim}: {p} has no such dimension (it has "
                                     f"{', '.join(sorted(dims))}); choose one of them")
                parts.append(np.asarray(dims[dim], float))
            vals = np.concatenate(parts)
        make_intensity_raster(xyz, vals, grid=grid, window_size=args.fill, radius=args.radius, bins=bins).write(
            args.intensity, nodata=args.nodata)
        print(f"{args.intensity}: mean {dim} per cell")
    if args.ndsm:
        ground = None
        if all(c is not None for c in cls):
            allc = np.concatenate(cls)
            if np.any(allc == 2):
                ground = allc == 2
        make_ndsm(xyz, grid=grid, ground_mask=ground, window_m=args.ground_window,
                  window_size=args.fill, bins=bins).write(args.ndsm, nodata=args.nodata)
        print(f"{args.ndsm}: nDSM ({'LAS class 2' if ground is not None else 'morphological ground filter'})")


def cmd_classify(args) -> int:
    from ..classify import (MaximumLikelihoodClassifier, classify_stack, labels_from_vector, read_stack,
                            training_samples, write_class_raster)
    from ..io.atomic import atomic_write_json
    from ..raster import read_geotiff

    rf = run_files(lists=[("raster", args.rasters)], inputs=[("--training", args.training)],
                   outputs=[("--out", args.out), ("--signatures", args.signatures)])
    check_numbers(args, "reject")
    priors = _pairs(args.priors, float)
    names = _pairs(args.names, str)
    with reading("raster", args.rasters):
        stack, grid = read_stack(args.rasters)
    tpath = Path(args.training)
    if tpath.suffix.lower() in (".tif", ".tiff", ".img", ".vrt"):
        with reading("training raster", tpath):
            labels, g = read_geotiff(tpath)
        if not g.same_grid(grid):
            raise InputError(f"training raster {tpath} is not on the grid of {args.rasters[0]}; make them alike")
    else:
        labels = labels_from_vector(tpath, args.field, grid)
    X, y = training_samples(stack, labels)
    clf = MaximumLikelihoodClassifier(priors=priors, reject_probability=args.reject).fit(X, y)
    classes = classify_stack(clf, stack)
    sig = clf.signatures(names=names, band_names=[Path(p).stem for p in args.rasters])
    with rf.transaction():
        write_class_raster(args.out, classes, grid, names=names)
        if args.signatures:
            atomic_write_json(args.signatures, {"classes": sig, "priors": np.exp(clf.log_priors_).tolist()})
    for s in sig:
        print(f"class {s['class']} ({s['name']}): {s['n']} training pixels, mean "
              + ", ".join(f"{m:.2f}" for m in s["mean"]))
    print(f"{args.out}: {classes.shape[1]} x {classes.shape[0]} class raster")
    return 0


def cmd_accuracy(args) -> int:
    from ..classify import accuracy_report, confusion_matrix, points_from_vector, sample_raster, to_grid_crs
    from ..io.atomic import atomic_write_json
    from ..raster import read_geotiff

    rf = run_files(inputs=[("classes", args.classes), ("--check", args.check)],
                   outputs=[("--json", args.json)])
    names = _pairs(args.names, str) or {}
    with reading("class raster", args.classes):
        arr, grid = read_geotiff(args.classes)
    xy, ref, wkt = points_from_vector(args.check, args.field)
    got = sample_raster(arr, grid, to_grid_crs(xy, wkt, grid))
    got = np.where(np.isfinite(got), got, 0)
    labels = sorted(set(np.unique(got[got > 0]).astype(int).tolist()) | set(np.unique(ref[ref > 0]).tolist()))
    cm = confusion_matrix(got, ref, labels=labels)
    rep = accuracy_report(cm, labels=labels, names=[names.get(v, str(v)) for v in labels])
    print(rep.text())
    if args.json:
        with rf.transaction():
            atomic_write_json(args.json, rep.to_dict())
    return 0
