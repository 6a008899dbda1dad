"""Planners end to end: every result verifies, determinism, group bookkeeping, refusals,
the command line, and a statistical success test on small scenes."""

import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import EXAMPLES

import mgmm_jax as mg
from mgmm_jax.planners import (
    CLASSICAL_PLANNERS,
    DromosConfig,
    PlannerOutput,
    SequentialRRTConfig,
    goals_reached,
    make_planner,
    planner_config,
)
from mgmm_jax.planning.roadmap import RoadmapConfig, RoadmapGuide, build_roadmap
from mgmm_jax.planning.rrt import RRTConfig
from mgmm_jax.planning.search import SearchConfig, grouped_search
from mgmm_jax.planning.solution import load_solution, verify
from mgmm_jax.planning.tree import MotionTree
from mgmm_jax.world.polyline import arc_lengths
from mgmm_jax.world.scene import scene_from_json
from mgmm_jax.world.sdf import scene_sdf

SMALL = EXAMPLES / "random-4-000.json"


STAGES = ("time_load", "time_sdf", "time_roadmap", "time_guide", "time_tours", "time_search",
          "time_verify")


@pytest.fixture(scope="module")
def warm_planners():
    """Every planner and robot planned once first, so that no test below spends its time
    limit compiling kernels."""
    for planner in CLASSICAL_PLANNERS:
        for robot in mg.ROBOT_NAMES:
            mg.plan(SMALL, robot, planner, seed=0, time_limit=300.0)


@pytest.mark.parametrize("planner", CLASSICAL_PLANNERS)
@pytest.mark.parametrize("robot", mg.ROBOT_NAMES)
def test_every_planner_and_robot(planner, robot, warm_planners):
    """Every planner solves the easy 3-goal example with every robot (a seed fixed, a
    generous limit), and the result passes the exact-only verification."""
    sol = mg.plan(SMALL, robot, planner, seed=1, time_limit=60.0)
    assert sol.solved, sol.reason
    check = verify(mg.load_scene(SMALL), sol, mg.make_robot(robot), exact_only=True)
    assert check.ok, check.reason
    assert sorted(sol.goal_order) == [0, 1, 2]
    for k in (*STAGES, "iterations", "tree_size", "extensions"):
        assert k in sol.stats, k
    # the stages are disjoint parts of the run
    assert sum(sol.stats[k] for k in STAGES) <= sol.runtime_s + 1e-6


@pytest.mark.parametrize("robot", mg.ROBOT_NAMES)
def test_sequential_rrt_statistical_success(robot, warm_planners, example_scenes):
    """SequentialRRT solves the easy example from several seeds (the seeds fixed)."""
    scene = example_scenes["random-4-000"]
    solved = [mg.plan(scene, robot, "sequential-rrt", seed=s, time_limit=60.0).solved
              for s in range(3)]
    assert all(solved), solved


def test_snake_dromos_statistical_success(warm_planners, example_scenes):
    scene = example_scenes["random-4-000"]
    solved = [mg.plan(scene, "snake", "dromos", seed=s, time_limit=60.0).solved
              for s in range(3)]
    assert all(solved), solved


def test_configs_are_checked_and_used(warm_planners, example_scenes):
    scene = example_scenes["random-4-000"]
    with pytest.raises(mg.MgmmError, match="takes a DromosConfig, not a SequentialRRTConfig"):
        mg.plan(scene, "car", "dromos", config=SequentialRRTConfig())
    with pytest.raises(mg.MgmmError, match="takes a SequentialRRTConfig, not a dict"):
        mg.plan(scene, "car", "sequential-rrt", config={"batch": 3})
    sol = mg.plan(scene, "car", "dromos", seed=1, time_limit=60.0,
                  config=DromosConfig(search=SearchConfig(batch=32)))
    assert sol.solved and sol.stats["extensions"] == 32 * sol.stats["iterations"]
    sol = mg.plan(scene, "car", "sequential-rrt", seed=1, time_limit=60.0,
                  config=SequentialRRTConfig(rrt=RRTConfig(batch=48)))
    assert sol.solved and sol.stats["extensions"] == 48 * sol.stats["iterations"]
    # a smaller roadmap has fewer edges
    few = mg.plan(scene, "car", "dromos", seed=1, time_limit=60.0,
                  config=DromosConfig(roadmap=RoadmapConfig(samples=500)))
    assert few.stats["roadmap_edges"] < sol.stats["roadmap_edges"]


def test_planner_functions_return_typed_output(warm_planners, example_scenes):
    scene = example_scenes["random-4-000"]
    robot = mg.make_robot("car")
    start = robot.start_state(scene.start)
    for name in CLASSICAL_PLANNERS:
        out = make_planner(name)(scene, scene_sdf(scene), robot, start, 1,
                                 time.perf_counter() + 60.0, planner_config(name))
        assert isinstance(out, PlannerOutput) and out.reason == ""
        states, controls, dt = out.trajectory
        assert len(states) == len(controls) + 1 == len(dt) + 1
        assert out.debug["tree"] is not None and out.debug["roadmap"] is not None
        assert {"time_roadmap", "time_guide", "time_tours", "time_search"} <= set(out.stats)


def test_solution_file_roundtrip(tmp_path, maze_scene):
    sol = mg.plan(maze_scene, "car", "dromos", seed=2)
    assert sol.solved
    sol.save(tmp_path / "s.json")
    again = load_solution(tmp_path / "s.json")
    assert verify(maze_scene, again).ok
    data = again.to_json()
    assert data["format"] == "mgmm-solution/1" and len(data["states"]) == len(data["dt"]) + 1
    # a tampered file fails verification with a reason
    again.states[10, 0] += 0.5
    bad = verify(maze_scene, again)
    assert not bad.ok and "RK4" in bad.reason


def test_determinism_by_seed(maze_scene):
    a = mg.plan(maze_scene, "car", "dromos", seed=4)
    b = mg.plan(maze_scene, "car", "dromos", seed=4)
    assert a.solved and b.solved
    np.testing.assert_array_equal(a.states, b.states)
    assert a.goal_order == b.goal_order


def test_group_bookkeeping_invariants(maze_scene):
    robot = mg.make_robot("car")
    sdf = scene_sdf(maze_scene)
    rm = build_roadmap(maze_scene, sdf, robot, np.random.default_rng(0))
    guide = RoadmapGuide(rm)
    res = grouped_search(maze_scene, sdf, robot, guide, robot.start_state(maze_scene.start), 0,
                         5.0, SearchConfig())
    tree, g = res.tree, res.table
    n = tree.size
    assert np.all(tree.parent[1:n] < np.arange(1, n)) and tree.parent[0] == -1
    full = (1 << maze_scene.n_goals) - 1
    seen = set()
    assert len(g.ids) == len(g)
    for gid, (region, unreached) in enumerate(zip(g.region[: len(g)], g.unreached[: len(g)])):
        assert g.ids[g.key(int(region), int(unreached))] == gid
        assert g.n_nodes[gid] == len(g.nodes[gid])
        nodes = np.asarray(g.nodes[gid])
        assert len(nodes) and not (set(nodes.tolist()) & seen)  # groups partition the nodes
        seen |= set(nodes.tolist())
        np.testing.assert_array_equal(guide.region(tree.states[nodes, :2]), region)
        np.testing.assert_array_equal(full & ~tree.reached[nodes], unreached)
        assert np.isfinite(g.log_weight[gid])
    # a child's reached set contains its parent's
    p = tree.parent[1:n]
    assert np.all((tree.reached[1:n] & tree.reached[p]) == tree.reached[p])
    # every stored state is valid
    sample = np.random.default_rng(0).choice(n, 500)
    assert mg.is_valid_exact(maze_scene, robot, tree.states[sample]).all()


def test_invalid_start_is_refused():
    scene = scene_from_json({
        "format": "mgmm-scene/1", "bounds": [0, 0, 20, 20],
        "obstacles": [{"box": {"center": [5.5, 5.6], "half_extent": [2, 0.3]}}],
        "goals": [{"center": [15, 15], "half_extent": [1, 1]}],
        "start": {"state": [5.0, 5.0, 0, 0, 0]}})
    with pytest.raises(mg.PlanningError, match="start state .* invalid for the car"):
        mg.plan(scene, "car")


def test_unsolvable_is_refused_before_the_search():
    scene = scene_from_json({
        "format": "mgmm-scene/1", "bounds": [0, 0, 20, 20],
        "obstacles": [{"polygon": [[10, 0], [11, 0], [11, 20], [10, 20]]}],
        "goals": [{"center": [15, 10], "half_extent": [1, 1]}],
        "start": {"state": [5.0, 10.0, 0, 0, 0]}})
    # the wall cuts the world in two: plan proves the goal unreachable before any search
    # (unsolved runs and their reasons: tests/test_failures.py)
    with pytest.raises(mg.PlanningError, match=r"goal 0 at \(15.00, 10.00\) cannot be reached"):
        mg.plan(scene, "car", "dromos", time_limit=120.0)


def test_goals_reached_follow_the_deepest_path():
    tree = MotionTree(np.zeros(5, np.float32), root_reached=0b0100, capacity=8)
    # chain root -> 1 -> 2 -> 3 reaching goal 2 (at the root), then 0, then 3; node 4 off the
    # root reaches goal 1 only
    states = np.zeros((2, 4, 5), np.float32)
    masks = np.array([[0b0101, 0b0101, 0b1101], [0b0110, 0, 0]], np.int64)
    tree.add_chains(np.array([0, 0]), states, np.zeros((2, 3, 2)), np.full((2, 3), 0.1),
                    np.array([3, 1]), masks)
    assert goals_reached(tree) == [2, 0, 3]


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"seed": -1}, "seed: must be an integer >= 0, not -1"),
    ({"seed": 1.5}, "seed: must be an integer"),
    ({"seed": True}, "seed: must be an integer"),
    ({"time_limit": 0.0}, "time_limit: must be a finite number of seconds > 0, not 0.0"),
    ({"time_limit": float("inf")}, "time_limit: must be a finite"),
    ({"time_limit": float("nan")}, "time_limit: must be a finite"),
    ({"time_limit": "10"}, "time_limit: must be a finite"),
])
def test_run_arguments_are_checked(kwargs, match):
    with pytest.raises(mg.MgmmError, match=match):
        mg.plan(SMALL, "car", "dromos", **kwargs)
    assert mg.plan(SMALL, "car", "dromos", seed=np.int64(0), time_limit=1e-3).reason_code == "time_limit"


def test_cli_plans_and_writes(tmp_path):
    out, png = tmp_path / "sol.json", tmp_path / "sol.png"
    # a generous limit: a cold process compiles its kernels inside the timed run
    r = subprocess.run([sys.executable, "-m", "mgmm_jax.plan", str(SMALL), "--time-limit", "120", "--out", str(out),
                        "--png", str(png)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "solved" in r.stdout and len(r.stdout.strip().splitlines()) == 1
    assert verify(mg.load_scene(SMALL), load_solution(out)).ok
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_error_path(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "mgmm-scene/1", "bounds": [0, 0, 1]}')
    r = subprocess.run([sys.executable, "-m", "mgmm_jax.plan", str(bad)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "bounds" in r.stderr
    assert "Traceback" not in r.stderr


def test_statistical_success_on_small_scenes(example_scenes):
    """DROMOS with the car solves the small published examples from several seeds."""
    scene = example_scenes["random-4-000"]
    solved = [mg.plan(scene, "car", "dromos", seed=s, time_limit=10.0).solved for s in range(5)]
    assert sum(solved) >= 5


@pytest.mark.slow
def test_statistical_success_all_examples(example_scenes):
    results = [mg.plan(scene, "car", "dromos", seed=s, time_limit=10.0).solved
               for scene in example_scenes.values() for s in range(5)]
    assert np.mean(results) >= 0.9


def test_provably_unreachable_goal_stops_early():
    from mgmm_jax.world.reach import unreachable_goals

    # goal 1 sits in a closed box: no planner can reach it
    scene = scene_from_json({
        "format": "mgmm-scene/1", "bounds": [0, 0, 30, 30],
        "obstacles": [{"box": {"center": c, "half_extent": h}} for c, h in
                      [([22, 18], [4, 0.3]), ([22, 26], [4, 0.3]), ([18, 22], [0.3, 4]),
                       ([26, 22], [0.3, 4])]],
        "goals": [{"center": [10, 20], "half_extent": [1, 1]},
                  {"center": [22, 22], "half_extent": [1, 1]}],
        "start": {"state": [5.0, 5.0, 0, 0, 0]}})
    robot = mg.make_robot("car")
    assert unreachable_goals(scene, scene_sdf(scene), robot) == [1]
    for planner in CLASSICAL_PLANNERS:
        # plan checks before its roadmap and search, and refuses the scene
        with pytest.raises(mg.PlanningError, match=r"goal 1 at \(22.00, 22.00\) cannot be reached"):
            mg.plan(scene, robot, planner, time_limit=120.0)
    # an open scene has no unreachable goal
    assert unreachable_goals(mg.load_scene(SMALL), scene_sdf(mg.load_scene(SMALL)), robot) == []


def test_roadmap_guide_waypoints_match_a_path_walk(maze_scene):
    robot = mg.make_robot("car")
    rm = build_roadmap(maze_scene, scene_sdf(maze_scene), robot, np.random.default_rng(0))
    guide = RoadmapGuide(rm, lookahead=3.0)
    for v in np.random.default_rng(1).choice(len(rm.xy), 100):
        for goal in range(maze_scene.n_goals):
            path = rm.path(int(v), goal)
            along = arc_lengths(rm.xy[path])
            want = path[min(int(np.searchsorted(along, 3.0)), len(path) - 1)]
            np.testing.assert_array_equal(guide.waypoint(int(v), goal), rm.xy[want])
