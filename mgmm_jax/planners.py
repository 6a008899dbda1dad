"""The planner registry and `plan`, the one call that turns a scene into a verified solution.

    dromos          = grouped search + roadmap guide (planning/search.py, planning/roadmap.py)
    sequential-rrt  = goals in one tour order from the root (over roadmap distances), then a
                      kinodynamic RRT to each in turn (planning/rrt.py)

Every solved result has passed `verify` (exact geometry) before it is returned; a failure
returns `solved=False` with `stats["reason"]` and does not raise. The one refusal that does
raise is a start state invalid for the chosen robot (`PlanningError`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mgmm_jax.errors import MgmmError, PlanningError
from mgmm_jax.planning.extend import stream_rng
from mgmm_jax.planning.roadmap import RoadmapConfig, RoadmapGuide, build_roadmap
from mgmm_jax.planning.rrt import RRTConfig, sequential_rrt
from mgmm_jax.planning.search import SearchConfig, grouped_search
from mgmm_jax.planning.solution import Solution, goal_hits, path_length, verify
from mgmm_jax.planning.steer import MAX_GOALS
from mgmm_jax.robots.models import Robot, make_robot
from mgmm_jax.world.exact import is_valid_exact
from mgmm_jax.world.scene import Scene, load_scene
from mgmm_jax.world.sdf import certified_valid, scene_sdf


def _roadmap_guide(scene, sdf, robot, seed, stats):
    """The seeded roadmap and its guide (waypoints, goal distances), timed into `stats`."""
    t = time.perf_counter()
    rm = build_roadmap(scene, sdf, robot, stream_rng(seed, "roadmap"), RoadmapConfig())
    stats["time_roadmap"] = time.perf_counter() - t
    stats["roadmap_edges"] = len(rm.edges)
    t = time.perf_counter()
    guide = RoadmapGuide(rm)
    stats["time_tours"] = time.perf_counter() - t
    return rm, guide


def _dromos(scene, sdf, robot, start, seed, deadline, stats):
    rm, guide = _roadmap_guide(scene, sdf, robot, seed, stats)
    res = grouped_search(scene, sdf, robot, guide, start, seed, 0.0, SearchConfig(),
                         deadline=deadline)
    stats["time_search"] = res.seconds
    stats.update(iterations=res.iterations, groups=res.groups, tree_size=res.tree.size,
                 extensions=res.extensions, rescues=res.rescues, time_rescue=res.rescue_seconds)
    if not res.solved:
        return None, res.reason, {"tree": res.tree, "roadmap": rm}
    _, states, controls, dt = res.tree.path_to(res.node)
    return (states, controls, dt), "", {"tree": res.tree, "roadmap": rm}


def _sequential_rrt(scene, sdf, robot, start, seed, deadline, stats):
    # The one tour at the root runs over the roadmap's shortest paths (as DROMOS's does), not
    # straight lines through walls: in storage and maze scenes that order is much shorter.
    rm, guide = _roadmap_guide(scene, sdf, robot, seed, stats)
    costs = (guide.start_costs(rm.start_vertex), guide.goal_distances())
    res = sequential_rrt(scene, sdf, robot, start, seed, deadline, RRTConfig(), costs)
    stats.update(time_search=res.seconds, iterations=res.iterations, tree_size=res.tree_size,
                 extensions=res.extensions, time_tours=res.tour_seconds, goals_done=res.goals_done)
    debug = {"tree": res.tree}
    if not res.solved:
        return None, res.reason, debug
    return (res.states, res.controls, res.dt), "", debug


VERIFY_RESERVE_S = 0.1

PLANNERS = {"dromos": _dromos, "sequential-rrt": _sequential_rrt}
PLANNER_NAMES = tuple(PLANNERS)


def make_planner(name: str):
    """The planner function called `name`."""
    try:
        return PLANNERS[name]
    except KeyError:
        raise MgmmError(f"unknown planner {name!r}; known planners: {', '.join(PLANNERS)}") from None


def plan(scene: Scene | str | Path, robot: str | Robot = "car", planner: str = "dromos",
         seed: int = 0, time_limit: float = 10.0, return_debug: bool = False):
    """Plan a trajectory that visits every goal of `scene`.

    Args:
        scene: a Scene, or the path of an `mgmm-scene/1` file (then the runtime includes
            reading it, as the paper measures).
        robot: "car", "snake" or a Robot.
        planner: a name from PLANNER_NAMES.
        seed: the same seed gives the same solution.
        time_limit: seconds for the whole run, scene reading included.
        return_debug: also return a dict with the planner's tree / roadmap (for pictures).

    Returns:
        Solution (and the debug dict when asked). `stats` holds the time per stage (sdf,
        roadmap, tours, search, verify), iterations, tree size and groups.

    Raises:
        SceneError: the scene file is invalid. PlanningError: the start state is invalid
        for the robot. MgmmError: unknown robot or planner name.
    """
    t0 = time.perf_counter()
    fn = make_planner(planner)
    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    robot = make_robot(robot) if isinstance(robot, str) else robot
    # Keep back a little of the limit for the exact verification of the result.
    deadline = t0 + max(time_limit - VERIFY_RESERVE_S, 0.5 * time_limit)
    stats: dict = {"seed": seed, "time_limit": time_limit}
    if scene.n_goals > MAX_GOALS:
        raise PlanningError(f"scene {scene.name!r} has {scene.n_goals} goals; the planners "
                            f"handle at most {MAX_GOALS}")
    start = robot.start_state(scene.start)
    t = time.perf_counter()
    sdf = scene_sdf(scene)
    stats["time_sdf"] = time.perf_counter() - t
    # The grid's certificate settles a start clear of the obstacles; pymunk decides the rest
    # (building its world costs ~25 ms, which the usual run then does not pay).
    if not (certified_valid(sdf, robot, start[None])[0] or is_valid_exact(scene, robot, start[None])[0]):
        raise PlanningError(
            f"scene {scene.name!r}: the start state {np.round(start, 3).tolist()} is invalid for "
            f"the {robot.name} (a body touches an obstacle or leaves the bounds)")
    traj, reason, debug = fn(scene, sdf, robot, start, seed, deadline, stats)
    if traj is None:
        sol = Solution.unsolved(scene.name, planner, robot.name, reason,
                                time.perf_counter() - t0, robot.dx, **stats)
        return (sol, debug) if return_debug else sol
    states, controls, dt = (np.asarray(x, dtype=np.float64) for x in traj)
    states[0] = start  # the float32 tree holds the start rounded; formats wants it exact
    hits = goal_hits(scene, states)
    first = np.where(hits.any(axis=0), hits.argmax(axis=0), -1)
    order = [int(g) for g in np.argsort(first, kind="stable")]
    sol = Solution(scene.name, planner, robot.name, True, states, controls, dt, order,
                   [int(first[g]) for g in order], path_length(states), 0.0, stats)
    t = time.perf_counter()
    check = verify(scene, sol, robot)
    stats["time_verify"] = time.perf_counter() - t
    stats["verify_exact_checks"] = check.exact_checks
    runtime = time.perf_counter() - t0
    if not check.ok:
        sol = Solution.unsolved(scene.name, planner, robot.name, f"verify_failed: {check.reason}",
                                runtime, robot.dx, **stats)
    else:
        sol.runtime_s = runtime
    return (sol, debug) if return_debug else sol
