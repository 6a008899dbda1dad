"""The executor layer: results equal a plain loop, and a task that raises, kills its worker or
hangs becomes one error Outcome while the other tasks still run; Ray gives the same rows."""

from __future__ import annotations

import functools
import os
import sys
import time

import pytest

from mgmm_jax import executor as ex

# Spawned workers import these by reference (this module is on their sys.path).


def _square(x):
    return x * x


def _pinned(x):
    return x, sorted(os.sched_getaffinity(0))


def _raises_on_3(x):
    if x == 3:
        raise ValueError(f"bad task {x}\nsecond line")
    return x + 100


def _dies_on_2(x):
    if x == 2:
        os._exit(7)
    return -x


def _hangs_on_1(x):
    if x == 1:
        time.sleep(600)
    return x


def _scaled(x, factor):
    return x * factor


def _collect(outcomes):
    outs = list(outcomes)
    assert sorted(o.index for o in outs) == list(range(len(outs)))  # each task exactly once
    return {o.index: o for o in outs}


@pytest.fixture(scope="module")
def two_workers():
    n = len(ex.available_cores())
    return 2 if n >= 2 else pytest.skip(f"needs 2 cores for 2 pinned workers, has {n}")


def test_results_equal_a_plain_loop_in_workers_and_in_process():
    tasks = list(range(12))
    want = [_square(t) for t in tasks]
    for workers in (2, 1):
        outs = _collect(ex.map_tasks(_square, tasks, workers=workers, compilation_cache=False))
        assert [outs[i].value for i in range(len(tasks))] == want
        assert all(o.ok and o.error == "" and o.seconds >= 0 for o in outs.values())
        if workers == 1:
            assert {o.worker for o in outs.values()} == {-1}
        else:
            assert {o.worker for o in outs.values()} <= set(ex.available_cores())


def test_a_partial_of_a_module_function_and_an_empty_task_list():
    outs = _collect(ex.map_tasks(functools.partial(_scaled, factor=3), [1, 2, 5], workers=2,
                                 compilation_cache=False))
    assert [outs[i].value for i in range(3)] == [3, 6, 15]
    assert list(ex.map_tasks(_square, [], workers=2)) == []


def test_each_worker_is_pinned_to_its_own_core(two_workers):
    outs = _collect(ex.map_tasks(_pinned, range(8), workers=two_workers))  # cache on
    for o in outs.values():
        assert o.ok and o.value[1] == [o.worker]
    before = os.sched_getaffinity(0)
    outs = _collect(ex.map_tasks(_pinned, range(2), workers=1, compilation_cache=False))
    assert all(len(o.value[1]) == 1 for o in outs.values())  # pinned while it ran
    assert os.sched_getaffinity(0) == before  # and restored after


@pytest.mark.parametrize("workers", [2, 1])
def test_a_task_that_raises_is_an_error_outcome(workers):
    outs = _collect(ex.map_tasks(_raises_on_3, range(6), workers=workers,
                                 compilation_cache=False))
    bad = outs[3]
    assert not bad.ok and bad.value is None
    assert bad.error == "ValueError: bad task 3 second line"  # one line
    assert "Traceback" in bad.traceback and "_raises_on_3" in bad.traceback
    assert {i: o.value for i, o in outs.items() if i != 3} == {i: i + 100 for i in (0, 1, 2, 4, 5)}


def test_a_worker_that_dies_is_an_error_outcome_and_the_rest_still_run():
    outs = _collect(ex.map_tasks(_dies_on_2, range(8), workers=2, compilation_cache=False))
    assert not outs[2].ok and outs[2].error == "worker died (exit code 7)"
    assert {i: o.value for i, o in outs.items() if i != 2} == {i: -i for i in range(8) if i != 2}


def test_a_task_that_hangs_times_out_and_the_rest_still_run():
    timeout = 2.0
    t0 = time.perf_counter()
    outs = _collect(ex.map_tasks(_hangs_on_1, range(6), workers=2, timeout_s=timeout,
                                 compilation_cache=False))
    wall = time.perf_counter() - t0
    hung = outs[1]
    assert not hung.ok and hung.error == "timeout after 2 s"
    assert timeout <= hung.seconds < timeout + 3.0  # killed soon after the limit, not at 600 s
    assert wall < 60.0
    assert {i: o.value for i, o in outs.items() if i != 1} == {i: i for i in (0, 2, 3, 4, 5)}


def test_closing_early_stops_the_workers():
    gen = ex.map_tasks(_hangs_on_1, [0, 1, 2, 3], workers=2, compilation_cache=False)
    first = next(gen)
    assert first.ok
    t0 = time.perf_counter()
    gen.close()  # the worker on task 1 sleeps for 600 s: it is killed, not awaited
    assert time.perf_counter() - t0 < 30.0


@pytest.mark.parametrize("kwargs, match", [
    ({"executor": "threads"}, "executor"),
    ({"workers": 0}, "workers"),
    ({"timeout_s": 0}, "timeout_s"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ex.ExecutorError, match=match):
        list(ex.map_tasks(_square, [1], **kwargs))


def test_progress_bar_counts_errors(capsys):
    outs = list(ex.map_tasks(_raises_on_3, range(5), workers=1, progress="unit",
                             compilation_cache=False))
    assert len(outs) == 5
    err = capsys.readouterr().err
    assert "unit" in err and "5/5" in err and "errors=1" in err


# --------------------------------------------------------------------------- ray


def _ray():
    try:
        import ray
    except ImportError:
        pytest.skip(f"Ray is not installed (optional extra: {ex.RAY_EXTRA})")
    return ray


def test_ray_missing_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ex.ExecutorError, match=r'pip install -e "\.\[ray\]"'):
        list(ex.map_tasks(_square, [1], executor="ray"))


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray of 2 CPUs for the module; the executor reuses it."""
    ray = _ray()
    # The workers import this test module by reference, like the process workers do.
    here = os.path.dirname(os.path.abspath(__file__))
    ray.init(num_cpus=2, include_dashboard=False,
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(
                 [here, *filter(None, [os.environ.get("PYTHONPATH")])])}})
    yield ray
    ray.shutdown()


def _rows(outs):
    return sorted((o.index, o.ok, o.value, o.error) for o in outs)


def test_ray_gives_the_same_rows_as_the_process_executor(ray_cluster):
    tasks = list(range(6))
    for fn in (_square, _raises_on_3):
        by_ray = _rows(ex.map_tasks(fn, tasks, executor="ray", compilation_cache=False))
        by_proc = _rows(ex.map_tasks(fn, tasks, workers=2, compilation_cache=False))
        assert by_ray == by_proc


def test_ray_reports_a_dead_worker_and_a_timeout(ray_cluster):
    outs = _collect(ex.map_tasks(_dies_on_2, range(4), executor="ray", compilation_cache=False))
    assert not outs[2].ok and outs[2].error.startswith("worker died")
    assert {i: o.value for i, o in outs.items() if i != 2} == {0: 0, 1: -1, 3: -3}
    outs = _collect(ex.map_tasks(_hangs_on_1, range(3), executor="ray", timeout_s=2.0,
                                 compilation_cache=False))
    assert outs[1].error == "timeout after 2 s" and outs[1].seconds < 5.0
    assert [outs[0].value, outs[2].value] == [0, 2]
