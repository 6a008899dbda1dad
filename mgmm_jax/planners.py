"""The planner registry and `plan`, the one call that turns a scene into a verified solution.

    dromos          = grouped search + roadmap guide (planning/search.py, planning/roadmap.py);
                      configured by `DromosConfig`
    sequential-rrt  = goals in one tour order from the root (over roadmap distances), then a
                      kinodynamic RRT to each in turn (planning/rrt.py); `SequentialRRTConfig`
    mgmm            = the motion memory's prediction for every pair (CallMMemory), a motion
                      map around the retrieved paths (GenerateMotionMap) and the same grouped
                      search with a `MemoryGuide` (memory/guide.py), which first drives
                      rollouts along the retrieved paths of its tour (`SearchConfig.track`);
                      `MgmmConfig`, or
                      `plan(..., memory=)`: a Memory, a bundle path, or None for the shipped
                      memory of the scene's cell

A planner function takes (scene, sdf, robot, start, seed, deadline, config) and returns a
`PlannerOutput`. Every solved result has passed `verify` (exact geometry) before `plan`
returns it; a failure returns `solved=False` with `stats["reason"]` and does not raise. The
refusals that raise are a start state invalid for the chosen robot and a goal its footprint
cannot reach (`PlanningError`, checked before any roadmap or search, `world/reach.py`) and a
config of the wrong type (`MgmmError`). An unsolved result keeps what it reached
(`Solution.partial`, `stats["goals_reached"]`).

Stage times in `Solution.stats` (seconds; the same meaning for every planner, a key is
absent when its stage did not run):

    time_load     reading the scene file (0 when a Scene was given)
    time_sdf      the signed-distance grid
    time_reach    the start and reachability checks (world/reach.py; ~10 ms)
    time_roadmap  roadmap sampling, edge checks and Dijkstra from every goal
    time_memory_load  mgmm: resolving the memory before the clock (reading its bundle the
                  first time a process uses it; ~0 after, and for a Memory given); part of
                  compile_s, not of the runtime
    time_memory   mgmm: the memory's prediction for every pair of the scene (`Prediction.seconds`
                  plus the call)
    time_map      mgmm: the motion map: samples near the retrieved paths, edge checks,
                  Dijkstra from every goal, stand-in paths where the map was cut
    time_guide    the guide's precompute (RoadmapGuide's / MemoryGuide's waypoint table)
    time_tours    the tour solver: DROMOS's exact tour table over the guide's goal distances,
                  SequentialRRT's root tour
    time_search   the tree search itself (tours excluded; rescues included)
    time_rescue   the part of time_search spent building rescue lattices
    time_fallback mgmm: the part of time_search spent building the fallback roadmap, in the
                  rare run that switched to it (`fallback_at`: the iteration it did)
    time_verify   the exact verification of the result

Outside the clock: compile_s, the seconds `plan` spent before its clock started, reading
the memory's bundle (mgmm) and compiling the kernels the scene needs (`warmup.prepare_plan`:
once per process and kernel shape, ~0 after; `plan(..., prepare=False)` skips it and
compiles inside the clock instead), and compiles_in_clock, the kernels that still compiled
inside the clock (0 once prepared).

and counters: iterations, tree_size, extensions, groups (DROMOS, MGMM), rescues (DROMOS,
MGMM), goals_done (SequentialRRT), roadmap_edges, verify_exact_checks; MGMM: map_vertices,
map_edges (checked edges kept), map_samples (positions tried), map_filled (uniform samples
added where the map around the retrieved paths was cut), map_cut (pairs the map still did
not connect, whose retrieved path stood in), memory_cell, memory_retrieval
(`MgmmConfig.retrieval`).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mgmm_jax.errors import MgmmError, PlanningError
from mgmm_jax.memory.guide import MapConfig, MemoryGuide, predict_and_map, resolve_memory
from mgmm_jax.planning.extend import DeadlinePassed, check_deadline, stream_rng
from mgmm_jax.planning.roadmap import RoadmapConfig, RoadmapGuide, build_roadmap
from mgmm_jax.planning.rrt import RRTConfig, sequential_rrt
from mgmm_jax.planning.search import SearchConfig, grouped_search
from mgmm_jax.planning.solution import (
    Solution,
    goal_hits,
    partial_from_tree,
    path_length,
    unsolved_reason,
    verify,
)
from mgmm_jax.planning.steer import MAX_GOALS
from mgmm_jax.robots.models import Robot, make_robot, robot_params
from mgmm_jax.world.reach import check_goals, check_start
from mgmm_jax.world.scene import Scene, load_scene
from mgmm_jax.world.sdf import scene_sdf


@dataclasses.dataclass(frozen=True)
class DromosConfig:
    """DROMOS: the roadmap, its guide's waypoint lookahead (m) and the grouped search."""

    roadmap: RoadmapConfig = RoadmapConfig()  # noqa: RUF009 (frozen, so one shared default is safe)
    search: SearchConfig = SearchConfig()  # noqa: RUF009
    lookahead: float = 5.0


@dataclasses.dataclass(frozen=True)
class SequentialRRTConfig:
    """SequentialRRT: the roadmap (for the root tour's distances) and the RRTs."""

    roadmap: RoadmapConfig = RoadmapConfig()  # noqa: RUF009
    rrt: RRTConfig = RRTConfig()  # noqa: RUF009


# MGMM's search: DROMOS's, plus tour rollouts along the retrieved paths (`SearchConfig.track`).
# Chosen on generated scenes (seeds 5000-5009; neither the memories nor the benchmark saw
# them) among 4 / 8 / 16 rollouts and 2-4 points ahead: 4 rollouts 3 points (1.5 m) ahead
# took MGMM from 0.83 / 1.08 / 0.96x DROMOS's median wall time to 0.69 / 0.72 / 0.70x on
# random-4 / storage-16 / curve-9 (maze-9: 0.87 -> 0.64x), lengths 1-4 % shorter. DROMOS
# with the same rollouts along its roadmap's paths: 0.95-1.05x (its paths are jagged).
# Since then the rollouts steer by pure pursuit (`SearchConfig.track_pursuit`) 2 points
# (1 m) ahead, chosen on published 0-99 (docs/benchmarks.md, "Tour rollouts that steer by pure
# pursuit").
MGMM_SEARCH = SearchConfig(track=4, track_retry=10, fallback_after=3,
                           track_turns=(0.0, 1.0, -1.0, 0.0))


@dataclasses.dataclass(frozen=True)
class MgmmConfig:
    """MGMM: the motion memory (a `Memory`, a bundle path, or None for the shipped bundle of
    the scene's cell), the retrieved paths per pair (k), the motion map, the guide's
    waypoint lookahead (m) and the grouped search (DROMOS's, with tour rollouts along the
    retrieved paths: `MGMM_SEARCH`); `fallback`: the uniform roadmap (DROMOS's) the search
    switches to after `search.fallback_after` fruitless rescues (None: never).

    `retrieval` (`memory.retrieval.RETRIEVALS`): how the memory finds each pair's paths.
    "learned" (the default): the encoder proposes `candidates` clusters per pair and only
    those are checked in the scene (the fastest at equal success and length on held-out
    published instances, docs/benchmarks.md, "Learned retrieval"); "check-all": every
    stored path checked, no encoder (Flax is not imported); "paper": the seed's pipeline, the encoder's nearest clusters with
    nothing checked, distances the mean of the top 5 lengths, the map sampled around each
    pair's top-1 path only and the tours run on the predicted distances
    (`memory.guide.map_config`: `map.paths` and `map.costs` are then not read).
    """

    memory: object = None
    k: int = 5
    map: MapConfig = MapConfig()  # noqa: RUF009
    search: SearchConfig = MGMM_SEARCH
    lookahead: float = 5.0
    fallback: RoadmapConfig | None = RoadmapConfig()  # noqa: RUF009 (frozen)
    retrieval: str = "learned"
    candidates: int = 8  # `memory.retrieval.LEARNED_CANDIDATES`

    def __post_init__(self):
        from mgmm_jax.memory.retrieval import check_retrieval

        check_retrieval(self.retrieval, "MgmmConfig")
        if (isinstance(self.candidates, bool) or not isinstance(self.candidates, numbers.Integral)
                or self.candidates < 1):
            raise MgmmError(f"MgmmConfig: candidates must be an integer >= 1, not "
                            f"{self.candidates!r}")


@dataclasses.dataclass(frozen=True)
class PlannerOutput:
    """What a planner function returns to `plan`.

    Attributes:
        trajectory: (states f[T+1,dx], controls f[T,2], dt f[T]) or None when unsolved.
        reason: why it is unsolved ("" when solved): "time_limit", or the search's own
            "unreachable_goal [..]" when it is called outside `plan` (which refuses an
            unreachable goal before planning).
        stats: stage times and counters (see the module doc).
        debug: the planner's tree / roadmap, for pictures.
    """

    trajectory: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    reason: str = ""
    stats: dict = dataclasses.field(default_factory=dict)
    debug: dict = dataclasses.field(default_factory=dict)


def _roadmap_guide(scene, sdf, robot, seed, cfg: RoadmapConfig, lookahead: float, deadline,
                   stats, stream: str = "roadmap"):
    """The roadmap seeded from `stream` and its guide (waypoints, goal distances), timed
    into `stats`. Raises DeadlinePassed."""
    t = time.perf_counter()
    rm = build_roadmap(scene, sdf, robot, stream_rng(seed, stream), cfg, deadline)
    stats["time_roadmap"] = time.perf_counter() - t
    stats["roadmap_edges"] = len(rm.edges)
    t = time.perf_counter()
    guide = RoadmapGuide(rm, lookahead, deadline)
    stats["time_guide"] = time.perf_counter() - t
    check_deadline(deadline)
    return rm, guide


def _grouped(scene, sdf, robot, guide, start, seed, deadline, search: SearchConfig, stats,
             debug, fallback=None) -> PlannerOutput:
    """The one grouped search of DROMOS and MGMM (they differ only in their guide)."""
    res = grouped_search(scene, sdf, robot, guide, start, seed, 0.0, search, deadline=deadline,
                         fallback=fallback)
    stats.update(time_tours=res.tour_seconds, time_search=res.seconds,
                 iterations=res.iterations, groups=res.groups, tree_size=res.tree.size,
                 extensions=res.extensions, rescues=res.rescues, time_rescue=res.rescue_seconds)
    if res.switched_at >= 0:
        stats["fallback_at"] = res.switched_at
    debug = {"tree": res.tree, **debug}
    if not res.solved:
        return PlannerOutput(None, res.reason, stats, debug)
    _, states, controls, dt = res.tree.path_to(res.node)
    return PlannerOutput((states, controls, dt), "", stats, debug)


def _dromos(scene, sdf, robot, start, seed, deadline, config: DromosConfig) -> PlannerOutput:
    stats: dict = {}
    try:
        rm, guide = _roadmap_guide(scene, sdf, robot, seed, config.roadmap, config.lookahead,
                                   deadline, stats)
    except DeadlinePassed:
        return PlannerOutput(None, "time_limit", stats)
    return _grouped(scene, sdf, robot, guide, start, seed, deadline, config.search, stats,
                    {"roadmap": rm})


def _sequential_rrt(scene, sdf, robot, start, seed, deadline,
                    config: SequentialRRTConfig) -> PlannerOutput:
    # The one tour at the root runs over the roadmap's shortest paths (as DROMOS's does), not
    # straight lines through walls: in storage and maze scenes that order is much shorter.
    stats: dict = {}
    try:
        rm, guide = _roadmap_guide(scene, sdf, robot, seed, config.roadmap, 5.0, deadline,
                                   stats)
    except DeadlinePassed:
        return PlannerOutput(None, "time_limit", stats)
    costs = (guide.start_costs(rm.start_vertex), guide.goal_distances())
    res = sequential_rrt(scene, sdf, robot, start, seed, deadline, config.rrt, costs)
    stats.update(time_tours=res.tour_seconds, time_search=res.seconds,
                 iterations=res.iterations, tree_size=res.tree_size, extensions=res.extensions,
                 goals_done=res.goals_done)
    debug = {"tree": res.tree, "roadmap": rm}
    if not res.solved:
        return PlannerOutput(None, res.reason, stats, debug)
    return PlannerOutput((res.states, res.controls, res.dt), "", stats, debug)


def _mgmm(scene, sdf, robot, start, seed, deadline, config: MgmmConfig) -> PlannerOutput:
    # `plan` resolved the memory before its clock; a direct call may pass a path.
    stats: dict = {}
    memory = resolve_memory(scene, config.memory)
    try:
        mmap = predict_and_map(scene, sdf, robot, memory, config.k,
                               stream_rng(seed, "roadmap"), config.map, deadline, stats,
                               config.retrieval, config.candidates)
        t = time.perf_counter()
        guide = MemoryGuide(mmap, config.lookahead, deadline)
        stats["time_guide"] = time.perf_counter() - t
        check_deadline(deadline)
    except DeadlinePassed:
        return PlannerOutput(None, "time_limit", stats)
    fallback = None
    if config.fallback is not None:
        def fallback():
            # DROMOS's roadmap from its own stream (the map drew from "roadmap"), timed into
            # time_fallback (part of time_search, as time_rescue is).
            t = time.perf_counter()
            _, out = _roadmap_guide(scene, sdf, robot, seed, config.fallback, config.lookahead,
                                    deadline, {}, stream="fallback")
            stats["time_fallback"] = time.perf_counter() - t
            return out
    return _grouped(scene, sdf, robot, guide, start, seed, deadline, config.search, stats,
                    {"roadmap": mmap.roadmap, "motion_map": mmap}, fallback)


@dataclasses.dataclass(frozen=True)
class _Planner:
    fn: Callable[..., PlannerOutput]
    config: type


PLANNERS = {"dromos": _Planner(_dromos, DromosConfig),
            "sequential-rrt": _Planner(_sequential_rrt, SequentialRRTConfig),
            "mgmm": _Planner(_mgmm, MgmmConfig)}
PLANNER_NAMES = tuple(PLANNERS)
# The planners that need no motion memory (mgmm reads one: tests/test_mgmm.py).
CLASSICAL_PLANNERS = ("dromos", "sequential-rrt")

# The search stops this long (at most half the limit) before the deadline, so that the exact
# verification of a solution found late still fits in the limit (it takes ~5-50 ms warm).
VERIFY_RESERVE_S = 0.1


def _spec(name: str) -> _Planner:
    try:
        return PLANNERS[name]
    except KeyError:
        raise MgmmError(f"unknown planner {name!r}; known planners: {', '.join(PLANNERS)}") from None


def make_planner(name: str) -> Callable[..., PlannerOutput]:
    """The planner function called `name`: fn(scene, sdf, robot, start, seed, deadline,
    config) -> PlannerOutput."""
    return _spec(name).fn


def planner_config(name: str, config=None):
    """`config` checked against planner `name` (its default config when None).

    Raises:
        MgmmError: unknown planner, or a config that is not the planner's config class.
    """
    spec = _spec(name)
    if config is None:
        return spec.config()
    if not isinstance(config, spec.config):
        raise MgmmError(f"config: planner {name!r} takes a {spec.config.__name__}, not a "
                        f"{type(config).__name__} ({config!r})")
    return config


def _check_run_arguments(seed, time_limit) -> None:
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise MgmmError(f"seed: must be an integer >= 0, not {seed!r}")
    if (isinstance(time_limit, bool) or not isinstance(time_limit, numbers.Real)
            or not math.isfinite(time_limit) or time_limit <= 0):
        raise MgmmError(f"time_limit: must be a finite number of seconds > 0, not {time_limit!r}")


def goals_reached(tree) -> list[int]:
    """The goals the tree's deepest node (most goals reached; the first such node) reached,
    in the order its path reached them."""
    reached = tree.reached[: tree.size]
    node = int(np.argmax(np.bitwise_count(reached)))
    idx, *_ = tree.path_to(node)
    masks = tree.reached[idx]
    have = int(masks[-1])
    goals = [g for g in range(have.bit_length()) if have >> g & 1]
    first = {g: int(np.argmax((masks >> g) & 1)) for g in goals}
    return sorted(goals, key=lambda g: (first[g], g))


def plan(scene: Scene | str | Path, robot: str | Robot = "car", planner: str = "dromos",
         seed: int = 0, time_limit: float = 10.0, config=None, return_debug: bool = False,
         memory=None, prepare: bool = True):
    """Plan a trajectory that visits every goal of `scene`.

    Args:
        scene: a Scene, or the path of an `mgmm-scene/1` file (then the runtime includes
            reading it, as the paper measures).
        robot: "car", "snake" or a Robot.
        planner: a name from PLANNER_NAMES.
        seed: the same seed gives the same solution, whatever the machine's speed (the seed
            spawns independent random streams for the roadmap, the search and the steering
            kernel; the clock only decides when a run stops).
        time_limit: seconds for the whole run, scene reading included, compilation not
            (`prepare`). Every stage looks at the deadline between its steps (the roadmap
            between its kernel calls, the guide per goal, the search per iteration,
            verification per chunk of exact checks, a rescue lattice per validity batch)
            and the run returns `solved=False`, reason "time_limit", as soon as it has
            passed. The steps that do not look at the clock are bounded: building the SDF
            grid (~0.06 s on an idle core, up to ~0.3 s on a loaded 2-core machine; it runs
            first), the exact tour table (~0.04 s at 16 goals), a rescue lattice's Dijkstra
            (~0.15 s). The search stops VERIFY_RESERVE_S (at most half the limit) early so
            that a late solution's verification fits. The wall time less compile_s is then
            at most the limit plus one such step (`experiments/time_limits.py` measures it
            for every planner, both robots and limits from 0.3 s, the first run of a fresh
            process included).
        config: the planner's config (`DromosConfig`, `SequentialRRTConfig`, `MgmmConfig`);
            None: defaults.
        return_debug: also return a dict with the planner's tree / roadmap (for pictures;
            mgmm adds "motion_map").
        memory: mgmm only: a `Memory`, a bundle path or cell name (replaces
            `MgmmConfig.memory`); None: the config's, by default the shipped memory of the
            scene's cell.
        prepare: compile the kernels the scene needs before the clock starts (once per
            process and kernel shape, reported as `stats["compile_s"]`; JAX's persistent
            cache is turned on for it, `mgmm_jax.cache`). False: they compile inside the
            clock when first called.

    Returns:
        Solution (and the debug dict when asked). `stats` holds the stage times and counters
        listed in the module doc and `robot_params` (the robot's parameters, so a custom
        robot is recorded as such). An unsolved run has `reason`, one line naming the goals
        not reached ("time_limit: goals 2, 5 not reached (reached 0, 3, 1)"; `reason_code`
        is "time_limit"), `stats["goals_reached"]` (in order) and `goals_missing`, and, when
        its planner reached a goal, `partial`: the verified trajectory to the last goal
        reached (OMPL's approximate solution; docs/formats.md).

    Raises:
        SceneError: the scene file is invalid. PlanningError: the start state is invalid
        for the robot (the message names the body and why), a goal the robot's footprint
        cannot reach (named with its position; checked before any roadmap or search,
        `world/reach.py`). MgmmError: unknown robot or planner name, a config of the wrong type,
        a seed that is not an integer >= 0, a time limit that is not finite and > 0; mgmm: a
        scene that matches no cell, a cell with no shipped memory (the message gives the
        `python -m mgmm_jax.train` command), a memory refused or of another cell, a memory
        given to another planner.
    """
    _check_run_arguments(seed, time_limit)
    fn = _spec(planner).fn
    config = planner_config(planner, config)
    if memory is not None:
        if not isinstance(config, MgmmConfig):
            raise MgmmError(f"memory: only the mgmm planner reads a motion memory, not {planner!r}")
        config = dataclasses.replace(config, memory=memory)
    t_load = time.perf_counter()
    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    time_load = time.perf_counter() - t_load
    # A custom robot's leaves as make_robot's (float64 numpy): `make_robot("car").replace(
    # v_max=1.5)` holds a Python float, whose weak type would recompile every kernel (~6 s).
    robot = make_robot(robot) if isinstance(robot, str) else robot.to_numpy()
    if scene.n_goals > MAX_GOALS:
        raise PlanningError(f"scene {scene.name!r} has {scene.n_goals} goals; the planners "
                            f"handle at most {MAX_GOALS}")
    # Before the clock: the memory's bundle is read (once per process and file, as a model
    # is loaded once) and the kernels this scene needs are compiled (once per process and
    # shape, `warmup.prepare_plan`); both are reported apart, in compile_s.
    t = time.perf_counter()
    memory_load = None
    if isinstance(config, MgmmConfig):
        try:
            config = dataclasses.replace(config, memory=resolve_memory(scene, config.memory))
        except MgmmError:
            pass  # refused in the clock, after the start and goal checks name theirs (`_mgmm`)
        memory_load = time.perf_counter() - t
    if prepare:
        from mgmm_jax.warmup import prepare_plan

        prepare_plan(scene, robot, planner, config)
    compile_s = time.perf_counter() - t
    from mgmm_jax.warmup import compile_log

    # The clock covers reading the scene file (the paper measures from the file), not the
    # preparation above; a kernel that still compiles inside it is counted.
    with compile_log() as clog:
        out = _plan_in_clock(scene, robot, planner, fn, seed, time_limit, config, return_debug,
                             time.perf_counter() - time_load, time_load)
    sol = out[0] if return_debug else out
    sol.stats["compile_s"] = compile_s
    if memory_load is not None:
        sol.stats["time_memory_load"] = memory_load
    sol.stats["compiles_in_clock"] = len(clog.compiles)
    return out


def _plan_in_clock(scene, robot, planner, fn, seed, time_limit, config, return_debug, t0,
                   time_load):
    """`plan`'s timed part, from t0 (the clock's start) to the verified solution."""
    deadline = t0 + time_limit
    stats: dict = {"seed": seed, "time_limit": time_limit, "time_load": time_load}
    stats["robot_params"] = robot_params(robot)
    start = robot.start_state(scene.start)
    hints = None  # `check_goals`'s: why a goal missed at the time limit may be out of reach

    def unsolved(reason: str, debug=None):
        tree = (debug or {}).get("tree")
        partial = None
        if tree is not None:
            stats["goals_reached"] = goals_reached(tree)
            # What it did reach, verified in the time kept back for verification.
            partial, why = partial_from_tree(scene, robot, tree, start, deadline)
            if partial is not None:
                stats["goals_reached"] = list(partial.goal_order)
            elif why != "no goal reached":
                stats["partial_rejected"] = why
        else:
            stats["goals_reached"] = [int(g) for g in np.flatnonzero(goal_hits(scene, start[None])[0])]
        stats["goals_missing"] = sorted(set(range(scene.n_goals)) - set(stats["goals_reached"]))
        if ":" not in reason:  # a reason with its own details (verify_failed) stays as it is
            reason = unsolved_reason(reason, scene.n_goals, stats["goals_reached"], hints)
        sol = Solution.unsolved(scene.name, planner, robot.name, reason,
                                time.perf_counter() - t0, robot.dx, partial=partial, **stats)
        return (sol, debug or {}) if return_debug else sol

    if time.perf_counter() >= deadline:
        return unsolved("time_limit")
    t = time.perf_counter()
    sdf = scene_sdf(scene)
    stats["time_sdf"] = time.perf_counter() - t
    # The grid's certificate settles a start clear of the obstacles; pymunk decides the rest
    # (building its world costs ~25 ms, which the usual run then does not pay). A goal the
    # footprint cannot reach is refused here, not after seconds of search.
    t = time.perf_counter()
    check_start(scene, robot, start, sdf)
    hints = check_goals(scene, sdf, robot)
    stats["time_reach"] = time.perf_counter() - t
    if time.perf_counter() >= deadline:
        return unsolved("time_limit")
    # The search's own deadline keeps back a little for the verification of its result.
    search_deadline = deadline - min(VERIFY_RESERVE_S, 0.5 * time_limit)
    out = fn(scene, sdf, robot, start, seed, search_deadline, config)
    stats.update(out.stats)
    if out.trajectory is None:
        return unsolved(out.reason, out.debug)
    states, controls, dt = (np.asarray(x, dtype=np.float64) for x in out.trajectory)
    states[0] = start  # the float32 tree holds the start rounded; formats wants it exact
    hits = goal_hits(scene, states)
    first = np.where(hits.any(axis=0), hits.argmax(axis=0), -1)
    order = [int(g) for g in np.argsort(first, kind="stable")]
    sol = Solution(scene.name, planner, robot.name, True, states, controls, dt, order,
                   [int(first[g]) for g in order], path_length(states), 0.0, stats)
    t = time.perf_counter()
    check = verify(scene, sol, robot, deadline=deadline)
    stats["time_verify"] = time.perf_counter() - t
    stats["verify_exact_checks"] = check.exact_checks
    if not check.ok:
        # A verification that ran out of time leaves the solution unproven: unsolved.
        return unsolved("time_limit" if check.reason == "time_limit"
                        else f"verify_failed: {check.reason}", out.debug)
    sol.runtime_s = time.perf_counter() - t0
    return (sol, out.debug) if return_debug else sol
