"""Tour rollouts (`SearchConfig.track`): the path-tracking kernel `track_batch` and the
search that starts with it. MGMM's search uses them along the retrieved paths."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from test_search import StraightLineGuide, _solution

import mgmm_jax as mg
from mgmm_jax.memory.guide import _clear_paths
from mgmm_jax.planning.extend import device_key
from mgmm_jax.planning.search import SearchConfig, grouped_search
from mgmm_jax.planning.solution import verify
from mgmm_jax.planning.steer import MAX_GOALS, SteerConfig, pad_goals, track_batch
from mgmm_jax.world.polyline import resample_legs
from mgmm_jax.world.scene import Box
from mgmm_jax.world.sdf import certified_valid, scene_sdf

N = 512  # path points (the search pads to 2048; any width works)


class TourLineGuide(StraightLineGuide):
    """The straight-line guide with a `tour_path`: straight legs between the goal centres."""

    def tour_path(self, order, spacing=0.5, origin=-1, region=None):
        pts = np.concatenate([self.start[None], self.goals])
        legs, prev = [], origin + 1
        for k, g in enumerate(order):
            a = self.centres[region] if region is not None and k == 0 else pts[prev]
            legs.append(np.stack([a, pts[g + 1]]))
            prev = g + 1
        return resample_legs(legs, spacing)

    def __init__(self, scene, **kw):
        super().__init__(scene, **kw)
        self.start = np.asarray(scene.start[:2], np.float64)


@pytest.fixture(scope="module")
def empty(example_scenes):
    """random-4-000 without its obstacles: the start (25, 42.5) facing +x, goals at
    (25, 7.5), (7.5, 25) and (42.5, 25)."""
    s = example_scenes["random-4-000"]
    return dataclasses.replace(s, name="empty-4", obstacles=())


def _rollouts(scene, path, order, ends, b=4, steps=512, ahead=3, start=None, side=None,
              cfg=None, pursuit=True):
    robot = mg.make_robot("car")
    cfg = SteerConfig() if cfg is None else cfg
    state = robot.start_state(scene.start).astype(np.float32) if start is None else start
    pad = np.repeat(path[-1:], N, axis=0).astype(np.float32)
    pad[: len(path)] = path
    gates = np.full(MAX_GOALS + 1, len(path) - 1, np.int32)
    bits = np.zeros(MAX_GOALS + 1, np.int32)
    gates[: len(order)], bits[: len(order)] = ends, 1 << np.asarray(order, np.int32)
    full = (1 << scene.n_goals) - 1
    zeros = np.zeros(b, np.int32)
    out = track_batch(scene_sdf(scene), robot.to_device(), np.repeat(state[None], b, 0), pad,
                      np.int32(len(path)), gates, bits, zeros, zeros, zeros, np.int32(full),
                      device_key(0), np.uint32(0), pad_goals(scene.goals), cfg,
                      steps, ahead, side, pursuit)
    names = ("states", "controls", "dt", "steps", "hits", "idx", "gate", "reached")
    return robot, dict(zip(names, jax.device_get(out)))


def test_a_rollout_follows_the_path_through_its_goals_in_order(empty):
    order = [1, 0, 2]
    pts = np.concatenate([empty.start[None, :2], empty.goals[:, :2]])
    path, ends = resample_legs([pts[[0, 2]], pts[[2, 1]], pts[[1, 3]]], 0.5)
    robot, out = _rollouts(empty, path, order, ends, steps=1024)
    full = (1 << empty.n_goals) - 1
    assert np.all(out["reached"] == full)
    for b in range(len(out["steps"])):
        k = int(out["steps"][b])
        first = [int(np.argmax((out["hits"][b, :k] >> g) & 1)) for g in order]
        assert first == sorted(first)  # goal 1, then 0, then 2
        xy = out["states"][b, : k + 1, :2]
        # it stays near the path: within a couple of metres of its nearest point
        d = np.linalg.norm(xy[:, None] - path[None], axis=-1).min(axis=1)
        assert d.max() < 3.0
        assert int(out["steps"][b]) < 1024  # it stopped once every goal was reached


@pytest.mark.slow
def test_a_rollout_stops_before_a_wall_with_a_valid_prefix(empty):
    wall = Box(np.array([25.0, 25.0]), np.array([8.0, 0.3]))  # across the start -> goal 0 line
    scene = dataclasses.replace(empty, obstacles=(wall,))
    pts = np.concatenate([scene.start[None, :2], scene.goals[:, :2]])
    path, ends = resample_legs([pts[[0, 1]]], 0.5)
    robot, out = _rollouts(scene, path, [0], ends)
    assert np.all(out["reached"] == 0)
    sdf = scene_sdf(scene)
    for b in range(len(out["steps"])):
        k = int(out["steps"][b])
        assert 0 < k < 512
        assert np.all(certified_valid(sdf, robot, out["states"][b, : k + 1]))
        assert out["states"][b, k, 1] > 25.0  # it stopped on the start's side of the wall


@pytest.mark.slow
def test_rollouts_turn_round_to_a_path_behind_them_the_way_they_are_told(empty):
    """The start faces +x and the path runs to -x: a rollout told +1 turns left (its
    heading grows), one told -1 turns right, and both come round to the path; the ones
    told 0 go the one way the PID picks, the same for all of them."""
    start = np.asarray(empty.start[:2], np.float64)
    path, ends = resample_legs([np.stack([start, start - [15.0, 0.0]])], 0.5)
    _, out = _rollouts(empty, path, [], ends, steps=250,
                         side=np.array([1.0, -1.0, 0.0, 0.0], np.float32))
    theta = out["states"][:, 1:, 2]
    k = 25  # after 2.5 s: turning (slowly: nearly on the spot), not yet round
    assert theta[0, k] > 0.3 and theta[1, k] < -0.3
    assert np.sign(theta[2, k]) == np.sign(theta[3, k]) != 0
    for b in range(4):  # all came round and drove down the path, heading -x
        x = out["states"][b, 1:, 0]
        assert x[-1] < start[0] - 10.0
        k = int(np.argmax(x < start[0] - 10.0))  # 10 m down (at its end it dithers)
        assert abs(np.cos(theta[b, k]) + 1.0) < 0.1, theta[b, k]


def test_search_solved_by_its_first_rollouts(empty):
    """On the empty scene the rollouts along the tour reach every goal: the search returns
    before its first iteration, with a solution the referee accepts."""
    robot = mg.make_robot("car")
    cfg = SearchConfig(track=4, track_ahead=3)
    res = grouped_search(empty, scene_sdf(empty), robot, TourLineGuide(empty),
                         robot.start_state(empty.start), seed=0, time_limit=60.0, cfg=cfg)
    assert res.solved and res.iterations == 0
    check = verify(empty, _solution(empty, robot, res), robot)
    assert check.ok, check.reason
    # without rollouts the same search needs iterations
    res0 = grouped_search(empty, scene_sdf(empty), robot, TourLineGuide(empty),
                          robot.start_state(empty.start), seed=0, time_limit=60.0,
                          cfg=SearchConfig())
    assert res0.solved and res0.iterations > 0


def test_rollouts_resume_after_a_wall_and_the_search_still_solves(example_scenes):
    """Straight legs run into the obstacles of random-4-000: the rollouts stop, the search
    goes on from the tree they left (and starts new ones at each new goal) and solves."""
    scene = example_scenes["random-4-000"]
    robot = mg.make_robot("car")
    cfg = SearchConfig(track=4, track_ahead=3)
    res = grouped_search(scene, scene_sdf(scene), robot, TourLineGuide(scene),
                         robot.start_state(scene.start), seed=0, time_limit=120.0, cfg=cfg)
    assert res.solved, res.reason
    check = verify(scene, _solution(scene, robot, res), robot)
    assert check.ok, check.reason
    again = grouped_search(scene, scene_sdf(scene), robot, TourLineGuide(scene),
                           robot.start_state(scene.start), seed=0, time_limit=120.0, cfg=cfg)
    assert again.node == res.node and again.tree.size == res.tree.size  # one seed, one run


def test_rollouts_retried_from_the_front(example_scenes, monkeypatch):
    """With `track_retry` the search also starts rollouts from its front (a node with the
    most goals, not in a goal) after that many iterations without a new goal: their path
    starts at the node's region, and the search still solves and verifies."""
    import mgmm_jax.planning.search as search

    scene = example_scenes["random-4-000"]
    robot = mg.make_robot("car")
    starts = []
    real = search._track

    def spy(s, node=0):
        starts.append(node)
        return real(s, node)

    monkeypatch.setattr(search, "_track", spy)
    guide = TourLineGuide(scene)
    cfg = SearchConfig(track=4, track_ahead=3, track_retry=2)
    res = grouped_search(scene, scene_sdf(scene), robot, guide, robot.start_state(scene.start),
                         seed=0, time_limit=120.0, cfg=cfg)
    assert res.solved, res.reason
    assert verify(scene, _solution(scene, robot, res), robot).ok
    xy = res.tree.states[np.asarray(starts[1:], np.int64), :2]
    in_goal = np.all(np.abs(xy[:, None] - scene.goals[None, :, :2]) <= scene.goals[None, :, 2:],
                     axis=-1).any(axis=1)
    assert len(starts) > 1 and not in_goal.all()  # some started away from every goal


def test_only_clear_retrieved_paths_lead_the_rollouts(empty):
    """`_clear_paths` keeps a path whose every point clears the car's half-width on the SDF
    grid, and drops one through a wall."""
    wall = Box(np.array([25.0, 25.0]), np.array([8.0, 0.3]))
    scene = dataclasses.replace(empty, obstacles=(wall,))
    robot, sdf = mg.make_robot("car"), scene_sdf(scene)
    through = np.array([[25.0, 42.5], [25.0, 7.5]])
    around = np.array([[25.0, 42.5], [38.0, 30.0], [38.0, 20.0], [25.0, 7.5]])
    kept = _clear_paths(sdf, robot, {(0, 1): through, (0, 2): around})
    assert list(kept) == [(0, 2)]


@pytest.mark.slow
@pytest.mark.parametrize("radius", [3.0, 6.0])
def test_pure_pursuit_rollouts_stay_on_a_curved_path(empty, radius):
    """Along a circle (a tight and a wide one), a rollout that steers by pure pursuit
    (`track_batch(pursuit=True)`: psi = atan(2 L sin(alpha) / d) toward the point `ahead`
    on the path) keeps its rear axle on the circle; the heading law (psi = alpha) steers
    too little and settles 0.2-0.3 m outside it, about the distance at which the rollouts
    of published scenes hit the obstacles beside their paths."""
    centre = np.array([25.0, 30.0])
    ang = np.linspace(np.pi / 2, np.pi / 2 - 1.8 * np.pi, 400)  # clockwise from the top
    arc = centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    path, _ = resample_legs([arc], 0.5)
    start = np.array([*arc[0], 0.0, 0.0, 0.0], np.float32)  # on the circle, tangent to it

    def off_circle(pursuit):
        _, out = _rollouts(empty, path, [], [], b=2, steps=200, start=start,
                           cfg=SteerConfig(jitter=0.0), pursuit=pursuit)
        xy = out["states"][0, 50:, :2]  # after 5 s, on its way round
        assert np.ptp(np.arctan2(*(xy - centre).T[::-1])) > 2.0  # it went round, not off
        return np.abs(np.linalg.norm(xy - centre, axis=1) - radius).max()

    assert off_circle(True) < 0.05
    assert off_circle(False) > 0.15
