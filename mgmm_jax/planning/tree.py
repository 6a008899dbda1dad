"""The motion tree: fixed-capacity numpy arrays that grow by doubling (no per-node objects).

Node 0 is the root (the start state). Every control step of an accepted extension becomes a
node whose parent is the previous step, so the trajectory to any node is read back through
the parents with its controls and durations.
"""

from __future__ import annotations

import numpy as np


class MotionTree:
    """Tree storage.

    Arrays (first `size` rows are live):
        states: f32[N, dx]; parent: i32[N] (-1 for the root); control: f32[N, 2] and
        dt: f32[N] of the step that led to the node; reached: i64[N] bitmask of the goals
        reached on the path from the root to the node (itself included).
    """

    def __init__(self, root_state, root_reached: int = 0, capacity: int = 4096):
        root_state = np.asarray(root_state, dtype=np.float32)
        dx = root_state.shape[0]
        self.states = np.zeros((capacity, dx), dtype=np.float32)
        self.parent = np.full(capacity, -1, dtype=np.int32)
        self.control = np.zeros((capacity, 2), dtype=np.float32)
        self.dt = np.zeros(capacity, dtype=np.float32)
        self.reached = np.zeros(capacity, dtype=np.int64)
        self.states[0] = root_state
        self.reached[0] = root_reached
        self.size = 1

    @property
    def capacity(self) -> int:
        return len(self.parent)

    def _grow(self, need: int) -> None:
        cap = self.capacity
        while cap < need:
            cap *= 2
        if cap == self.capacity:
            return
        for name in ("states", "parent", "control", "dt", "reached"):
            old = getattr(self, name)
            new = np.zeros((cap, *old.shape[1:]), dtype=old.dtype)
            new[: self.size] = old[: self.size]
            setattr(self, name, new)

    def add_chains(self, parents, states, controls, dts, steps, reached_masks):
        """Append one chain of nodes per extension.

        Args:
            parents: i[B] the node each extension started from.
            states: f[B, K+1, dx] extension states (index 0 is the parent's state).
            controls: f[B, K, 2]; dts: f[B, K].
            steps: i[B] accepted steps per extension (chain lengths).
            reached_masks: i64[B, K] goal bitmask of each new node (path-cumulative).

        Returns:
            i64[B, K] the index of each new node (-1 where k >= steps[b]).
        """
        steps = np.asarray(steps)
        k_max = states.shape[1] - 1
        live = np.arange(k_max)[None, :] < steps[:, None]  # [B, K]
        n = int(steps.sum())
        ids = np.full(live.shape, -1, dtype=np.int64)
        if n == 0:
            return ids
        self._grow(self.size + n)
        new = slice(self.size, self.size + n)
        # Boolean masks keep the row-major (extension, step) order: each chain is contiguous.
        ids[live] = np.arange(self.size, self.size + n)
        prev = np.empty_like(ids)
        prev[:, 0] = parents
        prev[:, 1:] = ids[:, :-1]
        self.states[new] = states[:, 1:][live]
        self.parent[new] = prev[live]
        self.control[new] = controls[live]
        self.dt[new] = dts[live]
        self.reached[new] = reached_masks[live]
        self.size += n
        return ids

    def path_to(self, node: int):
        """(node indices root..node, states f32[T+1,dx], controls f32[T,2], dt f32[T])."""
        chain = []
        while node >= 0:
            chain.append(node)
            node = int(self.parent[node])
        idx = np.asarray(chain[::-1])
        return idx, self.states[idx], self.control[idx[1:]], self.dt[idx[1:]]
