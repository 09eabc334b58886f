"""The calibration's tile tasks on forked worker processes (lidarcal/calibration/processes.py,
docs/scale.md *Local worker processes*).

Known answer: the thread pool. The same tile work on the same inputs, added in the same fixed
tree, must give the same bytes, also when step 4b moves the nuisance layout between requests
(the workers must follow it). Failures must surface in the parent and leave no process behind.
"""
from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np
import pytest

from lidarcal.calibration.processes import choose_engine, fork_available

needs_fork = pytest.mark.skipif(not fork_available(), reason="worker processes need fork (Linux)")

OPTS = dict(iterations=3, max_tiles_per_pair=8, switch_to_plain=False, workers=2)


@pytest.fixture(scope="module")
def inputs(small_mission):
    from lidarcal.io.slim import read_strips_slim

    return read_strips_slim(small_mission.strip_paths), small_mission.trajectory()


def _same(a, b):
    assert a.q == b.q > 0 and a.iterations == b.iterations
    assert np.array_equal(a.delta, b.delta)
    assert np.array_equal(a.sigmas, b.sigmas)
    assert np.array_equal(a.covariance, b.covariance)


def _no_workers_left():
    return not [p for p in mp.active_children() if p.name.startswith("lidarcal-tiles")]


@needs_fork
@pytest.mark.parametrize("error_model", ["prior", "estimate"])
def test_processes_give_the_bytes_of_the_thread_pool(inputs, error_model):
    """'estimate' runs step 4b: the fine nuisance layout and back, sent to the workers."""
    from lidarcal.calibration import calibrate

    strips, traj = inputs
    threads = calibrate(strips, traj, engine="threads", error_model=error_model, **OPTS)
    procs = calibrate(strips, traj, engine="processes", error_model=error_model, **OPTS)
    _same(threads, procs)
    assert _no_workers_left()


def test_engine_choice_and_option_check():
    from lidarcal.calibration import calibrate
    from lidarcal.errors import InputError

    assert choose_engine({"workers": 1, "engine": "auto"}) == "threads"
    assert choose_engine({"workers": 4, "engine": "threads"}) == "threads"
    assert choose_engine({"workers": 2, "engine": "auto"}) == ("processes" if fork_available() else "threads")
    with pytest.raises(InputError, match="engine must be"):
        calibrate([], None, engine="gpu")


@needs_fork
def test_a_worker_error_reaches_the_caller_and_stops_the_workers(inputs, monkeypatch):
    import lidarcal.calibration.observations as obs
    from lidarcal.calibration import calibrate

    def broken(*a, **k):
        raise FloatingPointError("tile arithmetic failed")

    monkeypatch.setattr(obs, "batch_tile_sums", broken)      # inherited by the forked workers
    strips, traj = inputs
    with pytest.raises(FloatingPointError, match="tile arithmetic failed") as info:
        calibrate(strips, traj, engine="processes", **OPTS)
    assert "broken" in getattr(info.value, "worker_traceback", "")
    assert _no_workers_left()


@needs_fork
def test_a_dead_worker_is_reported(inputs, monkeypatch):
    import lidarcal.calibration.observations as obs
    from lidarcal.calibration import calibrate
    from lidarcal.calibration.processes import WorkerLost

    monkeypatch.setattr(obs, "batch_tile_sums", lambda *a, **k: os._exit(3))
    strips, traj = inputs
    with pytest.raises(WorkerLost, match="exit code 3"):
        calibrate(strips, traj, engine="processes", **OPTS)
    assert _no_workers_left()


@needs_fork
def test_cancel_stops_the_workers(inputs):
    from lidarcal.calibration import calibrate
    from lidarcal.errors import CancelledError
    from lidarcal.progress import Cancel

    token = Cancel()

    def progress(fraction, message):
        if message.startswith("iteration 1: tile 3/"):
            token.cancel()

    strips, traj = inputs
    with pytest.raises(CancelledError):
        calibrate(strips, traj, engine="processes", progress=progress, cancel=token, **OPTS)
    assert _no_workers_left()


def test_even_batches_cover_every_task_once_in_order():
    from lidarcal.calibration.processes import _even_batches

    for n in (1, 7, 33, 100, 360, 1001):
        for w in (1, 2, 3, 8):
            b = _even_batches(n, w)
            assert [k for r in b for k in r] == list(range(n))
            assert max(len(r) for r in b) <= 16
    assert len(_even_batches(360, 2)) == 24          # not 23: no worker has a batch more


def _engine_in_child(q):
    q.put(choose_engine({"workers": 2, "engine": "processes"}))


@needs_fork
def test_a_daemonic_worker_runs_the_tiles_on_threads():
    """A Dask or multiprocessing worker is daemonic and may not start processes of its own."""
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_engine_in_child, args=(q,), daemon=True)
    p.start()
    assert q.get(timeout=30) == "threads"
    p.join()


@needs_fork
def test_workers_leave_when_the_parent_is_gone(inputs):
    """Each worker holds only its own pipe: when the parent's ends close (the parent died), every
    worker reads the end of the file and exits."""
    from lidarcal.calibration.processes import ProcessTiles
    from lidarcal.calibration.steps import Workspace
    import lidarcal.calibration.core  # noqa: F401

    ws = Workspace([], [], {"workers": 3}, 8)
    ws.tasks = list(range(6))                    # six dummy tasks: the workers are only started
    pool = ProcessTiles(ws, 3)
    for c in pool.conns:
        c.close()                                # what the kernel does when the parent dies
    for p in pool.procs:
        p.join(timeout=20)
        assert p.exitcode == 0, p
    pool.procs, pool.conns = [], []
    pool._finalizer.detach()
