"""Forked workers for independent solves (nric.parallel, issue 17 item 5): the serial results, in order, where
a fork is safe; serial where it is not or where one worker is asked for."""

import threading

import numpy as np
import pytest
from conftest import REPO

from nric.errors import NRICError
from nric.io import load_mesh
from nric.parallel import map_forked, requested_workers
from nric.space import ShapeSpace


def _task(seed, n):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    return np.linalg.solve(A @ A.T + n * np.eye(n), rng.standard_normal(n))


def test_forked_map_gives_the_serial_results_in_order(forks_allowed):
    tasks = [(seed, 30 + seed) for seed in range(5)]
    results, n_workers, note = map_forked(_task, tasks, workers=2)
    assert n_workers == 2 and note is None
    for (seed, n), got in zip(tasks, results):
        np.testing.assert_array_equal(got, _task(seed, n))


def test_a_closure_runs_in_the_workers_and_its_errors_come_back(forks_allowed):
    offset = np.arange(4.0)  # captured state, not sent: the workers inherit it
    results, _, _ = map_forked(lambda k: offset + k, [(1,), (2,)], workers=2)
    np.testing.assert_array_equal(results[1], offset + 2)

    def fails(k):
        raise NRICError(f"task {k} failed")

    with pytest.raises(NRICError, match="task 1 failed"):
        map_forked(fails, [(0,), (1,)][1:] * 2, workers=2)


def test_serial_where_one_worker_is_asked_for_or_threads_run(monkeypatch):
    monkeypatch.setenv("NRIC_NUM_THREADS", "1")
    assert requested_workers() == 1
    results, n_workers, note = map_forked(_task, [(0, 5), (1, 5)])
    assert n_workers == 1 and "one worker" in note
    np.testing.assert_array_equal(results[1], _task(1, 5))
    monkeypatch.setenv("NRIC_NUM_THREADS", "2")
    stop = threading.Event()
    thread = threading.Thread(target=stop.wait)
    thread.start()
    try:
        _, n_workers, note = map_forked(_task, [(0, 5), (1, 5)])
    finally:
        stop.set()
        thread.join()
    assert n_workers == 1 and "threads are running" in note


@pytest.mark.parametrize("value", ["0", "two", "-3"])
def test_a_bad_thread_count_is_named(monkeypatch, value):
    monkeypatch.setenv("NRIC_NUM_THREADS", value)
    with pytest.raises(NRICError, match="NRIC_NUM_THREADS must be a positive integer"):
        requested_workers()


def test_parallel_midpoints_give_the_serial_start_bit_for_bit(monkeypatch, forks_allowed):
    """The midpoint solves of the multilevel start on two processes: the same path, to the last bit, as one
    after the other (the full solve then takes the same steps)."""
    A, F = load_mesh(REPO / "data" / "plate" / "plate_rolledA.ply")
    B, _ = load_mesh(REPO / "data" / "plate" / "plate_rolledB.ply")
    runs = {}
    for workers in ("1", "2"):
        monkeypatch.setenv("NRIC_NUM_THREADS", workers)
        space = ShapeSpace(F, n_vertices=len(A))
        runs[workers] = space.interpolate(A, B, 8, start="multilevel", linear_solver="direct")
    serial, forked = runs["1"], runs["2"]
    assert serial.success and forked.success
    assert serial.settings["start_multilevel"]["workers"] == 1
    assert forked.settings["start_multilevel"]["workers"] == 2
    assert "serial_because" not in forked.settings["start_multilevel"]
    np.testing.assert_array_equal(forked.vertices, serial.vertices)
    assert forked.path_energy == serial.path_energy and forked.iterations == serial.iterations
