"""Strip pairs: parsing a user's ``--pairs``, finding the overlapping ones, naming how two flight
lines relate.

Shared by :mod:`lidarcal.calibration` and :mod:`lidarcal.quality`. Strips are numbered 1..n
in the order they are read; pairs are returned 0-based.
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np

from .errors import InputError


def is_auto(pairs) -> bool:
    """True for ``None`` or ``'auto'`` (find overlapping pairs automatically)."""
    return pairs is None or (isinstance(pairs, str) and pairs.strip().lower() == "auto")


def parse_pairs(pairs, n: int) -> Optional[List[Tuple[int, int]]]:
    """'auto' -> None; '1-2,3-4' (or '1&2', or [(1, 2), ...]; 1-based) -> 0-based index tuples."""
    if is_auto(pairs):
        return None
    items = pairs.split(",") if isinstance(pairs, str) else list(pairs)
    out = []
    for item in items:
        try:
            if isinstance(item, str):
                a, b = (int(v) for v in item.strip().replace("&", "-").split("-"))
            else:
                a, b = (int(v) for v in item)
        except ValueError:
            raise InputError(f"cannot read strip pair {item!r}: write pairs as 1-2,3-4 (1-based strip numbers "
                             "in the order given) or 'auto'") from None
        if not (1 <= a <= n and 1 <= b <= n) or a == b:
            raise InputError(f"strip pair {a}-{b} is invalid: strips are numbered 1..{n} in the order given, "
                             "and a pair needs two different strips")
        out.append((a - 1, b - 1))
    if not out:
        raise InputError("--pairs lists no strip pair; write 1-2,3-4 or 'auto'")
    return out


def relation(ka: float, kb: float) -> str:
    """'same', 'opposite' or 'crossing' (within 30 degrees) for two headings in radians."""
    if not (np.isfinite(ka) and np.isfinite(kb)):
        return "unknown"
    d = abs((ka - kb + np.pi) % (2 * np.pi) - np.pi)
    return "same" if d < np.radians(30) else ("opposite" if d > np.radians(150) else "crossing")


def overlapping_pairs(clouds, min_overlap: float = 0.05, max_points: int = 20_000, cell: float = 10.0):
    """Every pair ``(i, j)``, ``i < j``, of ``clouds`` ((n, 2+) arrays) whose footprints overlap by at
    least ``min_overlap`` of the smaller one (:func:`lidarcal.correspondence.overlap_fraction` on
    ``cell`` squares, each cloud thinned to about ``max_points``).

    Returns ``(chosen, fractions)``: the chosen pairs in order, and the overlap of every pair
    tried, ``{(i, j): fraction}`` (the skipped ones too, for the messages).
    """
    from .correspondence import overlap_fraction

    thin = [np.asarray(c)[:: max(1, len(c) // max_points)] for c in clouds]
    chosen, fractions = [], {}
    for i in range(len(thin)):
        for j in range(i + 1, len(thin)):
            f = float(overlap_fraction(thin[i], thin[j], cell=cell))
            fractions[(i, j)] = f
            if f >= min_overlap:
                chosen.append((i, j))
    return chosen, fractions
