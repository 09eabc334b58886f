"""Shared fixtures: simulated missions (made once per session, or cached across sessions in
``$LIDARCAL_TEST_CACHE``), the real samples in ``../shared/data/real``, and a PROJ set-up."""
from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
from pathlib import Path

import pytest

import lidarcal  # noqa: F401  (sets PROJ_DATA for Debian's pyproj in a venv)

REPO = Path(__file__).resolve().parents[1]


def _shared_dir() -> Path:
    env = os.environ.get("LIDARCAL_SHARED")
    return Path(env) if env else REPO.parent / "shared"


REAL_DATA = _shared_dir() / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.skip(f"real samples not found at {REAL_DATA} (set LIDARCAL_SHARED)")
    return REAL_DATA


@contextlib.contextmanager
def _locked(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _simulator_hash() -> str:
    """Hash of the simulator's and I/O's sources: a changed simulator never reuses a stale cache."""
    import hashlib

    h = hashlib.sha1()
    for sub in ("simulate", "io", "sensor"):
        for f in sorted((REPO / "lidarcal" / sub).rglob("*.py")):
            h.update(f.read_bytes())
    for f in ("trajectory.py", "atmosphere.py", "biasmodel.py"):
        p = REPO / "lidarcal" / f
        if p.exists():
            h.update(p.read_bytes())
    return h.hexdigest()[:10]


# GNSS/INS errors switched off (everything else of the preset kept): the mission on which the
# bias tolerances are not limited by the navigation errors
NO_NAV = {"gnss_sigma_m": [0.0, 0.0, 0.0], "ins_sigma_deg": [0.0, 0.0, 0.0]}


def _mission(tmp_path_factory, preset: str, zero: bool, seed: int = 1, overrides=None, tag: str = ""):
    """A simulated mission, made once and cached in $LIDARCAL_TEST_CACHE (default
    tests/.cache, git-ignored) under a key that includes a hash of the simulator's code."""
    from lidarcal.simulate import Mission, simulate

    cache = os.environ.get("LIDARCAL_TEST_CACHE")
    name = f"{preset}-{'zero' if zero else 'biased'}{tag}-seed{seed}-{_simulator_hash()}"
    root = Path(cache) if cache else REPO / "tests" / ".cache" / "missions"
    out = root / name
    marker = out / ".complete"
    with _locked(root / f".{name}.lock"):
        if not marker.exists():
            if out.exists():
                shutil.rmtree(out)
            out.mkdir(parents=True)
            biases = None
            if zero:
                from lidarcal.biasmodel import PARAM_NAMES

                biases = {k: 0.0 for k in PARAM_NAMES}
            simulate(preset=preset, out_dir=out, seed=seed, biases=biases, overrides=overrides)
            marker.write_text("ok\n")
    return Mission.load(out)


@pytest.fixture(scope="session")
def small_mission(tmp_path_factory):
    return _mission(tmp_path_factory, "small", zero=False)


@pytest.fixture(scope="session")
def small_mission_zero(tmp_path_factory):
    return _mission(tmp_path_factory, "small", zero=True)


@pytest.fixture(scope="session")
def bcit_mission(tmp_path_factory):
    return _mission(tmp_path_factory, "bcit", zero=False)


@pytest.fixture(scope="session")
def bcit_mission_zero(tmp_path_factory):
    return _mission(tmp_path_factory, "bcit", zero=True)


@pytest.fixture(scope="session")
def bcit_mission_nonav(tmp_path_factory):
    return _mission(tmp_path_factory, "bcit", zero=False, overrides=NO_NAV, tag="-nonav")
