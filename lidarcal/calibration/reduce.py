"""The fixed-order tree reduction of the tile tasks' normal equations (docs/scale.md
*Calibration on Dask*).

Floating-point addition is not associative, so the sum of the partial normal equations
(:class:`lidarcal.adjustment.NormalEquations`, Habib Eq. 25) depends on the order of the
additions. Both engines (the local thread pool and Dask) add the tasks' results in the same
binary tree over the task index: :class:`TreeSum` takes them one by one in index order and
keeps at most log2(tasks) partial sums (a binary counter), :func:`tree_sum` does the same on a
list level by level. The two give the same tree, hence the same bytes
(``tests/test_calibration_dask.py``). ``None`` (a task without a result) is the neutral element.
"""
from __future__ import annotations

from typing import Callable, List, Optional


def _add(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return a + b


class TreeSum:
    """Streaming pairwise sum in task-index order (module docstring).

    ``push(x)`` the results in index order; ``result()`` the total. Blocks of 2^k
    consecutive results are added as soon as they are complete; at the end the remaining
    blocks (largest first) are added from the right, as :func:`tree_sum` does."""

    def __init__(self, add: Callable = _add):
        self._add = add
        self._stack: List[list] = []     # [size, value] blocks, largest first

    def push(self, x) -> None:
        self._stack.append([1, x])
        while len(self._stack) >= 2 and self._stack[-1][0] == self._stack[-2][0]:
            size, right = self._stack.pop()
            left = self._stack.pop()[1]
            self._stack.append([2 * size, self._add(left, right)])

    def result(self) -> Optional[object]:
        if not self._stack:
            return None
        acc = self._stack[-1][1]
        for _, v in reversed(self._stack[:-1]):
            acc = self._add(v, acc)
        return acc


def tree_sum(items, add: Callable = _add):
    """The sum of ``items`` level by level: (0+1), (2+3), ... then pairs of those; an odd last
    item is carried to the next level. The same tree as :class:`TreeSum`."""
    level = list(items)
    if not level:
        return None
    while len(level) > 1:
        nxt = [add(level[i], level[i + 1]) for i in range(0, len(level) - 1, 2)]
        if len(level) % 2:
            nxt.append(level[-1])
        level = nxt
    return level[0]


# ------------------------------------------------------------------ one BLAS thread per task
_BLAS = []        # [(set_num_threads, get_num_threads)] of the loaded OpenBLAS, found once


def _openblas():
    if not _BLAS:
        import ctypes

        found = None
        try:
            with open("/proc/self/maps") as fh:
                paths = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ".so" in ln}
            for p in sorted(paths):
                lib = ctypes.CDLL(p)
                if hasattr(lib, "openblas_set_num_threads") and hasattr(lib, "openblas_get_num_threads"):
                    found = (lib.openblas_set_num_threads, lib.openblas_get_num_threads)
                    break
        except OSError:
            found = None
        _BLAS.append(found)
    return _BLAS[0]


class single_blas_thread:
    """``with single_blas_thread():`` the tile tasks run with one OpenBLAS thread.

    Decision: OpenBLAS splits a product over its threads and the split changes the rounding,
    so the same task gave sums that differ in the last bits with 1 or 2 BLAS threads (and the
    ill-conditioned biases, correlations about 0.95, then differ by 1e-9 relative). Dask
    workers run with one BLAS thread (distributed's ``OPENBLAS_NUM_THREADS=1``); the local thread
    pool does the same, so both engines compute each task identically (and the pool's threads
    are the parallelism: BLAS threads on top would oversubscribe the cores). Without OpenBLAS
    (another BLAS, or none found) this does nothing."""

    def __enter__(self):
        lib = _openblas()
        self._old = None
        if lib is not None:
            self._old = int(lib[1]())
            if self._old != 1:
                lib[0](1)
        return self

    def __exit__(self, *exc):
        lib = _openblas()
        if lib is not None and self._old is not None and self._old != 1:
            lib[0](self._old)
        return False


def in_index_order(futures: list, cancel=None):
    """``(k, result)`` of ``futures`` (concurrent.futures or dask.distributed futures) in index
    order, each released once taken; the rest are cancelled when the consumer stops early or
    ``cancel`` fires (:func:`lidarcal.progress.check`). Both engines of the tile tasks feed
    :class:`TreeSum` through it."""
    from ..progress import check

    try:
        for k in range(len(futures)):
            check(cancel)
            out = futures[k].result()
            futures[k] = None
            yield k, out
    finally:
        for f in futures:
            if f is not None:
                f.cancel()


def tile_batches(n: int, workers: int, per_worker: int = 4, largest: int = 16) -> list:
    """Consecutive runs of the task indices ``0..n-1``, about ``per_worker`` runs per worker and
    at most ``largest`` tasks each: the tile tasks one call of
    :func:`lidarcal.calibration.observations.batch_tile_sums` (one vectorised patch search)
    handles. A batch's results are those of its tasks one by one, so the batching changes the
    speed only (docs/scale.md *Calibration on Dask*)."""
    size = max(1, min(int(largest), -(-int(n) // max(1, int(workers) * int(per_worker)))))
    return [range(a, min(a + size, n)) for a in range(0, int(n), size)]
