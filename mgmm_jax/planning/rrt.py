"""SequentialRRT, the seed's baseline: the goals in one fixed tour order taken at the root
(the optimal open tour, over the roadmap's shortest paths when `plan` runs it, over
straight-line distances by default here), then a kinodynamic RRT to each goal in turn, with
5 % goal bias, on the same batched steering kernel and tree storage as DROMOS.

Each host iteration draws `batch` targets, finds each one's nearest tree node (positions;
a KD-tree rebuilt as the tree doubles, plus brute force over the nodes added since), and
extends all of them in one `steer_batch` call. When a node reaches the current goal, the
next RRT grows from the nodes of that batch that reached it (the hit and the steps after it);
the tree keeps every segment so the trajectory is read back through the parents.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from scipy.spatial import cKDTree

from mgmm_jax.planning.extend import UNREACHABLE_CHECK_S, SearchSetup, extend_tree
from mgmm_jax.planning.steer import SteerConfig
from mgmm_jax.planning.tours import make_tour_solver
from mgmm_jax.planning.tree import MotionTree
from mgmm_jax.robots.models import Robot
from mgmm_jax.world.reach import unreachable_goals
from mgmm_jax.world.scene import Scene
from mgmm_jax.world.sdf import SdfGrid


@dataclasses.dataclass(frozen=True)
class RRTConfig:
    """Attributes: batch (extensions per steer call), max_steps (per extension), goal_bias,
    neighbors and heading_weight (the parent is the best of the `neighbors` nearest nodes
    by distance + heading_weight * (1 - cos(heading error))), file_every (every k-th step
    and the last become nearest-neighbour candidates)."""

    batch: int = 128
    max_steps: int = 30
    goal_bias: float = 0.05
    neighbors: int = 6
    heading_weight: float = 1.5  # metres of distance one unit of (1 - cos) heading error costs
    file_every: int = 5
    # A random target is a direction to grow in, not a place to stop at: arrive only very
    # close, so an extension runs its full duration unless it meets an obstacle.
    steer: SteerConfig = SteerConfig(arrive=0.3, slow_clearance=0.3, reverse=0.15)  # noqa: RUF009


@dataclasses.dataclass
class RRTResult:
    solved: bool
    states: np.ndarray | None
    controls: np.ndarray | None
    dt: np.ndarray | None
    order: list
    iterations: int
    tree_size: int
    extensions: int
    seconds: float  # the RRTs (not the root tour)
    tour_seconds: float  # the root tour
    reason: str = ""
    goals_done: int = 0
    tree: MotionTree | None = None


class _Candidates:
    """Nearest-neighbour index over node positions that grows cheaply: KD-trees over chunks
    whose sizes follow a binary counter (two equal chunks merge into one), so an insertion
    costs O(log n) amortized rebuilds and a query visits O(log n) trees."""

    def __init__(self, nodes: np.ndarray, xy: np.ndarray):
        self.chunks: list[tuple[np.ndarray, np.ndarray, cKDTree]] = []
        self.add(nodes, xy)

    def add(self, nodes, xy):
        nodes = np.asarray(nodes, dtype=np.int64)
        xy = np.asarray(xy, dtype=np.float64)
        while self.chunks and len(self.chunks[-1][0]) <= len(nodes):
            n0, x0, _ = self.chunks.pop()
            nodes, xy = np.concatenate([n0, nodes]), np.concatenate([x0, xy])
        self.chunks.append((nodes, xy, cKDTree(xy)))

    def nearest(self, q: np.ndarray, k: int = 1):
        """The k tree nodes nearest to each query position f[M,2].

        Returns:
            (nodes i64[M,k], distances f64[M,k]), nearest first.
        """
        ds, ns = [], []
        for nodes, _, kd in self.chunks:
            kk = min(k, len(nodes))
            d, i = kd.query(q, k=kk)
            d, i = d.reshape(len(q), kk), i.reshape(len(q), kk)
            ds.append(d)
            ns.append(nodes[i])
        d, n = np.concatenate(ds, axis=1), np.concatenate(ns, axis=1)
        order = np.argsort(d, axis=1)[:, :k]
        return np.take_along_axis(n, order, 1), np.take_along_axis(d, order, 1)


def sequential_rrt(scene: Scene, sdf: SdfGrid, robot: Robot, start_state, seed: int,
                   deadline: float, cfg: RRTConfig = RRTConfig(),
                   tour_costs=None) -> RRTResult:
    """Plan to every goal of `scene` in one fixed order, one RRT per goal.

    The order is the optimal open tour from the start over `tour_costs` = (f[G] start to
    goal, f[G,G] goal to goal), by default straight-line distances. The host draws come from
    the seed's "rrt" stream (`planning/extend.py`); the clock only decides when it stops
    (and, after `UNREACHABLE_CHECK_S`, whether an unsolvable scene is reported early). The
    run ends at most one iteration past `deadline`.
    """
    t0 = time.perf_counter()
    setup = SearchSetup.start(scene, robot, start_state, seed, stream="rrt")
    rng, key, robot_dev, goals32, full, tree = (
        setup.rng, setup.key, setup.robot, setup.goals, setup.full, setup.tree)
    start_state = tree.states[0]
    n_goals = scene.n_goals
    centres = scene.goals[:, :2]
    if tour_costs is None:
        tour_costs = (np.linalg.norm(centres - start_state[:2], axis=1),
                      np.linalg.norm(centres[:, None] - centres[None], axis=-1))
    tours = make_tour_solver(np.asarray(tour_costs[1], dtype=np.float64))
    order, _ = tours.tour(np.asarray(tour_costs[0], dtype=np.float64), full & ~int(tree.reached[0]))
    tour_seconds = time.perf_counter() - t0
    lo, hi = scene.bounds[:2], scene.bounds[2:]
    B, K = cfg.batch, cfg.max_steps
    root, it, extensions = 0, 0, 0
    pending = [g for g in order]
    cand = _Candidates(np.array([0]), start_state[None, :2])
    check_at = t0 + UNREACHABLE_CHECK_S

    def _unreachable(blocked):
        return RRTResult(False, None, None, None, order, it, tree.size, extensions,
                         time.perf_counter() - t0 - tour_seconds, tour_seconds,
                         f"unreachable_goal {blocked}", n_goals - len(pending), tree)
    while pending and time.perf_counter() < deadline:
        if check_at is not None and time.perf_counter() > check_at:
            check_at = None
            blocked = unreachable_goals(scene, sdf, robot)
            if blocked:
                return _unreachable(blocked)
        goal = pending[0]
        if tree.reached[root] >> goal & 1:
            pending.pop(0)
            continue
        targets = rng.uniform(lo, hi, (B, 2))
        bias = rng.random(B) < cfg.goal_bias
        targets[bias] = centres[goal]
        # Among the k nearest nodes by position, prefer one already facing the target.
        near, dist = cand.nearest(targets, cfg.neighbors)
        to = targets[:, None, :] - tree.states[near, :2]
        heading = tree.states[near, 2]
        cos = (np.cos(heading) * to[..., 0] + np.sin(heading) * to[..., 1]) / np.maximum(dist, 1e-9)
        score = dist + cfg.heading_weight * (1.0 - cos)
        parents = near[np.arange(B), np.argmin(score, axis=1)]
        ids, masks, steps = extend_tree(tree, sdf, robot_dev, parents, targets, key, it,
                                        cfg.steer, K, goals32)
        it += 1
        extensions += B
        got = np.flatnonzero(((masks >> goal) & 1).astype(bool).reshape(-1) & (ids.reshape(-1) >= 0))
        if len(got):
            root = int(ids.reshape(-1)[got[0]])
            reached = int(tree.reached[root])
            pending = [g for g in pending if not (reached >> g) & 1]
            # The next RRT grows from every node of this batch that got there with the same
            # goals (the hit and the steps driven on after it): one node alone may be moving
            # too fast toward an obstacle for any extension of it to be valid.
            roots = ids.reshape(-1)[got]
            roots = roots[tree.reached[roots] == reached]
            cand = _Candidates(roots, tree.states[roots, :2])
            continue
        k = np.arange(K)[None, :]
        file_mask = (ids >= 0) & (((k + 1) % cfg.file_every == 0) | (k == steps[:, None] - 1))
        if file_mask.any():
            new = ids[file_mask]
            cand.add(new, tree.states[new, :2])
    seconds = time.perf_counter() - t0 - tour_seconds
    if pending:
        return RRTResult(False, None, None, None, order, it, tree.size, extensions, seconds,
                         tour_seconds, "time_limit", n_goals - len(pending), tree)
    _, states, controls, dt = tree.path_to(root)
    return RRTResult(True, states, controls, dt, order, it, tree.size, extensions, seconds,
                     tour_seconds, "", n_goals, tree)
