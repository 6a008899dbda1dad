"""Experiences: for every training environment of a cell and every ordered pair (a, b) of
its points, a collision-free, dynamically feasible trajectory from a to b, its length, and
the roadmap's shortest a -> b distance as the yardstick.

One environment is made in batches, not one search at a time:

1. one SDF grid and ONE roadmap whose goals are all P points (`build_roadmap` on a scene
   that starts at point 0 and has every point as a goal): Dijkstra gives every point's
   shortest-path tree, so every pair's reference path and distance at once. The paths
   the cars follow come from the same roadmap without the edges too narrow for the car's
   certified footprint (`drivable_roadmap`; the roadmap's own edge check clears only a
   disc of the half-width);
2. a batched *rollout*: every pair sends `len(replicas)` cars (starting forward or
   backward, two lookaheads) from rest at a along its path to b. Every iteration is ONE
   steering-kernel call (`steer_iteration`) for all cars still driving, each toward the
   point `lookahead` metres ahead of its progress along its path (progress moves forward
   only and at most `window` metres per iteration, so a car never skips to a later part of
   a path that folds back near it). A car is done when it enters b's goal square; a stuck
   car is rewound and goes on in the other direction, a few times. The pair keeps its
   shortest car that arrived;
3. every trajectory is checked like the referee (`verify`): controls and durations in
   bounds, each state the RK4 integration of the one before (float64), every state and 20
   sub-steps of every step valid (SDF certificate, pymunk for the rest), the end in b's
   goal square; all pairs in one batched check;
4. the pairs left are, in a few rounds, continued from a solved pair of the same source
   (from its state farthest along the left pair's own path, then a rollout of the rest:
   a hard spot near a is passed once for all of a's pairs), and one pair per source
   point per round falls back to the real grouped search of DROMOS (`grouped_search` on a
   one-goal scene start=a, goal=b, guided by the shared roadmap restricted to goal b),
   checked the same way; pairs that still fail are kept as `ok=False`;
5. optionally (`reverse_gain` > 0; off by default), a pair longer than `reverse_gain` times
   its reverse b -> a (or failed where b -> a arrived) is driven once more, along the
   reversed b -> a path (`_reverse_round`): the optimal lengths of the two are equal, so the
   longer one took a detour. The shorter car that passes the check is kept;
6. optionally (`taut`; off by default), every pair is driven once more along a taut line
   (`_taut_round`): the shorter of its own path and its reverse's, string-pulled with
   `taut_margin` m to spare; the shorter car that passes the check is kept. With
   `search_tries` > 1 the fallback search of step 4 runs that many times per pair (each its
   own seed) and keeps the shortest checked path. Both make the planned lengths less
   noisy (the memory is measured against them and learns from these paths) at 1-3x the time.

`method` records which way each path was made (METHOD_NAMES).

No long detours: rollout paths follow the car-drivable roadmap's shortest path by
construction; a continuation's prefix must stay within `prefix_detour` of the path's length
to where it joins; with step 5, a pair longer than its reverse is driven again along the
reverse's path, and with step 6 every pair along its shortest version pulled taut; search
paths are the longest (measured in
experiments/experience_quality.py, ratio length / reference). The stored path is the
trajectory's xy polyline (no loop trimming: a trimmed trajectory would no longer be
dynamically feasible).

b -> a is planned, not reused reversed: the time-reversed a -> b trajectory (v -> -v,
steering rate -> -rate) is dynamically feasible, but it starts where a -> b ended, inside
b's square with the car moving, not at rest at point b; and the rollout of all K pairs is
one kernel call per iteration anyway, so the reversal would save little.

Determinism: the same seed and scene give the same experiences, except where a fallback
search hits its time limit (`search_time`) on one run and not on another (a heavily loaded
machine); the search's kernels are compiled before its first run for that reason.

Environments come from a folder of `mgmm-scene/1` files (the published instances converted
with `python -m mgmm_jax.convert`) or, without one, from `make_family(family).sample(grid,
seed)` with the seeds of `scene_seeds`. Each environment is one shard written atomically;
`make_experiences` skips shards that exist and load, and remakes corrupt ones.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from mgmm_jax.errors import MgmmError
from mgmm_jax.memory.dataset import EnvExperiences, cell_pairs, cell_points, parse_cell, shard_path
from mgmm_jax.planning.roadmap import Roadmap, RoadmapConfig, RoadmapGuide, build_roadmap
from mgmm_jax.planning.search import SearchConfig, grouped_search
from mgmm_jax.planning.solution import MAX_DT, STATE_TOL, path_length, step_checks
from mgmm_jax.planning.steer import (
    SWEEP_FACTOR,
    SWEEP_SLACK,
    SteerConfig,
    pad_goals,
    steer_iteration,
)
from mgmm_jax.robots.models import Robot, make_robot
from mgmm_jax.world.exact import is_valid_exact
from mgmm_jax.world.polyline import arc_lengths, resample
from mgmm_jax.world.scene import Scene, load_scene
from mgmm_jax.world.sdf import SdfGrid, certified_valid, certify, pad_pow2, scene_sdf, sdf_lookup

METHOD_FAILED, METHOD_ROLLOUT, METHOD_SEARCH, METHOD_PREFIX, METHOD_REVERSE = 0, 1, 2, 3, 4
METHOD_TAUT = 5
METHOD_NAMES = {METHOD_FAILED: "failed", METHOD_ROLLOUT: "rollout", METHOD_SEARCH: "search",
                METHOD_PREFIX: "prefix+rollout", METHOD_REVERSE: "reverse-guided",
                METHOD_TAUT: "taut"}
METHOD_GAVE_UP = 255  # internal: the search failed too (recorded as METHOD_FAILED)
POINT_TOL = 1e-3  # metres: a scene's start/goal centre "is" a cell point within this
GOAL_HALF = 1.0  # half side of a point's goal square when a scene gives none
BOUND_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class ExperienceConfig:
    """Settings of one environment's experiences (frozen: the steering kernel's part is
    static).

    Attributes:
        roadmap: the shared all-points roadmap.
        lookahead: metres along the pair's path ahead of its progress to steer toward.
        spacing: metres between the resampled points of a pair's reference path.
        window: the farthest (m) progress may move forward in one iteration.
        steps: control steps per rollout iteration (one kernel call).
        max_iters: rollout iterations at most (x steps x dt = seconds of driving).
        stall_iters: a pair whose progress has not grown for this many iterations (or
            that made no step at all) is stuck: it is rewound `rewind` control steps and
            goes on in the other driving direction with targets perturbed within
            `retry_noise` m; after `retries` of these it is left to the fallback search.
        steer: the rollout's steering kernel (no random reversing; slow near obstacles;
            `arrive` below the goal square's half side, so a car aimed at b's centre
            always enters the square before it stops).
        margin: tracking margin (m) of `drivable_clearance`.
        replicas: (first driving direction, lookahead m) of each car a pair sends along its
            path in the one batched rollout; the pair keeps the shortest that arrives. A
            car that starts backward starts with its rear toward the path: some hairpins
            and gaps are taken only that way.
        prefix_rounds, prefix_tol, prefix_gain, prefix_detour: rounds of continuing the pairs
            left from a solved same-source trajectory (see `_continue_pairs`), each followed
            by one fallback search per source point.
        search: the fallback grouped search; search_time (s) per pair and try;
            search_tries: searches per pair (each its own seed), the shortest kept.
        reverse_gain: a pair whose trajectory is longer than `reverse_gain` times its
            reverse's (b -> a), or that failed where its reverse did not, is driven again
            along the reversed b -> a path (`_reverse_round`); the shorter one that passes
            the check is kept. 0 (the default) turns the round off. Measured with 1.0 on the
            4-point cells (docs/benchmarks.md, "Motion memory"): the planned lengths agree better with
            themselves and the memory ranks pairs better, but MGMM guided by such a
            memory searched longer (random-4 1.10x, storage-4 1.17x its time, storage-4
            97 % solved), so the shipped memories are made without it.
        taut, taut_margin, taut_reach: the taut round (`_taut_round`): every pair is driven
            once more along the string-pulled version of the shorter of its own path and
            its reverse's path reversed; a shortcut must keep `drivable_clearance` plus
            `taut_margin` m from every obstacle and be at most `taut_reach` m long.
    """

    roadmap: RoadmapConfig = RoadmapConfig()
    lookahead: float = 3.0
    spacing: float = 0.25
    window: float = 4.0
    steps: int = 10
    max_iters: int = 120
    stall_iters: int = 6
    retries: int = 4
    rewind: int = 15
    retry_noise: float = 1.0
    margin: float = 0.02
    replicas: tuple = ((1.0, 3.0), (-1.0, 3.0), (1.0, 1.5), (-1.0, 1.5))
    prefix_rounds: int = 3
    prefix_tol: float = 0.5
    prefix_gain: float = 3.0
    prefix_detour: float = 1.2
    steer: SteerConfig = SteerConfig(arrive=0.5, slow_clearance=0.2, jitter=0.05, reverse=0.0)
    search: SearchConfig = SearchConfig()
    search_time: float = 3.0
    search_tries: int = 1
    reverse_gain: float = 0.0
    taut: bool = False
    taut_margin: float = 0.25
    taut_reach: float = 15.0


# --------------------------------------------------------------------------- environments


def scene_seeds(seed: int, n_envs: int) -> np.ndarray:
    """i64[n]: the `make_family(...).sample` seed of each generated environment (recorded
    in the scene's name, e.g. `maze-9-gen-00017`)."""
    return int(seed) * 100_000 + np.arange(n_envs, dtype=np.int64)


_INDEX = re.compile(r"-(\d+)$")


def _instance_number(scene: Scene, path: Path) -> int:
    m = _INDEX.search(scene.name) or _INDEX.search(path.stem)
    return int(m.group(1)) if m else -1


def check_points(scene: Scene, cell: str, points: np.ndarray | None = None) -> None:
    """MgmmError naming the scene, the cell and the first start/goal centre that is not one
    of the cell's points (or the first point no scene position covers)."""
    points = cell_points(cell) if points is None else points
    pos = np.concatenate([np.asarray(scene.start, np.float64)[None, :2], scene.goals[:, :2]])
    for k, p in enumerate(pos):
        d = np.linalg.norm(points - p, axis=1)
        if d.min() > POINT_TOL:
            what = "start" if k == 0 else f"goal {k - 1}"
            raise MgmmError(f"scene {scene.name!r}: {what} {p.tolist()} is not a point of cell "
                            f"{cell} ({len(points)} points)")
    for i, q in enumerate(points):
        if np.linalg.norm(pos - q, axis=1).min() > POINT_TOL:
            raise MgmmError(f"scene {scene.name!r}: cell {cell} point {i} {q.tolist()} is "
                            "neither its start nor a goal")


def folder_scenes(folder, cell: str, n_envs: int) -> list[Scene]:
    """The first `n_envs` scenes of `cell` in a folder of `mgmm-scene/1` files (searched
    recursively: the converter writes `OUT/<cell>/<cell>-<NNN>.json`), sorted by instance
    number. A scene of the cell (by name or family) whose points are not the cell's raises
    MgmmError naming it."""
    family, grid = parse_cell(cell)
    folder = Path(folder)
    if not folder.is_dir():
        raise MgmmError(f"scenes folder {folder}: not a directory")
    found = []
    for path in sorted(folder.rglob("*.json")):
        if not (path.stem.startswith(f"{cell}-") or path.parent.name == cell):
            continue
        scene = load_scene(path)
        if scene.family not in (None, family) or scene.n_goals + 1 != grid * grid:
            continue
        check_points(scene, cell)
        found.append((_instance_number(scene, path), path.name, scene))
    if not found:
        raise MgmmError(f"scenes folder {folder}: no scene of cell {cell} (files named "
                        f"{cell}-NNN.json, e.g. from python -m mgmm_jax.convert)")
    found.sort(key=lambda t: (t[0], t[1]))
    return [s for _, _, s in found[:n_envs]]


def generated_scenes(cell: str, n_envs: int, seed: int = 0) -> list[Scene]:
    """`make_family(family).sample(grid, s)` for s in `scene_seeds(seed, n_envs)`."""
    from mgmm_jax.world.families import make_family

    family, grid = parse_cell(cell)
    fam = make_family(family)
    return [fam.sample(grid, int(s)) for s in scene_seeds(seed, n_envs)]


# --------------------------------------------------------------------------- one environment


def _with(scene: Scene, name: str, start, goals) -> Scene:
    return Scene(name=name, bounds=scene.bounds, obstacles=scene.obstacles,
                 goals=np.asarray(goals, np.float64).reshape(-1, 4),
                 start=np.asarray(start, np.float64), family=scene.family)


def _goal_squares(scene: Scene, points: np.ndarray) -> np.ndarray:
    """f64[P,4]: one goal square per point, of the scene's goal size."""
    half = scene.goals[:, 2:].max(axis=0) if scene.n_goals else np.array([GOAL_HALF, GOAL_HALF])
    return np.concatenate([points, np.broadcast_to(half, points.shape)], axis=1)


def _bucket(n: int) -> int:
    """Padded batch of n pairs: a power of two >= 16 (12, 72, 240 pairs: 16, 128, 256)."""
    return max(16, 1 << max(n - 1, 0).bit_length())


def _start_states(sdf: SdfGrid, scene: Scene, robot: Robot, xy: np.ndarray,
                  toward: np.ndarray, n_headings: int = 16) -> np.ndarray:
    """f64[M,dx] a valid state at rest at each xy, heading toward `toward` or the nearest
    valid heading to it (tried at `n_headings` offsets; NaN rows where none is valid)."""
    m = len(xy)
    d = toward - xy
    base = np.arctan2(d[:, 1], d[:, 0])
    # Offsets 0, +h, -h, +2h, ...: the first valid one is the nearest to the wanted heading.
    k = np.arange(n_headings)
    off = np.where(k % 2, (k + 1) // 2, -(k // 2)) * (2 * np.pi / n_headings)
    th = (base[:, None] + off[None, :] + np.pi) % (2 * np.pi) - np.pi
    s = np.zeros((m, n_headings, robot.dx))
    s[..., :2] = xy[:, None, :]
    s[..., 2] = th
    s[..., 5:] = th[..., None]
    flat = s.reshape(-1, robot.dx)
    ok = certified_valid(sdf, robot, flat).reshape(m, n_headings)
    need = np.flatnonzero(~ok.any(axis=1))
    if len(need):  # the grid is conservative: ask pymunk where it certified none
        ok[need] = is_valid_exact(scene, robot, s[need].reshape(-1, robot.dx)).reshape(
            len(need), n_headings)
    out = np.full((m, robot.dx), np.nan)
    have = ok.any(axis=1)
    out[have] = s[have, ok[have].argmax(axis=1)]
    return out


def _facing(line: np.ndarray, ahead: float = 1.5, spacing: float = 0.5) -> np.ndarray:
    """f64[2]: the point `ahead` m along the polyline (its end when shorter), which a car at
    rest at the line's start is set to face."""
    pts = resample(line, spacing)
    return pts[min(int(round(ahead / spacing)), len(pts) - 1)]


def _replica_starts(sdf: SdfGrid, scene: Scene, robot: Robot, src: np.ndarray,
                    toward: np.ndarray, replicas, forward: np.ndarray | None = None):
    """f64[R,M,dx]: every replica's start state at rest at src (`_start_states`), facing
    `toward` for the replicas that start forward (`forward`, when already made), with the
    rear toward it for those that start backward."""
    if forward is None:
        forward = _start_states(sdf, scene, robot, src, toward)
    backward = None
    out = []
    for sign, _ in replicas:
        if sign <= 0 and backward is None:
            backward = _start_states(sdf, scene, robot, src, 2.0 * src - toward)
        out.append(forward if sign > 0 else backward)
    return np.stack(out)


def drivable_clearance(robot: Robot, sdf: SdfGrid, cfg: ExperienceConfig) -> float:
    """Centre-line clearance (m) a path needs for the car to drive along it under the
    steering kernel's certificate: the footprint circles' lateral reach plus their radius,
    the grid error, the swept-motion bound at the slowed speed near obstacles, and a
    tracking margin. (The roadmap's edges clear only a disc of the half-width, 0.45 m for
    the car: the car's circle cover needs ~0.6 m.)"""
    offsets = np.asarray(robot.circle_offsets, np.float64)
    lateral = float(np.abs(offsets[:, 1]).max()) + float(robot.circle_radius)
    chord = cfg.steer.min_speed_frac * float(robot.v_max) * cfg.steer.dt
    sweep = SWEEP_FACTOR * chord + SWEEP_SLACK
    return lateral + float(sdf.error) + sweep + cfg.margin


@functools.partial(jax.jit, static_argnames=("n_points",))
def _edge_min_clearance(sdf: SdfGrid, a, b, n_points: int):
    """f32[E]: least interpolated SDF value at n_points fractions 0..1 along each a->b."""
    t = jnp.linspace(0.0, 1.0, n_points)
    pts = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    return jnp.min(sdf_lookup(sdf, pts), axis=1)


def drivable_roadmap(rm: Roadmap, sdf: SdfGrid, robot: Robot, cfg: ExperienceConfig) -> Roadmap:
    """The roadmap without the edges too narrow for the car (`drivable_clearance`), with
    its shortest-path trees recomputed (same vertices and goals)."""
    need = drivable_clearance(robot, sdf, cfg)
    edges = rm.edges
    keep = np.zeros(len(edges), bool)
    if len(edges):
        a, b = rm.xy[edges[:, 0]], rm.xy[edges[:, 1]]
        n_points = int(np.ceil(cfg.roadmap.max_edge / 0.1)) + 1
        clr = _edge_min_clearance(sdf, pad_pow2(a, 1024).astype(np.float32),
                                  pad_pow2(b, 1024).astype(np.float32), n_points)
        keep = np.asarray(clr)[: len(edges)] >= need
    edges = edges[keep]
    w = np.linalg.norm(rm.xy[edges[:, 0]] - rm.xy[edges[:, 1]], axis=1)
    n = len(rm.xy)
    graph = csr_matrix((np.concatenate([w, w]), (np.concatenate([edges[:, 0], edges[:, 1]]),
                                                 np.concatenate([edges[:, 1], edges[:, 0]]))),
                       shape=(n, n))
    dist, pred = dijkstra(graph, directed=False, indices=rm.goal_vertex, return_predecessors=True)
    return Roadmap(xy=rm.xy, edges=edges, goal_vertex=rm.goal_vertex,
                   start_vertex=rm.start_vertex, dist=dist, pred=pred, kd=rm.kd)


def _pair_polylines(rm: Roadmap, pairs: np.ndarray):
    """Per pair: the reference distance and the roadmap path's xy (None if disconnected)."""
    ref = rm.dist[pairs[:, 1], rm.goal_vertex[pairs[:, 0]]]
    lines = []
    for (a, b), r in zip(pairs.tolist(), ref.tolist()):
        lines.append(rm.xy[rm.path(int(rm.goal_vertex[a]), b)] if np.isfinite(r) else None)
    return ref, lines


def _join(chunks: list, dx: int):
    """One car's steps (states f32[T,dx], controls f32[T,2], dt f32[T]) from its chunks."""
    if not chunks:
        return np.zeros((0, dx), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    return tuple(np.concatenate([c[i] for c in chunks]) for i in range(3))


def rollout(sdf: SdfGrid, robot: Robot, starts: np.ndarray, lines: list, goal_index: np.ndarray,
            squares: np.ndarray, key, cfg: ExperienceConfig = ExperienceConfig(),
            rng: np.random.Generator | None = None, signs=None, lookahead=None):
    """Drive every pair's car along its path in one kernel call per iteration.

    A car that gets stuck (a hairpin it cannot take forward, a gap it came at too fast) is
    rewound `rewind` steps and goes on in the other driving direction (the rear leads: a
    car that cannot turn into a gap forward often backs into it), toward targets perturbed
    within `retry_noise` m; after `retries` of these it gives up.

    Args:
        starts: f64[M,dx] start states (valid, at rest).
        lines: M polylines f64[n_m,2] (the reference paths, from a to b).
        goal_index: i64[M] the goal square each car must enter (row of `squares`).
        squares: f64[P,4] goal squares (P <= 16).
        key: PRNG key (the kernel's jitter); rng: the host's draws (retry targets).
        signs: optional f[M] each car's first driving direction (+1 forward, -1 backward;
            default forward); lookahead: optional f[M] metres (default `cfg.lookahead`).

    Returns:
        (arrived bool[M], list of M (states f64[T+1,dx], controls f64[T,2], dt f64[T])),
        each trajectory cut at its first state inside its goal square when arrived.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    m = len(starts)
    pts = [resample(ln, cfg.spacing) for ln in lines]
    n_pts = np.array([len(p) for p in pts])
    padded = np.stack([np.concatenate([p, np.repeat(p[-1:], n_pts.max() - len(p), 0)])
                       for p in pts])  # [M, N, 2]
    look = np.full(m, cfg.lookahead) if lookahead is None else np.asarray(lookahead, float)
    ahead = np.rint(look / cfg.spacing).astype(np.int64)
    win = int(round(cfg.window / cfg.spacing))
    goals = jnp.asarray(pad_goals(squares))
    robot_dev = robot.to_device()
    state = np.asarray(starts, np.float64).copy()
    progress = np.zeros(m, np.int64)
    best = np.zeros(m, np.int64)
    since = np.zeros(m, np.int64)
    retries = np.zeros(m, np.int64)
    # Driving direction: +1 forward, -1 backward.
    sign = np.ones(m, np.float32) if signs is None else np.asarray(signs, np.float32).copy()
    noisy = np.zeros(m, bool)  # targets perturbed (after a retry)
    active = np.ones(m, bool)
    arrived = np.zeros(m, bool)
    # Per car: its steps so far, one (states after each step, controls, durations) chunk
    # per iteration (joined at the end, or when the car is rewound).
    chunks: list[list] = [[] for _ in range(m)]
    bit = np.int64(1) << goal_index.astype(np.int64)
    for it in range(cfg.max_iters):
        idx = np.flatnonzero(active)
        if not len(idx):
            break
        # Progress: the nearest resampled path point within the forward window.
        cand = np.minimum(progress[idx, None] + np.arange(win + 1)[None, :], n_pts[idx, None] - 1)
        d = np.linalg.norm(padded[idx[:, None], cand] - state[idx, None, :2], axis=-1)
        progress[idx] = cand[np.arange(len(idx)), d.argmin(axis=1)]
        at = np.minimum(progress[idx] + ahead[idx], n_pts[idx] - 1)
        tgt = padded[idx, at]
        shake = noisy[idx] & (at < n_pts[idx] - 1)
        if shake.any():
            r = cfg.retry_noise * np.sqrt(rng.random(int(shake.sum())))
            a = rng.uniform(0.0, 2.0 * np.pi, len(r))
            tgt[shake] += np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
        # Two shapes per rollout (all cars; a quarter once most are home): two compiles per
        # process and cell, and the stragglers do not pay for the finished cars.
        b = _bucket(m) if len(idx) > _bucket(m) // 4 else max(_bucket(m) // 4, 16)
        st = np.zeros((b, robot.dx), np.float32)
        tg = np.zeros((b, 2), np.float32)
        sg = np.ones(b, np.float32)
        st[: len(idx)], tg[: len(idx)] = state[idx], tgt
        sg[: len(idx)] = sign[idx]
        st[len(idx):], tg[len(idx):] = st[0], tg[0]
        out = steer_iteration(sdf, robot_dev, st, tg, key, np.uint32(it), cfg.steer, cfg.steps,
                              goals, sg)
        states, controls, dts, steps, _, hits = jax.device_get(out)
        steps = steps[: len(idx)]
        for j, p in enumerate(idx.tolist()):
            n = int(steps[j])
            inside = np.flatnonzero((hits[j, :n] & bit[p]) != 0)
            if len(inside):
                n = int(inside[0]) + 1
                arrived[p], active[p] = True, False
            if n:
                chunks[p].append((states[j, 1:n + 1], controls[j, :n], dts[j, :n]))
                state[p] = states[j, n]
        grew = progress[idx] > best[idx]
        best[idx] = np.maximum(best[idx], progress[idx])
        at_end = (progress[idx] >= n_pts[idx] - 1) & (steps > 0)
        since[idx] = np.where(grew | at_end, 0, since[idx] + 1)
        stuck = idx[(steps == 0) | (since[idx] >= cfg.stall_iters)]
        stuck = stuck[active[stuck]]
        for p in stuck.tolist():
            if retries[p] >= cfg.retries:
                active[p] = False
                continue
            retries[p] += 1
            ts, tu, tdt = _join(chunks[p], robot.dx)
            keep = max(len(tu) - cfg.rewind, 0)
            chunks[p] = [(ts[:keep], tu[:keep], tdt[:keep])]
            state[p] = ts[keep - 1] if keep else starts[p]
            sign[p], noisy[p], since[p] = -sign[p], True, 0
            # Progress goes back with the car (the nearest path point behind it).
            back = np.linalg.norm(padded[p, : progress[p] + 1] - state[p, :2], axis=1)
            best[p] = progress[p] = int(back.argmin())
    trajs = []
    for p in range(m):
        ts, tu, tdt = _join(chunks[p], robot.dx)
        s = np.concatenate([np.asarray(starts[p], np.float64)[None], ts.astype(np.float64)])
        trajs.append((s, tu.astype(np.float64), tdt.astype(np.float64)))
    return arrived, trajs


def check_trajectories(scene: Scene, sdf: SdfGrid, robot: Robot, trajs: list, starts: np.ndarray,
                       squares: np.ndarray) -> np.ndarray:
    """bool[M]: the referee's checks (`solution.verify`) on M one-goal trajectories at once.

    Trajectory m must start at starts[m], keep controls and durations in bounds, have every
    state within STATE_TOL of the float64 RK4 integration of the one before, be valid at
    every state and between states (`solution.step_checks`: the grid certificate of whole
    steps or of SUBSTEPS sub-states each, pymunk for the sub-states it does not certify),
    and end inside the square squares[m] (f64[M,4]).
    """
    m = len(trajs)
    ok = np.ones(m, bool)
    lim = np.array([float(robot.a_max), float(robot.omega_max)]) + BOUND_TOL
    subs, owner = [], []
    for k, (s, u, dt) in enumerate(trajs):
        if len(u) == 0 or np.max(np.abs(s[0] - starts[k])) > 1e-3:
            ok[k] = False
            continue
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(u)) and np.all(np.isfinite(dt))):
            ok[k] = False
            continue
        if np.any((dt <= 0) | (dt > MAX_DT + BOUND_TOL)) or np.any(np.abs(u) > lim):
            ok[k] = False
            continue
        end = s[-1, :2]
        if np.any(np.abs(end - squares[k, :2]) > squares[k, 2:]):
            ok[k] = False
            continue
        subs.append((s, u, dt))
        owner.append(k)
    if not owner:
        return ok
    knots = np.concatenate([s for s, _, _ in subs])
    first = np.cumsum([0] + [len(s) for s, _, _ in subs[:-1]])
    step_start = np.concatenate([o + np.arange(len(u)) for o, (_, u, _) in zip(first, subs)])
    u_all = np.concatenate([u for _, u, _ in subs])
    dt_all = np.concatenate([dt for _, _, dt in subs])
    who = np.repeat(np.asarray(owner), [len(u) for _, u, _ in subs])
    # Most steps are certified from their ends (`step_checks`); the grid at the sub-states
    # of the rest, then pymunk.
    ends, step, _, left = step_checks(sdf, robot, knots, step_start, u_all, dt_all)
    bad = np.any(np.abs(ends - knots[step_start + 1]) > STATE_TOL, axis=1)
    check = np.concatenate([np.stack([s[0] for s, _, _ in subs]), left])
    check_who = np.concatenate([np.asarray(owner), who[step]])
    certified, body_free = certify(sdf, robot, check)
    todo = np.flatnonzero(~certified)
    valid = np.ones(len(check), bool)
    if len(todo):
        valid[todo] = is_valid_exact(scene, robot, check[todo], known_free=body_free[todo])
    ok[np.unique(who[bad])] = False
    ok[np.unique(check_who[~valid])] = False
    return ok


_WARM: set = set()


def _warm_search(robot: Robot) -> None:
    """Compile the grouped search's kernels once per process, before the first fallback:
    its time limit would otherwise go to compiling, and the pair would fail or not with the
    machine's load (the same seed must give the same experiences)."""
    if robot.name not in _WARM:
        from mgmm_jax.warmup import warm_kernels

        warm_kernels(robot, planners=("dromos",))
        _WARM.add(robot.name)


def _best_replica(scene: Scene, sdf: SdfGrid, robot: Robot, rep_start: np.ndarray, lines: list,
                  goal: np.ndarray, squares: np.ndarray, key, cfg: ExperienceConfig, rng):
    """Roll out every replica (`cfg.replicas`) of M cars in one batch; per car the shortest
    replica that arrived and passes the referee's check.

    Args:
        rep_start: f64[R,M,dx] each replica's start state (NaN rows: none valid).
        lines: M paths; goal: i64[M] goal-square rows.

    Returns:
        (ok bool[M], M trajectories (or None), the chosen start states f64[M,dx]).
    """
    n_rep, m = rep_start.shape[:2]
    live = np.all(np.isfinite(rep_start), axis=2).reshape(-1)
    flat = rep_start.reshape(n_rep * m, -1)
    flat = np.where(live[:, None], flat, np.tile(np.nan_to_num(rep_start[0]), (n_rep, 1)))
    arrived, got = rollout(sdf, robot, flat, list(lines) * n_rep, np.tile(goal, n_rep), squares,
                           key, cfg, rng,
                           signs=np.repeat([sg for sg, _ in cfg.replicas[:n_rep]], m),
                           lookahead=np.repeat([la for _, la in cfg.replicas[:n_rep]], m))
    arrived &= live
    lens = np.array([path_length(t[0]) for t in got]).reshape(n_rep, m)
    lens = np.where(arrived.reshape(n_rep, m), lens, np.inf)
    pick = lens.argmin(axis=0)
    home = np.isfinite(lens.min(axis=0))
    chosen = [got[r * m + j] for j, r in enumerate(pick.tolist())]
    start = flat.reshape(n_rep, m, -1)[pick, np.arange(m)]
    good = home & check_trajectories(scene, sdf, robot, chosen, start, squares[goal])
    return good, [c if g else None for c, g in zip(chosen, good)], start


def _continue_pairs(scene, sdf, robot, left, pairs, lines, trajs, method, starts, squares, key,
                    cfg: ExperienceConfig, rng) -> None:
    """Continue each pair in `left` from a solved same-source trajectory: from its state
    farthest along the pair's own path (within `prefix_tol` m of it, at least
    `prefix_gain` m along), roll out the rest of the path; a car that arrives and passes
    the check is the pair's trajectory (prefix + rollout, METHOD_PREFIX). Updates trajs,
    method and starts (the prefix's start) in place."""
    plans = []
    for i in left:
        a = int(pairs[i, 0])
        pts = resample(lines[i], cfg.spacing)
        tree = cKDTree(pts)
        best = (int(round(cfg.prefix_gain / cfg.spacing)) - 1, None, 0)
        for j in np.flatnonzero((pairs[:, 0] == a) & (method != METHOD_FAILED)
                                & (method != METHOD_GAVE_UP)).tolist():
            xy = trajs[j][0][:, :2]
            d, idx = tree.query(xy)
            # Near the path, and no detour to get there (the prefix at most `prefix_detour`
            # times the path's length to that point, plus 2 m).
            walked = arc_lengths(xy)
            idx = np.where((d <= cfg.prefix_tol)
                           & (walked <= cfg.prefix_detour * idx * cfg.spacing + 2.0), idx, -1)
            t = int(idx.argmax())
            if idx[t] > best[0]:
                best = (int(idx[t]), j, t)
        if best[1] is not None:
            plans.append((i, best[1], best[2], pts[best[0]:]))
    if not plans:
        return
    n_rep = len(cfg.replicas)
    st = np.stack([trajs[j][0][t] for _, j, t, _ in plans])
    ok, got, _ = _best_replica(scene, sdf, robot, np.broadcast_to(st, (n_rep, *st.shape)).copy(),
                               [p[3] for p in plans], pairs[[p[0] for p in plans], 1], squares,
                               key, cfg, rng)
    for (i, j, t, _), good, g in zip(plans, ok, got):
        if good:
            s0, u0, dt0 = trajs[j]
            trajs[i] = (np.concatenate([s0[:t + 1], g[0][1:]]), np.concatenate([u0[:t], g[1]]),
                        np.concatenate([dt0[:t], g[2]]))
            method[i], starts[i] = METHOD_PREFIX, s0[0]


def _fallback(scene: Scene, sdf: SdfGrid, robot: Robot, rm: Roadmap, squares, a: int, b: int,
              start, seed: int, cfg: ExperienceConfig):
    """The grouped search from `start` (at point a) to point b's square, guided by the
    shared roadmap restricted to goal b. (states, controls, dt) or None."""
    one = Roadmap(xy=rm.xy, edges=rm.edges, goal_vertex=rm.goal_vertex[b:b + 1],
                  start_vertex=int(rm.goal_vertex[a]), dist=rm.dist[b:b + 1],
                  pred=rm.pred[b:b + 1], kd=rm.kd)
    scene_ab = _with(scene, f"{scene.name}:{a}->{b}", start[:5], squares[b:b + 1])
    res = grouped_search(scene_ab, sdf, robot, RoadmapGuide(one), start, seed, cfg.search_time,
                         cfg.search)
    if not res.solved:
        return None
    _, s, u, dt = res.tree.path_to(res.node)
    s = s.astype(np.float64)
    s[0] = start
    return s, u.astype(np.float64), dt.astype(np.float64)


def _reverse_round(scene, sdf, robot, pairs, points, trajs, method, starts, squares, key,
                   cfg: ExperienceConfig, rng) -> None:
    """Drive a -> b again along the reversed b -> a path where b -> a came out shorter.

    The optimal a -> b and b -> a lengths are equal (a path driven backwards is the same
    geometry), so a pair longer than `reverse_gain` times its reverse took a detour that the
    reverse did not (a roadmap path the car could not follow closely, a continuation, a
    fallback search). Every such pair, and every failed pair whose reverse arrived, follows
    the b -> a trajectory's xy path reversed, from rest at a (all replicas, one batched
    rollout); the car that arrives, passes the check and is shorter replaces the pair's
    trajectory (METHOD_REVERSE). Updates trajs, method and starts in place.
    """
    if not cfg.reverse_gain:
        return
    k = len(pairs)
    rev = np.full(k, -1, np.int64)
    index = {(int(a), int(b)): i for i, (a, b) in enumerate(pairs)}
    for i, (a, b) in enumerate(pairs):
        rev[i] = index.get((int(b), int(a)), -1)
    length = np.array([path_length(t[0]) if t is not None else np.inf for t in trajs])
    todo = [i for i in range(k) if rev[i] >= 0 and np.isfinite(length[rev[i]])
            and length[i] > cfg.reverse_gain * length[rev[i]]]
    if not todo:
        return
    # The reversed b -> a path ends inside a's goal square: start it at a itself.
    lines = [np.concatenate([points[pairs[i, 0]][None], trajs[rev[i]][0][::-1, :2]])
             for i in todo]
    src = points[pairs[todo, 0]]
    rep_start = _replica_starts(sdf, scene, robot, src, np.stack([_facing(ln) for ln in lines]),
                                cfg.replicas)
    ok, got, got_start = _best_replica(scene, sdf, robot, rep_start, lines, pairs[todo, 1],
                                       squares, key, cfg, rng)
    for j, i in enumerate(todo):
        if ok[j] and path_length(got[j][0]) < length[i]:
            trajs[i], method[i], starts[i] = got[j], METHOD_REVERSE, got_start[j]


def taut_line(sdf_host: SdfGrid, xy: np.ndarray, clear: float, reach: float,
              spacing: float = 0.25, probe: float = 0.1) -> np.ndarray:
    """f64[n,2]: the polyline xy pulled taut: from each kept vertex, the farthest later point
    (every `spacing` m along xy, at most `reach` m of straight line away) that a straight
    segment reaches keeping at least `clear` m from every obstacle (the SDF grid sampled
    every `probe` m; `sdf_host` with numpy leaves). Where no such segment leaves a point
    (a start or goal closer than `clear` to an obstacle), the path's own next point is kept.
    The ends stay where they are."""
    pts = resample(xy, spacing)
    n = len(pts)
    if n <= 2:
        return pts
    span = max(int(reach / spacing), 1)
    t = np.linspace(0.0, 1.0, max(int(np.ceil(reach / probe)), 1) + 1)
    # A segment is free only if both its ends are: points too near an obstacle are kept
    # without a lookup and are no shortcut's end.
    roomy = sdf_lookup(sdf_host, pts.astype(np.float32), xp=np) >= clear
    out = [0]
    i = 0
    while i < n - 1:
        j = np.arange(i + 1, min(i + span, n - 1) + 1)
        j = j[roomy[j]] if roomy[i] else j[:0]
        if len(j):
            seg = pts[i] + t[None, :, None] * (pts[j] - pts[i])[:, None, :]  # [J, S, 2]
            free = (sdf_lookup(sdf_host, seg.astype(np.float32), xp=np) >= clear).all(axis=1)
            j = j[free]
        i = int(j[-1]) if len(j) else i + 1
        out.append(i)
    return pts[out]


def _taut_round(scene, sdf, robot, pairs, points, trajs, method, starts, squares, key,
                cfg: ExperienceConfig, rng) -> None:
    """Drive every pair once more along a taut line: the shorter of its own path and its
    reverse's path reversed (the optimal a -> b and b -> a lengths are equal), string-pulled
    with `drivable_clearance` + `taut_margin` to spare (`taut_line`), ending at b. One
    batched rollout of all replicas; a car that arrives, passes the check and is shorter
    replaces the pair's trajectory (METHOD_TAUT). Its purpose: the lengths of the roadmap's
    zig-zags, of fallback searches and of continuations are the planner's noise, not the
    layout's; a memory is measured against these lengths and learns from these paths.
    Updates trajs, method and starts in place."""
    if not cfg.taut:
        return
    index = {(int(a), int(b)): i for i, (a, b) in enumerate(pairs)}
    length = np.array([path_length(t[0]) if t is not None else np.inf for t in trajs])
    host = jax.tree_util.tree_map(np.asarray, sdf)
    clear = drivable_clearance(robot, sdf, cfg) + cfg.taut_margin
    todo, lines = [], []
    for i, (a, b) in enumerate(pairs.tolist()):
        r = index.get((b, a), -1)
        own = length[i]
        back = length[r] if r >= 0 else np.inf
        if not np.isfinite(min(own, back)):
            continue
        xy = trajs[i][0][:, :2] if own <= back else trajs[r][0][::-1, :2]
        xy = np.concatenate([points[a][None], xy, points[b][None]])
        todo.append(i)
        lines.append(taut_line(host, xy, clear, cfg.taut_reach))
    if not todo:
        return
    todo = np.asarray(todo)
    rep_start = _replica_starts(sdf, scene, robot, points[pairs[todo, 0]],
                                np.stack([_facing(ln) for ln in lines]), cfg.replicas)
    ok, got, got_start = _best_replica(scene, sdf, robot, rep_start, lines, pairs[todo, 1],
                                       squares, key, cfg, rng)
    for j, i in enumerate(todo.tolist()):
        if ok[j] and path_length(got[j][0]) < length[i]:
            trajs[i], method[i], starts[i] = got[j], METHOD_TAUT, got_start[j]


def env_experiences(cell: str, index: int, scene: Scene, seed: int, robot: str | Robot = "car",
                    cfg: ExperienceConfig = ExperienceConfig(), return_trajectories: bool = False):
    """Every ordered pair's trajectory in one environment (the per-task function).

    Args:
        cell: e.g. "maze-9"; the scene's start and goals must be its points.
        index: the environment's number (shard name).
        scene: the environment.
        seed: seeds the roadmap, the rollout's jitter and the fallback searches.
        robot: "car" (the memories are made with the car) or a Robot.
        cfg: settings.
        return_trajectories: also return, per pair, the full trajectory (states f64[T+1,dx],
            controls f64[T,2], dt f64[T]) or None, the start states f64[K,dx] and b's goal
            squares f64[K,4] (for checks with `solution.verify`).

    Returns:
        EnvExperiences with `method` u8[K]: METHOD_ROLLOUT, METHOD_SEARCH or METHOD_FAILED
        (and the trajectories, see above).
    """
    t0 = time.perf_counter()
    points = cell_points(cell)
    check_points(scene, cell, points)
    robot = make_robot(robot) if isinstance(robot, str) else robot
    n_p = len(points)
    pairs = cell_pairs(n_p)
    k = len(pairs)
    squares = _goal_squares(scene, points)
    sdf = scene_sdf(scene)
    rng = np.random.default_rng([int(seed), int(index)])
    all_pts = _with(scene, f"{scene.name}:all", np.r_[points[0], 0.0, 0.0, 0.0], squares)
    rm = build_roadmap(all_pts, sdf, robot, rng, cfg.roadmap)
    ref, lines = _pair_polylines(rm, pairs)
    # Follow the car-drivable roadmap's path where it has one (else the full roadmap's).
    _, car_lines = _pair_polylines(drivable_roadmap(rm, sdf, robot, cfg), pairs)
    lines = [c if c is not None else ln for c, ln in zip(car_lines, lines)]

    # Start states: at rest at a, facing the path ~1.5 m ahead (b if disconnected), or with
    # the rear toward it for the replicas that start driving backward.
    toward = np.stack([_facing(ln) if ln is not None else points[b]
                       for ln, (_, b) in zip(lines, pairs)])
    src = points[pairs[:, 0]]
    starts = _start_states(sdf, scene, robot, src, toward)
    method = np.zeros(k, np.uint8)
    trajs: list = [None] * k
    can = np.flatnonzero(np.isfinite(ref) & np.all(np.isfinite(starts), axis=1))
    reps = cfg.replicas
    key = jax.random.PRNGKey(int(rng.integers(2**31)))
    if len(can):
        rep_start = _replica_starts(sdf, scene, robot, src[can], toward[can], reps,
                                    forward=starts[can])
        home, got, got_start = _best_replica(scene, sdf, robot, rep_start,
                                             [lines[i] for i in can], pairs[can, 1], squares,
                                             jax.random.fold_in(key, 0), cfg, rng)
        for j, i in enumerate(can.tolist()):
            if home[j]:
                trajs[i], method[i], starts[i] = got[j], METHOD_ROLLOUT, got_start[j]
    # The pairs left: per round, continue each from the farthest point along its own path
    # that a solved pair from the same point reached (a hard spot near a is then passed
    # once for all its pairs), then search one pair per source point; the rest search.
    for rnd in range(cfg.prefix_rounds + 1):
        left = [i for i in can.tolist() if method[i] in (METHOD_FAILED, METHOD_GAVE_UP)]
        if not left:
            break
        if rnd:
            _continue_pairs(scene, sdf, robot, left, pairs, lines, trajs, method, starts,
                            squares, jax.random.fold_in(key, rnd), cfg, rng)
        left = [i for i in left if method[i] == METHOD_FAILED]  # a pair is searched once
        if rnd < cfg.prefix_rounds:
            # One search per source point, the pair with the longest reference first.
            firsts = {}
            for i in sorted(left, key=lambda i: -ref[i]):
                firsts.setdefault(int(pairs[i, 0]), i)
            left = list(firsts.values())
        for i in left:
            _warm_search(robot)
            a, b = (int(x) for x in pairs[i])
            # `search_tries` searches (each its own seed); the shortest that passes.
            best = None
            for _ in range(cfg.search_tries):
                got = _fallback(scene, sdf, robot, rm, squares, a, b, starts[i],
                                int(rng.integers(2**31)), cfg)
                if (got is not None and (best is None or path_length(got[0]) < path_length(best[0]))
                        and check_trajectories(scene, sdf, robot, [got], starts[i:i + 1],
                                               squares[b:b + 1])[0]):
                    best = got
            if best is not None:
                trajs[i], method[i] = best, METHOD_SEARCH
            else:
                method[i] = METHOD_GAVE_UP
    method[method == METHOD_GAVE_UP] = METHOD_FAILED
    _reverse_round(scene, sdf, robot, pairs, points, trajs, method, starts, squares,
                   jax.random.fold_in(key, 1000), cfg, rng)
    _taut_round(scene, sdf, robot, pairs, points, trajs, method, starts, squares,
                jax.random.fold_in(key, 2000), cfg, rng)
    ok = method != METHOD_FAILED
    length = np.array([path_length(t[0]) if t is not None else np.nan for t in trajs])
    paths = tuple(t[0][:, :2].copy() if t is not None else np.zeros((0, 2)) for t in trajs)
    ex = EnvExperiences(cell=cell, index=int(index), scene=scene, points=points, ok=ok,
                        length=length, paths=paths, reference=ref.astype(np.float64),
                        seconds=time.perf_counter() - t0, method=method)
    if return_trajectories:
        return ex, trajs, starts, squares[pairs[:, 1]]
    return ex


# --------------------------------------------------------------------------- many environments


def _shard_ok(folder, index: int, cell: str, scene: Scene) -> bool:
    """A shard of this cell, index and scene exists and loads (else it is (re)made)."""
    path = shard_path(folder, index)
    if not path.is_file():
        return False
    try:
        ex = EnvExperiences.load(path)
    except MgmmError:
        return False
    return ex.cell == cell and ex.index == index and ex.scene.name == scene.name


def _task(task: tuple) -> dict:
    """One environment: make it and write its shard (module level: picklable for workers)."""
    cell, index, scene_json, seed, out_dir, cfg = task
    from mgmm_jax.world.scene import scene_from_json

    ex = env_experiences(cell, index, scene_from_json(json.loads(scene_json), f"env {index}"),
                         seed, "car", cfg)
    ex.save(out_dir)
    return {"index": index, "seconds": ex.seconds,
            "method": np.bincount(ex.method, minlength=len(METHOD_NAMES)).tolist()}


def make_experiences(cell: str, out_dir, scenes=None, n_envs: int = 100, seed: int = 0,
                     executor: str = "process", workers: int | None = None,
                     ray_address: str | None = None, progress: bool = True,
                     time_limit: float | None = None, pin: bool = True,
                     cfg: ExperienceConfig = ExperienceConfig()) -> list[EnvExperiences]:
    """Make (or resume) a cell's experience shards in `out_dir` and return them all.

    Args:
        cell: e.g. "maze-9".
        out_dir: shard folder; shards already there that load are kept (resume), corrupt
            ones are remade.
        scenes: a folder of `mgmm-scene/1` files (the cell's first `n_envs` by instance
            number), a list of Scenes, or None: `make_family` samples (`scene_seeds`).
        n_envs: environments.
        seed: seeds the generated scenes and every environment's planning.
        executor, workers, ray_address, progress, pin: see `mgmm_jax.executor.map_tasks`
            (workers=1 runs in this process).
        time_limit: seconds per environment task (None: no limit; not enforced with
            workers=1).
        cfg: settings.

    Raises:
        MgmmError: a bad cell, a scene whose points are not the cell's, an environment
            that failed.
    """
    parse_cell(cell)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if scenes is None:
        envs = generated_scenes(cell, n_envs, seed)
    elif isinstance(scenes, (str, Path)):
        envs = folder_scenes(scenes, cell, n_envs)
    else:
        envs = list(scenes)[:n_envs]
        for s in envs:
            check_points(s, cell)
    todo = [i for i in range(len(envs)) if not _shard_ok(out, i, cell, envs[i])]
    tasks = [(cell, i, json.dumps(envs[i].to_json()), int(seed), str(out), cfg) for i in todo]
    errors = []
    if tasks:
        from mgmm_jax.executor import map_tasks

        for res in map_tasks(_task, tasks, executor=executor, workers=workers,
                             timeout_s=time_limit, ray_address=ray_address, progress=progress,
                             desc=f"experiences {cell}", pin=pin):
            if not res.ok:
                errors.append(f"env {todo[res.index]}: {res.error}")
    if errors:
        raise MgmmError(f"experiences {cell}: {len(errors)} environment(s) failed: "
                        + "; ".join(errors[:3]))
    return [EnvExperiences.load(shard_path(out, i)) for i in range(len(envs))]
