"""SequentialRRT's parts: the growing nearest-neighbour forest against brute force, the
motion tree's invariants under random growth (property tests), and determinism by seed."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import mgmm_jax as mg
from mgmm_jax.planning.rrt import _Candidates
from mgmm_jax.planning.tree import MotionTree

WARM_SCENE = (Path(__file__).resolve().parents[1] / "mgmm_jax" / "data" / "examples" /
              "random-4-000.json")  # the scene of conftest's warm_plan

# No deadline: the machine is shared and timing is not what these tests are about.
PROPERTY = settings(max_examples=60, deadline=None, derandomize=True)


def _brute_nearest(xy: np.ndarray, q: np.ndarray, k: int):
    d = np.linalg.norm(q[:, None, :] - xy[None], axis=-1)
    order = np.argsort(d, axis=1)[:, :k]
    return order, np.take_along_axis(d, order, 1)


@PROPERTY
@given(sizes=st.lists(st.integers(1, 70), min_size=1, max_size=12),
       k=st.integers(1, 8), seed=st.integers(0, 2**31 - 1))
def test_candidates_match_brute_force(sizes, k, seed):
    rng = np.random.default_rng(seed)
    total = sum(sizes)
    xy = rng.uniform(0, 50, (total, 2))
    # Node ids are not positions in the array: the forest must carry them through.
    ids = rng.permutation(10 * total)[:total]
    cand = _Candidates(ids[: sizes[0]], xy[: sizes[0]])
    pos = sizes[0]
    for n in sizes[1:]:
        cand.add(ids[pos : pos + n], xy[pos : pos + n])
        pos += n
    # The binary-counter layout: chunk sizes strictly decrease and cover every node once.
    chunk_sizes = [len(c[0]) for c in cand.chunks]
    assert all(a > b for a, b in itertools.pairwise(chunk_sizes))
    assert sorted(np.concatenate([c[0] for c in cand.chunks]).tolist()) == sorted(ids.tolist())
    kk = min(k, total)
    q = rng.uniform(-5, 55, (40, 2))
    nodes, dist = cand.nearest(q, kk)
    want_idx, want_d = _brute_nearest(xy, q, kk)
    assert nodes.shape == dist.shape == (len(q), kk)
    np.testing.assert_allclose(dist, want_d, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(nodes, ids[want_idx])


def test_candidates_single_node_and_k_one():
    cand = _Candidates(np.array([7]), np.array([[1.0, 2.0]]))
    nodes, dist = cand.nearest(np.array([[4.0, 6.0], [1.0, 2.0]]), 1)
    assert nodes.tolist() == [[7], [7]] and np.allclose(dist[:, 0], [5.0, 0.0])


@PROPERTY
@given(batches=st.lists(st.lists(st.integers(0, 9), min_size=1, max_size=6), min_size=1,
                        max_size=8),
       seed=st.integers(0, 2**31 - 1))
def test_tree_invariants_under_random_growth(batches, seed):
    """parent[i] < i, size <= capacity, every chain contiguous and read back by `path_to`,
    goal masks kept, whatever the extensions' lengths (capacity 4 forces many doublings)."""
    rng = np.random.default_rng(seed)
    dx, k_max = 5, 9
    tree = MotionTree(np.zeros(dx), root_reached=0, capacity=4)
    for steps in batches:
        steps = np.asarray(steps)
        b = len(steps)
        parents = rng.integers(0, tree.size, b)
        states = rng.normal(size=(b, k_max + 1, dx)).astype(np.float32)
        states[:, 0] = tree.states[parents]
        controls = rng.normal(size=(b, k_max, 2)).astype(np.float32)
        dts = rng.uniform(0.01, 0.2, (b, k_max)).astype(np.float32)
        masks = rng.integers(0, 16, (b, k_max)).astype(np.int64)
        before = tree.size
        ids = tree.add_chains(parents, states, controls, dts, steps, masks)
        assert tree.size == before + steps.sum() <= tree.capacity
        live = ids >= 0
        assert np.array_equal(live, np.arange(k_max)[None] < steps[:, None])
        assert np.array_equal(np.sort(ids[live]), np.arange(before, tree.size))
        for e in range(b):
            n = steps[e]
            if not n:
                continue
            chain = ids[e, :n]
            assert np.array_equal(chain, np.arange(chain[0], chain[0] + n))  # contiguous
            np.testing.assert_array_equal(tree.states[chain], states[e, 1 : n + 1])
            np.testing.assert_array_equal(tree.reached[chain], masks[e, :n])
            idx, path_states, path_u, path_dt = tree.path_to(int(chain[-1]))
            assert idx[0] == 0 and idx[-1] == chain[-1]
            assert np.array_equal(idx[-n:], chain) and idx[-n - 1] == parents[e]
            np.testing.assert_array_equal(path_u[-n:], controls[e, :n])
            np.testing.assert_array_equal(path_dt[-n:], dts[e, :n])
            assert len(path_states) == len(path_u) + 1
    p = tree.parent[: tree.size]
    assert p[0] == -1 and np.all(p[1:] < np.arange(1, tree.size)) and np.all(p[1:] >= 0)


@pytest.mark.parametrize("robot", ["car", "snake"])
def test_rrt_is_deterministic_by_seed(warm_plan, robot):
    """The same seed gives the same trajectory (the first run compiled, the second did not);
    another seed another one."""
    first = warm_plan("sequential-rrt", robot)
    assert first.solved, first.reason
    scene = mg.load_scene(WARM_SCENE)
    again = mg.plan(scene, robot=robot, planner="sequential-rrt", seed=0, time_limit=20.0)
    assert again.solved, again.reason
    np.testing.assert_array_equal(again.states, first.states)
    np.testing.assert_array_equal(again.controls, first.controls)
    np.testing.assert_array_equal(again.dt, first.dt)
    assert again.goal_order == first.goal_order
    assert again.goal_reached_at == first.goal_reached_at
    other = mg.plan(scene, robot=robot, planner="sequential-rrt", seed=1, time_limit=20.0)
    assert other.solved, other.reason
    assert other.states.shape != first.states.shape or not np.array_equal(other.states,
                                                                          first.states)
