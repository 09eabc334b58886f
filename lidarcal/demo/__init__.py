"""``lidarcal demo``: the whole chain on the built-in simulated mission, ending in one HTML report.

Steps run in order; each is a module ``steps_<name>.py`` in this package with
``run(ctx, report)``. A step that is not installed is skipped; a step that fails is reported on
the page (with its error) and the demo carries on, so a person always gets the report.
"""
from __future__ import annotations

import importlib
import logging
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from ..progress import sub_progress, tick
from ..report import Report

log = logging.getLogger(__name__)

STEPS = ("calibration", "radiometry", "csm")


@dataclass
class DemoContext:
    out: Path
    mission: object = None
    products: dict = field(default_factory=dict)
    progress: Optional[Callable] = None
    preset: str = "bcit"
    seed: int = 1


def run_demo(out, preset: str = "bcit", seed: int = 1, progress=None, steps=STEPS) -> Path:
    """Simulate the mission into ``out/mission`` and run every step; returns the report path."""
    from ..simulate import simulate

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = Report(f"lidarcal demo: simulated '{preset}' mission")
    ctx = DemoContext(out=out, progress=progress, preset=preset, seed=seed)
    n = len(steps) + 1
    t0 = time.perf_counter()
    ctx.mission = simulate(preset=preset, out_dir=out / "mission", seed=seed,
                           progress=sub_progress(progress, 0.0, 1.0 / n))
    timings = [("simulate", time.perf_counter() - t0, "ok")]
    report.heading("Mission")
    report.paragraph(f"Simulated preset '{preset}' (seed {seed}) in {ctx.mission.out}: "
                     f"{len(ctx.mission.strip_paths)} strips.")
    if getattr(ctx.mission, "biases", None):
        from ..biasmodel import ANGLE_PARAMS, to_display

        report.table([(k, to_display(k, v), "arcsec" if k in ANGLE_PARAMS else ("m" if k in ("dX", "dY", "dZ", "dr") else ""))
                      for k, v in ctx.mission.biases.items()], header=("bias", "injected", "unit"),
                     caption="Injected system biases (docs/conventions.md Section 2)")
    for i, name in enumerate(steps, start=1):
        try:
            mod = importlib.import_module(f"{__name__}.steps_{name}")
        except ModuleNotFoundError as exc:
            log.info("demo step %s not available: %s", name, exc)
            continue
        tick(progress, i / n, f"demo: {name}")
        ctx.progress = sub_progress(progress, i / n, (i + 1) / n)
        t1 = time.perf_counter()
        try:
            mod.run(ctx, report)
            timings.append((name, time.perf_counter() - t1, "ok"))
        except Exception as exc:  # the report must still come out
            log.error("demo step %s failed: %s", name, exc)
            report.heading(f"{name}: failed")
            report.warning(f"{type(exc).__name__}: {exc}")
            report.html("<pre>" + traceback.format_exc()[-3000:] + "</pre>")
            timings.append((name, time.perf_counter() - t1, f"failed: {exc}"))
    report.heading("Run times")
    report.table([(n_, f"{t:.1f} s", s) for n_, t, s in timings], header=("step", "time", "status"))
    path = report.save(out / "report.html")
    tick(progress, 1.0, "demo done")
    return path
