"""``lidarcal demo``: the whole chain on the built-in simulated mission, ending in one HTML report.

Steps run in order; each is a module ``steps_<name>.py`` in this package with
``run(ctx, report)``. A step that is not installed is skipped; a step that fails is reported on
the page (with its error) and the demo carries on, so a person always gets the report.

``announce`` (e.g. ``print``) receives one line when a step starts and one when it ends, with its
time; a step times its parts with ``ctx.part(name)`` (a context manager) and those times appear
in the report's run-time table under the step, so every time quoted on the page is the one in the
table. Every warning logged during the run (``lidarcal.*`` loggers) is listed at the end of the
report with what it concerns; :attr:`DemoContext.summary` tells what was written.
"""
from __future__ import annotations

import contextlib
import importlib
import logging
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Tuple

from ..progress import sub_progress, tick
from ..report import Report

log = logging.getLogger(__name__)

STEPS = ("calibration", "radiometry", "csm")

#: what a logger's warnings concern, for the report's warning list
_CONCERNS = {"lidarcal.calibration": "calibration", "lidarcal.adjustment": "calibration",
             "lidarcal.quality": "quality assessment", "lidarcal.radiometry": "radiometric correction",
             "lidarcal.csm": "NGA sensor model", "lidarcal.simulate": "simulated mission",
             "lidarcal.raster": "rasters", "lidarcal.classify": "classification"}


@dataclass
class DemoContext:
    out: Path
    mission: object = None
    products: dict = field(default_factory=dict)
    progress: Optional[Callable] = None
    preset: str = "bcit"
    seed: int = 1
    announce: Optional[Callable[[str], None]] = None
    step: str = ""
    #: (step, part, seconds) of every timed part
    parts: List[Tuple[str, str, float]] = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    def say(self, text: str) -> None:
        if self.announce is not None:
            self.announce(text)

    @contextlib.contextmanager
    def part(self, name: str):
        """Time a part of the current step (announced, and listed in the run-time table)."""
        t0 = time.perf_counter()
        yield
        self.record(name, time.perf_counter() - t0)

    def record(self, name: str, seconds: float) -> None:
        """A part of the current step timed elsewhere."""
        self.parts.append((self.step, name, float(seconds)))
        self.say(f"      {name}: {seconds:.1f} s")

    def part_time(self, name: str) -> float:
        return sum(t for s, n, t in self.parts if s == self.step and n == name)


class _WarningLog(logging.Handler):
    """Collects the warnings of the ``lidarcal`` loggers during a run, with the step they came in."""

    def __init__(self, ctx: DemoContext):
        super().__init__(logging.WARNING)
        self.ctx = ctx
        self.rows: List[Tuple[str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        name = record.name
        what = next((v for k, v in _CONCERNS.items() if name == k or name.startswith(k + ".")), name)
        step = f"step {self.ctx.step}: " if self.ctx.step and self.ctx.step != what else ""
        self.rows.append((f"{step}{what}", record.getMessage()))


def _size(path: Path) -> Tuple[int, int]:
    files = [p for p in path.rglob("*") if p.is_file()]
    return len(files), sum(p.stat().st_size for p in files)


def run_demo(out, preset: str = "bcit", seed: int = 1, progress=None, steps=STEPS,
             announce: Optional[Callable[[str], None]] = None) -> Path:
    """Simulate the mission into ``out/mission`` and run every step; returns the report path.

    ``announce(line)`` gets a line per step (start, end with its time) and a last line saying
    where the report is and how much the demo wrote.
    """
    from ..simulate import simulate

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = Report(f"lidarcal demo: simulated '{preset}' mission")
    ctx = DemoContext(out=out, progress=progress, preset=preset, seed=seed, announce=announce)
    catcher = _WarningLog(ctx)
    root = logging.getLogger("lidarcal")
    root.addHandler(catcher)
    n = len(steps) + 1
    t_start = time.perf_counter()
    try:
        ctx.step = "simulate"
        ctx.say(f"[1/{n}] simulate the '{preset}' mission (seed {seed}) into {out / 'mission'}")
        t0 = time.perf_counter()
        ctx.mission = simulate(preset=preset, out_dir=out / "mission", seed=seed,
                               progress=sub_progress(progress, 0.0, 1.0 / n))
        timings = [("simulate", time.perf_counter() - t0, "ok")]
        ctx.say(f"      {len(ctx.mission.strip_paths)} strips in {timings[0][1]:.1f} s")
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
            ctx.step = name
            ctx.say(f"[{i + 1}/{n}] {name}")
            tick(progress, i / n, f"demo: {name}")
            ctx.progress = sub_progress(progress, i / n, (i + 1) / n)
            t1 = time.perf_counter()
            try:
                mod.run(ctx, report)
                status = "ok"
            except Exception as exc:  # the report must still come out
                msg = f"demo step {name} failed: {type(exc).__name__}: {exc}"
                log.error(msg)
                report.heading(f"{name}: failed")
                report.warning(msg, concerns=f"step {name}")
                report.html("<pre>" + traceback.format_exc()[-3000:] + "</pre>")
                status = f"failed: {exc}"
            timings.append((name, time.perf_counter() - t1, status))
            ctx.say(f"      {name} {'done' if status == 'ok' else status} in {timings[-1][1]:.1f} s")
        ctx.step = ""
        report.heading("Run times")
        rows = []
        for name, t, status in timings:
            rows.append((name, f"{t:.1f} s", status))
            rows.extend((f"{name} › {part}", f"{dt:.1f} s", "") for s, part, dt in ctx.parts if s == name)
        rows.append(("total", f"{time.perf_counter() - t_start:.1f} s", ""))
        report.table(rows, header=("step", "time", "status"),
                     caption="Wall-clock time of each step and of its parts (the times quoted above)")
    finally:
        root.removeHandler(catcher)
    report.warnings_section(catcher.rows)
    path = report.save(out / "report.html")
    n_files, n_bytes = _size(out)
    n_warn = len(report.listed_warnings)
    ctx.summary = {"report": str(path), "files": n_files, "bytes": n_bytes,
                   "seconds": time.perf_counter() - t_start, "warnings": n_warn}
    ctx.say(f"report: {path.resolve()}")
    ctx.say(f"wrote {n_files} files, {n_bytes / 1e6:.0f} MB in {out.resolve()} "
            f"in {ctx.summary['seconds']:.0f} s; {n_warn} warning(s), listed at the end of the report")
    tick(progress, 1.0, "demo done")
    return path
