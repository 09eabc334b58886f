"""Classification accuracy from check points (Habib Tables 6-7, docs/conventions.md Section 6).

Confusion matrix rows are the classification, columns the reference. With ``p_ij = n_ij / n``:

- overall accuracy ``p0 = sum_i p_ii``;
- overall kappa ``(p0 - pc) / (1 - pc)``, ``pc = sum_i p_i+ p_+i`` (Habib's "average kappa
  coefficient": Table 6 gives 0.442 = the overall kappa of its matrix);
- per-class conditional kappa ``(p_ii - p_i+ p_+i) / (p_i+ - p_i+ p_+i)`` (the "KC" column of
  Habib Tables 6-7, computed along the classification rows);
- producer's accuracy ``n_ii / n_+i`` (column), user's accuracy ``n_ii / n_i+`` (row).

A class with no samples in its row or column gets NaN for the figures that divide by them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np

from .errors import InputError


def confusion_matrix(classified, reference, labels: Optional[Sequence[int]] = None,
                     ignore: Sequence[int] = (0,)) -> np.ndarray:
    """Counts ``cm[i, j]`` of samples classified as ``labels[i]`` whose reference is ``labels[j]``.

    ``labels`` defaults to the sorted union of both inputs less ``ignore`` (0 = unclassified /
    no reference). Pairs where either side is in ``ignore`` or not in ``labels`` are dropped.
    """
    c = np.asarray(classified).ravel()
    r = np.asarray(reference).ravel()
    if c.shape != r.shape:
        raise InputError(f"{c.size} classified values for {r.size} reference values; give one of each per check point")
    if np.issubdtype(c.dtype, np.floating):
        ok = np.isfinite(c)
        c, r = c[ok], r[ok]
    c = c.astype(np.int64)
    r = r.astype(np.int64)
    if labels is None:
        labels = sorted(set(np.unique(c).tolist()) | set(np.unique(r).tolist()))
        labels = [v for v in labels if v not in set(ignore)]
    labels = np.asarray(labels, dtype=np.int64)
    if labels.size == 0:
        raise InputError("no class labels to compare; check the reference field and the class raster")
    lut_c = _lookup(c, labels)
    lut_r = _lookup(r, labels)
    m = (lut_c >= 0) & (lut_r >= 0)
    k = labels.size
    return np.bincount(lut_c[m] * k + lut_r[m], minlength=k * k).reshape(k, k)


def _lookup(values, labels):
    order = np.argsort(labels)
    s = labels[order]
    idx = np.searchsorted(s, values)
    idx = np.clip(idx, 0, s.size - 1)
    hit = s[idx] == values
    return np.where(hit, order[idx], -1)


@dataclass
class AccuracyReport:
    """Accuracy figures of one confusion matrix (rows classification, columns reference)."""

    matrix: np.ndarray
    labels: List[int]
    names: List[str]
    overall_accuracy: float
    kappa: float
    conditional_kappa: np.ndarray
    producers_accuracy: np.ndarray
    users_accuracy: np.ndarray
    n: int

    def table(self, digits: int = 3):
        """(header, rows) in the layout of Habib Tables 6-7 (counts, Total, KC, PA, UA)."""
        header = [""] + self.names + ["Total", "KC", "User's", "Producer's"]
        rows = []
        row_tot = self.matrix.sum(axis=1)
        for i, name in enumerate(self.names):
            rows.append([name] + [int(v) for v in self.matrix[i]] + [int(row_tot[i]),
                        _fmt(self.conditional_kappa[i], digits), _fmt(self.users_accuracy[i], digits),
                        _fmt(self.producers_accuracy[i], digits)])
        rows.append(["Total"] + [int(v) for v in self.matrix.sum(axis=0)] + [int(self.n), "", "", ""])
        return header, rows

    def text(self) -> str:
        header, rows = self.table()
        cells = [header] + [[str(c) for c in r] for r in rows]
        widths = [max(len(str(r[i])) for r in cells) for i in range(len(header))]
        lines = ["  ".join(str(c).rjust(w) for c, w in zip(r, widths)) for r in cells]
        lines.append(f"Overall accuracy = {100 * self.overall_accuracy:.1f}%   "
                     f"Kappa coefficient = {self.kappa:.3f}   (n = {self.n})")
        return "\n".join(lines)

    def to_dict(self) -> Dict:
        return {
            "labels": [int(v) for v in self.labels],
            "names": list(self.names),
            "confusion_matrix": self.matrix.astype(int).tolist(),
            "rows": "classification",
            "columns": "reference",
            "n": int(self.n),
            "overall_accuracy": float(self.overall_accuracy),
            "kappa": float(self.kappa),
            "conditional_kappa": {n: _num(v) for n, v in zip(self.names, self.conditional_kappa)},
            "producers_accuracy": {n: _num(v) for n, v in zip(self.names, self.producers_accuracy)},
            "users_accuracy": {n: _num(v) for n, v in zip(self.names, self.users_accuracy)},
        }


def _fmt(v, digits):
    return "" if not np.isfinite(v) else f"{v:.{digits}f}"


def _num(v):
    return None if not np.isfinite(v) else float(v)


def accuracy_report(cm, labels: Optional[Sequence[int]] = None,
                    names: Optional[Sequence[str]] = None) -> AccuracyReport:
    """Overall accuracy, overall kappa, conditional kappa, producer's/user's accuracy (docs/conventions.md Section 6)."""
    cm = np.asarray(cm, dtype=float)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1] or cm.shape[0] == 0:
        raise InputError(f"confusion matrix must be square and non-empty, got shape {cm.shape}")
    if np.any(cm < 0):
        raise InputError("confusion matrix has negative counts")
    n = cm.sum()
    if n <= 0:
        raise InputError("confusion matrix is all zeros: no check point was classified; check extents and fields")
    k = cm.shape[0]
    labels = list(range(1, k + 1)) if labels is None else [int(v) for v in labels]
    names = [str(v) for v in labels] if names is None else [str(v) for v in names]
    if len(labels) != k or len(names) != k:
        raise InputError(f"{len(labels)} labels / {len(names)} names for a {k}x{k} matrix")
    p = cm / n
    diag = np.diag(p)
    rows = p.sum(axis=1)   # p_i+ (classification)
    cols = p.sum(axis=0)   # p_+i (reference)
    p0 = diag.sum()
    pc = float(np.sum(rows * cols))
    with np.errstate(invalid="ignore", divide="ignore"):
        kappa = (p0 - pc) / (1.0 - pc) if pc < 1.0 else np.nan
        ck = (diag - rows * cols) / (rows - rows * cols)
        pa = np.diag(cm) / cm.sum(axis=0)
        ua = np.diag(cm) / cm.sum(axis=1)
    return AccuracyReport(cm.astype(np.int64) if np.all(cm == np.round(cm)) else cm, labels, names,
                          float(p0), float(kappa), ck, pa, ua, int(round(n)))
