"""No recompilation for a new scene: after `warm_kernels`, planning published scenes of
several cells builds no new executable (every kernel shape is bucketed), and the counter
that shows it does see a compilation when one happens."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mgmm_jax as mg
from mgmm_jax.warmup import compile_log, warm_kernels
from mgmm_jax.world.published import load_published_instance
from mgmm_jax.world.sdf import ROW_BUCKETS, map_rows, row_chunks

# The published instances copied into tests/data: (family, grid, index), 5 of the 12 cells.
LOCAL = [("curve", 3, 1), ("maze", 3, 1), ("maze", 4, 5), ("random", 2, 0), ("random", 3, 7),
         ("storage", 4, 2)]


@pytest.fixture(scope="module")
def scenes(published_root, example_scenes):
    out = {f"{f}-{g * g}-{i}": load_published_instance(published_root, f, g, i)
           for f, g, i in LOCAL}
    out.update(example_scenes)
    return out


def _plan_without_compiling(scene, robot, planner, time_limit=10.0):
    with compile_log() as log:
        sol = mg.plan(scene, robot, planner, seed=1, time_limit=time_limit)
    assert not log.compiles, (f"{scene.name} {robot} {planner}: a warm process compiled "
                              f"for a new scene:\n{log.describe()}")
    return sol


def test_compile_log_sees_a_compilation():
    """The counter the other tests rely on: a new shape of a jitted function is counted."""
    f = jax.jit(lambda x: jnp.sin(x) * 2.0)
    with compile_log() as log:
        f(np.zeros(3, np.float32))
    assert [n for n, _ in log.compiles] == ["jit(<lambda>)"]
    assert any("float32[3]" in m for m in log.lowerings)
    with compile_log() as again:
        f(np.ones(3, np.float32))  # same shape: no compilation
    assert not again.compiles


@pytest.mark.parametrize("n", [0, 1, 63, 64, 65, 4095, 4096, 4097, 12345, 40001])
def test_row_chunks_use_bucket_shapes_only(n):
    pieces = row_chunks(n)
    assert {m for _, _, m in pieces} <= set(ROW_BUCKETS)
    assert pieces[0][0] == 0 and pieces[-1][1] == n
    assert all(b - a <= m for a, b, m in pieces)
    assert all(pieces[k][1] == pieces[k + 1][0] for k in range(len(pieces) - 1))


def test_map_rows_matches_the_direct_call():
    f = jax.jit(lambda x, y: (x[:, 0] + y, x * 2.0))
    rng = np.random.default_rng(0)
    for n in (0, 5, 4096, 9000):
        x = rng.normal(size=(n, 3)).astype(np.float32)
        y = rng.normal(size=n).astype(np.float32)
        a, b = map_rows(f, x, y)
        np.testing.assert_allclose(a, x[:, 0] + y, rtol=1e-6)
        np.testing.assert_allclose(b, x * 2.0, rtol=1e-6)
        assert a.shape == (n,) and b.shape == (n, 3)


def test_warm_car_process_compiles_nothing_for_new_scenes(scenes):
    warm_kernels("car", ("dromos", "sequential-rrt"))
    solved = 0
    for scene in scenes.values():
        # A generous limit: the count below must not depend on the machine's load.
        solved += _plan_without_compiling(scene, "car", "dromos", time_limit=60.0).solved
    # Not a success test, but a run that stops early would skip kernels (verification).
    assert solved >= len(scenes) - 1
    for name in ("random-4-000", "maze-9-1", "curve-9-1"):
        _plan_without_compiling(scenes[name], "car", "sequential-rrt")


def test_warm_snake_process_compiles_nothing_for_new_scenes(scenes):
    warm_kernels("snake", ("dromos",))
    for name in ("maze-9-1", "random-4-0", "storage-16-2", "curve-9-001"):
        _plan_without_compiling(scenes[name], "snake", "dromos")


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["car", "snake"])
def test_no_compilation_over_all_twelve_published_cells(shared_root, robot):
    """Five instances of every published cell, both planners: nothing compiles once warm."""
    planners = ("dromos", "sequential-rrt")
    warm_kernels(robot, planners)
    for family in ("random", "curve", "maze", "storage"):
        for grid in (2, 3, 4):
            for index in (10, 41, 87, 133, 199):
                scene = load_published_instance(shared_root, family, grid, index)
                for planner in planners:
                    _plan_without_compiling(scene, robot, planner)
