"""The plugin as a GIS technician installs it, driven through the real ``qgis_process``.

In a fresh HOME (so a fresh QGIS profile, no ~/.local packages): the built zip is unzipped into
the profile's python/plugins and enabled in QGIS3.ini ([PythonPlugins]); the "Install missing
packages" algorithm runs the QGIS Python's pip (``--no-deps --target
<profile>/python/lidarcal-packages``, pinned laspy/lazrs from PyPI; the pip cache lives in the
test cache); then every algorithm runs once on the small simulated mission with checks of what
it wrote, calibrate + apply are compared with the ``lidarcal`` CLI, and QGIS's numpy, scipy and
GDAL must still import afterwards (docs/qgis.md, "Dependencies" and "Tested through qgis_process").

On Debian, ``qgis_process`` is a shell wrapper that adds ``--noversioncheck``, which 3.22 rejects:
the ``qgis_process.bin`` beside it is called instead.
"""
import configparser
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _qgis_process():
    for name in ("qgis_process.bin", "qgis_process"):
        found = shutil.which(name) or (("/usr/bin/" + name) if os.path.isfile("/usr/bin/" + name) else None)
        if found:
            beside = found if found.endswith(".bin") else found + ".bin"
            return beside if os.path.isfile(beside) else found
    return None


QGIS_PROCESS = _qgis_process()
QGIS_PYTHON = "/usr/bin/python3"  # the interpreter Debian's QGIS embeds
pytestmark = [pytest.mark.qgis, pytest.mark.skipif(
    QGIS_PROCESS is None, reason="qgis_process not found: install the Debian package `qgis` (make setup does)")]
PLUGIN = "lidarcal_qgis"
ALGS = {"simulate", "rebuild_trajectory", "calibrate", "apply", "quality", "correct_intensity", "tpu", "dsm", "intensity", "classify",
        "accuracy", "install_dependencies"}
ITER, MAX_POINTS = 2, 10000  # keep calibrate short; the CLI gets the same options


class QgisProcess:
    """A fresh HOME with the plugin installed and enabled; ``run(alg, **params)`` -> results dict."""

    def __init__(self, root):
        self.root = root
        self.home = root / "home"
        self.profile = self.home / ".local" / "share" / "QGIS" / "QGIS3" / "profiles" / "default"
        self.runtime = root / "runtime"
        self.runtime.mkdir(mode=0o700, parents=True)
        cache = os.environ.get("LIDARCAL_TEST_CACHE")
        self.env = {"PATH": "/usr/bin:/bin", "HOME": str(self.home), "QT_QPA_PLATFORM": "offscreen",
                    "XDG_RUNTIME_DIR": str(self.runtime), "LANG": "C.UTF-8"}
        if cache:  # the real pip path and PyPI, but downloads cached between runs
            self.env["PIP_CACHE_DIR"] = os.path.join(cache, "pip")
        for k in ("HTTPS_PROXY", "HTTP_PROXY", "https_proxy", "http_proxy", "NO_PROXY", "no_proxy",
                  "OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
            if k in os.environ:
                self.env[k] = os.environ[k]

    def install_zip(self, zip_path):
        plugins = self.profile / "python" / "plugins"
        plugins.mkdir(parents=True)
        with zipfile.ZipFile(zip_path) as zf:
            zf.extractall(plugins)
        ini = self.profile / "QGIS" / "QGIS3.ini"
        ini.parent.mkdir(parents=True)
        cp = configparser.ConfigParser()
        cp.optionxform = str
        cp["PythonPlugins"] = {PLUGIN: "true"}
        with open(ini, "w") as fh:
            cp.write(fh)

    def call(self, *args, timeout=300, env=None):
        return subprocess.run([QGIS_PROCESS] + list(args), capture_output=True, text=True,
                              env=dict(self.env, **(env or {})), cwd=str(self.root), timeout=timeout)

    def run(self, alg, check=True, env=None, **params):
        args = ["--json", "run", "lidarcal:" + alg, "--"]
        for key, value in params.items():
            for v in (value if isinstance(value, (list, tuple)) else [value]):
                args.append("%s=%s" % (key, v))
        proc = self.call(*args, env=env)
        out = proc.stdout[proc.stdout.find("{"):]
        data = json.loads(out) if proc.returncode == 0 and out.strip() else None
        if check:
            assert data is not None, "%s failed (rc %s):\n%s\n%s" % (alg, proc.returncode, proc.stdout[-3000:],
                                                                     proc.stderr[-3000:])
        return (data or {}).get("results"), proc, data


@pytest.fixture(scope="module")
def qp(tmp_path_factory):
    sys.path.insert(0, str(REPO / "qgis_plugin"))
    import build_zip
    root = tmp_path_factory.mktemp("qgis_process")
    q = QgisProcess(root)
    q.zip = Path(build_zip.build(str(root / "dist")))
    q.install_zip(q.zip)
    q.listing = q.call("list")
    # before the installer: the missing-package message names the action, never a traceback
    _res, q.before, _ = q.run("simulate", check=False, PRESET=0, SEED=3, OUTPUT=root / "nosim")
    q.install = q.run("install_dependencies")
    return q


@pytest.fixture(scope="module")
def mission(qp):
    res, proc, _ = qp.run("simulate", PRESET=0, SEED=3, OUTPUT=qp.root / "sim")
    return res


def test_fresh_profile_lists_every_algorithm(qp):
    assert qp.listing.returncode == 0, qp.listing.stderr[-2000:]
    listed = {ln.split()[0].split(":")[1] for ln in qp.listing.stdout.splitlines()
              if ln.strip().startswith("lidarcal:")}
    assert listed == ALGS


def test_missing_packages_message_before_the_installer(qp):
    text = qp.before.stdout + qp.before.stderr
    assert qp.before.returncode != 0
    assert "laspy, lazrs are not installed" in text and "Install missing packages" in text
    assert "/usr/bin/python3 -m pip install --no-deps" in text
    assert str(qp.profile / "python" / "lidarcal-packages") in text
    assert "Traceback" not in text


def test_installer_puts_pinned_laspy_lazrs_in_the_profile_and_nothing_else(qp):
    from qgis_plugin import deps
    res, proc, data = qp.install
    target = qp.profile / "python" / "lidarcal-packages"
    assert res["TARGET"] == str(target) and res["INSTALLED"] == ",".join(deps.PINS + deps.OPTIONAL_PINS)
    tops = {n.split("-")[0].split(".")[0].lower() for n in os.listdir(target)}
    assert {"laspy", "lazrs", "pythoncdt"} <= tops and not tops & {"numpy", "scipy", "osgeo", "gdal", "pyproj"}
    assert {n for n in os.listdir(target) if n.endswith(".dist-info")} == {
        "laspy-2.5.4.dist-info", "lazrs-0.6.2.dist-info", "pythoncdt-2.0.2.dist-info"}
    # nothing half-written is left beside it
    assert not [n for n in os.listdir(target.parent) if n.startswith(".lidarcal-packages")]
    log = "\n".join(data["log"]["info"])
    assert "Successfully installed laspy-2.5.4 lazrs-0.6.2" in log and "Successfully installed pythoncdt-2.0.2" in log
    assert "installed with %s" % QGIS_PYTHON in log


def test_offline_reinstall_from_a_wheel_folder_replaces_the_folder(qp):
    """No index at all (PIP_NO_INDEX): FORCE + 'Folder of downloaded wheels' (--find-links) installs
    the same pins and swaps the folder in; nothing is left beside it. Without the optional
    pythoncdt wheel in the folder, the install succeeds and says that qhull will be used."""
    from qgis_plugin import deps
    wheels = qp.root / "wheels"
    subprocess.run([QGIS_PYTHON, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "-d",
                    str(wheels)] + list(deps.PINS), check=True, env=qp.env, timeout=300)
    target = qp.profile / "python" / "lidarcal-packages"
    (target / "stale.txt").write_text("from the first install")
    res, proc, data = qp.run("install_dependencies", FORCE="true", WHEELS=wheels,
                             env={"PIP_NO_INDEX": "1", "PIP_CACHE_DIR": str(qp.root / "nocache")})
    assert res["TARGET"] == str(target) and res["INSTALLED"] == ",".join(deps.PINS)
    assert not (target / "stale.txt").exists()  # a new folder, swapped in whole
    assert {n for n in os.listdir(target) if n.endswith(".dist-info")} == {
        "laspy-2.5.4.dist-info", "lazrs-0.6.2.dist-info"}
    assert "optional pythoncdt==2.0.2 not installed" in "\n".join(data["log"]["info"])
    assert not [n for n in os.listdir(target.parent) if n.startswith(".lidarcal-packages")]
    assert "Processing " in "\n".join(data["log"]["info"])  # pip took the local files
    # with its wheel in the folder the optional package comes too (and stays for the tests below:
    # the plugin's calibration then builds the TINs as the command line does)
    subprocess.run([QGIS_PYTHON, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "-d",
                    str(wheels)] + list(deps.OPTIONAL_PINS), check=True, env=qp.env, timeout=300)
    res, proc, data = qp.run("install_dependencies", FORCE="true", WHEELS=wheels,
                             env={"PIP_NO_INDEX": "1", "PIP_CACHE_DIR": str(qp.root / "nocache")})
    assert res["INSTALLED"] == ",".join(deps.PINS + deps.OPTIONAL_PINS)
    assert {n for n in os.listdir(target) if n.endswith(".dist-info")} == {
        "laspy-2.5.4.dist-info", "lazrs-0.6.2.dist-info", "pythoncdt-2.0.2.dist-info"}


def test_qgis_numpy_scipy_gdal_still_import_after_the_install(qp):
    """What the issue's numpy-2-in-~/.local broke: QGIS's own numpy/scipy/GDAL, with the profile's
    folder first on sys.path as the plugin puts it, are the system's and import."""
    target = qp.profile / "python" / "lidarcal-packages"
    code = ("import sys; sys.path.insert(0, %r); import json, numpy, scipy.spatial, laspy, lazrs, pyproj; "
            "from osgeo import gdal, ogr; from qgis.core import Qgis; "
            "print(json.dumps({'numpy': numpy.__file__, 'scipy': scipy.__file__, 'gdal': gdal.__file__, "
            "'laspy': laspy.__file__, 'np': numpy.__version__, 'qgis': Qgis.QGIS_VERSION, "
            "'tree': float(scipy.spatial.cKDTree(numpy.eye(3)).query([0, 0, 0])[0])}))" % str(target))
    proc = subprocess.run([QGIS_PYTHON, "-c", code], capture_output=True, text=True, env=qp.env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("numpy", "scipy", "gdal"):
        assert got[key].startswith("/usr/lib/python3/dist-packages/"), got
    assert got["laspy"].startswith(str(target))
    ref = subprocess.run([QGIS_PYTHON, "-I", "-c", "import numpy; print(numpy.__version__)"], capture_output=True,
                         text=True).stdout.strip()
    assert got["np"] == ref and got["qgis"].startswith("3.") and got["tree"] == 1.0
    assert "numpy %s" % ref in qp.install[0]["VERSIONS"]


def test_simulate(qp, mission):
    from lidarcal.io.las import read_las
    assert mission["N_STRIPS"] >= 2 and len(mission["STRIPS"]) == mission["N_STRIPS"]
    for p in mission["STRIPS"]:
        s = read_las(p)
        assert s.n > 1000 and np.isfinite(s.xyz).all()
    for key in ("TRAJECTORY", "CONTROL", "TRAINING", "CHECK", "TRUTH"):
        assert os.path.getsize(mission[key]) > 0, key


@pytest.fixture(scope="module")
def calibrated(qp, mission):
    out = qp.root / "cal"
    out.mkdir()
    res, proc, data = qp.run("calibrate", STRIPS=mission["STRIPS"], TRAJECTORY=mission["TRAJECTORY"],
                             CONTROL=mission["CONTROL"], ITERATIONS=ITER, MAX_POINTS=MAX_POINTS,
                             OUTPUT=out / "calibration.json", REPORT=out / "report.html", PLOT=out / "plots.png")
    proc.log = data["log"]
    cli = out / "cli.json"
    env = dict(os.environ, LIDARCAL_NO_PROGRESS="1")
    subprocess.run([str(Path(sys.executable).parent / "lidarcal"), "calibrate", *mission["STRIPS"], "--trajectory",
                    mission["TRAJECTORY"], "--control", mission["CONTROL"], "--out", str(cli), "--no-progress",
                    "--option", "max_distance=1.5", "--option", "iterations=%d" % ITER,
                    "--option", "max_points_per_pair=%d" % MAX_POINTS], check=True, env=env, timeout=300)
    return res, proc, cli


def test_calibrate_equals_the_cli(qp, mission, calibrated):
    res, proc, cli = calibrated
    got = json.loads(Path(res["OUTPUT"]).read_text())
    ref = json.loads(cli.read_text())
    assert res["ESTIMATED"] and res["ESTIMATED"].split(",") == [n for n in got["parameters"]
                                                                if got["parameters"][n]["status"] == "estimated"]
    assert np.isfinite(res["SIGMA0"]) and res["SIGMA0"] > 0 and abs(res["SIGMA0"] - ref["sigma0"]) <= 1e-9
    for name, p in ref["parameters"].items():
        q = got["parameters"][name]
        assert q["status"] == p["status"], name
        for key in ("value", "sigma"):
            if p.get(key) is not None:
                assert abs(q[key] - p[key]) <= 1e-9 * max(1.0, abs(p[key])), (name, key, q[key], p[key])
    assert os.path.getsize(res["PLOT"]) > 1000 and "Estimated biases" in Path(res["REPORT"]).read_text()
    # warnings are warnings (pushWarning): in qgis_process's warning log, never printed as ERROR
    assert got["warnings"] and sorted(proc.log.get("warning", [])) == sorted(got["warnings"])
    assert "ERROR" not in proc.stdout + proc.stderr and "error" not in proc.log


def test_apply_equals_the_cli_bit_for_bit(qp, mission, calibrated):
    import laspy
    res, _proc, _cli = calibrated
    out = qp.root / "applied"
    got, _p, _d = qp.run("apply", STRIPS=mission["STRIPS"], TRAJECTORY=mission["TRAJECTORY"],
                         CALIBRATION=res["OUTPUT"], OUTPUT=out)
    assert len(got["STRIPS_OUT"]) == len(mission["STRIPS"]) and got["MAX_CORRECTION"] > 0
    for src, dst in zip(mission["STRIPS"], got["STRIPS_OUT"]):
        ref = qp.root / ("cli_" + os.path.basename(dst))
        subprocess.run([str(Path(sys.executable).parent / "lidarcal"), "apply", src, str(ref), "--calibration",
                        res["OUTPUT"], "--trajectory", mission["TRAJECTORY"], "--no-progress"], check=True, timeout=300)
        a, b = laspy.read(dst), laspy.read(str(ref))
        assert a.header.point_count == b.header.point_count == laspy.read(src).header.point_count
        assert np.array_equal(a.header.scales, b.header.scales) and np.array_equal(a.header.offsets, b.header.offsets)
        assert a.points.array.tobytes() == b.points.array.tobytes()  # every point record, bit for bit
        moved = np.abs(np.asarray(a.z) - np.asarray(laspy.read(src).z)).max()
        assert 0 < moved <= got["MAX_CORRECTION"] + 1e-3


def test_quality_intensity_tpu(qp, mission, calibrated):
    from lidarcal.io.las import read_las
    res, _p, _c = calibrated
    q, proc, _ = qp.run("quality", STRIPS=mission["STRIPS"], TRAJECTORY=mission["TRAJECTORY"],
                        CONTROL=mission["CONTROL"], CALIBRATION=res["OUTPUT"], PAIRS="1-2", MAX_POINTS=3000,
                        OUTPUT=qp.root / "quality.html")
    assert q["N_PAIRS"] == 1 and q["RMS_AFTER"] < q["RMS_BEFORE"], q
    assert "Strip" in Path(q["OUTPUT"]).read_text()
    first = mission["STRIPS"][:1]
    ic, _p, _d = qp.run("correct_intensity", STRIPS=first, TRAJECTORY=mission["TRAJECTORY"],
                        OUTPUT=qp.root / "icorr")
    a, b = read_las(first[0]), read_las(ic["STRIPS_OUT"][0])
    assert a.n == b.n and np.array_equal(a.xyz, b.xyz)
    assert not np.array_equal(np.asarray(a.dims["intensity"]), np.asarray(b.dims["intensity"]))
    t, _p, _d = qp.run("tpu", STRIPS=first, TRAJECTORY=mission["TRAJECTORY"], OUTPUT=qp.root / "tpu")
    out = read_las(t["STRIPS_OUT"][0])
    sz = np.asarray(out.dims["TpuStdZ"])
    assert out.n == a.n and (sz > 0).all() and sz.max() < 1.0
    assert t["MEDIAN_STD_Z"] == pytest.approx(float(np.median(sz)), rel=1e-3)


def test_rasters_classify_accuracy(qp, mission):
    from osgeo import gdal
    from lidarcal.io.las import read_las
    dsm, _p, _d = qp.run("dsm", STRIPS=mission["STRIPS"], CELL=2.0, OUTPUT=qp.root / "dsm.tif")
    inten, _p, _d = qp.run("intensity", STRIPS=mission["STRIPS"], CELL=2.0, OUTPUT=qp.root / "intensity.tif")
    z = np.concatenate([read_las(p).xyz[:, 2] for p in mission["STRIPS"]])
    ds = gdal.Open(dsm["OUTPUT"])
    band = ds.GetRasterBand(1)
    arr = band.ReadAsArray().astype(float)
    nod = band.GetNoDataValue()
    valid = arr[arr != nod] if nod is not None else arr[np.isfinite(arr)]
    assert dsm["VALID_CELLS"] == valid.size > 0
    assert valid.max() == pytest.approx(z.max(), abs=1e-3) and valid.min() >= z.min() - 1e-3
    assert inten["VALID_CELLS"] > 0
    cls, _p, _d = qp.run("classify", RASTERS=[dsm["OUTPUT"], inten["OUTPUT"]], TRAINING=mission["TRAINING"],
                         CLASS_FIELD="class", OUTPUT=qp.root / "classes.tif")
    assert cls["N_CLASSES"] >= 2 and gdal.Open(cls["OUTPUT"]).RasterXSize == ds.RasterXSize
    acc, _p, _d = qp.run("accuracy", CLASSIFICATION=cls["OUTPUT"], REFERENCE=mission["CHECK"],
                         CLASS_FIELD="class", OUTPUT=qp.root / "accuracy.html")
    assert 0.5 < acc["OVERALL_ACCURACY"] <= 1.0 and -1.0 <= acc["KAPPA"] <= 1.0
    assert os.path.getsize(acc["OUTPUT"]) > 0


def test_rebuild_trajectory_on_the_ncalm_scan_cycle(qp, real_data):
    from lidarcal.io.las import read_las
    from lidarcal.trajectory import read_trajectory
    d = real_data / "ncalm-titan"
    res, _p, _d = qp.run("rebuild_trajectory", STRIPS=[str(d / "112-one-scan-cycle.laz")], RATE=0.01,
                         OUTPUT=qp.root / "rebuilt.csv")
    assert 240 <= res["PULSES"] <= 280 and 0 < res["SIGMA_3D"] < 0.5
    strip = read_las(d / "112-one-scan-cycle.laz")
    got = read_trajectory(res["OUTPUT"], crs=strip.crs)
    ref = read_trajectory(d / "112-trajectory.txt", crs=strip.crs)
    t = got.time[(got.time >= ref.time[0]) & (got.time <= ref.time[-1])]
    err = got.position(t) - ref.position(t)
    assert t.size >= 3 and np.sqrt((err ** 2).sum(axis=1).mean()) < 0.25  # the 0.25 m 3-D RMS
