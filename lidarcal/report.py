"""Self-contained HTML report pages (tables and matplotlib figures embedded as PNG).

One file a person can open, mail or archive: no side-car images. Used by ``lidarcal demo``,
``calibrate --report``, ``quality`` and the QGIS plugin. The page starts with a table of contents
of its sections (when it has more than two) and ends with every warning given on it, each with
the section it concerns; numbers never wrap inside a table cell and very small or large ones are
written ``1.23 × 10⁻⁵``.
"""
from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import re
from pathlib import Path
from typing import Iterable, Optional, Sequence

from .io.atomic import atomic_write_text

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;max-width:1100px;color:#222}
h1{border-bottom:2px solid #2b6cb0;padding-bottom:.2em}h2{color:#2b6cb0;margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.92em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#edf2f7}
td{white-space:nowrap}td:first-child,th:first-child{text-align:left;white-space:normal}caption{caption-side:top;text-align:left;font-weight:600;padding:.3em 0}
figure{margin:1em 0}figcaption{font-size:.9em;color:#555}img{max-width:100%}
.meta{color:#666;font-size:.85em}nav.toc{background:#f7fafc;border:1px solid #e2e8f0;padding:.4em 1.2em;margin:1em 0}
nav.toc ol{margin:.3em 0;padding-left:1.4em}nav.toc li{margin:.1em 0}.warn{background:#fff5e6;border-left:4px solid #dd6b20;padding:.4em .8em}
"""


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")
_SCI = re.compile(r"^([+-]?\d+(?:\.\d+)?)e([+-]?\d+)$")


def readable_number(text: str) -> str:
    """``'1.23e-05'`` -> ``'1.23 × 10⁻⁵'``; any other text unchanged."""
    m = _SCI.match(text.strip())
    if not m:
        return text
    mant, exp = m.group(1), int(m.group(2))
    return f"{mant} × 10{str(exp).translate(_SUPERSCRIPT)}"


def _fmt(v) -> str:
    if isinstance(v, float):
        if v != v:
            return "–"
        a = abs(v)
        if a != 0 and (a < 1e-3 or a >= 1e6):
            return readable_number(f"{v:.3g}")
        return f"{v:.4f}".rstrip("0").rstrip(".") if a < 1000 else f"{v:.1f}"
    return html.escape(readable_number(str(v)))


def figure_png(fig, dpi: int = 110) -> bytes:
    """PNG bytes of a matplotlib figure (the figure is closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


class Report:
    """An HTML page built section by section: ``heading``, ``paragraph``, ``table``, ``figure``."""

    def __init__(self, title: str):
        self.title = title
        self._parts: list[str] = []
        self._sections: list[tuple[str, str]] = []      # (anchor, title) of the level-2 headings
        self.warnings: list[tuple[str, str]] = []       # (section it concerns, text)
        self.listed_warnings: list[tuple[str, str]] = []   # what warnings_section listed

    @property
    def section(self) -> str:
        """Title of the current level-2 section ('' before the first)."""
        return self._sections[-1][1] if self._sections else ""

    def heading(self, text: str, level: int = 2) -> "Report":
        if level == 2:
            anchor = f"s{len(self._sections) + 1}"
            self._sections.append((anchor, text))
            self._parts.append(f'<h2 id="{anchor}">{html.escape(text)}</h2>')
        else:
            self._parts.append(f"<h{level}>{html.escape(text)}</h{level}>")
        return self

    def paragraph(self, text: str, css_class: Optional[str] = None) -> "Report":
        cls = f' class="{css_class}"' if css_class else ""
        self._parts.append(f"<p{cls}>{html.escape(text)}</p>")
        return self

    def warning(self, text: str, concerns: Optional[str] = None) -> "Report":
        """A highlighted paragraph, also listed at the end of the page under "Warnings" with what
        it ``concerns`` (default: the current section)."""
        self.warnings.append((concerns or self.section or self.title, text))
        return self.paragraph(text, "warn")

    def html(self, raw: str) -> "Report":
        self._parts.append(raw)
        return self

    def table(self, rows: Iterable[Sequence], header: Optional[Sequence] = None,
              caption: Optional[str] = None) -> "Report":
        out = ["<table>"]
        if caption:
            out.append(f"<caption>{html.escape(caption)}</caption>")
        if header:
            out.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>")
        for r in rows:
            out.append("<tr>" + "".join(f"<td>{_fmt(v)}</td>" for v in r) + "</tr>")
        out.append("</table>")
        self._parts.append("".join(out))
        return self

    def figure(self, fig_or_png, caption: str = "") -> "Report":
        """Embed a matplotlib figure, PNG bytes or a PNG file path."""
        if isinstance(fig_or_png, (bytes, bytearray)):
            data = bytes(fig_or_png)
        elif isinstance(fig_or_png, (str, Path)):
            data = Path(fig_or_png).read_bytes()
        else:
            data = figure_png(fig_or_png)
        b64 = base64.b64encode(data).decode("ascii")
        cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
        self._parts.append(f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{b64}">{cap}</figure>')
        return self

    def extend(self, other: "Report") -> "Report":
        """Append the sections of another page (its headings re-numbered, its warnings kept)."""
        rename = {}
        for anchor, text in other._sections:
            rename[anchor] = f"s{len(self._sections) + 1}"
            self._sections.append((rename[anchor], text))
        for part in other._parts:
            m = re.match(r'<h2 id="(s\d+)">', part)
            self._parts.append(part.replace(m.group(0), f'<h2 id="{rename[m.group(1)]}">', 1) if m else part)
        self.warnings.extend(other.warnings)
        return self

    def warnings_section(self, extra: Iterable[tuple[str, str]] = ()) -> "Report":
        """Append the section "Warnings": every warning of the page, and ``extra`` ones
        (``(what it concerns, text)``, e.g. the log warnings of a run), each text once (with what
        it concerns where it was first given)."""
        seen, rows = set(), []
        for concerns, text in list(self.warnings) + list(extra):
            if text not in seen:
                seen.add(text)
                rows.append((concerns, text))
        self.listed_warnings = rows
        self.heading("Warnings")
        if rows:
            self.table(rows, header=("concerns", "warning"),
                       caption=f"{len(rows)} warning(s) given during the run")
        else:
            self.paragraph("No warning was given.")
        return self

    def _toc(self) -> str:
        if len(self._sections) < 3:
            return ""
        items = "".join(f'<li><a href="#{a}">{html.escape(t)}</a></li>' for a, t in self._sections)
        return f'<nav class="toc"><strong>Contents</strong><ol>{items}</ol></nav>'

    def to_html(self) -> str:
        from . import __version__

        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        body = "\n".join(self._parts)
        return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}</title>"
                f"<style>{_CSS}</style></head><body><h1>{html.escape(self.title)}</h1>"
                f"<p class='meta'>lidarcal {__version__} · {stamp}</p>{self._toc()}{body}</body></html>\n")

    def save(self, path) -> Path:
        """Write the page atomically and return its path."""
        return atomic_write_text(path, self.to_html())

