"""The QGIS plugin in real QGIS 3.22, headless: loading, provider, every algorithm on the small
simulated mission (outputs checked for content), styles, errors, cancellation, the workflow
dialog (screenshots to tests/.screenshots/, or docs/screenshots/ with LIDARCAL_UPDATE_SCREENSHOTS=1) and the built zip installed into a fresh profile."""
import configparser
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))

import qgis_harness  # noqa: E402

# Screenshots go to tests/.screenshots (git-ignored) so a test run leaves the tree clean;
# LIDARCAL_UPDATE_SCREENSHOTS=1 writes the README's copies in docs/screenshots instead.
SHOTS = REPO / "docs" / "screenshots" if os.environ.get("LIDARCAL_UPDATE_SCREENSHOTS") else REPO / "tests" / ".screenshots"
SHOTS.mkdir(parents=True, exist_ok=True)
EXPECTED = {"simulate", "rebuild_trajectory", "calibrate", "apply", "quality", "correct_intensity", "tpu", "dsm", "intensity",
            "classify", "accuracy", "install_dependencies"}


@pytest.fixture(scope="session")
def qgis_app():
    return qgis_harness.start_qgis()


@pytest.fixture(scope="session")
def plugin(qgis_app):
    import qgis_plugin
    iface = qgis_harness.StubIface()
    plug = qgis_plugin.classFactory(iface)
    plug.initGui()
    yield plug, iface
    plug.unload()


def run(alg, params, context=None, feedback=None):
    import processing
    return processing.run("lidarcal:" + alg, params, context=context, feedback=feedback)


def engine_has(module, attr):
    import importlib
    try:
        return hasattr(importlib.import_module("lidarcal." + module), attr)
    except ImportError:
        return False


def needs(module, attr):
    return pytest.mark.skipif(not engine_has(module, attr), reason="engine lidarcal.%s.%s not there yet" % (module, attr))


# -- loading ------------------------------------------------------------------------------------
def test_metadata_has_the_required_fields():
    cp = configparser.ConfigParser(interpolation=None)
    cp.read(REPO / "metadata.txt", encoding="utf-8")
    g = cp["general"]
    for key in ("name", "qgisMinimumVersion", "description", "about", "version", "author", "email",
                "repository", "tracker", "icon"):
        assert g.get(key, "").strip(), key
    assert g["qgisMinimumVersion"] == "3.22"
    assert g["hasProcessingProvider"] == "yes"
    assert (REPO / "qgis_plugin" / g["icon"]).is_file()
    import lidarcal
    assert g["version"] == lidarcal.__version__


def test_plugin_loads_and_registers_every_algorithm(plugin):
    from qgis.core import QgsApplication
    plug, iface = plugin
    assert iface.menus and iface.menus[0][0] == "&LiDAR calibration"
    assert iface.toolbar == [plug.action]
    prov = QgsApplication.processingRegistry().providerById("lidarcal")
    assert prov is not None
    ids = {a.name() for a in prov.algorithms()}
    assert ids == EXPECTED
    groups = {a.groupId() for a in prov.algorithms()}
    assert len(groups) >= 4
    for alg in prov.algorithms():
        assert len(alg.shortHelpString()) > 80, alg.id()
        assert alg.displayName() and alg.group()
        for p in alg.parameterDefinitions():
            assert p.description(), (alg.id(), p.name())


def test_unload_removes_provider_and_menu_and_reload_works(plugin):
    from qgis.core import QgsApplication
    plug, iface = plugin
    reg = QgsApplication.processingRegistry()
    plug.unload()
    assert reg.providerById("lidarcal") is None and not iface.menus and not iface.toolbar
    plug.initGui()  # what "reload plugin" does
    assert reg.providerById("lidarcal") is not None and len(iface.menus) == 1
    assert len(reg.providerById("lidarcal").algorithms()) == len(EXPECTED)


def test_reports_are_html_outputs_and_inputs_are_typed(plugin):
    from qgis.core import QgsApplication
    prov = QgsApplication.processingRegistry().providerById("lidarcal")
    kinds = {}
    for alg in prov.algorithms():
        for out in alg.outputDefinitions():
            kinds[(alg.name(), out.name())] = out.type()
        for p in alg.parameterDefinitions():
            kinds[(alg.name(), "param:" + p.name())] = p.type()
    for key in (("calibrate", "REPORT"), ("quality", "OUTPUT"), ("accuracy", "OUTPUT"), ("tpu", "REPORT"),
                ("correct_intensity", "REPORT"), ("classify", "REPORT")):
        assert kinds[key] == "outputHtml", key
    assert kinds[("dsm", "OUTPUT")] == "outputRaster" and kinds[("classify", "OUTPUT")] == "outputRaster"
    assert kinds[("calibrate", "param:STRIPS")] == "multilayer"
    assert kinds[("calibrate", "param:TRAJECTORY")] == "file" and kinds[("calibrate", "param:CONTROL")] == "file"
    assert kinds[("classify", "param:TRAINING")] == "source" and kinds[("classify", "param:RASTERS")] == "multilayer"
    assert kinds[("accuracy", "param:CLASSIFICATION")] == "raster"
    traj = prov.algorithm("calibrate").parameterDefinition("TRAJECTORY")
    assert "*.out" in traj.fileFilter() and "*.csv" in traj.fileFilter()


def test_every_algorithm_dialog_builds_in_the_processing_gui(plugin):
    """QGIS's own Processing dialog builds a widget for every parameter (help panel included)."""
    from qgis.core import QgsApplication
    from processing.gui.AlgorithmDialog import AlgorithmDialog
    SHOTS.mkdir(parents=True, exist_ok=True)
    for alg in QgsApplication.processingRegistry().providerById("lidarcal").algorithms():
        dlg = AlgorithmDialog(alg.create())
        panel = dlg.mainWidget()
        for p in alg.parameterDefinitions():
            assert panel.wrappers.get(p.name()) is not None, (alg.id(), p.name())
        if alg.name() == "calibrate":
            dlg.resize(900, 700)
            assert dlg.grab().save(str(SHOTS / "processing-calibrate.png"))
        dlg.close()


def test_calibrate_parameter_choice_defaults_to_the_engine(plugin):
    from qgis.core import QgsApplication, QgsProcessingContext
    alg = QgsApplication.processingRegistry().createAlgorithmById("lidarcal:calibrate")
    ctx = QgsProcessingContext()
    assert alg.solve_list({}, ctx) is None and alg.solve_list({"PARAMS": None}, ctx) is None
    assert alg.solve_list({"PARAMS": []}, ctx) is None
    assert alg.solve_list({"PARAMS": [0, 3]}, ctx) == ["dX", "dw"]


def test_calibrate_gnss_ins_error_model_matches_the_engine_defaults(plugin):
    """The advanced GNSS/INS parameters default to the engine's trajectory error model and
    reach it in engine units (degrees for the attitude)."""
    import pytest
    from qgis.core import QgsApplication, QgsProcessingContext, QgsProcessingParameterDefinition

    from lidarcal.calibration import DEFAULTS
    from qgis_plugin.algorithms.calibrate import GNSS_INS, gnss_ins_options

    alg = QgsApplication.processingRegistry().createAlgorithmById("lidarcal:calibrate")
    ctx = QgsProcessingContext()
    defaults = {k: alg.parameterDefinition(k).defaultValue() for k, *_ in GNSS_INS}
    for k, *_ in GNSS_INS:
        assert alg.parameterDefinition(k).flags() & QgsProcessingParameterDefinition.FlagAdvanced
    opts = gnss_ins_options(alg, defaults, ctx)
    assert opts["position_sigma_m"] == pytest.approx(DEFAULTS["position_sigma_m"])
    assert opts["attitude_sigma_deg"] == pytest.approx(DEFAULTS["attitude_sigma_deg"])
    assert opts["position_tau_s"] == DEFAULTS["position_tau_s"]
    assert opts["attitude_tau_s"] == DEFAULTS["attitude_tau_s"]
    opts = gnss_ins_options(alg, dict(defaults, INS_SIGMA_RP=5.4, GNSS_SIGMA_V=0.05), ctx)
    assert opts["attitude_sigma_deg"][0] == pytest.approx(0.0015) and opts["position_sigma_m"][2] == 0.05
    # the error model choice and the strip adjustment: the engine's defaults unless asked
    from qgis_plugin.algorithms.calibrate import ERROR_MODELS, model_options

    for k in ("ERROR_MODEL", "STRIP_ADJUSTMENT"):
        assert alg.parameterDefinition(k).flags() & QgsProcessingParameterDefinition.FlagAdvanced
    assert model_options(alg, {}, ctx) == {"error_model": DEFAULTS["error_model"]}
    assert DEFAULTS["strip_adjustment_seconds"] == 0
    assert model_options(alg, {"ERROR_MODEL": ERROR_MODELS.index("estimate"), "STRIP_ADJUSTMENT": True},
                         ctx) == {"error_model": "estimate", "strip_adjustment_seconds": 1.0}


def test_menu_action_opens_the_workflow_dialog(plugin):
    plug, _iface = plugin
    plug.action.trigger()
    assert plug.dialog is not None and plug.dialog.isVisible()
    assert plug.dialog.pages.count() == 6


def test_missing_package_names_the_installer_and_a_command(plugin, monkeypatch, tmp_path):
    from qgis.core import QgsProcessingException
    from qgis_plugin import deps
    msg = deps.missing_message(["laspy", "lazrs"])
    assert "'Install missing packages'" in msg and "lidarcal > Setup > Install missing packages" in msg
    cmd = '%s -m pip install --no-deps --only-binary=:all: --target "%s" laspy==2.5.4 lazrs==0.6.2' % (
        deps.platform_python_hint(), deps.packages_dir())
    assert cmd in msg and "--user" not in msg
    assert deps.packages_dir().endswith(os.path.join("python", "lidarcal-packages"))
    # QGIS's own packages are named, never pip-installed
    msg = deps.missing_message(["numpy", "laspy"])
    assert "sudo apt install python3-numpy" in msg and "never installs it" in msg
    assert "pip install" in msg and "numpy==" not in msg
    real = deps.missing
    monkeypatch.setattr(deps, "missing", lambda names: ["laspy"] if "laspy" in names else real(names))
    with pytest.raises(QgsProcessingException, match=r"Install missing packages.*--no-deps"):
        run("dsm", {"STRIPS": [str(tmp_path / "x.laz")], "OUTPUT": str(tmp_path / "d.tif")})


def test_install_command_per_platform(monkeypatch, tmp_path):
    """Windows: `python` in the OSGeo4W Shell; macOS: the bundle's python3; Linux: /usr/bin/python3
    (or <prefix>/bin/python3 for a QGIS built on another Python, e.g. conda)."""
    from qgis_plugin import deps
    monkeypatch.setattr(deps.sys, "prefix", "/usr")
    assert deps.install_command("T").startswith('/usr/bin/python3 -m pip install --no-deps')
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "python3").write_text("")
    monkeypatch.setattr(deps.sys, "prefix", str(tmp_path))
    assert deps.install_command("T").startswith(str(tmp_path / "bin" / "python3") + " -m pip install")
    monkeypatch.setattr(deps.sys, "executable", str(tmp_path / "QGIS"))  # QGIS.app/Contents/MacOS/QGIS
    monkeypatch.setattr(deps.sys, "platform", "darwin")
    assert deps.install_command("T").startswith(str(tmp_path / "bin" / "python3") + " -m pip install "
                                                "--no-deps --only-binary=:all: --target \"T\" laspy==")
    monkeypatch.setattr(deps.sys, "executable", "/nowhere/QGIS")
    assert deps.install_command("T").startswith("/Applications/QGIS.app/Contents/MacOS/bin/python3 -m pip")
    monkeypatch.setattr(deps.os, "name", "nt")
    assert deps.install_command("T").startswith("python -m pip install --no-deps")
    assert "OSGeo4W Shell" in deps.missing_message(["lazrs"])


def test_real_python_is_found_and_pip_failures_are_explained(tmp_path):
    from qgis_plugin import deps
    py = deps.find_python()
    out = subprocess.run([py, "-c", "import sys; print(sys.version)"], capture_output=True, text=True)
    assert out.stdout.strip() == sys.version  # the interpreter QGIS embeds, same build
    assert "no pip" in deps.explain_pip_failure(1, "/usr/bin/python3: No module named pip", "T")
    net = deps.explain_pip_failure(1, "ERROR: Could not find a version that satisfies the requirement laspy==2.5.4\n"
                                      "ERROR: No matching distribution found for laspy==2.5.4", "T")
    assert "no network" in net and "Folder of downloaded wheels" in net
    # no network, no cache: pip fails, the message says so and the old folder stays as it was
    target = tmp_path / "python" / "lidarcal-packages"
    target.mkdir(parents=True)
    (target / "keep.txt").write_text("old")
    env = {"PIP_INDEX_URL": "http://127.0.0.1:9/simple", "PIP_RETRIES": "0", "PIP_TIMEOUT": "2",
           "PIP_NO_CACHE_DIR": "1"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        with pytest.raises(deps.DependencyError, match="no network"):
            deps.install(target=str(target), python=py, timeout=120)
    finally:
        for k, v in saved.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    assert sorted(os.listdir(target.parent)) == ["lidarcal-packages"] and (target / "keep.txt").read_text() == "old"


@pytest.mark.parametrize("system", ["windows", "macos", "linux"])
def test_find_python_per_platform(system, tmp_path, monkeypatch):
    """sys.executable is the QGIS program; the real interpreter is found where each installer puts
    it (OSGeo4W: python3.exe/python.exe under sys.prefix; macOS: QGIS.app/Contents/MacOS/bin/python3;
    Linux: <prefix>/bin/python3.X), and one of another Python version is skipped."""
    from qgis_plugin import deps
    real = os.path.realpath("/usr/bin/python3")
    ver = "%d.%d" % sys.version_info[:2]

    def link(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(real, path)
        return str(path)

    def other_version(path):  # answers like another Python would
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("#!/bin/sh\necho '3.9.18 (main, Jan 1 2024)'\n")
        path.chmod(0o755)
        return str(path)

    if system == "windows":
        prefix = tmp_path / "OSGeo4W" / "apps" / "Python39"
        other_version(prefix / "python3.exe")
        want = link(prefix / "python.exe")
        monkeypatch.setattr(deps.os, "name", "nt")
        exe = tmp_path / "OSGeo4W" / "bin" / "qgis-ltr-bin.exe"
    elif system == "macos":
        macos = tmp_path / "QGIS.app" / "Contents" / "MacOS"
        want = link(macos / "bin" / "python3")
        prefix = tmp_path / "QGIS.app" / "Contents" / "Frameworks"
        monkeypatch.setattr(deps.sys, "platform", "darwin")
        exe = macos / "QGIS"
    else:
        prefix = tmp_path / "usr"
        other_version(prefix / "bin" / ("python" + ver))
        want = link(prefix / "bin" / "python3")
        exe = prefix / "bin" / "qgis.bin"
    exe.parent.mkdir(parents=True, exist_ok=True)
    exe.write_text("")
    for name in ("prefix", "exec_prefix", "base_prefix"):
        monkeypatch.setattr(deps.sys, name, str(prefix))
    monkeypatch.setattr(deps.sys, "executable", str(exe))
    assert deps.find_python() == want


def test_installer_cancel_and_pip_errors_leave_the_folder_as_it_was(tmp_path, monkeypatch):
    """Cancel stops pip at its next output line; pip's own error (an unknown version) is reported
    with pip's last ERROR line; neither touches the existing folder nor leaves a temporary one."""
    from qgis_plugin import deps
    py = deps.find_python()
    target = tmp_path / "python" / "lidarcal-packages"
    target.mkdir(parents=True)
    (target / "keep.txt").write_text("old")
    for k, v in {"PIP_INDEX_URL": "http://127.0.0.1:9/simple", "PIP_RETRIES": "0", "PIP_TIMEOUT": "2",
                 "PIP_NO_CACHE_DIR": "1"}.items():
        monkeypatch.setenv(k, v)
    seen = []
    with pytest.raises(deps.DependencyError, match="cancelled by the user; nothing was changed"):
        deps.install(target=str(target), python=py, cancel=lambda: True, log=seen.append)
    assert seen  # pip had started
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    monkeypatch.setenv("PIP_NO_INDEX", "1")
    with pytest.raises(deps.DependencyError, match="holds no wheel of laspy==2.5.4 / lazrs==0.6.2"):
        deps.install(target=str(target), python=py, find_links=str(wheels))
    assert sorted(os.listdir(target.parent)) == ["lidarcal-packages"] and (target / "keep.txt").read_text() == "old"


def test_every_output_file_is_written_through_base_write_output():
    """One place for output checks: algorithms call writers (save, write_las, ...) only inside
    ``self.write_output(path, writer, ...)`` (algorithms/base.py)."""
    import ast
    writers = {"save", "save_png", "write_las", "write", "write_class_raster", "write_corrected_strip", "tpu_file"}
    bad = []
    for path in sorted((REPO / "qgis_plugin" / "algorithms").glob("*.py")):
        tree = ast.parse(path.read_text())
        parents = {c: n for n in ast.walk(tree) for c in ast.iter_child_nodes(n)}
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            name = getattr(node.func, "attr", getattr(node.func, "id", None))
            if name in writers:
                inside, up = False, parents.get(node)
                while up is not None and not inside:  # an argument of write_output, or write_output itself
                    inside = ((isinstance(up, ast.Call) and getattr(up.func, "attr", None) == "write_output") or
                              (isinstance(up, ast.FunctionDef) and up.name == "write_output"))
                    up = parents.get(up)
                if not inside:
                    bad.append("%s:%d %s" % (path.name, node.lineno, name))
            elif isinstance(node.func, ast.Attribute) and node.func.attr == "write_output":
                for arg in node.args[1:2]:  # the writer passed by reference
                    if isinstance(arg, ast.Attribute) and arg.attr not in writers:
                        bad.append("%s:%d unknown writer %s" % (path.name, node.lineno, arg.attr))
    assert not bad, bad


def test_warnings_use_push_warning_not_report_error():
    from qgis.core import QgsProcessingFeedback
    from qgis_plugin.algorithms import base
    seen = []

    class FB(QgsProcessingFeedback):
        def pushWarning(self, m):  # noqa: N802
            seen.append(("warning", m))

        def reportError(self, m, fatalError=False):  # noqa: N802
            seen.append(("error", m))

    base.warn(FB(), "dY/dw correlated")
    assert seen == [("warning", "dY/dw correlated")]
    src = "".join(p.read_text() for p in (REPO / "qgis_plugin" / "algorithms").glob("*.py"))
    assert "reportError(" not in src


# -- synthetic data (known answers, no simulator needed) ------------------------------------------
@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """Two classes on a 60 m square: a 10 m high block with low intensity, ground with high."""
    from lidarcal.io.las import new_las
    d = tmp_path_factory.mktemp("synthetic")
    rng = np.random.default_rng(7)
    xy = rng.uniform(0, 60, (30000, 2))
    cls = np.where(xy[:, 0] < 30, 1, 2)
    z = np.where(cls == 1, 10.0, 0.0) + rng.normal(0, 0.05, len(xy))
    inten = (np.where(cls == 1, 60.0, 220.0) + rng.normal(0, 6, len(xy))).clip(0).astype(np.uint16)
    xyz = np.c_[xy + [500000.0, 5400000.0], z]
    path = d / "synthetic.laz"
    new_las(path, xyz, {"intensity": inten, "classification": cls.astype(np.uint8)},
            crs="EPSG:32610", gps_time=np.arange(len(xy)) * 1e-4)
    from lidarcal.io.las import read_las
    xyz = read_las(path).xyz  # the stored (1 mm quantised) coordinates
    return {"dir": d, "las": str(path), "xyz": xyz, "intensity": inten.astype(float), "cls": cls}


def reference_max(xyz, values, grid_path, how="max"):
    """Per-cell max (or mean) by the writers.gdal grid rule, computed independently with numpy."""
    from osgeo import gdal
    ds = gdal.Open(str(grid_path))
    x0, res, _, ytop, _, _ = ds.GetGeoTransform()
    w, h = ds.RasterXSize, ds.RasterYSize
    col = np.floor((xyz[:, 0] - x0) / res).astype(int)
    row = (h - 1) - np.floor((xyz[:, 1] - (ytop - h * res)) / res).astype(int)
    flat = row * w + col
    if how == "max":
        out = np.full(w * h, -np.inf)
        np.maximum.at(out, flat, values)
        out[~np.isfinite(out)] = np.nan
    else:
        s = np.bincount(flat, weights=values, minlength=w * h)
        c = np.bincount(flat, minlength=w * h)
        out = np.where(c > 0, s / np.maximum(c, 1), np.nan)
    return out.reshape(h, w)


def test_dsm_is_the_highest_return_per_cell_and_styled(plugin, synthetic, tmp_path):
    from qgis.core import (QgsProcessingContext, QgsProcessingFeedback, QgsProject, QgsRasterLayer,
                           QgsSingleBandPseudoColorRenderer)
    from lidarcal.raster import read_geotiff
    ctx = QgsProcessingContext()
    ctx.setProject(QgsProject.instance())
    out = tmp_path / "dsm.tif"
    res = run("dsm", {"STRIPS": [synthetic["las"]], "CELL": 2.0, "WINDOW": 0, "OUTPUT": str(out)}, ctx,
              QgsProcessingFeedback())
    a, grid = read_geotiff(out)
    ref = reference_max(synthetic["xyz"], synthetic["xyz"][:, 2], out)
    assert np.array_equal(np.isfinite(a), np.isfinite(ref))
    assert np.nanmax(np.abs(a - ref)) < 1e-3  # LAS scale 1 mm, float32 raster
    assert res["VALID_CELLS"] == int(np.isfinite(ref).sum())
    # Processing will load it with the terrain ramp
    details = ctx.layersToLoadOnCompletion()
    assert str(out) in details and details[str(out)].postProcessor() is not None
    layer = QgsRasterLayer(str(out), "dsm")
    details[str(out)].postProcessor().postProcessLayer(layer, ctx, QgsProcessingFeedback())
    assert isinstance(layer.renderer(), QgsSingleBandPseudoColorRenderer)
    items = layer.renderer().shader().rasterShaderFunction().colorRampItemList()
    assert len(items) >= 3 and items[0].value < items[-1].value


def test_intensity_raster_is_the_mean_per_cell_in_greyscale(plugin, synthetic, tmp_path):
    from qgis.core import QgsRasterLayer, QgsSingleBandGrayRenderer
    from lidarcal.raster import read_geotiff
    from qgis_plugin.styles import style_intensity
    out = tmp_path / "int.tif"
    run("intensity", {"STRIPS": [synthetic["las"]], "CELL": 2.0, "WINDOW": 0, "OUTPUT": str(out)})
    a, _ = read_geotiff(out)
    ref = reference_max(synthetic["xyz"], synthetic["intensity"], out, how="mean")
    assert np.nanmax(np.abs(a - ref)) < 1e-2
    layer = QgsRasterLayer(str(out), "int")
    style_intensity(layer)
    r = layer.renderer()
    assert isinstance(r, QgsSingleBandGrayRenderer)
    ce = r.contrastEnhancement()
    assert 40 < ce.minimumValue() < ce.maximumValue() < 260


def _label_raster(path, grid_like, values):
    from lidarcal.raster import read_geotiff, write_geotiff
    _, grid = read_geotiff(grid_like)
    write_geotiff(path, values.astype(float), grid, nodata=None, dtype="uint8")
    return str(path)


def test_classification_and_accuracy_on_a_known_scene(plugin, synthetic, tmp_path):
    from qgis.core import QgsPalettedRasterRenderer, QgsRasterLayer
    from lidarcal.raster import read_geotiff
    from qgis_plugin.styles import style_classes
    dsm, inten = tmp_path / "dsm.tif", tmp_path / "int.tif"
    run("dsm", {"STRIPS": [synthetic["las"]], "CELL": 2.0, "OUTPUT": str(dsm)})
    run("intensity", {"STRIPS": [synthetic["las"]], "CELL": 2.0, "OUTPUT": str(inten)})
    a, grid = read_geotiff(dsm)
    cx = grid.origin_x + (np.arange(grid.width) + 0.5) * grid.resolution - 500000.0
    truth = np.broadcast_to(np.where(cx < 30, 1, 2), a.shape).copy()
    truth[:, np.abs(cx - 30) < 2] = 0  # mixed cells on the edge: no label
    train = truth.copy()
    train[:, 4:-4] = 0  # train on a strip at each side only
    tr_path = _label_raster(tmp_path / "train.tif", dsm, train)
    ref_path = _label_raster(tmp_path / "ref.tif", dsm, truth)
    out = tmp_path / "classes.tif"
    res = run("classify", {"RASTERS": [str(dsm), str(inten)], "TRAINING_RASTER": tr_path, "OUTPUT": str(out),
                           "REPORT": str(tmp_path / "sig.html")})
    assert res["N_CLASSES"] == 2
    got, _ = read_geotiff(out)
    lab = truth > 0
    assert np.mean(got[lab] == truth[lab]) > 0.99
    assert "training pixels" in (tmp_path / "sig.html").read_text()
    layer = QgsRasterLayer(str(out), "classes")
    style_classes(layer)
    assert isinstance(layer.renderer(), QgsPalettedRasterRenderer)
    assert {c.value for c in layer.renderer().classes()} == {1, 2}  # only the codes present
    # accuracy against the reference raster: compare with the counts done here
    acc = run("accuracy", {"CLASSIFICATION": str(out), "REFERENCE_RASTER": ref_path, "OUTPUT": str(tmp_path / "acc.html")})
    oa = float(np.mean(got[lab] == truth[lab]))
    assert acc["OVERALL_ACCURACY"] == pytest.approx(oa)
    html = (tmp_path / "acc.html").read_text()
    assert "Confusion matrix" in html and "Kappa" in html
    # a deliberately wrong reference (classes swapped) gives kappa -1
    swapped = np.where(truth == 1, 2, np.where(truth == 2, 1, 0))
    bad = run("accuracy", {"CLASSIFICATION": str(out), "REFERENCE_RASTER": _label_raster(tmp_path / "sw.tif", dsm, swapped),
                           "OUTPUT": str(tmp_path / "acc2.html")})
    assert bad["OVERALL_ACCURACY"] == pytest.approx(1 - oa)
    assert bad["KAPPA"] < -0.95


def test_accuracy_from_check_points_in_a_vector(plugin, synthetic, tmp_path):
    from osgeo import ogr, osr
    out = tmp_path / "classes.tif"
    dsm = tmp_path / "dsm.tif"
    run("dsm", {"STRIPS": [synthetic["las"]], "CELL": 2.0, "OUTPUT": str(dsm)})
    # classification = truth by construction (x < 30 -> 1)
    from lidarcal.raster import read_geotiff
    from lidarcal.classify import write_class_raster
    a, grid = read_geotiff(dsm)
    cx = grid.origin_x + (np.arange(grid.width) + 0.5) * grid.resolution - 500000.0
    write_class_raster(out, np.broadcast_to(np.where(cx < 30, 1, 2), a.shape).copy(), grid)
    gpkg = str(tmp_path / "check.gpkg")
    drv = ogr.GetDriverByName("GPKG")
    ds = drv.CreateDataSource(gpkg)
    srs = osr.SpatialReference()
    srs.ImportFromEPSG(32610)
    lyr = ds.CreateLayer("check", srs, ogr.wkbPoint)
    lyr.CreateField(ogr.FieldDefn("class", ogr.OFTInteger))
    pts = [(10, 10, 1), (20, 50, 1), (45, 15, 2), (50, 40, 2), (5, 30, 2)]  # the last one is wrong
    for x, y, c in pts:
        f = ogr.Feature(lyr.GetLayerDefn())
        f.SetField("class", c)
        g = ogr.Geometry(ogr.wkbPoint)
        g.AddPoint_2D(500000.0 + x, 5400000.0 + y)
        f.SetGeometry(g)
        lyr.CreateFeature(f)
    ds = None
    res = run("accuracy", {"CLASSIFICATION": str(out), "REFERENCE": gpkg, "CLASS_FIELD": "class",
                           "OUTPUT": str(tmp_path / "acc.html")})
    assert res["OVERALL_ACCURACY"] == pytest.approx(4 / 5)
    # kappa of [[2,1],[0,2]] (rows classification): p0 = .8, pc = (2/5*3/5 + 3/5*2/5) = .48
    assert res["KAPPA"] == pytest.approx((0.8 - 0.48) / (1 - 0.48))


def test_bad_inputs_raise_clear_processing_errors(plugin, synthetic, tmp_path):
    from qgis.core import QgsProcessingException
    txt = tmp_path / "points.txt"
    txt.write_text("not a point cloud")
    with pytest.raises(QgsProcessingException, match="not a .las or .laz"):
        run("dsm", {"STRIPS": [str(txt)], "OUTPUT": str(tmp_path / "d.tif")})
    with pytest.raises(QgsProcessingException, match="does not exist"):
        run("dsm", {"STRIPS": [str(tmp_path / "missing.laz")], "OUTPUT": str(tmp_path / "d.tif")})
    with pytest.raises(QgsProcessingException, match="trajectory file .* does not exist"):
        run("tpu", {"STRIPS": [synthetic["las"]], "TRAJECTORY": str(tmp_path / "none.out"),
                    "OUTPUT": str(tmp_path / "tpu")})
    with pytest.raises(QgsProcessingException, match="unknown bias name"):
        run("simulate", {"BIASES": "dQ=1", "OUTPUT": str(tmp_path / "sim")})
    with pytest.raises(QgsProcessingException, match="no rasters to classify"):
        run("classify", {"RASTERS": [], "OUTPUT": str(tmp_path / "c.tif")})
    run("dsm", {"STRIPS": [synthetic["las"]], "CELL": 4.0, "OUTPUT": str(tmp_path / "dsm.tif")})
    with pytest.raises(QgsProcessingException, match="no training data"):
        run("classify", {"RASTERS": [str(tmp_path / "dsm.tif")], "OUTPUT": str(tmp_path / "c.tif")})
    # an engine error (corrupt LAS) keeps the engine's message
    bad = tmp_path / "corrupt.laz"
    bad.write_bytes(b"LASF" + b"\0" * 50)
    with pytest.raises(QgsProcessingException) as exc:
        run("dsm", {"STRIPS": [str(bad)], "OUTPUT": str(tmp_path / "d2.tif")})
    assert "corrupt.laz" in str(exc.value) and "Traceback" not in str(exc.value)
    assert not (tmp_path / "d2.tif").exists()


def test_cancel_inside_the_strip_loop(plugin, small_mission, tmp_path):
    """Cancelling while the second strip is processed stops, and no strip is written (the outputs
    of a run are renamed together at its end: docs/inputs-outputs.md)."""
    from qgis.core import QgsProcessingException, QgsProcessingFeedback
    fb = QgsProcessingFeedback()
    fb.progressChanged.connect(lambda v: fb.cancel() if v > 30 else None)
    with pytest.raises(QgsProcessingException, match="cancel"):
        run("correct_intensity", {"STRIPS": [str(p) for p in small_mission.strip_paths],
                                  "TRAJECTORY": str(small_mission.sbet_path), "OUTPUT": str(tmp_path / "ic")},
            feedback=fb)
    written = list((tmp_path / "ic").glob("*.laz"))
    assert written == []
    assert not list((tmp_path / "ic").glob(".*part*"))  # no half-written file left


def test_cancel_is_honoured_and_leaves_no_output(plugin, synthetic, tmp_path):
    from qgis.core import QgsProcessingException, QgsProcessingFeedback
    fb = QgsProcessingFeedback()
    fb.cancel()
    with pytest.raises(QgsProcessingException, match="cancel"):
        run("dsm", {"STRIPS": [synthetic["las"]], "OUTPUT": str(tmp_path / "d.tif")}, feedback=fb)
    assert not (tmp_path / "d.tif").exists()


# -- the small simulated mission ---------------------------------------------------------------
def laz_xyz(path):
    from lidarcal.io.las import read_las
    return read_las(path)


def test_simulate_algorithm_writes_a_mission_with_the_asked_biases(plugin, small_mission, tmp_path):
    from osgeo import ogr
    from lidarcal.simulate import Mission
    res = run("simulate", {"PRESET": 0, "SEED": 1, "BIASES": "dX=0.1, dw=20", "OUTPUT": str(tmp_path / "m")})
    m = Mission.load(res["OUTPUT"])
    assert res["N_STRIPS"] == len(m.strip_paths) == len(small_mission.strip_paths)
    assert m.biases["dX"] == pytest.approx(0.1)
    assert m.biases["dw"] == pytest.approx(20 * np.pi / 180 / 3600)
    for k in ("dY", "dZ", "dphi", "dk", "dr", "dS"):  # the others keep the preset's values
        assert m.biases[k] == pytest.approx(small_mission.biases[k])
    assert res["TRAJECTORY"] == str(m.sbet_path) and os.path.isfile(res["CONTROL"])
    coords = {}
    for key in ("TRAINING", "CHECK"):
        ds = ogr.Open(res[key])  # keep the data source alive while reading its layer
        lyr = ds.GetLayer(0)
        feats = [(f.GetField("class"), f.GetGeometryRef().GetX(), f.GetGeometryRef().GetY()) for f in lyr]
        assert {c for c, _, _ in feats} == {2, 3, 5, 6}  # soil, grass, tree, built-up
        coords[key] = {(round(x, 3), round(y, 3)) for _, x, y in feats}
    assert not coords["TRAINING"] & coords["CHECK"]


def test_apply_with_the_true_biases_recovers_the_truth(plugin, small_mission, tmp_path):
    """Simulator truth: X_true = X_stored - A delta_true + noise (Habib Eq. 7, 13)."""
    from lidarcal.biasmodel import PARAM_NAMES
    from lidarcal.calibration import CalibrationResult
    cal = CalibrationResult(delta=small_mission.delta, covariance=np.zeros((8, 8)),
                            status={n: "estimated" for n in PARAM_NAMES})
    cal.save(tmp_path / "true.json")
    strip = str(small_mission.strip_paths[0])
    before = os.path.getmtime(strip)
    res = run("apply", {"STRIPS": [strip], "TRAJECTORY": str(small_mission.sbet_path),
                        "CALIBRATION": str(tmp_path / "true.json"), "WRITE_CORRECTION": True,
                        "OUTPUT": str(tmp_path / "out")})
    assert os.path.getmtime(strip) == before  # input untouched
    raw, fixed = laz_xyz(strip), laz_xyz(res["STRIPS_OUT"][0])
    truth = small_mission.truth()[0]["xyz"]
    assert fixed.n == raw.n
    err_raw = np.sqrt(np.mean(np.sum((raw.xyz - truth) ** 2, axis=1)))
    err_fixed = np.sqrt(np.mean(np.sum((fixed.xyz - truth) ** 2, axis=1)))
    assert err_fixed < 0.5 * err_raw, (err_raw, err_fixed)
    corr = np.c_[fixed.dims["CalibDX"], fixed.dims["CalibDY"], fixed.dims["CalibDZ"]]
    assert np.abs(raw.xyz - corr - fixed.xyz).max() < 2e-3  # 1 mm LAS quantisation on each side
    assert res["MAX_CORRECTION"] == pytest.approx(np.abs(corr).max(), rel=1e-3)


def test_tpu_with_range_noise_only_is_the_range_sigma(plugin, small_mission, tmp_path):
    """Closed form: with only sigma_range, the covariance is sigma_r^2 u u^T (|u| = 1)."""
    from qgis_plugin.algorithms.tpu import SIGMAS
    params = {name: 0.0 for name, *_ in SIGMAS}
    params.update({"RANGE": 0.05, "STRIPS": [str(small_mission.strip_paths[1])],
                   "TRAJECTORY": str(small_mission.sbet_path), "OUTPUT": str(tmp_path / "tpu"),
                   "REPORT": str(tmp_path / "tpu.html")})
    res = run("tpu", params)
    s = laz_xyz(res["STRIPS_OUT"][0])
    total = np.sqrt(s.dims["TpuStdX"].astype(float) ** 2 + s.dims["TpuStdY"] ** 2 + s.dims["TpuStdZ"] ** 2)
    assert np.allclose(total, 0.05, rtol=1e-3)
    assert 0.04 < res["MEDIAN_STD_Z"] <= 0.05  # near nadir most of the range error is vertical
    html = (tmp_path / "tpu.html").read_text()
    assert "strip2" in html and "Per-strip TPU" in html


def test_tpu_default_sigmas(plugin, small_mission, tmp_path):
    res = run("tpu", {"STRIPS": [str(small_mission.strip_paths[0])], "TRAJECTORY": str(small_mission.sbet_path),
                      "OUTPUT": str(tmp_path / "tpu")})
    s = laz_xyz(res["STRIPS_OUT"][0])
    sz = s.dims["TpuStdZ"].astype(float)
    # vertical sigma at least the GNSS vertical sigma (0.03 m), horizontal grows with the range
    assert sz.min() >= 0.03 - 1e-6 and res["MEDIAN_STD_H"] > 0.02
    assert res["MEDIAN_STD_Z"] == pytest.approx(np.median(sz), rel=1e-3)


def test_dask_scheduler_parameter_gives_the_local_files(plugin, small_mission, tmp_path):
    """The advanced DASK parameter of apply, correct_intensity, tpu and dsm, through the
    Processing registry: with the address of a running scheduler (a LocalCluster of 2 worker
    processes) the files are those of the run without it, byte for byte (the DSM: every cell),
    and so are the outputs' numbers."""
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    from lidarcal.biasmodel import PARAM_NAMES
    from lidarcal.calibration import CalibrationResult
    from qgis.core import QgsApplication
    from qgis_plugin import compat
    cal = CalibrationResult(delta=small_mission.delta, covariance=np.zeros((8, 8)),
                            status={n: "estimated" for n in PARAM_NAMES})
    cal.save(tmp_path / "true.json")
    for alg in ("apply", "correct_intensity", "tpu", "dsm"):
        p = QgsApplication.processingRegistry().algorithmById("lidarcal:" + alg).parameterDefinition("DASK")
        assert p is not None and p.flags() & compat.ADVANCED
    assert QgsApplication.processingRegistry().algorithmById("lidarcal:intensity").parameterDefinition("DASK") is None
    strip = str(small_mission.strip_paths[1])
    common = {"STRIPS": [strip], "TRAJECTORY": str(small_mission.sbet_path)}
    jobs = {"apply": dict(common, CALIBRATION=str(tmp_path / "true.json"), WRITE_CORRECTION=True),
            "correct_intensity": dict(common, DIAGNOSTICS=True), "tpu": dict(common)}
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        for alg, params in jobs.items():
            local = run(alg, dict(params, OUTPUT=str(tmp_path / (alg + "_local"))))
            dask = run(alg, dict(params, OUTPUT=str(tmp_path / (alg + "_dask")), DASK=cluster.scheduler_address))
            (a,), (b,) = local["STRIPS_OUT"], dask["STRIPS_OUT"]
            assert os.path.basename(a) == os.path.basename(b)
            assert Path(a).read_bytes() == Path(b).read_bytes(), alg
            if alg == "correct_intensity":        # the diagnostic dimensions asked for, on both paths
                assert "incidence_angle" in laz_xyz(a).dims and "range_m" in laz_xyz(b).dims
            for key in ("MAX_CORRECTION", "MEDIAN_STD_Z", "MEDIAN_STD_H"):
                if key in local:
                    assert dask[key] == pytest.approx(local[key], rel=1e-9), (alg, key)
        from lidarcal.raster import read_geotiff
        strips = [str(x) for x in small_mission.strip_paths[:2]]
        dsm = {}
        for name, extra in (("local", {}), ("dask", {"DASK": cluster.scheduler_address})):
            dsm[name] = run("dsm", dict({"STRIPS": strips, "CELL": 2.0, "WINDOW": 2,
                                         "OUTPUT": str(tmp_path / ("dsm_%s.tif" % name))}, **extra))
        (a, ga), (b, gb) = read_geotiff(dsm["local"]["OUTPUT"]), read_geotiff(dsm["dask"]["OUTPUT"])
        assert ga.same_grid(gb) and np.array_equal(a, b, equal_nan=True) and np.isfinite(a).mean() > 0.5
        assert dsm["dask"]["VALID_CELLS"] == dsm["local"]["VALID_CELLS"] == int(np.isfinite(a).sum())
    with pytest.raises(Exception, match="--dask"):
        run("apply", dict(jobs["apply"], OUTPUT=str(tmp_path / "bad"), DASK="nonsense"))


# -- the workflow dialog, every step as a Processing task --------------------------------------
@pytest.fixture(scope="module")
def workflow(plugin, small_mission, tmp_path_factory):
    """Drive the dialog through data -> calibrate -> correct -> rasters -> classify -> assess.

    Each step runs as a QgsProcessingAlgRunnerTask on the task manager; a screenshot of every
    page is saved to docs/screenshots/.
    """
    from qgis.core import QgsProject
    from qgis_plugin import samples
    plug, _iface = plugin
    QgsProject.instance().clear()
    out = tmp_path_factory.mktemp("workflow")
    SHOTS.mkdir(parents=True, exist_ok=True)
    dlg = plug.show_dialog()
    finished = []
    dlg.step_finished.connect(lambda alg_id, ok: finished.append((alg_id, ok)))
    shots = {}

    def shot(index, name):
        dlg.go(index)
        qgis_harness.wait_for(lambda: False, timeout=0.2)
        path = SHOTS / ("workflow-%d-%s.png" % (index + 1, name))
        assert dlg.grab().save(str(path))
        shots[name] = path

    def step(fn):
        n = len(finished)
        task = fn()
        assert task is not None, dlg.log.toPlainText()
        assert qgis_harness.wait_for(lambda: not dlg.busy() and len(finished) > n, timeout=300), "step timed out"
        bad = [f for f in finished[n:] if not f[1]]
        assert not bad, dlg.log.toPlainText()
        assert "could not show" not in dlg.log.toPlainText(), dlg.log.toPlainText()

    dlg.out_dir.setText(str(out))
    dlg.set_strips([str(p) for p in small_mission.strip_paths])
    dlg.traj.setText(str(small_mission.sbet_path))
    dlg.control.setText(str(small_mission.control_path))
    samples.class_samples(dlg.strips(), str(out / "training.gpkg"), str(out / "check.gpkg"))
    dlg.training.setText(str(out / "training.gpkg"))
    dlg.reference.setText(str(out / "check.gpkg"))
    shot(0, "data")
    dlg.iterations.setValue(2)  # keep the test short: the engine's default is 8 / its own subsample
    dlg.max_points.setValue(10000)
    step(dlg.run_calibrate)
    shot(1, "calibrate")
    step(dlg.run_apply)
    step(dlg.run_intensity)
    dlg.pairs.setText("1-2,3-4")  # quality of one opposite and one parallel pair keeps the test short
    step(lambda: dlg.run_quality(max_points=5000))
    shot(2, "correct")
    step(lambda: dlg.run_raster("dsm"))
    step(lambda: dlg.run_raster("intensity"))
    shot(3, "rasters")
    step(dlg.run_classify)
    shot(4, "classify")
    step(dlg.run_assess)
    shot(5, "assess")
    (out / "workflow.log").write_text(dlg.log.toPlainText())  # step timings, for a person to read
    yield {"dialog": dlg, "out": out, "shots": shots, "results": dict(dlg.results), "state": dict(dlg.state),
           "mission": small_mission}
    dlg.close()


def test_dialog_offers_the_optional_triangulation_where_it_can_be_installed(plugin, monkeypatch):
    """laspy and lazrs found, pythoncdt not: the status says so and the button is enabled (the
    installer adds it); on a Python without pythoncdt wheels (< 3.10) it is not offered."""
    from qgis_plugin import deps
    from qgis_plugin.dialog import WorkflowDialog
    real = deps.missing
    monkeypatch.setattr(deps, "missing", lambda names: [n for n in names if n == "pythoncdt"] or real(names))
    dlg = WorkflowDialog(None)
    try:
        assert dlg.refresh_deps() == []
        assert "optional pythoncdt missing" in dlg.deps_status.text() and dlg.install_btn.isEnabled()
        monkeypatch.setattr(deps.sys, "version_info", (3, 9, 18))
        assert deps.optional_missing() == []
        dlg.refresh_deps()
        assert dlg.deps_status.text() == "all found" and not dlg.install_btn.isEnabled()
    finally:
        dlg.close()


def test_dialog_install_button_runs_the_installer_algorithm(plugin, monkeypatch, tmp_path):
    """The Data page shows what is missing; the button runs lidarcal:install_dependencies as a task
    (progress bar, Cancel, log), which calls deps.install with the profile folder; a failure is one
    line in the log. (The real pip run is tested through qgis_process, tests/test_qgis_process.py.)"""
    from qgis_plugin import deps
    from qgis_plugin.dialog import WorkflowDialog
    real = deps.missing
    monkeypatch.setattr(deps, "missing", lambda names: [n for n in names if n in ("laspy", "lazrs")] or real(names))
    calls = []

    def fake_install(**kw):
        calls.append(kw)
        kw["progress"](0.5, "Collecting laspy==2.5.4")
        if len(calls) == 2:
            raise deps.DependencyError("pip could not download laspy==2.5.4 (no network ...)")
        return {"target": kw["target"], "python": "/usr/bin/python3", "pins": list(deps.PINS),
                "versions": {"numpy": "1.24.2", "scipy": "1.10.1", "gdal": "3.6.2", "pyproj": "3.4.1",
                             "laspy": "2.5.4"}}

    monkeypatch.setattr(deps, "install", fake_install)
    dlg = WorkflowDialog(None)
    assert dlg.refresh_deps() == ["laspy", "lazrs"]
    assert "missing: laspy, lazrs" in dlg.deps_status.text() and dlg.install_btn.isEnabled()
    done = []
    dlg.step_finished.connect(lambda a, ok: done.append((a, ok)))
    assert dlg.run_install() is not None
    assert qgis_harness.wait_for(lambda: done, timeout=60)
    assert done == [("lidarcal:install_dependencies", True)], dlg.log.toPlainText()
    assert calls[0]["target"] == deps.packages_dir() and calls[0]["find_links"] is None
    assert "installed laspy==2.5.4,lazrs==0.6.2 into %s" % deps.packages_dir() in dlg.log.toPlainText()
    assert dlg.run_install() is not None
    assert qgis_harness.wait_for(lambda: len(done) == 2, timeout=60)
    assert done[1] == ("lidarcal:install_dependencies", False)
    assert "no network" in dlg.log.toPlainText()
    dlg.close()


def test_dialog_simulate_button_fills_the_data_page(plugin, tmp_path):
    from qgis_plugin.dialog import WorkflowDialog
    dlg = WorkflowDialog(None)
    dlg.out_dir.setText(str(tmp_path))
    done = []
    dlg.step_finished.connect(lambda a, ok: done.append(ok))
    assert dlg.run_simulate() is not None
    assert qgis_harness.wait_for(lambda: done, timeout=120) and done == [True], dlg.log.toPlainText()
    assert len(dlg.strips()) >= 2 and all(os.path.isfile(p) for p in dlg.strips())
    assert os.path.isfile(dlg.traj.text()) and os.path.isfile(dlg.control.text())
    assert dlg.training.text().endswith("landcover_training.gpkg") and os.path.isfile(dlg.reference.text())
    dlg.close()


def test_dialog_reports_a_failed_step_and_can_cancel(plugin, small_mission, tmp_path):
    from qgis_plugin.dialog import WorkflowDialog
    dlg = WorkflowDialog(None)
    dlg.out_dir.setText(str(tmp_path))
    done = []
    dlg.step_finished.connect(lambda a, ok: done.append(ok))
    dlg.set_strips([str(small_mission.strip_paths[0])])
    dlg.traj.setText(str(tmp_path / "missing.out"))
    assert dlg.run_calibrate() is not None
    assert qgis_harness.wait_for(lambda: done, timeout=60) and done == [False]
    assert "missing.out does not exist" in dlg.log.toPlainText()
    # a long step cancelled from the dialog
    dlg.set_strips([str(p) for p in small_mission.strip_paths])
    dlg.traj.setText(str(small_mission.sbet_path))
    assert dlg.run_calibrate() is not None and dlg.cancel_btn.isEnabled()
    qgis_harness.wait_for(lambda: dlg.progress.value() > 0, timeout=30)
    dlg.cancel_btn.click()
    assert qgis_harness.wait_for(lambda: len(done) == 2, timeout=120) and done[1] is False
    assert "Calibrate strips failed: cancelled" in dlg.log.toPlainText()
    assert not (tmp_path / "calibration.json").exists() and not dlg.busy()
    dlg.close()


def test_workflow_screenshots_are_saved(workflow):
    from qgis.PyQt.QtGui import QImage
    assert len(workflow["shots"]) == 6
    for path in workflow["shots"].values():
        img = QImage(str(path))
        assert img.width() >= 900 and img.height() >= 600
        # not a blank grab: many distinct colours
        colours = {img.pixel(x, y) for x in range(0, img.width(), 7) for y in range(0, img.height(), 7)}
        assert len(colours) > 8, path


def test_workflow_calibration_table_shows_values_sigmas_in_arcseconds(workflow):
    from lidarcal.calibration import CalibrationResult
    dlg = workflow["dialog"]
    path = workflow["state"]["calibration"]
    data = json.loads(Path(path).read_text())
    result = CalibrationResult.load(path)
    table = dlg.calib_table
    assert table.rowCount() == 8
    for i, name in enumerate(data["parameter_order"]):
        p = data["parameters"][name]
        assert table.item(i, 0).text().startswith(name)
        assert table.item(i, 4).text() == p["status"]
        if p["status"] != "estimated":
            assert table.item(i, 2).text() == "—"  # no sigma for a parameter held fixed
        if name in ("dw", "dphi", "dk"):  # arc-seconds, as the engine's own conversion
            assert table.item(i, 1).text() == "%.1f" % p["value_arcsec"]
            if p["status"] == "estimated":
                assert table.item(i, 2).text() == "%.1f" % p["sigma_arcsec"]
            assert table.item(i, 3).text() == "″"
        else:
            assert float(table.item(i, 1).text()) == pytest.approx(p["value"], abs=1e-4 if name != "dS" else 1e-6)
    assert result.solved, "nothing estimated"
    assert result.options.get("params") is None  # the engine chose what to estimate (nothing forced)
    # the estimated biases are the simulator's. The test runs only 2 iterations on a 10k-point
    # subsample (the engine's own tests check its full accuracy), so the bound is loose: 6 sigma
    # plus a floor. It still catches what the plugin could get wrong: a sign, a unit
    # (radians vs arc-seconds) or a parameter mapped to the wrong name.
    truth = workflow["mission"].biases
    for name in result.solved:
        j = list(data["parameter_order"]).index(name)
        tol = 6 * result.sigmas[j] + (0.03 if name in ("dX", "dY", "dZ", "dr") else
                                      1e-4 if name == "dS" else 10 * np.pi / 180 / 3600)
        assert abs(result.delta[j] - truth[name]) < tol, (name, result.delta[j], truth[name], result.sigmas[j])
    assert not dlg.calib_plot.pixmap().isNull()  # the quality plots are shown
    rep = Path(workflow["out"] / "calibration.html").read_text()
    assert all(n in rep for n in data["parameter_order"]) and "Strip pairs" in rep


def test_workflow_apply_and_quality(workflow):
    state = workflow["state"]
    m = workflow["mission"]
    assert len(state["corrected"]) == len(m.strip_paths)
    from lidarcal.calibration import CalibrationResult
    delta = CalibrationResult.load(state["calibration"]).delta
    raw, fixed = laz_xyz(m.strip_paths[0]), laz_xyz(state["corrected"][0])
    shift = np.linalg.norm(raw.xyz - fixed.xyz, axis=1)
    assert raw.n == fixed.n and shift.max() > 0
    assert shift.max() < np.abs(delta[:3]).sum() + 1000 * np.abs(delta[3:6]).sum() + abs(delta[6]) + 0.01
    q = state["quality"]
    assert q["N_PAIRS"] == 2
    # the simulated strips carry biases: the calibration brings them together and onto the ground
    assert q["RMS_AFTER"] < q["RMS_BEFORE"]
    assert q["CONTROL_RMSE_AFTER"] < q["CONTROL_RMSE_BEFORE"]
    assert workflow["dialog"].quality_table.rowCount() == 2
    html = Path(q["OUTPUT"]).read_text()
    assert q["METHOD"] == "icpatch"  # lidarcal.quality.assess_quality: Habib Tables 3-4 and Figure 4
    assert "Table 3" in html and "Table 4" in html and "data:image/png" in html


def test_workflow_intensity_correction_tracks_reflectance_better(workflow):
    m = workflow["mission"]
    truth = m.truth()[0]
    s = laz_xyz(workflow["state"]["intensity"][0])
    ok = s.dims["radiometric_flags"] == 0
    refl = truth["reflectance"][ok]
    r_raw = np.corrcoef(s.dims["intensity_original"][ok].astype(float), refl)[0, 1]
    r_cor = np.corrcoef(s.dims["intensity"][ok].astype(float), refl)[0, 1]      # the corrected Intensity
    assert r_cor > r_raw, (r_raw, r_cor)
    assert "intensity_corrected" not in s.dims and "incidence_angle" not in s.dims    # no diagnostics asked


def test_workflow_layers_are_loaded_with_styles(workflow):
    from qgis.core import (QgsPalettedRasterRenderer, QgsProject, QgsSingleBandGrayRenderer,
                           QgsSingleBandPseudoColorRenderer)
    layers = {lyr.name(): lyr for lyr in QgsProject.instance().mapLayers().values()}
    assert isinstance(layers["DSM"].renderer(), QgsSingleBandPseudoColorRenderer)
    assert isinstance(layers["Intensity"].renderer(), QgsSingleBandGrayRenderer)
    assert isinstance(layers["Classification"].renderer(), QgsPalettedRasterRenderer)
    names = {c.label for c in layers["Classification"].renderer().classes()}
    assert names == {"2 soil", "3 grass", "5 tree", "6 built-up"}


def test_workflow_accuracy_matches_the_check_points(workflow):
    """Overall accuracy recomputed here by sampling the class raster at the check points."""
    from osgeo import gdal, ogr
    state, res = workflow["state"], workflow["results"]["lidarcal:accuracy"]
    ds = gdal.Open(state["classes"])
    x0, r, _, ytop, _, _ = ds.GetGeoTransform()
    cls = ds.GetRasterBand(1).ReadAsArray()
    src = ogr.Open(str(workflow["out"] / "check.gpkg"))
    pts = [(f.GetGeometryRef().GetX(), f.GetGeometryRef().GetY(), f.GetField("class")) for f in src.GetLayer(0)]
    hit, n = 0, 0
    for x, y, c in pts:
        col, row = int(np.floor((x - x0) / r)), int(np.floor((ytop - y) / r))
        if 0 <= row < cls.shape[0] and 0 <= col < cls.shape[1]:
            n += 1
            hit += int(cls[row, col] == c)
    assert res["OVERALL_ACCURACY"] == pytest.approx(hit / n)
    assert res["OVERALL_ACCURACY"] > 0.5 and res["KAPPA"] > 0.3  # DSM + intensity separate the classes
    html = workflow["dialog"].assess_view.toPlainText()
    assert "Kappa" in html and "%.3f" % res["KAPPA"] in html


# -- the installable zip ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def plugin_zip(tmp_path_factory):
    sys.path.insert(0, str(REPO / "qgis_plugin"))
    import build_zip
    out = tmp_path_factory.mktemp("dist")
    return Path(build_zip.build(str(out)))


def test_zip_has_metadata_code_engine_icon_and_licence(plugin_zip):
    import lidarcal
    assert plugin_zip.name == "lidarcal-qgis-%s.zip" % lidarcal.__version__
    names = zipfile.ZipFile(plugin_zip).namelist()
    assert {n.split("/")[0] for n in names} == {"lidarcal_qgis"}  # one top-level folder
    for need in ("metadata.txt", "__init__.py", "provider.py", "dialog.py", "icons/lidarcal.svg", "icons/lidarcal.png", "LICENSE",
                 "lidarcal/__init__.py", "lidarcal/calibration/__init__.py", "lidarcal/io/las.py", "algorithms/base.py"):
        assert "lidarcal_qgis/" + need in names, need
    assert not [n for n in names if "__pycache__" in n or n.endswith((".pyc", "build_zip.py"))]
    meta = zipfile.ZipFile(plugin_zip).read("lidarcal_qgis/metadata.txt").decode()
    assert meta == (REPO / "metadata.txt").read_text()


def _install(plugin_zip, tmp_path):
    sys.path.append("/usr/share/qgis/python")
    from pyplugin_installer.unzip import unzip  # what QGIS's plugin manager uses
    profile = tmp_path / "profiles" / "default"
    plugins = profile / "python" / "plugins"
    plugins.mkdir(parents=True)
    unzip(str(plugin_zip), str(plugins))
    return profile


def _check(profile, tmp_path, *extra):
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", PYTHONPATH="")
    proc = subprocess.run([sys.executable, str(REPO / "tests" / "qgis_install_check.py"), str(profile),
                           "lidarcal_qgis", str(tmp_path)] + list(extra), capture_output=True, text=True,
                          timeout=240, env=env, cwd=str(tmp_path))
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, proc.stdout[-2000:] + proc.stderr[-4000:]
    return json.loads(line[-1][len("RESULT "):])


def test_zip_installs_into_a_fresh_profile_and_loads(plugin_zip, tmp_path):
    profile = _install(plugin_zip, tmp_path)
    res = _check(profile, tmp_path)
    assert res["available"] == ["lidarcal_qgis"] and res["compatible"]
    assert res["metadata"]["hasProcessingProvider"] == "yes" and res["metadata"]["qgisMinimumVersion"] == "3.22"
    assert res["loaded"] and res["started"] and res["menus"] == ["&LiDAR calibration"]
    assert {a.split(":")[1] for a in res["algorithms"]} == EXPECTED
    # the engine used is the copy vendored inside the installed plugin, not the repository
    assert res["plugin_file"].startswith(str(profile)) and res["engine_file"].startswith(str(profile))
    assert res["error"] is None and res["simulate"]["n_strips"] >= 2
    assert all(os.path.isfile(p) for p in res["simulate"]["strips"])
    assert res["unloaded"]


def test_plugin_loads_without_its_packages_and_says_how_to_install_them(plugin_zip, tmp_path):
    profile = _install(plugin_zip, tmp_path)
    res = _check(profile, tmp_path, "--block", "laspy,lazrs")
    assert res["loaded"] and res["started"] and len(res["algorithms"]) == len(EXPECTED)
    assert res["simulate"] is None
    assert "Install missing packages" in res["error"] and "pip install --no-deps" in res["error"]
    assert "Traceback" not in res["error"]
    # not even numpy: the plugin still loads (the engine is imported only inside a run)
    res = _check(profile, tmp_path, "--block", "numpy,scipy,pyproj,laspy,lazrs,matplotlib")
    assert res["loaded"] and res["started"] and len(res["algorithms"]) == len(EXPECTED)
    assert "numpy, scipy, pyproj, laspy, lazrs" in res["error"] and "python3-numpy python3-scipy" in res["error"]


# -- real samples ----------------------------------------------------------------------------
@pytest.mark.parametrize("sample,cloud,traj,unc", [
    ("ncalm-titan", "112-one-scan-cycle.laz", "112-trajectory.txt", "Titan-C2-1064nm.json"),
    ("leeward", "points.las", "sbet.out", "config.toml"),
])
def test_tpu_on_real_samples_matches_the_engine(plugin, real_data, tmp_path, sample, cloud, traj, unc):
    """The plugin's TPU (uncertainty file, GPS week / adjusted time, text / SBET trajectory) equals
    lidarcal.csm.tpu.point_tpu called directly; the inputs stay untouched."""
    from lidarcal.csm.tpu import load_uncertainty, point_tpu
    from lidarcal.io.las import read_las
    from lidarcal.trajectory import read_trajectory
    d = real_data / sample
    res = run("tpu", {"STRIPS": [str(d / cloud)], "TRAJECTORY": str(d / traj), "UNCERTAINTY": str(d / unc),
                      "OUTPUT": str(tmp_path / "tpu"), "REPORT": str(tmp_path / "tpu.html")})
    out = read_las(res["STRIPS_OUT"][0])
    src = read_las(d / cloud)
    assert out.n == src.n
    # the leeward LAS has no CRS: the engine takes UTM 11N (WGS 84) from its config.toml
    tr = read_trajectory(d / traj, crs=src.crs or "EPSG:32611", time_system=src.time_system)
    ref = point_tpu(src.xyz, src.gps_time, tr, load_uncertainty(d / unc))
    for dim, key in (("TpuStdX", "std_x"), ("TpuStdY", "std_y"), ("TpuStdZ", "std_z")):
        assert np.allclose(out.dims[dim], ref[key], rtol=1e-5, atol=1e-6), dim
    assert res["MEDIAN_STD_Z"] == pytest.approx(np.median(ref["std_z"]), rel=1e-4)
    assert cloud.split(".")[0] in (tmp_path / "tpu.html").read_text()
    if src.crs is None:  # the CRS parameter gives the same answer as the config's UTM zone
        res2 = run("tpu", {"STRIPS": [str(d / cloud)], "TRAJECTORY": str(d / traj), "UNCERTAINTY": str(d / unc),
                           "CRS": "EPSG:32611", "OUTPUT": str(tmp_path / "tpu2")})
        assert np.allclose(read_las(res2["STRIPS_OUT"][0]).dims["TpuStdZ"], out.dims["TpuStdZ"], rtol=1e-6)
