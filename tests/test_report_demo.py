"""The HTML report and the demo's account of a run: table of contents, readable numbers, every
warning with what it concerns (the ICPatch non-convergence naming its pair), legends of plotted
strips only, a line per demo step and the size of what it wrote."""
from __future__ import annotations

import logging
import re
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from lidarcal.quality import assess_arrays, profile_figure, strip_pair_transform
from lidarcal.report import Report, readable_number


def _surface(n_side=120, spacing=0.8, seed=0):
    """A rolling surface with two raised blocks (every ICPatch parameter is observable)."""
    rng = np.random.default_rng(seed)
    g = np.arange(n_side) * spacing
    x, y = np.meshgrid(g, g)
    x = x.ravel() + rng.uniform(-0.3, 0.3, x.size)
    y = y.ravel() + rng.uniform(-0.3, 0.3, y.size)
    z = 3 * np.sin(x / 15.0) + 2 * np.cos(y / 11.0) + 0.02 * x
    z += np.where((abs(x - 30) < 8) & (abs(y - 40) < 6), 6.0, 0.0)
    z += np.where((abs(x - 70) < 6) & (abs(y - 65) < 9), 4.0 + 0.3 * (x - 70), 0.0)
    return np.column_stack([x, y, z])


def test_readable_numbers():
    assert readable_number("1.23e-05") == "1.23 × 10⁻⁵"
    assert readable_number("-4e+12") == "-4 × 10¹²"
    assert readable_number("0.5") == "0.5"
    assert readable_number("strip1") == "strip1"


def test_report_has_a_table_of_contents_and_lists_every_warning():
    rep = Report("t")
    rep.heading("Calibration")
    rep.table([[1.5e-7, "2.5e-06", "x"]], header=("a", "b", "c"))
    rep.warning("correlation 0.93", concerns="calibration: dY, dw")
    rep.heading("Quality")
    rep.warning("pair 1-2 did not converge")
    other = Report("o")
    other.heading("Radiometry")
    other.warning("grazing angles clipped")
    rep.extend(other)
    rep.warnings_section([("step csm: NGA sensor model", "a logged warning")])
    page = rep.to_html()
    toc = page[page.index("<nav"):page.index("</nav>")]
    assert re.findall(r'href="#(s\d)">([^<]+)<', toc) == [("s1", "Calibration"), ("s2", "Quality"),
                                                          ("s3", "Radiometry"), ("s4", "Warnings")]
    for anchor in ("s1", "s2", "s3", "s4"):
        assert page.count(f'<h2 id="{anchor}">') == 1
    assert "1.5 × 10⁻⁷" in page and "2.5 × 10⁻⁶" in page and "e-0" not in page
    assert "td{white-space:nowrap}" in page
    warn = page[page.index('<h2 id="s4">'):]
    assert "4 warning(s)" in warn
    for concerns, text in (("calibration: dY, dw", "correlation 0.93"), ("Quality", "pair 1-2 did not converge"),
                           ("Radiometry", "grazing angles clipped"), ("step csm: NGA sensor model", "a logged warning")):
        assert f"<td>{concerns}</td><td>{text}</td>" in warn


def test_icpatch_non_convergence_names_its_pair_and_reaches_the_report(caplog):
    a = _surface()
    b = _surface(seed=1) + np.array([0.3, -0.2, 0.15])
    with caplog.at_level(logging.WARNING, logger="lidarcal"):
        t = strip_pair_transform(a, b, max_iterations=1, label="pair 1-2 (north, south) before")
    assert not t.converged and t.last_update > 5e-4
    assert any(r.getMessage().startswith("pair 1-2 (north, south) before: ICPatch did not converge in 1 ")
               for r in caplog.records)
    res = assess_arrays([a, b], names=["north", "south"], icpatch={"max_iterations": 1}, profile=False)
    assert any(w.startswith("pair 1-2 (north, south) before calibration: ICPatch did not converge in 1 ")
               for w in res.warnings), res.warnings
    page = res.report(Report("q")).warnings_section().to_html()
    assert "<td>quality assessment</td><td>pair 1-2 (north, south) before calibration: ICPatch" in page
    # converged with the default iterations: no warning
    res = assess_arrays([a, b], names=["north", "south"], profile=False)
    assert res.pairs[0]["before"].converged and not res.warnings
    assert res.pairs[0]["before"].params[:3] == pytest.approx([0.3, -0.2, 0.15], abs=0.02)


def test_profile_legend_names_only_the_plotted_strips():
    a = _surface()
    far = a + np.array([500.0, 0.0, 0.0])          # nowhere near the profile line
    fig = profile_figure([a, a + 0.05, far], start_xy=(10, 40), end_xy=(50, 40),
                         names=["strip1", "strip2", "strip3"])
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels == ["strip1", "strip2"]


def test_demo_announces_each_step_lists_logged_warnings_and_says_what_it_wrote(tmp_path, monkeypatch):
    import lidarcal.demo as demo
    import lidarcal.simulate as simulate

    def fake_simulate(preset, out_dir, seed, progress=None):
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True)
        (out_dir / "strip1.laz").write_bytes(b"x" * 1000)
        return types.SimpleNamespace(out=out_dir, strip_paths=[out_dir / "strip1.laz"], biases={})

    step = types.ModuleType("lidarcal.demo.steps_fake")

    def run(ctx, report):
        with ctx.part("first part"):
            (ctx.out / "product.bin").write_bytes(b"y" * 2_000_000)
        report.heading("Fake step")
        report.warning("a warning on the page")
        logging.getLogger("lidarcal.radiometry").warning("a warning on the page")   # listed once
        logging.getLogger("lidarcal.quality.icpatch").warning("ICPatch of pair 1-2 (a, b) after did not converge")

    step.run = run
    monkeypatch.setitem(sys.modules, "lidarcal.demo.steps_fake", step)
    monkeypatch.setattr(simulate, "simulate", fake_simulate)
    lines = []
    path = demo.run_demo(tmp_path / "out", preset="small", steps=("fake",), announce=lines.append)
    assert lines[0].startswith("[1/2] simulate the 'small' mission")
    assert lines[2] == "[2/2] fake"
    assert re.fullmatch(r" +first part: \d+\.\d s", lines[3])
    assert lines[-2] == f"report: {path.resolve()}"
    size = sum(p.stat().st_size for p in (tmp_path / "out").rglob("*") if p.is_file())
    assert re.fullmatch(rf"wrote 3 files, {size / 1e6:.0f} MB in .*out in \d+ s; 2 warning\(s\), listed at the end "
                        "of the report", lines[-1])
    page = path.read_text(encoding="utf-8")
    assert '<nav class="toc">' in page
    times = page[page.index(">Run times<"):]
    assert re.search(r"<td>fake › first part</td><td>\d+\.\d s</td>", times)
    warn = page[page.index(">Warnings<"):]
    assert "<td>Fake step</td><td>a warning on the page</td>" in warn
    assert "<td>step fake: quality assessment</td><td>ICPatch of pair 1-2 (a, b) after did not converge</td>" in warn
