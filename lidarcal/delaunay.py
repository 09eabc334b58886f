"""The 2-D Delaunay triangulation of a tile's points (the TIN of Habib Section 2.3.1), as the
arrays the patch search walks: ``simplices`` and ``neighbors`` in scipy's layout.

Decision (docs/scale.md *Calibration speed, fourth round*): the triangulation is built with CDT
(PyPI ``pythoncdt``, MPL-2.0; Bowyer-Watson insertion in a kd-tree order with Shewchuk's exact
predicates) when it is installed, else with qhull (``scipy.spatial.Delaunay``). On the 360
tiles of the 6-strip benchmark mission (2,900 points each) CDT took 3.7 ms a tile against
qhull's 10.3 ms, and gave the same triangles on every tile (the calibration's SHA-1 did not
change). The Delaunay triangulation of points in general position is unique, so the two can
differ only where four or more points lie on one circle (a regular grid, a regular scan
pattern). There CDT's exact predicates give a Delaunay triangulation, and qhull's merging of
nearly cocircular facets may not: on the NCALM Titan scan cycle (6,184 points, cm coordinates
on regular scan lines), 86 of 12,349 triangles differ, both cover the same hull, and qhull's
leave points inside some circumcircles (tests/test_delaunay.py).

Rules, the same on both paths:

- duplicate points (equal x and y) are triangulated once: the first in input order is the
  vertex, the others are in no triangle (qhull: "coplanar" points);
- fewer than three distinct points, or all of them on one line, raise qhull's ``QhullError``
  (CDT gives no triangle there; qhull is asked, so the error and its message are qhull's);
- non-finite coordinates go to qhull, which refuses them with ``ValueError``.
"""
from __future__ import annotations

from typing import Tuple

import numpy as np
from scipy.spatial import Delaunay

try:        # optional: the faster triangulation (pyproject dependency; a plain scipy works too)
    import pythoncdt as _cdt
except ImportError:          # pragma: no cover - exercised by monkeypatching ``_cdt`` in the tests
    _cdt = None

# CDT's neighbour k lies across the edge (v_k, v_k+1); scipy's neighbour j is opposite vertex j
_TO_SCIPY = [1, 2, 0]


def backend() -> str:
    """``'cdt'`` or ``'qhull'``: what :func:`delaunay` uses here."""
    return "qhull" if _cdt is None else "cdt"


def _first_unique(p: np.ndarray) -> np.ndarray:
    """Indices (ascending) of the first point of each distinct (x, y) in ``p`` (n, 2)."""
    v = np.ascontiguousarray(p).view(np.complex128).ravel()      # sorts by x, then y
    order = np.argsort(v, kind="stable")
    s = v[order]
    first = np.ones(s.size, bool)
    first[1:] = s[1:] != s[:-1]
    return np.sort(order[first])


def _cdt_arrays(p: np.ndarray):
    t = _cdt.Triangulation(_cdt.VertexInsertionOrder.AUTO, _cdt.IntersectingConstraintEdges.NOT_ALLOWED, 0.0)
    t.insert_vertices(p)
    t.erase_super_triangle()
    tt = t.triangles_array(copy=False)
    simplices = tt["vertices"].astype(np.intc)              # scipy's index type (int32)
    nb = tt["neighbors"][:, _TO_SCIPY].view(np.intc)         # NO_NEIGHBOR (2^32 - 1) is -1
    return simplices, np.ascontiguousarray(nb)


def delaunay(xy) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(points, simplices, neighbors)`` of the Delaunay triangulation of ``xy`` (n, 2+):
    ``points`` (n, 2) float, ``simplices`` (t, 3) int32 indices into them, ``neighbors`` (t, 3) the
    triangle opposite each vertex (-1 at the hull), as ``scipy.spatial.Delaunay``. Module
    docstring for the rules; raises ``QhullError`` / ``ValueError`` as scipy does."""
    p = np.ascontiguousarray(np.asarray(xy, float)[:, :2])
    if p.shape[0] == 0 or not np.isfinite(p).all():
        tin = Delaunay(p)                       # raises ValueError, as scipy does
        return tin.points, tin.simplices, tin.neighbors
    # duplicates first (0.2 ms a tile): CDT refuses them, qhull would keep any one of them
    keep = _first_unique(p)
    q = p if keep.size == p.shape[0] else np.ascontiguousarray(p[keep])
    simplices = None
    if _cdt is not None and q.shape[0] >= 3:
        try:
            simplices, nb = _cdt_arrays(q)
        except RuntimeError:                    # any refusal of CDT: qhull decides
            simplices = None
        if simplices is not None and not simplices.shape[0]:
            simplices = None                    # collinear: qhull's error and message
    if simplices is None:
        tin = Delaunay(q)
        simplices, nb = tin.simplices, tin.neighbors
    if q is not p:
        simplices = keep.astype(np.intc)[simplices]
    return p, simplices, nb
