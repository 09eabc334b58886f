"""Python packages the lidarcal engine needs, where the plugin installs the missing ones, and how.

The plugin itself loads with nothing but QGIS: every algorithm imports the engine lazily,
inside ``processAlgorithm``, after :func:`require` has checked that its packages are present.
A missing package therefore turns into a ``QgsProcessingException`` whose message names the
action that installs it, never into a plugin that fails to load.

Decision (docs/qgis.md, "Dependencies"): the only packages the plugin ever installs are the
pure-LAS ones QGIS does not ship, :data:`PINS` (laspy and its LAZ backend lazrs), and the
optional :data:`OPTIONAL_PINS` (pythoncdt, the calibration's faster TIN), with the Python that
QGIS runs::

    <python> -m pip install --no-deps --only-binary=:all: --target <profile>/python/lidarcal-packages PINS
    <python> -m pip install --no-deps --only-binary=:all: --target <same folder> OPTIONAL_PINS

into a folder of the QGIS profile that :func:`add_packages_dir` puts on ``sys.path`` when the
plugin loads. ``--no-deps`` keeps pip from touching numpy; ``--target`` needs no write access to
the system and is not refused by PEP 668 ("externally-managed-environment", Debian 12,
Ubuntu 23.04+). numpy, scipy, GDAL and pyproj belong to QGIS (OSGeo4W, the macOS bundle,
Debian packages): the plugin never installs or upgrades them (:data:`NEVER_INSTALL`).
"""
import importlib
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import time

#: Pinned versions known to work together and with numpy 1.21 - 2.x: laspy 2.5.4 is pure Python
#: (Python >= 3.8), lazrs 0.6.2 has binary wheels for CPython 3.9 - 3.13 on Windows (win_amd64),
#: macOS (x86_64, arm64) and Linux (manylinux2014). Checked: docs/qgis.md, "Dependencies".
PINS = ("laspy==2.5.4", "lazrs==0.6.2")
#: Optional, installed after :data:`PINS` where this system has a wheel (CPython >= 3.10 on
#: Windows, macOS, and Linux with glibc >= 2.27): CDT, the faster TIN of the calibration
#: (lidarcal/delaunay.py; the same triangles as scipy's qhull for points in general position, so
#: the plugin's calibration equals the command line's). Without it qhull runs; its failure to
#: install is reported in the log and is not an error.
OPTIONAL_PINS = ("pythoncdt==2.0.2",)
#: import names of :data:`OPTIONAL_PINS`
OPTIONAL = ("pythoncdt",)


def optional_missing():
    """The optional packages that are absent and that this Python could install (pythoncdt has
    wheels for CPython >= 3.10 only: on an older Python nothing is reported, so the installer is
    not offered again and again for a package it cannot get)."""
    if sys.version_info < (3, 10):
        return []
    return missing(OPTIONAL)
#: import names the installer provides
INSTALLABLE = ("laspy", "lazrs")
#: never installed, upgraded or shadowed by the plugin (they come with QGIS)
NEVER_INSTALL = ("numpy", "scipy", "osgeo", "gdal", "pyproj")
#: folder of the QGIS profile (``<profile>/python/<name>``) holding the installed packages
PACKAGES_FOLDER = "lidarcal-packages"

#: import name -> how it is obtained when missing (QGIS packages are named, never pip-installed)
SYSTEM_HINT = {
    "numpy": "numpy", "scipy": "scipy", "pyproj": "pyproj", "matplotlib": "matplotlib",
    "osgeo": "GDAL",
}

#: what each part of the engine needs (decision: the whole engine needs numpy; LAS readers
#: need laspy + lazrs for LAZ; trajectories and CRS need pyproj; correspondences need scipy).
#: Raster-only algorithms (classification, accuracy) work without laspy.
NEEDS = {
    "core": ("numpy", "scipy", "pyproj", "laspy", "lazrs"),
    "raster": ("numpy", "scipy"),   # GDAL grids, classification, accuracy (no LAS reading)
}


class DependencyError(RuntimeError):
    """The installer could not run or failed; the message says why and what to do."""


# -- where ------------------------------------------------------------------------------------
def profile_python_dir():
    """``<QGIS profile>/python`` of the running QGIS (``~/.qgis-lidarcal/python`` outside QGIS)."""
    try:
        from qgis.core import QgsApplication
        base = QgsApplication.qgisSettingsDirPath()
    except Exception:  # pragma: no cover - outside QGIS
        base = ""
    if not base:
        base = os.path.join(os.path.expanduser("~"), ".qgis-lidarcal")
    return os.path.join(os.path.normpath(base), "python")


def packages_dir():
    """The folder the installer writes to: ``<profile>/python/lidarcal-packages``."""
    return os.path.join(profile_python_dir(), PACKAGES_FOLDER)


def add_packages_dir(folder=None):
    """Put the installer's folder first on ``sys.path`` (once); returns it, or None if absent.

    Called when the plugin loads, before anything imports laspy. It holds laspy and lazrs (and
    pythoncdt) only (``--no-deps``), so nothing QGIS ships (numpy, scipy, GDAL, pyproj) can be
    shadowed.
    """
    folder = folder or packages_dir()
    if not os.path.isdir(folder):
        return None
    if folder not in sys.path:
        sys.path.insert(0, folder)
        importlib.invalidate_caches()
    return folder


# -- what is missing --------------------------------------------------------------------------
def missing(names):
    """Import names from ``names`` that cannot be found (without importing them)."""
    out = []
    for name in names:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            out.append(name)
    return out


def platform_python_hint():
    """How to name the QGIS Python in a terminal, per platform (for messages; no subprocess)."""
    if os.name == "nt":
        return "python"  # in the OSGeo4W Shell, the QGIS Python is `python`
    if sys.platform == "darwin":  # the bundle QGIS runs from, else the standard location
        here = os.path.join(os.path.dirname(sys.executable or ""), "bin", "python3")
        return here if os.path.isfile(here) else "/Applications/QGIS.app/Contents/MacOS/bin/python3"
    if os.path.normpath(sys.prefix) != "/usr" and os.path.isfile(os.path.join(sys.prefix, "bin", "python3")):
        return os.path.join(sys.prefix, "bin", "python3")  # e.g. a conda or self-built QGIS
    return "/usr/bin/python3"


def install_command(target=None, python=None):
    """The shell command that installs :data:`PINS` as the plugin's installer does.

    Windows: to type in the *OSGeo4W Shell* (Start menu, QGIS folder); macOS: in Terminal with
    the Python inside the QGIS bundle; Debian/Ubuntu: in a terminal with the system Python that
    QGIS embeds. ``--target`` makes it work where PEP 668 refuses ``pip install --user``.
    """
    target = target or packages_dir()
    python = python or platform_python_hint()
    return '%s -m pip install --no-deps --only-binary=:all: --target "%s" %s' % (
        python, target, " ".join(PINS))


def missing_message(names):
    """Sentence naming the missing packages and how to get them; '' when nothing is missing."""
    if not names:
        return ""
    ours = [n for n in names if n in INSTALLABLE]
    system = [n for n in names if n not in INSTALLABLE]
    plural = len(names) > 1
    parts = ["the Python package%s %s %s not installed for the Python that QGIS uses" % (
        "s" if plural else "", ", ".join(names), "are" if plural else "is")]
    if ours:
        parts.append("install %s with the lidarcal dialog's 'Install missing packages' button or the "
                     "Processing algorithm lidarcal > Setup > Install missing packages, or in a terminal%s: %s"
                     % (" and ".join(ours), " (the OSGeo4W Shell on Windows)" if os.name == "nt" else "",
                        install_command()))
    if system:
        hint = ", ".join(SYSTEM_HINT.get(n, n) for n in system)
        parts.append("%s come%s with QGIS and the plugin never installs %s: on Debian/Ubuntu "
                     "`sudo apt install %s`, on Windows the OSGeo4W installer (Advanced install), on macOS "
                     "reinstall the official QGIS bundle" % (
                         hint, "" if len(system) > 1 else "s", "them" if len(system) > 1 else "it",
                         " ".join("python3-" + SYSTEM_HINT.get(n, n).lower() for n in system)))
    return "; ".join(parts) + "; then restart QGIS"


def require(part="core", extra=()):
    """Raise ``ImportError`` with :func:`missing_message` when a package of ``part`` is absent."""
    add_packages_dir()
    names = missing(tuple(NEEDS.get(part, ())) + tuple(extra))
    if names:
        raise ImportError(missing_message(names))


# -- the QGIS interpreter ---------------------------------------------------------------------
def _candidates():
    """Interpreters that may be the one QGIS embeds (``sys.executable`` is often QGIS itself)."""
    ver = "%d.%d" % sys.version_info[:2]
    exe = sys.executable or ""
    out = []
    if os.path.basename(exe).lower().startswith("python"):
        out.append(exe)
    if os.name == "nt":  # OSGeo4W / standalone: <root>\apps\Python3x\python.exe (sys.prefix)
        for base in (sys.prefix, sys.exec_prefix, getattr(sys, "base_prefix", sys.prefix)):
            out += [os.path.join(base, "python3.exe"), os.path.join(base, "python.exe")]
    elif sys.platform == "darwin":  # QGIS.app/Contents/MacOS/QGIS -> QGIS.app/Contents/MacOS/bin/python3
        here = os.path.dirname(exe)
        out += [os.path.join(here, "bin", "python3"), os.path.join(here, "bin", "python" + ver),
                os.path.join(sys.prefix, "bin", "python3"), os.path.join(sys.prefix, "bin", "python" + ver)]
    else:
        for base in (sys.prefix, sys.exec_prefix, "/usr"):
            out += [os.path.join(base, "bin", "python" + ver), os.path.join(base, "bin", "python3")]
    seen, uniq = set(), []
    for c in out:
        if c and c not in seen and os.path.isfile(c):
            seen.add(c)
            uniq.append(c)
    return uniq


def _env():
    env = dict(os.environ, PIP_NO_INPUT="1", PIP_DISABLE_PIP_VERSION_CHECK="1", PYTHONNOUSERSITE="1")
    env.pop("PYTHONPATH", None)  # QGIS's own python folders are not needed by pip
    return env


def find_python():
    """Path of the Python interpreter QGIS runs (same version as ``sys.version``), or raise.

    On Linux it is /usr/bin/python3.X (the embedded libpython's), on Windows OSGeo4W's
    python.exe under ``sys.prefix``, on macOS the bundle's ``bin/python3``.
    """
    for cand in _candidates():
        try:
            out = subprocess.run([cand, "-c", "import sys; print(sys.version)"], capture_output=True,
                                 text=True, timeout=60, env=_env(), **_no_window())
        except (OSError, subprocess.SubprocessError):
            continue
        if out.returncode == 0 and out.stdout.strip().split()[:1] == sys.version.split()[:1]:
            return cand
    raise DependencyError(
        "could not find the Python %s interpreter that QGIS runs (looked for %s); install laspy and lazrs "
        "by hand in a terminal: %s" % (sys.version.split()[0], ", ".join(_candidates()) or "python3",
                                       install_command()))


def _no_window():
    if os.name == "nt":  # no console window flashing up on Windows
        return {"creationflags": getattr(subprocess, "CREATE_NO_WINDOW", 0)}
    return {}


# -- the installer ----------------------------------------------------------------------------
NETWORK_SIGNS = ("NewConnectionError", "Temporary failure in name resolution", "Name or service not known",
                 "Network is unreachable", "Connection refused", "timed out", "ProxyError", "SSLError",
                 "No matching distribution found", "Could not find a version")


def explain_pip_failure(rc, text, target, find_links=None):
    """One sentence for a failed pip run: no pip, no network, or pip's own last line."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if find_links and "No matching distribution found" in text:
        return ("the folder %s holds no wheel of %s for this Python (CPython %d.%d); download them with "
                "`pip download --no-deps --only-binary=:all: --python-version %d.%d %s` on a machine of the "
                "same system, or install without the folder when PyPI is reachable" % (
                    find_links, " / ".join(PINS), sys.version_info[0], sys.version_info[1],
                    sys.version_info[0], sys.version_info[1], " ".join(PINS)))
    if "No module named pip" in text:
        return ("the Python that QGIS runs has no pip; install it (Debian/Ubuntu: `sudo apt install python3-pip`; "
                "Windows: OSGeo4W installer, package python3-pip; macOS: it comes with the QGIS bundle) and "
                "click 'Install missing packages' again")
    if any(s in text for s in NETWORK_SIGNS):
        return ("pip could not download %s (no network, or a proxy that pip does not know: set HTTPS_PROXY); "
                "on a machine without internet download the two wheels (`pip download --no-deps %s`), "
                "copy them here and give their folder as 'Folder of downloaded wheels'" % (
                    " and ".join(PINS), " ".join(PINS)))
    last = next((ln for ln in reversed(lines) if ln.upper().startswith("ERROR")), lines[-1] if lines else "")
    return "pip failed (exit %s) installing into %s: %s" % (rc, target, last)


def install(progress=None, cancel=None, log=None, find_links=None, python=None, target=None, timeout=600):
    """Install :data:`PINS`, then :data:`OPTIONAL_PINS` where this system has wheels of them, into
    :func:`packages_dir` with the QGIS Python's pip; returns a dict (``pins``: what was installed).

    ``progress(fraction, message)``, ``cancel()`` -> True to stop, ``log(line)`` per pip line.
    pip writes into a temporary folder beside the target that replaces it only when the
    install and an import check succeeded; a failure or cancel leaves the old folder as it was.
    Raises :class:`DependencyError` with what was wrong and what to do.
    """
    def say(f, msg):
        if progress is not None:
            progress(f, msg)

    target = os.path.abspath(target or packages_dir())
    parent = os.path.dirname(target)
    os.makedirs(parent, exist_ok=True)
    say(0.02, "looking for the Python that QGIS runs")
    python = python or find_python()
    say(0.05, "using %s" % python)
    tmp = tempfile.mkdtemp(prefix="." + os.path.basename(target) + ".", suffix=".part", dir=parent)
    text = []
    installed = list(PINS)
    try:
        rc = _pip(python, tmp, PINS, find_links, text, log, say, cancel, timeout, (0.05, 0.7))
        if rc != 0:
            raise DependencyError(explain_pip_failure(rc, "".join(text), target, find_links))
        extra = []
        rc = _pip(python, tmp, OPTIONAL_PINS, find_links, extra, log, say, cancel, timeout, (0.7, 0.85))
        text += extra
        if rc == 0:
            installed += list(OPTIONAL_PINS)
        else:
            why = next((ln.strip() for ln in reversed(extra) if ln.strip().upper().startswith("ERROR")),
                       "pip exit %s" % rc)
            note = ("optional %s not installed (%s): the calibration builds its TINs with scipy's qhull "
                    "instead, which is slower" % (", ".join(OPTIONAL_PINS), why))
            text.append(note + "\n")
            if log is not None:
                log(note)
        got = sorted(os.listdir(tmp))
        bad = [n for n in got if n.split("-")[0].split(".")[0].lower() in NEVER_INSTALL]
        if bad:  # --no-deps makes this impossible; keep the promise checked anyway
            raise DependencyError("pip put %s into %s; refusing to install packages that QGIS provides"
                                  % (", ".join(bad), target))
        say(0.9, "checking that laspy, lazrs, numpy, scipy and GDAL import")
        versions = check_imports(python, tmp)
        _replace(tmp, target)
        tmp = None
    except OSError as exc:
        raise DependencyError("could not run %s: %s; install by hand in a terminal: %s" % (
            python, exc, install_command(target)))
    finally:
        if tmp and os.path.isdir(tmp):
            shutil.rmtree(tmp, ignore_errors=True)
    add_packages_dir(target)
    for name in INSTALLABLE:  # a failed earlier import may be cached as absent
        sys.modules.pop(name, None)
    say(1.0, "installed %s into %s" % (", ".join(installed), target))
    return {"target": target, "python": python, "pins": installed, "versions": versions, "log": "".join(text)}


def _pip(python, folder, pins, find_links, text, log, say, cancel, timeout, span):
    """Run ``pip install --no-deps --only-binary=:all: --target folder pins``; its lines go to
    ``text`` and ``log``, progress within ``span``. Returns pip's exit code; a cancel or the
    timeout raises :class:`DependencyError`."""
    cmd = [python, "-m", "pip", "install", "--no-deps", "--only-binary=:all:", "--no-input",
           "--disable-pip-version-check", "--no-warn-script-location", "--progress-bar", "off",
           "--target", folder] + list(pins)
    if find_links:
        cmd += ["--find-links", str(find_links)]
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          env=_env(), **_no_window()) as proc:
        start, done = time.time(), span[0]
        for line in proc.stdout:
            text.append(line)
            if log is not None:
                log(line.rstrip())
            if line.startswith(("Collecting", "Downloading", "Processing", "Installing", "Successfully")):
                done = min(done + 0.15, span[1])
                say(done, line.strip()[:120])
            if (cancel is not None and cancel()) or time.time() - start > timeout:
                proc.kill()
                proc.wait()
                raise DependencyError("installation %s; nothing was changed" % (
                    "cancelled by the user" if cancel is not None and cancel() else
                    "stopped after %d s" % timeout))
        return proc.wait()


CHECK = ("import sys; sys.path.insert(0, sys.argv[1]); import json, numpy, laspy, lazrs; "
         "r = {'numpy': numpy.__version__, 'laspy': laspy.__version__, "
         "'laspy_file': laspy.__file__, 'numpy_file': numpy.__file__}\n"
         "try:\n import scipy.spatial; r['scipy'] = scipy.__version__\nexcept ImportError: r['scipy'] = None\n"
         "try:\n from osgeo import gdal; r['gdal'] = gdal.__version__\nexcept ImportError: r['gdal'] = None\n"
         "try:\n import pyproj; r['pyproj'] = pyproj.__version__\nexcept ImportError: r['pyproj'] = None\n"
         "print('LIDARCAL ' + json.dumps(r))")


def check_imports(python, folder):
    """Versions of numpy/scipy/laspy/GDAL/pyproj imported by ``python`` with ``folder`` first on the path."""
    import json
    out = subprocess.run([python, "-c", CHECK, folder], capture_output=True, text=True, timeout=120,
                         env=_env(), **_no_window())
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("LIDARCAL ")]
    if out.returncode != 0 or not line:
        tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
        raise DependencyError("the installed packages do not import (%s); nothing was changed; report this "
                              "with your QGIS version" % tail)
    res = json.loads(line[-1][len("LIDARCAL "):])
    if os.path.abspath(res["numpy_file"]).startswith(os.path.abspath(folder)):
        raise DependencyError("numpy would be taken from %s; nothing was changed" % folder)
    return res


def _replace(new, target):
    """Swap ``new`` in as ``target`` (the old folder is removed only after the swap)."""
    old = None
    try:
        if os.path.exists(target):
            old = tempfile.mkdtemp(prefix="." + os.path.basename(target) + ".", suffix=".old",
                                   dir=os.path.dirname(target))
            os.rmdir(old)
            os.replace(target, old)
        os.replace(new, target)
    except OSError as exc:  # Windows: a loaded lazrs .pyd locks the old folder
        if old and os.path.isdir(old) and not os.path.exists(target):
            os.replace(old, target)
        raise DependencyError("could not replace %s (%s): restart QGIS and install again before running "
                              "a lidarcal algorithm" % (target, exc))
    if old:
        shutil.rmtree(old, ignore_errors=True)


class LazyModule:
    """Stands for a module imported on first attribute access (``np = LazyModule('numpy')``).

    Plugin modules use it so that importing them (when QGIS loads the plugin) never needs
    numpy; the import happens inside an algorithm run, after :func:`require` has checked.
    """

    def __init__(self, name):
        self._name = name

    def __getattr__(self, attr):
        return getattr(importlib.import_module(self._name), attr)
