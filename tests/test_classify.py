"""Maximum-likelihood classification and accuracy figures (Habib Tables 6-7, docs/conventions.md Section 6)."""
from __future__ import annotations

import json
import re
import os
from pathlib import Path

import numpy as np
import pytest

from lidarcal.classify import (MaximumLikelihoodClassifier, accuracy_report, classify_stack, confusion_matrix,
                               labels_from_vector, points_from_vector, read_stack, sample_raster,
                               training_samples, write_class_raster)
from lidarcal.errors import DegenerateError, InputError
from lidarcal.raster import GridSpec, read_geotiff, write_geotiff

SEED = (Path(os.environ.get("LIDARCAL_SHARED") or Path(__file__).resolve().parents[2] / "shared")
        / "seeds" / "habib2011-lidar-calibration-radiometric-correction.txt")


def _seed_tables():
    """Parse Habib Tables 6 and 7 (confusion matrix, per-class KC, overall accuracy, kappa)."""
    if not SEED.exists():
        pytest.skip(f"seed text not found at {SEED}")
    lines = SEED.read_text(encoding="utf-8").splitlines()
    tables = []
    i = 0
    while i < len(lines):
        if lines[i].startswith("\tTree\tBuilt-up\tGrass\tSoil\tTotal\tKC"):
            rows, kc = [], []
            for j in range(1, 5):
                cells = lines[i + j].split("\t")
                rows.append([int(c) for c in cells[1:5]])
                kc.append(float(cells[6]))
            summary = lines[i + 6]
            nums = re.findall(r"\d+\.\d+", summary)
            tables.append({"cm": np.array(rows), "kc": np.array(kc),
                           "oa_pct": float(nums[0]), "kappa": float(nums[1]),
                           "totals": [int(c) for c in lines[i + 5].split("\t")[1:6]]})
            i += 6
        i += 1
    assert len(tables) == 2, "expected Tables 6 and 7 in the seed"
    return tables


@pytest.mark.parametrize("which", [0, 1], ids=["table6", "table7"])
def test_habib_tables_reproduced_exactly(which):
    t = _seed_tables()[which]
    cm = t["cm"]
    # the seed's totals agree with its matrix (sanity of the parse)
    assert list(cm.sum(axis=0)) + [int(cm.sum())] == t["totals"]
    rep = accuracy_report(cm, labels=[1, 2, 3, 4], names=["Tree", "Built-up", "Grass", "Soil"])
    np.testing.assert_array_equal(np.round(rep.conditional_kappa, 3), t["kc"])
    # percent with one decimal as printed (Table 7: 70.4 %; the prose's "70.5 %" is a typo)
    assert round(100 * rep.overall_accuracy, 1) == t["oa_pct"]
    assert round(rep.kappa, 3) == t["kappa"]  # Habib's "average kappa" is the overall kappa


def test_accuracy_closed_form_small_matrix():
    cm = np.array([[40, 10], [5, 45]])
    rep = accuracy_report(cm)
    p0 = 0.85
    pc = 0.5 * 0.45 + 0.5 * 0.55
    assert rep.overall_accuracy == pytest.approx(p0)
    assert rep.kappa == pytest.approx((p0 - pc) / (1 - pc))
    assert rep.users_accuracy == pytest.approx([0.8, 0.9])
    assert rep.producers_accuracy == pytest.approx([40 / 45, 45 / 55])
    # conditional kappa (rows = classification)
    assert rep.conditional_kappa[0] == pytest.approx((0.40 - 0.5 * 0.45) / (0.5 - 0.5 * 0.45))
    d = rep.to_dict()
    json.dumps(d)
    assert d["rows"] == "classification" and d["confusion_matrix"] == cm.tolist()
    assert "Overall accuracy = 85.0%" in rep.text()


def test_confusion_matrix_orientation_and_ignore():
    classified = np.array([1, 1, 2, 2, 2, 0, 3])
    reference = np.array([1, 2, 2, 2, 1, 1, 3])
    cm = confusion_matrix(classified, reference)
    # rows classification, columns reference; label 0 (unclassified) dropped
    np.testing.assert_array_equal(cm, [[1, 1, 0], [1, 2, 0], [0, 0, 1]])
    with pytest.raises(InputError):
        confusion_matrix([1, 2], [1])
    with pytest.raises(InputError):
        accuracy_report(np.zeros((2, 2)))


def _gauss_data(rng, n=400):
    means = {1: [0.0, 0.0], 2: [3.0, 0.0], 3: [0.0, 4.0]}
    covs = {1: [[1.0, 0.3], [0.3, 0.5]], 2: [[0.5, 0.0], [0.0, 2.0]], 3: [[1.5, -0.4], [-0.4, 0.8]]}
    X, y = [], []
    for c in means:
        X.append(rng.multivariate_normal(means[c], covs[c], n))
        y.append(np.full(n, c))
    return np.vstack(X), np.concatenate(y), means, covs


def test_ml_classifier_matches_explicit_gaussian_rule():
    rng = np.random.default_rng(3)
    X, y, means, covs = _gauss_data(rng)
    clf = MaximumLikelihoodClassifier().fit(X, y)
    np.testing.assert_allclose(clf.means_, [np.mean(X[y == c], axis=0) for c in (1, 2, 3)])
    np.testing.assert_allclose(clf.covariances_[1], np.cov(X[y == 2], rowvar=False))
    # discriminant = -ln|S| - (x-m)^T S^-1 (x-m) with equal priors (the issue's formula)
    Xt = rng.normal(0, 3, (50, 2))
    g = np.empty((50, 3))
    for k in range(3):
        S = clf.covariances_[k]
        d = Xt - clf.means_[k]
        g[:, k] = -np.log(np.linalg.det(S)) - np.einsum("ni,ij,nj->n", d, np.linalg.inv(S), d)
    np.testing.assert_allclose(clf.decision_function(Xt) - 2 * np.log(1 / 3), g, atol=1e-9)
    np.testing.assert_array_equal(clf.predict(Xt), np.array([1, 2, 3])[np.argmax(g, axis=1)])
    # well separated classes are recovered
    Xv, yv, _, _ = _gauss_data(np.random.default_rng(4), 300)
    assert np.mean(clf.predict(Xv) == yv) > 0.95


def test_priors_and_rejection():
    rng = np.random.default_rng(5)
    X, y, _, _ = _gauss_data(rng)
    x_mid = np.array([[1.5, 0.0]])
    equal = MaximumLikelihoodClassifier().fit(X, y)
    tilted = MaximumLikelihoodClassifier(priors={1: 0.98, 2: 0.01, 3: 0.01}).fit(X, y)
    g_eq = equal.decision_function(x_mid)
    g_ti = tilted.decision_function(x_mid)
    np.testing.assert_allclose((g_ti - g_eq)[0], 2 * np.log(np.array([0.98, 0.01, 0.01]) * 3), atol=1e-9)
    assert tilted.predict(np.array([[1.6, 0.0]]))[0] == 1
    rej = MaximumLikelihoodClassifier(reject_probability=0.99).fit(X, y)
    out = rej.predict(np.array([[50.0, 50.0], [0.0, 0.0], [np.nan, 1.0]]))
    assert out.tolist() == [0, 1, 0]


def test_too_few_training_pixels_is_a_clear_error():
    rng = np.random.default_rng(6)
    X = rng.normal(size=(30, 2))
    y = np.array([1] * 28 + [2] * 2)
    with pytest.raises(DegenerateError, match="class 2 has 2 training pixel"):
        MaximumLikelihoodClassifier().fit(X, y)
    Xc = np.column_stack([rng.normal(size=40), np.ones(40)])  # constant band in class 1
    with pytest.raises(DegenerateError, match="singular"):
        MaximumLikelihoodClassifier().fit(Xc, np.array([1] * 20 + [2] * 20))
    with pytest.raises(InputError, match="not trained"):
        MaximumLikelihoodClassifier().predict(X)


def _write_vector(path, geoms, field, values, srs_wkt=None):
    from osgeo import ogr, osr

    ogr.UseExceptions()
    drv = ogr.GetDriverByName("GPKG")
    ds = drv.CreateDataSource(str(path))
    srs = None
    if srs_wkt:
        srs = osr.SpatialReference()
        srs.ImportFromWkt(srs_wkt)
    lyr = ds.CreateLayer("layer", srs)
    lyr.CreateField(ogr.FieldDefn(field, ogr.OFTInteger))
    for wkt, v in zip(geoms, values):
        f = ogr.Feature(lyr.GetLayerDefn())
        f.SetGeometry(ogr.CreateGeometryFromWkt(wkt))
        f.SetField(field, int(v))
        lyr.CreateFeature(f)
    ds = None


def test_raster_workflow_polygons_to_class_geotiff_and_accuracy(tmp_path):
    from pyproj import CRS

    wkt = CRS.from_epsg(32610).to_wkt()
    grid = GridSpec(500000.0, 5400000.0, 1.0, 60, 40, wkt)
    rng = np.random.default_rng(7)
    truth = np.ones(grid.shape, int)
    truth[:, 30:] = 2
    truth[25:, :] = 3
    height = np.choose(truth - 1, [10.0, 0.5, 0.2]) + rng.normal(0, 0.5, grid.shape)
    inten = np.choose(truth - 1, [30.0, 60.0, 20.0]) + rng.normal(0, 3, grid.shape)
    write_geotiff(tmp_path / "h.tif", height, grid)
    write_geotiff(tmp_path / "i.tif", inten, grid)
    stack, g = read_stack([tmp_path / "h.tif", tmp_path / "i.tif"])
    assert stack.shape == (40, 60, 2) and g.same_grid(grid)
    # training polygons (one per class), in map coordinates
    x0, y_top = grid.origin_x, grid.origin_y + grid.height
    polys = [f"POLYGON(({x0+2} {y_top-2},{x0+12} {y_top-2},{x0+12} {y_top-12},{x0+2} {y_top-12},{x0+2} {y_top-2}))",
             f"POLYGON(({x0+40} {y_top-2},{x0+50} {y_top-2},{x0+50} {y_top-12},{x0+40} {y_top-12},{x0+40} {y_top-2}))",
             f"POLYGON(({x0+5} {y_top-30},{x0+15} {y_top-30},{x0+15} {y_top-38},{x0+5} {y_top-38},{x0+5} {y_top-30}))"]
    _write_vector(tmp_path / "train.gpkg", polys, "class", [1, 2, 3], wkt)
    labels = labels_from_vector(tmp_path / "train.gpkg", "class", grid)
    assert set(np.unique(labels)) == {0, 1, 2, 3}
    assert np.all(truth[labels > 0] == labels[labels > 0])
    X, y = training_samples(stack, labels)
    clf = MaximumLikelihoodClassifier().fit(X, y)
    classes = classify_stack(clf, stack)
    assert np.mean(classes == truth) > 0.97
    out = write_class_raster(tmp_path / "classes.tif", classes, grid, names={1: "tree", 2: "built-up", 3: "grass"})
    from osgeo import gdal

    ds = gdal.Open(str(out))
    band = ds.GetRasterBand(1)
    assert band.GetRasterColorTable() is not None and band.GetRasterColorTable().GetCount() >= 4
    assert band.GetNoDataValue() == 0
    assert "32610" in ds.GetProjection() or "UTM zone 10N" in ds.GetProjection()
    assert band.GetRasterCategoryNames()[1] == "tree"
    ds = None
    assert not list(tmp_path.glob(".*"))          # no temporary files or side-cars left
    # check points from the truth
    rows, cols = rng.integers(0, 40, 200), rng.integers(0, 60, 200)
    cx = grid.origin_x + (cols + 0.5)
    cy = grid.origin_y + grid.height - (rows + 0.5)
    pts = [f"POINT({a} {b})" for a, b in zip(cx, cy)]
    _write_vector(tmp_path / "check.gpkg", pts, "ref", truth[rows, cols], wkt)
    xy, ref, _ = points_from_vector(tmp_path / "check.gpkg", "ref")
    arr, g2 = read_geotiff(out)
    got = sample_raster(arr, g2, xy)
    rep = accuracy_report(confusion_matrix(got, ref))
    assert rep.overall_accuracy == pytest.approx(np.mean(classes[rows, cols] == truth[rows, cols]))
    with pytest.raises(InputError, match="no field"):
        labels_from_vector(tmp_path / "train.gpkg", "nope", grid)


def test_stack_of_different_grids_is_refused(tmp_path):
    g1 = GridSpec(0.0, 0.0, 1.0, 10, 10)
    g2 = GridSpec(0.0, 0.0, 2.0, 5, 5)
    write_geotiff(tmp_path / "a.tif", np.zeros(g1.shape), g1)
    write_geotiff(tmp_path / "b.tif", np.zeros(g2.shape), g2)
    with pytest.raises(InputError, match="not on the grid"):
        read_stack([tmp_path / "a.tif", tmp_path / "b.tif"])


def test_cli_classify_and_accuracy(tmp_path, capsys):

    grid = GridSpec(1000.0, 2000.0, 1.0, 40, 30, None)
    rng = np.random.default_rng(9)
    truth = np.ones(grid.shape, int)
    truth[:, 20:] = 2
    write_geotiff(tmp_path / "a.tif", np.choose(truth - 1, [0.0, 5.0]) + rng.normal(0, 0.5, grid.shape), grid)
    write_geotiff(tmp_path / "b.tif", np.choose(truth - 1, [10.0, 3.0]) + rng.normal(0, 1.0, grid.shape), grid)
    train = np.zeros(grid.shape)
    train[5:12, 3:10] = 1
    train[5:12, 25:32] = 2
    write_geotiff(tmp_path / "train.tif", train, grid, nodata=None)
    rc = _cli(["classify", str(tmp_path / "a.tif"), str(tmp_path / "b.tif"), "--training", str(tmp_path / "train.tif"),
               "--out", str(tmp_path / "cls.tif"), "--names", "1=left,2=right", "--signatures", str(tmp_path / "sig.json"),
               "--no-progress"])
    assert rc == 0
    sig = json.loads((tmp_path / "sig.json").read_text())
    assert [c["n"] for c in sig["classes"]] == [49, 49]
    rows, cols = rng.integers(0, 30, 100), rng.integers(0, 40, 100)
    pts = [f"POINT({grid.origin_x + c + 0.5} {grid.origin_y + grid.height - r - 0.5})" for r, c in zip(rows, cols)]
    _write_vector(tmp_path / "chk.gpkg", pts, "ref", truth[rows, cols])
    rc = _cli(["accuracy", str(tmp_path / "cls.tif"), "--check", str(tmp_path / "chk.gpkg"), "--field", "ref",
               "--json", str(tmp_path / "acc.json"), "--no-progress"])
    assert rc == 0
    acc = json.loads((tmp_path / "acc.json").read_text())
    assert acc["overall_accuracy"] > 0.95 and sum(map(sum, acc["confusion_matrix"])) == 100
    assert "Overall accuracy" in capsys.readouterr().out
    # too few training pixels for a class: exit 2 with a clear line
    train[5:12, 25:32] = 0
    train[5, 25] = 2
    write_geotiff(tmp_path / "train2.tif", train, grid, nodata=None)
    assert _cli(["classify", str(tmp_path / "a.tif"), str(tmp_path / "b.tif"), "--training",
                 str(tmp_path / "train2.tif"), "--out", str(tmp_path / "c2.tif"), "--no-progress"]) == 2
    assert "class 2 has 1 training pixel" in capsys.readouterr().err
    assert not (tmp_path / "c2.tif").exists()


def test_check_points_in_another_crs_are_reprojected():
    from pyproj import CRS, Transformer

    from lidarcal.classify import to_grid_crs

    grid = GridSpec(500000.0, 5450000.0, 1.0, 10, 10, CRS.from_epsg(32610).to_wkt())
    lon, lat = Transformer.from_crs(32610, 4326, always_xy=True).transform(500005.5, 5450004.5)
    xy = to_grid_crs(np.array([[lon, lat]]), CRS.from_epsg(4326).to_wkt(), grid)
    np.testing.assert_allclose(xy, [[500005.5, 5450004.5]], atol=1e-3)
    assert to_grid_crs(xy, None, grid) is xy


def _cli(argv):
    """Run the real ``lidarcal`` command line (one clear line and exit 2 on a LidarcalError)."""
    from lidarcal.cli import main

    return main(argv)
