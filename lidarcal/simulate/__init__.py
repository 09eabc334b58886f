"""The mission simulator: a physically faithful airborne LiDAR test bed with known truth.

``simulate(preset, out_dir, seed, biases, overrides, progress) -> Mission`` builds an analytic
scene (:mod:`.scene`: terrain with slopes of every aspect, buildings with flat, pitched and
hipped roofs in varied orientations, trees that give multiple returns, land cover classes),
flies the strips of the preset (:mod:`.flight`: heading, height, speed, oscillating mirror,
PRF, wandering attitude, correlated GNSS errors), casts every pulse with the *true* sensor
parameters (:mod:`.raycast`, NGA Eq. 3 through :func:`lidarcal.sensor.pointscanner.forward_local`)
and stores the points as the system computes them with the *nominal* parameters
(:mod:`.run`), so that ``X_stored - X_true ~= A(x, z, k, beta) @ delta`` (Habib Eq. 7-8,
docs/conventions.md Section 2) plus the noise. Intensities follow the radar equation (conventions
Section 5) and are quantised to uint16. Files: see :mod:`.mission`.

Land cover codes (= LAS classification written): 2 soil, 3 grass, 5 tree, 6 built-up.

Decisions where the spec is silent are recorded in the module docstrings; the main ones:
the world is the projected map frame treated as Cartesian (the local-level model of
``forward_local``: grid scale factor and earth curvature are not simulated); heading wander
and crab are about the grid heading; the SBET carries the true heading and the CSV the grid
heading; LAZ point format 6.
"""
from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pyproj

from ..errors import InputError
from ..progress import sub_progress, tick
from .mission import Mission, project_origin, write_outputs, write_strip
from .presets import DEFAULT_BIASES, PRESETS, ZERO_BIASES
from .run import NOISE_FREE, build, resolve_biases, resolve_settings
from .scene import BUILT, CLASS_NAMES, GRASS, SOIL, TREE

log = logging.getLogger(__name__)

__all__ = ["simulate", "Mission", "PRESETS", "DEFAULT_BIASES", "ZERO_BIASES", "NOISE_FREE",
           "SOIL", "GRASS", "TREE", "BUILT", "CLASS_NAMES"]


def simulate(preset: str = "small", out_dir=None, seed: int = 1, biases=None, overrides=None,
             progress=None, workers: int = 1) -> Mission:
    """Simulate mission ``preset`` ('small' or 'bcit') into ``out_dir``; deterministic per seed.

    ``biases``: None (the preset defaults, Habib Table 2 exp. II), 'zero', a dict name -> value
    in docs/conventions.md Section 2 units (m, rad, unitless; missing names keep the defaults) or JSON
    text / a JSON file path. ``overrides``: dict of settings replacing the preset's (see
    :mod:`.presets`; e.g. ``NOISE_FREE`` switches off wander and noise). ``progress``: callable
    ``progress(fraction, message)``. ``workers``: processes simulating strips in parallel
    (the result does not depend on it; 1, the default, stays in this process).
    """
    if out_dir is None:
        raise InputError("simulate needs an output folder (out_dir / --out DIR)")
    try:
        seed = int(seed)
    except (TypeError, ValueError):
        raise InputError(f"seed must be an integer, got {seed!r}") from None
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} exists and is not a folder; choose another --out")
    settings = resolve_settings(preset, overrides)
    b = resolve_biases(biases)
    t0 = time.perf_counter()
    tick(progress, 0.0, "building the scene")
    origin = project_origin(settings)
    out.mkdir(parents=True, exist_ok=True)
    crs = pyproj.CRS.from_user_input(settings["crs"])
    # each strip's LAZ is written in a worker thread while the next strip is simulated (the
    # large numpy operations release the interpreter lock; lazrs holds it, but codes on its
    # own threads: docs/scale.md, section 1)
    pool = ThreadPoolExecutor(max_workers=1)
    futures = []

    def on_strip(k, line, st):
        futures.append(pool.submit(write_strip, out, settings, line, st, settings["strips"][k], origin, crs))

    try:
        scene, lines, _, control, extra = build(settings, b, seed, sub_progress(progress, 0.0, 0.85),
                                                on_strip=on_strip, workers=int(workers))
        written = []
        for k, f in enumerate(futures):
            written.append(f.result())
            tick(progress, 0.85 + 0.1 * (k + 1) / len(futures), f"wrote {written[-1][0].name}")
    finally:
        pool.shutdown(wait=True)
    log.info("simulated and wrote %d points in %.1f s", sum(w[2]["points"] for w in written),
             time.perf_counter() - t0)
    m = write_outputs(out, settings, b, seed, scene, lines, written, control, extra, origin)
    tick(progress, 1.0, "done")
    log.info("mission written to %s in %.1f s", out, time.perf_counter() - t0)
    return m
