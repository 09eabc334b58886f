"""The calibration's tile tasks on forked worker processes of this machine (docs/scale.md
*Local worker processes*).

The tile work (patch search, design rows, normal-equation sums of
:func:`lidarcal.calibration.observations.batch_tile_sums`) is thousands of numpy calls on
small arrays, and a thread holds the interpreter lock for most of each one: on two cores two
threads ran an iteration only 1.2 to 1.3 x faster than one. Processes do not share that lock.

Decisions:

- **fork, not spawn.** The workers are forked once, after the strips are read and their
  geometry computed, so each sees the parent's arrays without a copy (copy-on-write) and
  nothing is pickled but ``delta``, the options and the results. Where fork is not available
  (Windows, macOS), or inside a GUI process (the QGIS plugin passes ``engine='threads'``), the
  thread pool runs instead.
- **A tile stays on its worker.** The batches of consecutive tiles
  (:func:`lidarcal.calibration.reduce.tile_batches`) are dealt to the workers in turn, once, so
  a tile's TIN, kd-tree and walk hints, built in the first iteration, live in that worker for
  every later one. The parent never builds them.
- **The same bytes as the thread pool.** A worker runs the same function on the same inputs with
  one BLAS thread, and the parent adds the results in the fixed tree over the task index
  (:mod:`lidarcal.calibration.reduce`), so the estimate does not depend on the engine (tested).
- **What changes between iterations** is sent with each request (``delta``, the Tukey scale,
  the nuisance vector, the options, the number of unknowns), and the nuisance layout of the
  strips (``node``, ``node1``, ``frac``, which step 4b may move) whenever it changed.
- **Failures.** A worker's exception is raised in the parent with the worker's traceback; a
  worker that dies (killed, out of memory) raises :class:`WorkerLost`; cancelling, or any error,
  terminates the workers. No file is written by a worker.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import pickle
import signal
import sys
import traceback
import weakref
from multiprocessing.connection import wait as _wait

from .reduce import single_blas_thread, tile_batches

log = logging.getLogger(__name__)

_LAYOUT = ("node", "node1", "frac")


class WorkerLost(RuntimeError):
    """A worker process of the calibration stopped without an answer."""


def fork_available() -> bool:
    """True where worker processes can be forked (Linux)."""
    return sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods()


def choose_engine(opts: dict) -> str:
    """``'processes'`` or ``'threads'`` for option ``engine`` (``'auto'``: processes when there
    are several workers and fork is available)."""
    engine = str(opts.get("engine", "auto"))
    workers = max(1, int(opts.get("workers", 1)))
    if engine == "threads" or workers < 2:
        return "threads"
    if mp.current_process().daemon:
        # a daemonic process (a Dask or multiprocessing worker) may not start children
        if engine == "processes":
            log.warning("engine='processes' inside a daemonic worker process; running the tile tasks on threads")
        return "threads"
    if engine == "processes" and not fork_available():
        log.warning("engine='processes' needs fork (Linux); running the tile tasks on threads")
        return "threads"
    return "processes" if fork_available() else "threads"


def _even_batches(n_tasks: int, workers: int) -> list:
    """:func:`lidarcal.calibration.reduce.tile_batches`, made a multiple of ``workers`` in number
    when it is not (360 tiles on 2 workers: 24 batches of 15, not 23 of 16), so no worker has a
    batch more than the others; the batching does not change the results."""
    batches = tile_batches(n_tasks, workers)
    if workers > 1 and len(batches) % workers:
        want = -(-len(batches) // workers) * workers
        size = -(-n_tasks // want)
        batches = [range(a, min(a + size, n_tasks)) for a in range(0, n_tasks, size)]
    return batches


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it pickles, else a RuntimeError with its text; the worker's traceback is kept
    in ``worker_traceback``."""
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    try:
        pickle.loads(pickle.dumps(exc))
        out = exc
    except Exception:   # noqa: BLE001 - any unpicklable exception
        out = RuntimeError(f"{type(exc).__name__}: {exc}")
    out.__traceback__ = None
    try:
        out.worker_traceback = tb
    except AttributeError:
        pass
    return out


def _serve(conn, ws, mine, others=()) -> None:
    """A worker's loop: for each request, the batches ``mine`` [(batch index, task indices)]
    of workspace ``ws`` (its forked copy), one answer per batch. ``others``: the parent's ends
    of its own pipe and of the workers forked before (inherited by the fork), closed here so
    that the worker sees the end of the file when the parent goes away."""
    from .observations import batch_tile_sums

    for c in others:
        c.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # Ctrl-C is the parent's to handle
    with single_blas_thread():
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return
            if msg is None:
                return
            if msg[0] == "layout":
                for si, arrays in msg[1].items():
                    for name, a in zip(_LAYOUT, arrays):
                        setattr(ws.data[si], name, a)
                continue
            _, seq, delta, scale, it, xfull, P, opts = msg
            for i, ks in mine:
                try:
                    outs = batch_tile_sums([ws.local_input(k) for k in ks], [ws.caches[k] for k in ks],
                                           delta, scale, it, opts, P, xfull)
                except BaseException as exc:   # noqa: BLE001 - reported to the parent
                    conn.send(("error", seq, i, _portable(exc)))
                    break
                conn.send(("ok", seq, i, outs))


def _stop(procs, conns, terminate: bool) -> None:
    for c in conns:
        try:
            if not terminate:
                c.send(None)
        except (OSError, ValueError):
            pass
    for p in procs:
        if terminate and p.is_alive():
            p.terminate()
        p.join(timeout=5)
        if p.is_alive():
            p.kill()
            p.join()
    for c in conns:
        c.close()


class ProcessTiles:
    """The tile tasks of workspace ``ws`` (:class:`lidarcal.calibration.steps.Workspace`) on
    ``workers`` forked processes (module docstring). :meth:`results` yields ``(k, TileSums or
    None)`` in task-index order, like the thread pool; :meth:`close` stops the workers."""

    def __init__(self, ws, workers: int):
        ctx = mp.get_context("fork")
        self.data = ws.data
        self.batches = _even_batches(len(ws.tasks), int(workers))
        n = max(1, min(int(workers), len(self.batches)))
        self._sent = [tuple(getattr(d, a) for a in _LAYOUT) for d in self.data]
        self.procs, self.conns = [], []
        self._seq = 0
        for w in range(n):
            mine = [(i, list(self.batches[i])) for i in range(w, len(self.batches), n)]
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(child, ws, mine, self.conns + [parent]), daemon=True,
                            name=f"lidarcal-tiles-{w + 1}")
            p.start()
            child.close()
            self.procs.append(p)
            self.conns.append(parent)
        self._finalizer = weakref.finalize(self, _stop, self.procs, self.conns, True)
        log.debug("calibration tile tasks on %d worker processes", n)

    def _sync_layout(self) -> None:
        changed = {}
        for si, d in enumerate(self.data):
            now = tuple(getattr(d, a) for a in _LAYOUT)
            if any(x is not y for x, y in zip(now, self._sent[si])):
                changed[si] = now
                self._sent[si] = now
        if changed:
            for c in self.conns:
                c.send(("layout", changed))

    def results(self, delta, scale, it, xfull, P, opts, cancel=None):
        from ..progress import check

        if not self.procs:
            raise WorkerLost("the calibration's worker processes were stopped")
        self._seq += 1
        seq = self._seq
        try:
            self._sync_layout()
            msg = ("run", seq, delta, float(scale), int(it), xfull, int(P), dict(opts))
            for c in self.conns:
                c.send(msg)
            pending, k = {}, 0
            for nxt in range(len(self.batches)):
                while nxt not in pending:
                    check(cancel)
                    self._receive(pending, seq)
                for out in pending.pop(nxt):
                    yield k, out
                    k += 1
        except BaseException:
            self.close(terminate=True)
            raise

    def _receive(self, pending: dict, seq: int) -> None:
        ready = _wait(self.conns + [p.sentinel for p in self.procs], timeout=0.25)
        for r in ready:
            if r in self.conns:
                try:
                    kind, s, i, payload = r.recv()
                except (EOFError, OSError):
                    continue       # its process ended: its sentinel says how
                if s != seq:
                    continue
                if kind == "error":
                    raise payload
                pending[i] = payload
        for p in self.procs:
            if p.sentinel in ready and not p.is_alive():
                raise WorkerLost(f"calibration worker process {p.name} stopped (exit code {p.exitcode}); "
                                 "if it ran out of memory, lower --option workers, or run with "
                                 "--option engine=threads")

    def close(self, terminate: bool = False) -> None:
        """Stop the workers (at once with ``terminate``); the object cannot run again."""
        if self.procs:
            self._finalizer.detach()
            _stop(self.procs, self.conns, terminate)
            self.procs, self.conns = [], []
