"""The MGMM guide: a motion map grown around the memory's retrieved paths (the seed's
GenerateMotionMap) and the `Guide` the grouped search follows over it.

    pred = memory.predict(scene)                 # CallMMemory: every pair in one call
    mmap = motion_map(scene, sdf, robot, pred, rng, MapConfig())
    guide = MemoryGuide(mmap, lookahead=5.0)     # for planning.search.grouped_search

The motion map (`motion_map`):

1. Every retrieved path the scene needs (start -> goal and goal -> goal, the top
   `MapConfig.paths` of each, fewer where `max_paths` in all would be passed) is resampled every `spacing` m; around every `every`-th
   point, `tries` positions are drawn in a disc of `radius` m with the path's heading, and
   the first `keep` valid ones are kept (the published code: every second point, 10 tries in
   a 4 m disc, 2 states kept). All tries of all paths go through ONE validity call
   (`world.sdf.certified_valid`).
2. The kept positions are thinned to one per `thin` m grid cell (the paths of a scene's
   pairs share corridors), capped at `max_vertices`, and joined to their nearest
   neighbours; the edges are checked on the SDF grid in ONE batched call, and Dijkstra runs
   from every goal (`planning.roadmap.connect_roadmap`: the map is a `Roadmap`).
3. Where the map does not connect two of the scene's points, `MapConfig.fill` uniform
   samples (DROMOS's sampler) join it and it is connected once more; where it still does
   not, the retrieved top-1 path stands in (the seed: "we call the motion memory again to
   use the predicted trajectory as an alternative path"): its points become vertices joined along the path by unchecked
   edges, and Dijkstra runs once more; the pair's entry of the cost table is then the
   memory's predicted distance instead of the map's.

The cost table (`MotionMap.costs`, the tours' input) is the map's shortest distance where
the map connects a pair and the predicted distance where it does not (`MapConfig.costs`
"predicted": the predicted distance for every pair, as the seed's tours run; MGMM's
retrieval "paper" sets it, `map_config`). `MemoryGuide` is a `RoadmapGuide` over the map
(waypoints `lookahead` m ahead along the map's path, which runs along the stand-in path
where the map was cut) with that cost table.

Arrows point down: planners.py -> memory/ -> planning/.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mgmm_jax.errors import MgmmError
from mgmm_jax.memory.dataset import POINT_TOL, cell_points
from mgmm_jax.planning.extend import check_deadline
from mgmm_jax.planning.roadmap import (
    Roadmap,
    RoadmapConfig,
    RoadmapGuide,
    connect_roadmap,
    sample_states,
    segments_clear,
)
from mgmm_jax.robots.models import Robot
from mgmm_jax.world.polyline import resample_many, resample_with_heading
from mgmm_jax.world.scene import Scene
from mgmm_jax.world.sdf import SdfGrid, certified_valid

if TYPE_CHECKING:
    from mgmm_jax.memory.retrieval import Memory, Prediction

CELLS = tuple(f"{f}-{p}" for f in ("random", "curve", "maze", "storage") for p in (4, 9, 16))
MAP_COSTS = ("map", "predicted")  # `MapConfig.costs`


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """The motion map's settings (see the module doc).

    Attributes:
        paths: retrieved paths per pair the map samples around (best first). The seed
            samples around the top-1 only; around the top 5 the map was cut on 0 of 20
            held-out random-4 scenes of a barely trained memory (top-1: 9 of 20) at about
            the same map time. With a memory trained on 40 environments (published
            instances 100-115, one unpinned process, noisy): random-4 top-5 cut 0 of 16
            scenes, median plan 0.130 s, length 80.5 m; top-2: cut 3, 0.158 s, 87.4 m;
            top-1: cut 12, 0.193 s, 99.9 m (DROMOS 0.149 s, 79.6 m); maze-9 top-5 0.204 s,
            top-2 0.145 s, top-1 0.149 s (one unsolved), DROMOS 0.195 s; none cut. Where
            the map is cut, the stand-in path crosses obstacles and misleads the tree.
        max_paths: paths in all beyond which each pair gets fewer than `paths`, but never
            fewer than `min_paths`: min(paths, max(min_paths, max_paths // pairs)), so
            4-point scenes keep 5 per pair and 9- and 16-point ones the best 2 (the
            retrieval orders them by their check in the scene). At 5 per pair a 16-point
            map cost as much as DROMOS's roadmap (0.13 s); with the best 2, random-16 /
            maze-9 (published 100-109, loaded VM): wall 0.386 / 0.299 s against 0.470 /
            0.347 s, lengths within 1.5 %. With 1, the map of the example storage-9-156
            was cut; with the tour rollouts and the fill (generated storage-16 scenes,
            seeds 5000-5007): map 0.050 s against 0.064 s, but search 0.195 against 0.176 s.
        spacing: m between the points of a resampled retrieved path.
        every: sample around every `every`-th point.
        tries: positions drawn per sampled point; keep: at most this many valid ones kept.
        radius: m, the disc the tries are drawn in (2 m: a 4 m disc).
        thin: m, one vertex per grid cell of this side.
        max_vertices: cap on the map's sampled vertices (an even random subset beyond it).
        neighbors, max_edge, edge_step: the kNN edges (m) and their check spacing (m). At
            max_edge 4 m the check shares its compiled kernel with the roadmap's 2-4 m class.
            10 neighbours, not 15: published 0-99 of all 12 cells, every variant in turn in
            one process per core (`experiments/tune_mgmm.py --variant
            nb10=map.neighbors:10`), median wall 0.977x (geometric mean; 0.94-1.04 per
            cell), 1,193 of 1,200 solved either way, lengths the same (geometric mean
            1.000); 5 tries instead of 10 gave 0.992x, both together 0.976x.
        stand_in_step: m between the vertices of a stand-in (retrieved) path.
        dedupe: m; sample around one path point per square of this side (the first
            path's), not around every path's own points (0: every point): where paths
            overlap, the same positions would be tried again and thinned away (`thin`).
            Only for maps of more than `dedupe_paths` paths (9-point scenes: 144,
            16-point: 480; 4-point: 45).
            Generated scenes (seeds 5000-5013): storage-16 map 0.054 -> 0.028 s, wall
            0.78 -> 0.70x DROMOS; curve-16 0.041 -> 0.025 s, 0.76 -> 0.69x; at 4 points
            (60 paths) it saved 2 ms and its thinner map lost random-4-gen-5001 (a map
            connected through a gap the car cannot drive, where the full one was cut and
            filled), hence the threshold. It was 200 (16 points only) until the 9-point
            cells were measured: published 0-59 of the four 9-point cells, both settings
            in turn in one process (`experiments/tune_mgmm.py --variant
            dd100=map.dedupe_paths:100`), median wall 0.939x (geometric mean; random 1.01,
            curve 0.87, maze 0.95, storage 0.94), the same runs solved (237 of 240),
            median lengths 1.00-1.02x.
        fill: where the map around the retrieved paths does not connect a pair the tours
            need, this many uniform samples (`planning.roadmap.sample_states`, as DROMOS
            samples) join it before a stand-in path is used (0: never). The retrieved
            paths then missed a way the scene has, which published held-out scenes never
            did (0 of 240, 20 per cell) and generated ones did in 4 of 240 (4-point
            cells); there, without the fill, the stand-in ran through a wall and the tree
            did not find random-4-gen-5001's way in 10 s (DROMOS: 0.14 s).
        costs: the tours' distances (`MotionMap.costs`): "map", the map's shortest
            distance where it connects a pair (the memory's prediction where it does not);
            "predicted", the memory's predicted distance for every pair (the seed's with
            retrieval "paper": the map guides the tree, the tours run on the prediction).
    """

    paths: int = 5
    max_paths: int = 128
    min_paths: int = 2
    spacing: float = 1.0
    every: int = 2
    tries: int = 10
    keep: int = 2
    radius: float = 2.0
    thin: float = 1.0
    max_vertices: int = 3000
    neighbors: int = 10
    max_edge: float = 4.0
    edge_step: float = 0.2
    stand_in_step: float = 1.0
    fill: int = 1000
    dedupe: float = 1.0
    dedupe_paths: int = 100
    costs: str = "map"

    def __post_init__(self):
        if self.costs not in MAP_COSTS:
            raise MgmmError(f"MapConfig: costs {self.costs!r}, expected one of "
                            f"{', '.join(MAP_COSTS)}")


@dataclasses.dataclass
class MotionMap:
    """A scene's motion map.

    Attributes:
        roadmap: the map as a `Roadmap` (its vertices: sampled ones, then stand-in path
            points, then the start and the goals), with Dijkstra from every goal over the
            checked edges and the stand-in paths.
        costs: f64[G,G] goal i -> goal j: map distance, or the predicted distance where the
            map has no path (`MapConfig.costs` "predicted": the predicted distance).
        start_costs: f64[G] start -> goal, the same way.
        cut: (i, j) scene-point pairs (0 = start, 1+g = goal g) the map did not connect
            (each unordered pair once), whose retrieved path stands in.
        stand_ins: the stand-in polylines f64[n,2], one per `cut` pair.
        map_vertices: sampled vertices (fill samples included); samples: positions tried;
            checked_edges: kept checked edges; filled: uniform samples added because the
            map was cut (`MapConfig.fill`; 0 when it was not).
        order: i64[G+1] the memory point of the start and of each goal.
    """

    roadmap: Roadmap
    costs: np.ndarray
    start_costs: np.ndarray
    cut: list
    stand_ins: list
    map_vertices: int
    samples: int
    checked_edges: int
    order: np.ndarray
    filled: int = 0
    top: dict = dataclasses.field(default_factory=dict)  # (i, j) -> the clear retrieved top-1


@functools.cache
def _points(cell: str) -> np.ndarray:
    return cell_points(cell)


def scene_points(scene: Scene) -> np.ndarray:
    """f64[G+1,2]: the scene's start and goal centres."""
    return np.concatenate([np.asarray(scene.start, np.float64)[None, :2],
                           np.asarray(scene.goals, np.float64)[:, :2]])


def scene_cell(scene: Scene) -> str | None:
    """The cell whose fixed points are exactly the scene's start and goal centres (within
    `retrieval.POINT_TOL`), or None."""
    pos = scene_points(scene)
    for cell in CELLS:
        pts = _points(cell)
        if len(pts) != len(pos):
            continue
        d = np.linalg.norm(pos[:, None, :] - pts[None, :, :], axis=-1)
        near = d.min(axis=1) <= POINT_TOL
        if near.all() and len(set(d.argmin(axis=1).tolist())) == len(pts):
            return cell
    return None


def train_command(cell: str, out) -> str:
    return f"python -m mgmm_jax.train --cell {cell} --out {out}"


_LOADED: dict = {}


def _load_cached(path: Path) -> Memory:
    """`load_memory`, memoized per (file, mtime, size): a bundle is read once per process."""
    from mgmm_jax.memory.bundle import load_memory

    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _LOADED:
        _LOADED[key] = load_memory(path)
    return _LOADED[key]


def given_memory(memory) -> Memory:
    """`memory` itself (a Memory), or the bundle at a path or of a cell name, read once per
    process (`_load_cached`: every caller gets the same Memory object, so what is made once
    per memory, its device arrays and prepared kernels, is made once).

    Raises:
        MgmmError: no such file; the bundle is refused by `load_memory`.
    """
    from mgmm_jax.memory.retrieval import Memory  # jax loads only when mgmm runs

    if isinstance(memory, Memory):
        return memory
    from mgmm_jax.memory.bundle import resolve

    path = resolve(memory)
    if not path.is_file():
        raise MgmmError(f"memory bundle {path}: no such file")
    return _load_cached(path)


def resolve_memory(scene: Scene, memory=None) -> Memory:
    """The memory for `scene`: `memory` itself (a Memory), the bundle at a path, or (None)
    the shipped bundle of the scene's cell (`mgmm_jax/data/memory/<cell>.npz`).

    Raises:
        MgmmError: the scene matches no cell; its cell has no shipped bundle (the message
            gives the `python -m mgmm_jax.train` command that makes it); the bundle is
            refused by `load_memory`; a given memory is of another cell (`Memory.match`).
    """
    if memory is not None:
        memory = given_memory(memory)
        memory.match(scene)  # a memory of another cell: MgmmError naming the first point
        return memory
    from mgmm_jax.memory.bundle import DATA_DIR

    cell = scene_cell(scene)
    if cell is None:
        raise MgmmError(
            f"scene {scene.name!r}: its start and {scene.n_goals} goals match the fixed points "
            "of no cell (random, curve, maze or storage with 4, 9 or 16 points), so there is "
            "no shipped memory for it; give memory=<bundle> (--memory), trained with "
            "python -m mgmm_jax.train --cell <cell> --scenes <folder of such scenes>")
    path = DATA_DIR / f"{cell}.npz"
    if not path.is_file():
        raise MgmmError(f"scene {scene.name!r} is cell {cell}, which has no shipped memory "
                        f"({path}); make it with {train_command(cell, path)}")
    return _load_cached(path)


def _needed_pairs(n_points: int) -> np.ndarray:
    """i64[M,2] scene-point pairs (i, j) the tours use: start -> goal, goal -> goal."""
    i, j = np.meshgrid(np.arange(n_points), np.arange(1, n_points), indexing="ij")
    keep = i != j
    return np.stack([i[keep], j[keep]], axis=1)


def _tries(robot: Robot, paths: list, rng: np.random.Generator, cfg: MapConfig) -> np.ndarray:
    """f64[n, tries, dx]: every state the map's sampling tries around `paths`, each point's
    tries in draw order (positions in a `radius` disc, the heading of the path there)."""
    # Every `every`-th point of each path resampled every `spacing` m, one per square of
    # that side (the paths of a scene's pairs share corridors: at 16 points, 480 paths).
    step = cfg.spacing * cfg.every
    pts, hd, _ = resample_many(paths, step)
    if cfg.dedupe > 0 and len(paths) > cfg.dedupe_paths and len(pts):
        key = np.floor(pts / cfg.dedupe).astype(np.int64)
        _, first = np.unique(key[:, 0] * 1_000_003 + key[:, 1], return_index=True)
        first = np.sort(first)
        pts, hd = pts[first], hd[first]
    n, t = len(pts), cfg.tries
    r = cfg.radius * np.sqrt(rng.uniform(0.0, 1.0, (n, t)))
    a = rng.uniform(-np.pi, np.pi, (n, t))
    s = np.zeros((n, t, robot.dx))
    s[..., 0] = pts[:, None, 0] + r * np.cos(a)
    s[..., 1] = pts[:, None, 1] + r * np.sin(a)
    s[..., 2] = hd[:, None]
    s[..., 5:] = s[..., 2:3]
    return s


def _sample_around(sdf: SdfGrid, robot: Robot, paths: list, rng: np.random.Generator,
                   cfg: MapConfig):
    """(f64[N,2] kept positions, tried count): the map's samples around `paths`, the first
    `keep` valid tries of each point (`_tries`), in two validity calls."""
    s = _tries(robot, paths, rng, cfg)
    n, t = s.shape[:2]
    if n == 0:
        return np.zeros((0, 2)), 0
    # The first `keep + 1` tries of every point are checked first, the others only where
    # fewer than `keep` of those passed: the same samples as checking every try (the first
    # `keep` valid ones of each point, in draw order) for about half the checks.
    first = min(cfg.keep + 1, t)
    ok = np.zeros((n, t), bool)
    ok[:, :first] = certified_valid(sdf, robot, s[:, :first].reshape(-1, robot.dx)).reshape(
        n, first)
    more = np.flatnonzero(ok[:, :first].sum(axis=1) < cfg.keep)
    if len(more) and first < t:
        ok[more, first:] = certified_valid(
            sdf, robot, s[more, first:].reshape(-1, robot.dx)).reshape(len(more), t - first)
    ok = ok & (np.cumsum(ok, axis=1) <= cfg.keep)
    return s[ok][:, :2], n * t


def _thin(xy: np.ndarray, cell: float, cap: int, rng: np.random.Generator) -> np.ndarray:
    """One position per `cell` grid square (the first drawn), at most `cap` (random subset)."""
    if len(xy) == 0:
        return xy
    key = np.floor(xy / cell).astype(np.int64)
    key = key[:, 0] * 1_000_003 + key[:, 1]
    _, first = np.unique(key, return_index=True)
    xy = xy[np.sort(first)]
    if len(xy) > cap:
        xy = xy[np.sort(rng.choice(len(xy), cap, replace=False))]
    return xy


def motion_map(scene: Scene, sdf: SdfGrid, robot: Robot, pred: Prediction,
               rng: np.random.Generator, cfg: MapConfig = MapConfig(),
               deadline: float | None = None) -> MotionMap:
    """GenerateMotionMap: the scene's motion map around the retrieved paths (module doc).

    Args:
        pred: the memory's prediction for this scene (`Memory.predict`).
        rng: the map's sampler (the seed's "roadmap" stream: the map stands where DROMOS's
            roadmap would).

    Raises:
        DeadlinePassed: between its kernel calls once `deadline` has passed.
    """
    order = pred.memory.match(scene)
    n_pts = len(order)
    need = _needed_pairs(n_pts)
    per_pair = min(cfg.paths, max(cfg.min_paths, cfg.max_paths // max(len(need), 1)))
    paths = []
    tops = {}
    for i, j in need.tolist():
        got = pred.paths(order[i], order[j])[:per_pair]
        paths += got
        if got:
            tops[(i, j)] = got[0]
    top = _clear_paths(sdf, robot, tops, cfg)
    check_deadline(deadline)
    kept, tried = _sample_around(sdf, robot, paths, rng, cfg)
    verts = _thin(kept, cfg.thin, cfg.max_vertices, rng)
    check_deadline(deadline)
    rcfg = RoadmapConfig(neighbors=cfg.neighbors, edge_step=cfg.edge_step, max_edge=cfg.max_edge)
    classes = ((0.0, np.inf),)
    rm = connect_roadmap(scene, sdf, robot, verts, rcfg, deadline, classes=classes)
    table = _point_table(rm, n_pts)
    filled = 0
    if cfg.fill and not np.isfinite(table[need[:, 0], need[:, 1]]).all():
        # Cut: the retrieved paths miss a way the scene has. Uniform samples (DROMOS's
        # sampler, `fill` of them) join the map before any path has to stand in.
        check_deadline(deadline)
        extra = sample_states(scene, sdf, robot, cfg.fill, rng, headings=8,
                              deadline=deadline)[:, :2]
        verts, filled = np.concatenate([verts, extra]), len(extra)
        rm = connect_roadmap(scene, sdf, robot, verts, rcfg, deadline, classes=classes)
        table = _point_table(rm, n_pts)
    checked = len(rm.edges)
    g = scene.n_goals
    predicted = pred.distances[order[:, None], order[None, :]]
    # A pair with no retrieved cluster has no prediction: as RoadmapGuide does where its
    # roadmap is disconnected, twice the straight line plus 1 km stands in (finite, last).
    line = np.linalg.norm(scene_points(scene)[:, None] - scene_points(scene)[None], axis=-1)
    predicted = np.where(np.isfinite(predicted), predicted, 2.0 * line + 1e3)
    cut, stand_ins = [], []
    for i, j in need.tolist():
        if np.isfinite(table[i, j]):
            continue
        if i < j or i == 0:  # each unordered pair once (the map is undirected)
            cut.append((i, j))
    if cut:
        chains, pts = [], []
        base = len(verts)
        for i, j in cut:
            cand = pred.paths(order[i], order[j])
            line = cand[0] if cand else np.stack([scene_points(scene)[i],
                                                  scene_points(scene)[j]])
            p, _ = resample_with_heading(line, cfg.stand_in_step)
            inner = p[1:]
            if len(inner) and np.linalg.norm(inner[-1] - line[-1]) < 0.5 * cfg.stand_in_step:
                inner = inner[:-1]
            stand_ins.append(np.concatenate([line[:1], inner, line[-1:]]))
            ids = list(range(base, base + len(inner)))
            base += len(inner)
            pts.append(inner)
            chains.append((i, j, ids))
        pts = np.concatenate(pts) if pts else np.zeros((0, 2))
        n_v = len(verts) + len(pts)
        start_v = n_v
        goal_v = n_v + 1 + np.arange(g)
        pv = np.concatenate([[start_v], goal_v])
        allxy = np.concatenate([verts, pts, scene_points(scene)])
        ee, ww = [], []
        for i, j, ids in chains:
            seq = [int(pv[i]), *ids, int(pv[j])]
            for a, b in itertools.pairwise(seq):
                ee.append((a, b))
                ww.append(float(np.linalg.norm(allxy[a] - allxy[b])))
        check_deadline(deadline)
        rm = connect_roadmap(scene, sdf, robot, np.concatenate([verts, pts]), rcfg, deadline,
                             classes=classes, extra_edges=np.asarray(ee, np.int64),
                             extra_weights=np.asarray(ww))
    costs = (np.where(np.isfinite(table), table, predicted) if cfg.costs == "map"
             else predicted)
    return MotionMap(roadmap=rm, costs=costs[1:, 1:].copy(), start_costs=costs[0, 1:].copy(),
                     cut=cut, stand_ins=stand_ins, map_vertices=len(verts), samples=tried,
                     checked_edges=checked, order=order, filled=filled, top=top)


def _clear_paths(sdf: SdfGrid, robot: Robot, paths: dict, cfg: MapConfig = MapConfig()) -> dict:
    """The entries of `paths` (key -> f64[n,2] polyline) that pass the map's own edge check
    (`planning.roadmap.segments_clear`) piece by piece: resampled every metre, each piece
    checked every `edge_step` m or closer; all pieces of all paths in one call."""
    if not paths:
        return {}
    keys = list(paths)
    pts, _, owner = resample_many([paths[k] for k in keys], 1.0)
    ends = np.concatenate([np.asarray(paths[k], np.float64).reshape(-1, 2)[-1:] for k in keys])
    pts = np.concatenate([pts, ends])  # each polyline's last point closes it
    owner = np.concatenate([owner, np.arange(len(keys))])
    order = np.argsort(owner, kind="stable")
    pts, owner = pts[order], owner[order]
    same = owner[1:] == owner[:-1]
    n_points = int(np.ceil(cfg.max_edge / cfg.edge_step)) + 1  # the map's edge kernel
    ok = segments_clear(sdf, robot, pts[:-1][same], pts[1:][same], n_points)
    bad = np.zeros(len(keys), bool)
    np.logical_or.at(bad, owner[:-1][same], ~ok)
    return {key: paths[key] for n, key in enumerate(keys) if not bad[n]}


def _point_table(rm: Roadmap, n_pts: int) -> np.ndarray:
    """f64[P,P]: map distance from scene point i (0 = start, 1+g = goal g) to point j (column
    0, the start as a destination, is 0: the tours never end there); inf where cut."""
    point_vertex = np.concatenate([[rm.start_vertex], rm.goal_vertex])
    table = np.zeros((n_pts, n_pts))
    table[:, 1:] = rm.dist[:, point_vertex].T  # [G+1, G]: point i -> goal j (undirected)
    return table


class MemoryGuide(RoadmapGuide):
    """The MGMM guide: a `RoadmapGuide` over the motion map (its waypoints run along the
    map's path, or the stand-in path where the map was cut, `lookahead` m ahead) whose goal
    distances are the map's cost table (predicted distances where the map was cut). It
    implements the `Guide` protocol of `planning/search.py`.

    Raises DeadlinePassed between goals once `deadline` has passed.
    """

    def __init__(self, mmap: MotionMap, lookahead: float = 5.0, deadline: float | None = None):
        super().__init__(mmap.roadmap, lookahead, deadline)
        self.map = mmap

    def goal_distances(self) -> np.ndarray:
        return self.map.costs.copy()

    def _tour_leg(self, point: int, goal: int, vertex: int | None = None):
        """A leg of the rollouts' tour path (`RoadmapGuide.tour_path`): the retrieved top-1
        path where it clears the SDF grid (`MotionMap.top`: driven by the robot in a past
        scene, so smoother than the map's), else the map's path (always the map's for a
        first leg from a region `vertex`)."""
        p = self.map.top.get((point, goal + 1)) if vertex is None else None
        if p is None:
            return super()._tour_leg(point, goal, vertex)
        rm = self.rm
        a = rm.xy[rm.start_vertex] if point == 0 else rm.xy[rm.goal_vertex[point - 1]]
        return np.concatenate([a[None], np.asarray(p, np.float64)[1:-1],
                               rm.xy[rm.goal_vertex[goal]][None]])


# The distances the map takes from the memory (where the map is cut) with retrieval
# "check-all" or "learned": "verified" whatever the bundle's default. The tours run on the
# map's own distances; a bundle's "geodesic" (better ranked, docs/benchmarks.md) would add
# ~30 ms to a 4-point plan of ~50-70 ms for the few pairs the map cuts. With "paper" the
# distances are the seed's ("mean5", `retrieval.PAPER_COMBINE`) and the tours run on them.
MAP_COMBINE = "verified"


def map_prediction(scene: Scene, memory: Memory, k: int, retrieval: str = "check-all",
                   candidates: int | None = None) -> Prediction:
    """CallMMemory as MGMM calls it (and `warmup` compiles it): `memory.predict` with the
    retrieval mode, k paths per pair, `candidates` for "learned" (None: the default 8), the
    distances of `MAP_COMBINE` ("paper": its own, "mean5")."""
    from mgmm_jax.memory.retrieval import check_retrieval

    check_retrieval(retrieval, "MgmmConfig.retrieval")
    return memory.predict(scene, k=k, retrieval=retrieval,
                          combine=None if retrieval == "paper" else MAP_COMBINE,
                          candidates=candidates if retrieval == "learned" else None)


def map_config(cfg: MapConfig, retrieval: str) -> MapConfig:
    """The motion map's settings for a retrieval mode: "paper" (the seed's pipeline) samples
    around each pair's top-1 path only and its tours run on the predicted distances
    (paths 1, costs "predicted"); the other modes take `cfg` as it is."""
    if retrieval == "paper":
        return dataclasses.replace(cfg, paths=1, min_paths=1, costs="predicted")
    return cfg


def predict_and_map(scene: Scene, sdf: SdfGrid, robot: Robot, memory: Memory, k: int,
                    rng: np.random.Generator, cfg: MapConfig, deadline: float | None,
                    stats: dict, retrieval: str = "check-all",
                    candidates: int | None = None) -> MotionMap:
    """CallMMemory then GenerateMotionMap, timed into stats["time_memory"] / ["time_map"]
    (`map_prediction`, `map_config`: `retrieval` decides both)."""
    t = time.perf_counter()
    pred = map_prediction(scene, memory, k, retrieval, candidates)
    stats["time_memory"] = time.perf_counter() - t
    check_deadline(deadline)
    t = time.perf_counter()
    mmap = motion_map(scene, sdf, robot, pred, rng, map_config(cfg, retrieval), deadline)
    stats["time_map"] = time.perf_counter() - t
    stats.update(map_vertices=mmap.map_vertices, map_edges=mmap.checked_edges,
                 map_samples=mmap.samples, map_cut=len(mmap.cut), map_filled=mmap.filled,
                 memory_cell=memory.cell, memory_retrieval=retrieval)
    return mmap
