"""The heading-aware lattice of the narrow-passage rescue, and the rescue in the search."""

import numpy as np
import pytest
from conftest import EXAMPLES

import mgmm_jax as mg
from mgmm_jax.errors import RobotError
from mgmm_jax.planning.lattice import build_lattice
from mgmm_jax.planning.roadmap import RoadmapGuide, build_roadmap
from mgmm_jax.planning.search import SearchConfig, grouped_search
from mgmm_jax.planning.steer import SteerConfig, steer_iteration
from mgmm_jax.world.scene import scene_from_json
from mgmm_jax.world.sdf import scene_sdf

HARD = EXAMPLES / "storage-9-156.json"


def doorway_scene(gap: float):
    """A wall across the world at x = 10 with one doorway of width `gap`, the goal behind it."""
    lo, hi = 6.0 - gap / 2, 6.0 + gap / 2
    return scene_from_json({
        "format": "mgmm-scene/1", "bounds": [0, 0, 20, 12],
        "obstacles": [
            {"polygon": [[9.75, 0], [10.25, 0], [10.25, lo], [9.75, lo]]},
            {"polygon": [[9.75, hi], [10.25, hi], [10.25, 12], [9.75, 12]]},
        ],
        "goals": [{"center": [16, 6], "half_extent": [1, 1]}],
        "start": {"state": [4.0, 6.0, 0, 0, 0]}})


def window_lattice(scene, robot):
    """A lattice over the doorway only (the goal outside it): its border exits are priced by
    the straight-line distance to the goal."""

    def exit_cost(p):
        return np.linalg.norm(p - scene.goals[0, :2], axis=1)

    return build_lattice(scene, scene_sdf(scene), robot, 0, (6.0, 2.0, 14.0, 10.0), exit_cost)


def test_lattice_passes_a_doorway_the_car_fits_lengthwise():
    scene, robot = doorway_scene(1.3), mg.make_robot("car")  # the car is 0.9 m wide, 2 m long
    lat = window_lattice(scene, robot)
    front = np.array([[7.0, 6.0, 0.0, 0.0, 0.0], [7.0, 6.0, np.pi / 2, 0.0, 0.0]])
    u = lat.snap(front)
    assert np.all(u >= 0)
    # Either heading has a way: the cheapest path through the door is about 7 m (to the
    # east border), plus the exit price, plus the turn of the second state.
    cost = lat.cost[u]
    assert np.all(np.isfinite(cost)) and cost[0] < cost[1]
    # Every valid state's chain strictly lowers the cost-to-go.
    nxt = lat.nxt[u]
    assert np.all(lat.cost[nxt] < cost)


def test_lattice_refuses_a_doorway_narrower_than_the_car():
    scene, robot = doorway_scene(0.8), mg.make_robot("car")
    lat = window_lattice(scene, robot)
    u = lat.snap(np.array([[7.0, 6.0, 0.0, 0.0, 0.0]]))
    # The west side connects only to the west border, which has an exit too: its cost is
    # finite but the walk leads west, never through the wall.
    xy, _, ok = lat.targets(np.array([[7.0, 6.0, 0.0, 0.0, 0.0]]), 3.0)
    assert ok[0] and u[0] >= 0
    assert xy[0, 0] < 9.75
    # East of the wall, the states nearest the goal are not reachable from the west: the
    # two sides' chains end at different borders.
    east = lat.targets(np.array([[12.0, 6.0, 0.0, 0.0, 0.0]]), 3.0)[0]
    assert east[0, 0] > 10.25


def test_targets_are_far_enough_to_move_and_signed():
    scene, robot = doorway_scene(1.3), mg.make_robot("car")
    lat = window_lattice(scene, robot)
    states = np.array([[7.0, 6.0, 0.0, 0.0, 0.0],       # facing the door
                       [8.5, 6.0, np.pi, 0.0, 0.0]])    # the door behind it
    xy, sign, ok = lat.targets(states, 2.0)
    assert ok.all()
    assert np.all(np.linalg.norm(xy - states[:, :2], axis=1) >= 2.0 - 1e-9)
    assert sign[0] == 1.0  # drives forward through the door
    assert sign[1] == -1.0  # backs through it rather than turning around in front of the wall
    assert np.all(xy[:, 0] > states[:, 0])  # both head for the door


def test_lattice_is_for_robots_without_trailers():
    scene = doorway_scene(1.3)
    with pytest.raises(RobotError, match="without trailers only, not the snake"):
        build_lattice(scene, scene_sdf(scene), mg.make_robot("snake"), 0, (6, 2, 14, 10))


def test_steer_sign_fixes_the_direction():
    scene, robot = doorway_scene(1.3), mg.make_robot("car")
    sdf = scene_sdf(scene)
    states = np.tile(np.array([[4.0, 6.0, 0.0, 0.0, 0.0]], np.float32), (4, 1))
    targets = np.tile(np.array([[2.0, 6.0]], np.float32), (4, 1))
    signs = np.array([1, -1, 1, -1], np.float32)
    cfg = SteerConfig(reverse=0.5)
    import jax

    out = steer_iteration(sdf, robot.to_device(), states, targets, jax.random.PRNGKey(0),
                          np.uint32(0), cfg, 20, None, signs)
    v = np.asarray(out[0])[:, 1:, 4]
    assert np.all(v[signs > 0] >= -1e-6) and np.all(v[signs < 0] <= 1e-6)
    assert np.any(v[signs < 0] < -0.1)  # the reverse ones did drive backward


def test_rescue_runs_and_keeps_results_deterministic(maze_scene):
    """With a tiny stall threshold the rescue starts on an easy scene, and a seed still gives
    one result (the time limit is far: only the check that a rescue fits in the time left
    depends on the clock)."""
    robot = mg.make_robot("car")
    sdf = scene_sdf(maze_scene)
    guide = RoadmapGuide(build_roadmap(maze_scene, sdf, robot, np.random.default_rng(0)))
    cfg = SearchConfig(rescue_after=10)
    runs = [grouped_search(maze_scene, sdf, robot, guide, robot.start_state(maze_scene.start),
                           3, 120.0, cfg) for _ in range(2)]
    assert all(r.solved for r in runs)
    assert runs[0].rescues >= 1 and runs[0].rescue_seconds > 0
    assert runs[0].tree.size == runs[1].tree.size and runs[0].node == runs[1].node


def test_rescue_solves_a_published_doorway_trap():
    """storage-9-156: goal 5's room is entered only around a Z-shaped obstacle, which the
    plain search did not manage in 10 s (and the published C++ DROMOS did not solve)."""
    sol = mg.plan(HARD, "car", "dromos", seed=0, time_limit=10.0)
    assert sol.solved, sol.reason
    assert sol.stats["rescues"] >= 1
    assert mg.verify(mg.load_scene(HARD), sol).ok
