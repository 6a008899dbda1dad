"""The roadmap guide of DROMOS: a PRM over the free space and, from every goal, the shortest
roadmap path and its cost to every roadmap vertex (Dijkstra, `scipy.sparse.csgraph`).

Vertices are valid robot states (x, y, theta) found by one batched validity kernel; the
start and the goal centres are vertices too. Edges join each vertex to its ~25 nearest
neighbours (`scipy.spatial.cKDTree`) and are checked every 0.2 m in one batched kernel:
an edge is kept when a disc of the robot's half-width clears every checked point (the
certified SDF bound), which is the corridor a robot driving along it needs at least.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from mgmm_jax import aot
from mgmm_jax.planning.extend import check_deadline
from mgmm_jax.robots.models import Robot
from mgmm_jax.world.polyline import resample_legs
from mgmm_jax.world.scene import Scene
from mgmm_jax.world.sdf import SdfGrid, certified_valid, map_rows, pad_pow2, sdf_lookup


@dataclasses.dataclass(frozen=True)
class RoadmapConfig:
    """Attributes: samples (vertex count), neighbors (k of the kNN graph), edge_step (m
    between edge checks), sample_batch (states per validity call), headings (tried per
    sampled position, see `sample_states`), max_edge (m)."""

    samples: int = 3000
    neighbors: int = 25
    edge_step: float = 0.2
    sample_batch: int = 4096
    headings: int = 8
    max_edge: float = 6.0


@dataclasses.dataclass
class Roadmap:
    """A roadmap with shortest paths to every goal.

    Attributes:
        xy: f64[V,2] vertex positions (the start is vertex V-G-1, goal g is vertex V-G+g).
        edges: i64[E,2] kept edges.
        goal_vertex: i64[G]; start_vertex: int.
        dist: f64[G,V] roadmap cost from every vertex to goal g (inf if disconnected).
        pred: i32[G,V] next vertex on the shortest path from a vertex toward goal g
            (Dijkstra's predecessor in the tree rooted at goal g; -9999 at the root).
        kd: cKDTree over xy, for the region (nearest vertex) of a position.
    """

    xy: np.ndarray
    edges: np.ndarray
    goal_vertex: np.ndarray
    start_vertex: int
    dist: np.ndarray
    pred: np.ndarray
    kd: cKDTree

    def region(self, xy) -> np.ndarray:
        """i64[M]: the nearest roadmap vertex of each position f[M,2]."""
        return self.kd.query(np.asarray(xy, dtype=np.float64).reshape(-1, 2))[1]

    def goal_distances(self) -> np.ndarray:
        """f64[G,G]: roadmap cost from goal i to goal j."""
        return self.dist[:, self.goal_vertex].T.copy()

    def path(self, vertex: int, goal: int, max_len: int = 10_000) -> np.ndarray:
        """Vertex indices of the shortest roadmap path from `vertex` to goal `goal`."""
        out = [vertex]
        p = self.pred[goal]
        while out[-1] != self.goal_vertex[goal] and p[out[-1]] >= 0 and len(out) < max_len:
            out.append(int(p[out[-1]]))
        return np.asarray(out)


@aot.jit(static_argnames=("n_points",))
def _edge_clear(sdf: SdfGrid, a, b, radius, n_points: int):
    """bool[E]: every point at fractions 0..1 (n_points) of a->b clears the disc radius."""
    t = jnp.linspace(0.0, 1.0, n_points)
    pts = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    return jnp.all(sdf_lookup(sdf, pts) - sdf.error > radius, axis=1)


def segments_clear(sdf: SdfGrid, robot: Robot, a, b, n_points: int) -> np.ndarray:
    """bool[E]: segments a -> b (f[E,2]) whose `n_points` evenly spaced points all clear a
    disc of the robot's half-width on the grid (the roadmap's edge check), in padded row
    buckets so that the kernel's shapes stay few."""
    if len(a) == 0:
        return np.zeros(0, bool)
    aa = pad_pow2(np.asarray(a), minimum=1024).astype(np.float32)
    bb = pad_pow2(np.asarray(b), minimum=1024).astype(np.float32)
    # Called with keywords and a Python float: one jit cache key (the warm-up calls it so).
    res = map_rows(functools.partial(_edge_clear, sdf, radius=half_width(robot),
                                     n_points=n_points), aa, bb)
    return np.asarray(res[: len(a)], bool)


def sample_states(scene: Scene, sdf: SdfGrid, robot: Robot, n: int, rng: np.random.Generator,
                  batch: int = 4096, headings: int = 1, deadline: float | None = None) -> np.ndarray:
    """n valid robot states (x, y, theta, 0, 0, trailers = theta): f64[n,dx].

    Positions are uniform over the scene. With `headings` = H > 1, each position is tried at
    H evenly spaced headings (one random offset per position) and kept, at its first valid
    heading, when any of them is valid: the vertices are then uniform over the positions
    where the robot fits at all, so a corridor the robot fits only lengthwise still gets
    its vertices (a random heading fits there too rarely for a uniform sampler to see).

    Raises DeadlinePassed between validity batches once `deadline` has passed.
    """
    xmin, ymin, xmax, ymax = scene.bounds
    per = max(batch // headings, 1)
    out, have = [], 0
    for _ in range(200):
        check_deadline(deadline)
        s = np.zeros((per, headings, robot.dx))
        s[..., 0] = rng.uniform(xmin, xmax, per)[:, None]
        s[..., 1] = rng.uniform(ymin, ymax, per)[:, None]
        s[..., 2] = (rng.uniform(-np.pi, np.pi, per)[:, None]
                     + 2.0 * np.pi / headings * np.arange(headings)[None, :])
        s[..., 2] = (s[..., 2] + np.pi) % (2.0 * np.pi) - np.pi
        s[..., 5:] = s[..., 2:3]
        ok = certified_valid(sdf, robot, s.reshape(-1, robot.dx)).reshape(per, headings)
        keep = np.flatnonzero(ok.any(axis=1))
        out.append(s[keep, ok[keep].argmax(axis=1)])
        have += len(keep)
        if have >= n:
            break
    return np.concatenate(out)[:n]


def half_width(robot: Robot) -> float:
    rect = np.asarray(robot.rect, dtype=np.float64)
    return 0.5 * float(rect[3] - rect[2])


def build_roadmap(scene: Scene, sdf: SdfGrid, robot: Robot, rng: np.random.Generator,
                  cfg: RoadmapConfig = RoadmapConfig(), deadline: float | None = None) -> Roadmap:
    """Sample, connect, check and search the roadmap of a scene.

    Raises DeadlinePassed (planning/extend.py) between its batched kernels once `deadline`
    (a `time.perf_counter()` time) has passed: it ends at most one kernel call (~10 ms) late.
    """
    verts = sample_states(scene, sdf, robot, cfg.samples, rng, cfg.sample_batch,
                          cfg.headings, deadline)[:, :2]
    return connect_roadmap(scene, sdf, robot, verts, cfg, deadline)


# The edge-length classes of the roadmap's edge check (one kernel call each, so short edges
# do not pay for the longest).
EDGE_CLASSES = ((0.0, 2.0), (2.0, 4.0), (4.0, np.inf))


def connect_roadmap(scene: Scene, sdf: SdfGrid, robot: Robot, verts: np.ndarray,
                    cfg: RoadmapConfig = RoadmapConfig(), deadline: float | None = None,
                    classes=EDGE_CLASSES, extra_edges: np.ndarray | None = None,
                    extra_weights: np.ndarray | None = None) -> Roadmap:
    """A roadmap over given vertex positions: kNN edges checked on the SDF grid, Dijkstra
    from every goal (the start and goal centres are appended as the last vertices).

    Args:
        verts: f64[N,2] vertex positions (valid for the robot; not checked here).
        classes: (lo, hi) edge-length classes, one batched edge check each.
        extra_edges: i64[M,2] edges (indices into verts + start + goals) kept unchecked,
            with extra_weights f64[M]: the motion map's stand-in paths.

    Raises DeadlinePassed between its kernel calls once `deadline` has passed.
    """
    xy = np.concatenate([np.asarray(verts, np.float64).reshape(-1, 2), scene.start[None, :2],
                         scene.goals[:, :2]])
    g = scene.n_goals
    start_vertex = len(xy) - g - 1
    goal_vertex = np.arange(len(xy) - g, len(xy))
    kd = cKDTree(xy)
    k = min(cfg.neighbors + 1, len(xy))
    dist, nbr = kd.query(xy, k=k, distance_upper_bound=cfg.max_edge)
    i = np.repeat(np.arange(len(xy)), k - 1)
    j = nbr[:, 1:].reshape(-1)
    d = dist[:, 1:].reshape(-1)
    fin = np.isfinite(d)
    # Each unordered pair once, whether one or both ends chose it: a sort of 1-D keys and a
    # neighbour compare (numpy 2.4's np.unique took 10-100 ms on these ~75k keys, this ~1 ms).
    lo, hi = np.minimum(i[fin], j[fin]), np.maximum(i[fin], j[fin])
    key = np.sort(lo.astype(np.int64) * len(xy) + hi)
    key = key[np.concatenate([[True], key[1:] != key[:-1]])]
    pairs = np.stack([key // len(xy), key % len(xy)], axis=1)
    if len(pairs):
        a, b = xy[pairs[:, 0]], xy[pairs[:, 1]]
        n_points = int(np.ceil(cfg.max_edge / cfg.edge_step)) + 1
        lengths = np.linalg.norm(b - a, axis=1)
        ok = np.zeros(len(pairs), dtype=bool)
        for lo, hi in classes:
            sel = np.flatnonzero((lengths >= lo) & (lengths < hi))
            if len(sel) == 0:
                continue
            check_deadline(deadline)
            npts = int(np.ceil(min(hi, cfg.max_edge) / cfg.edge_step)) + 1
            ok[sel] = segments_clear(sdf, robot, a[sel], b[sel], min(npts, n_points))
        pairs = pairs[ok]
        w = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
    else:
        pairs = np.zeros((0, 2), np.int64)
        w = np.zeros(0)
    check_deadline(deadline)
    n = len(xy)
    ga, gb, gw = pairs[:, 0], pairs[:, 1], w
    if extra_edges is not None and len(extra_edges):
        ee = np.asarray(extra_edges, np.int64).reshape(-1, 2)
        ga, gb = np.concatenate([ga, ee[:, 0]]), np.concatenate([gb, ee[:, 1]])
        gw = np.concatenate([gw, np.asarray(extra_weights, np.float64)])
    r, c, v = np.concatenate([ga, gb]), np.concatenate([gb, ga]), np.concatenate([gw, gw])
    if extra_edges is not None and len(extra_edges):
        # csr_matrix would sum an extra edge that repeats a checked one: keep the minimum.
        order = np.lexsort((v, c, r))
        r, c, v = r[order], c[order], v[order]
        first = np.concatenate([[True], (r[1:] != r[:-1]) | (c[1:] != c[:-1])])
        r, c, v = r[first], c[first], v[first]
    graph = csr_matrix((v, (r, c)), shape=(n, n))
    dist_g, pred = dijkstra(graph, directed=False, indices=goal_vertex, return_predecessors=True)
    return Roadmap(xy=xy, edges=pairs, goal_vertex=goal_vertex, start_vertex=start_vertex,
                   dist=dist_g, pred=pred, kd=kd)


class RoadmapGuide:
    """The DROMOS guide over a `Roadmap` (regions = roadmap vertices).

    The waypoint of a (region, goal) pair is the first vertex on the region's shortest
    path to the goal that lies at least `lookahead` metres of path ahead (or the goal),
    precomputed for every vertex and goal at once by pointer doubling over Dijkstra's
    predecessor trees. It implements the `Guide` protocol of `planning/search.py`.

    Raises DeadlinePassed (planning/extend.py) between goals once `deadline` has passed.
    """

    def __init__(self, roadmap, lookahead: float = 5.0, deadline: float | None = None):
        self.rm = roadmap
        self.lookahead = lookahead
        dist = roadmap.dist
        if not np.all(np.isfinite(dist)):
            # Where the roadmap is disconnected, straight-line distance times 2 stands in, so
            # a tour still exists and the tree may yet find the way the roadmap missed.
            eu = np.linalg.norm(roadmap.xy[None, :, :] - roadmap.xy[roadmap.goal_vertex][:, None, :],
                                axis=-1)
            self._dist = np.where(np.isfinite(dist), dist, 2.0 * eu + 1e3)
        else:
            self._dist = dist
        self._wp = self._waypoints(roadmap, lookahead, deadline)

    @staticmethod
    def _waypoints(rm, lookahead: float, deadline: float | None = None) -> np.ndarray:
        """i64[G,V]: the waypoint vertex of every (goal, vertex)."""
        n_goals, n = rm.dist.shape
        verts = np.arange(n)
        out = np.empty((n_goals, n), dtype=np.int64)
        for g in range(n_goals):
            check_deadline(deadline)
            d = rm.dist[g]
            up = np.where(rm.pred[g] >= 0, rm.pred[g], verts)  # the root points to itself
            jumps = [up]
            while True:  # pointer doubling until every chain has reached its root
                nxt = jumps[-1][jumps[-1]]
                if np.array_equal(nxt, jumps[-1]):
                    break
                jumps.append(nxt)
            # Climb to the last vertex less than `lookahead` ahead, then take one step more.
            u = verts.copy()
            with np.errstate(invalid="ignore"):  # inf - inf where disconnected: fixed below
                for jump in reversed(jumps):
                    cand = jump[u]
                    closer = (d - d[cand]) < lookahead
                    u = np.where(closer, cand, u)
            wp = up[u]
            # Disconnected vertices head straight for the goal.
            out[g] = np.where(np.isfinite(d), wp, rm.goal_vertex[g])
        return out

    def region(self, xy):
        return self.rm.region(xy)

    def start_costs(self, region) -> np.ndarray:
        return self._dist[:, region].T

    def goal_distances(self) -> np.ndarray:
        return self._dist[:, self.rm.goal_vertex].T.copy()

    def waypoint(self, region, goal) -> np.ndarray:
        return self.rm.xy[self._wp[goal, region]]

    def tour_path(self, order, spacing: float = 0.5, origin: int = -1,
                  region: int | None = None):
        """The roadmap's path through the goals in `order` from the start (origin -1), from
        goal `origin`, or from region (vertex) `region` when one is given, for the search's
        tour rollouts (`SearchConfig.track`): (f64[n,2] points every `spacing` m,
        i64[len(order)] the index of each goal's centre on it), or None where the roadmap
        does not connect two consecutive points of the tour."""
        legs, prev = [], origin + 1
        for k, g in enumerate(order):
            leg = self._tour_leg(prev, g, region if k == 0 else None)
            if leg is None:
                return None
            legs.append(leg)
            prev = g + 1
        return resample_legs(legs, spacing)

    def _tour_leg(self, point: int, goal: int, vertex: int | None = None):
        """f64[n,2] the roadmap path from scene point `point` (0 = start, 1+g = goal g), or
        from `vertex` when given, to goal `goal`; None where they are not connected."""
        rm = self.rm
        v = vertex if vertex is not None else (
            rm.start_vertex if point == 0 else rm.goal_vertex[point - 1])
        if not np.isfinite(rm.dist[goal, v]):
            return None
        return rm.xy[rm.path(v, goal)]
