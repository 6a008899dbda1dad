"""What both tree searches (the grouped search of DROMOS/MGMM and SequentialRRT) share: the
seeded start of a search (`SearchSetup`), the per-seed random streams, and the batched
extension step (`extend_tree`).

Random streams: one seed gives independent streams per consumer, spawned from
`np.random.SeedSequence(seed)` (`seed_streams`): the roadmap's sampler, the grouped search's
host draws, SequentialRRT's host draws, and the steering kernel's jax key. Two consumers
never draw the same numbers, and adding draws to one leaves the others unchanged.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from mgmm_jax import pytree
from mgmm_jax.planning.solution import goal_mask
from mgmm_jax.planning.steer import SteerConfig, pad_goals, steer_iteration
from mgmm_jax.planning.tree import MotionTree
from mgmm_jax.robots.models import Robot
from mgmm_jax.world.scene import Scene
from mgmm_jax.world.sdf import SdfGrid

# A search still running after this many seconds asks once whether a goal is provably out
# of reach (world/reach.py, ~10 ms). The check only ever ends an unsolvable run early with
# its reason; it never changes what a solvable run returns.
UNREACHABLE_CHECK_S = 1.0

# Appending a name keeps the others' streams (SeedSequence child i is the same for any count).
STREAMS = ("roadmap", "search", "rrt", "device", "fallback")


class DeadlinePassed(Exception):
    """Raised by a planning stage (roadmap, guide) that saw its deadline pass; `plan` turns
    it into an unsolved result with reason "time_limit". Not an input error."""


def check_deadline(deadline: float | None) -> None:
    """Raise DeadlinePassed when `deadline` (a `time.perf_counter()` time) has passed."""
    if deadline is not None and time.perf_counter() >= deadline:
        raise DeadlinePassed


def seed_streams(seed: int) -> dict[str, np.random.SeedSequence]:
    """The independent seed sequences of one planner seed, by consumer (`STREAMS`)."""
    return dict(zip(STREAMS, np.random.SeedSequence(seed).spawn(len(STREAMS))))


def stream_rng(seed: int, name: str) -> np.random.Generator:
    """The numpy generator of consumer `name` (one of `STREAMS`) for `seed`."""
    return np.random.default_rng(seed_streams(seed)[name])


def device_key(seed: int) -> jax.Array:
    """u32[2]: the steering kernel's PRNG key for `seed` (a raw threefry key, as
    `jax.random.PRNGKey` makes), from the seed's "device" stream."""
    return pytree.device(seed_streams(seed)["device"].generate_state(2, np.uint32))


@dataclasses.dataclass
class SearchSetup:
    """What both tree searches start from: the seeded host generator and device key, the
    device-side robot and padded goals, the goal bitmask of everything and the tree rooted
    at the start."""

    rng: np.random.Generator
    key: jax.Array
    robot: Robot  # device leaves
    goals: jax.Array  # f32[G', 4] padded (`pad_goals`)
    full: int
    tree: MotionTree

    @classmethod
    def start(cls, scene: Scene, robot: Robot, start_state, seed: int,
              stream: str = "search") -> SearchSetup:
        """Args: stream: which of the seed's host streams this search draws from
        ("search" for the grouped search, "rrt" for SequentialRRT)."""
        start_state = np.asarray(start_state, dtype=np.float32)
        tree = MotionTree(start_state, goal_mask(scene, start_state), capacity=8192)
        return cls(stream_rng(seed, stream), device_key(seed), robot.to_device(),
                   pytree.device(pad_goals(scene.goals)), (1 << scene.n_goals) - 1, tree)


def extend_tree(tree: MotionTree, sdf: SdfGrid, robot: Robot, parents, targets, key,
                index: int, steer_cfg: SteerConfig, max_steps: int, goals, signs=None):
    """One batched extension: steer from `parents` toward `targets` and append the accepted
    steps to the tree with their path-cumulative goal masks.

    Args:
        parents: i64[B] tree nodes; targets: f[B,2]; key: the search's PRNG key and index
        the iteration (the extensions' keys are split from `fold_in(key, index)`);
        goals: f32[G',4] padded goal squares (`pad_goals`); signs: optional f[B] driving
        direction per extension (+1 / -1; 0 or None: drawn by the kernel).

    Returns:
        (ids i64[B,K] new node per step or -1, masks i64[B,K] goals reached, steps i32[B]).
    """
    # Always an array, never None: one compiled kernel whether or not a rescue steers.
    signs = np.zeros(len(parents), np.float32) if signs is None else np.asarray(signs, np.float32)
    out = steer_iteration(sdf, robot, tree.states[parents], np.asarray(targets, np.float32), key,
                          np.uint32(index), steer_cfg, max_steps, goals, signs)
    states, controls, dts, steps, _, hits = out
    return append_chains(tree, parents, *jax.device_get((states, controls, dts, steps, hits)))


def append_chains(tree: MotionTree, parents, states, controls, dts, steps, hits):
    """Append steered chains (host arrays, as `steer_batch` / `track_batch` return them) to
    the tree with their path-cumulative goal masks: (ids i64[B,K], masks i64[B,K], steps)."""
    masks = np.bitwise_or.accumulate(hits | tree.reached[parents][:, None], axis=1)
    ids = tree.add_chains(parents, states, controls, dts, steps, masks)
    return ids, masks, steps
