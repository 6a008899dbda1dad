"""The MGMM planner: the memory-guided motion map, its stand-in paths, the planner through
`plan`, its refusals and the command line.

The memory is the memory tests' small random-4 memory (tests/memory_fixture.py: a few
training steps on 6 generated environments, seconds); the scenes it plans are generated
environments it did not see (seeds >= 100) and the packaged example random-4-000.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import EXAMPLES
from memory_fixture import small_memory

import mgmm_jax as mg
from mgmm_jax.memory import bundle
from mgmm_jax.memory.guide import (
    CELLS,
    MapConfig,
    MemoryGuide,
    motion_map,
    resolve_memory,
    scene_cell,
)
from mgmm_jax.planners import MgmmConfig
from mgmm_jax.planning.solution import verify
from mgmm_jax.world.families import make_family
from mgmm_jax.world.polyline import resample_with_heading
from mgmm_jax.world.scene import Box, Scene, scene_from_json
from mgmm_jax.world.sdf import certified_valid, scene_sdf

RANDOM4 = EXAMPLES / "random-4-000.json"


@pytest.fixture(scope="module")
def memory():
    return small_memory()[0]


@pytest.fixture(scope="module")
def held_out():
    """Three random-4 environments the memory did not see (it saw seeds 0-5)."""
    fam = make_family("random")
    return [fam.sample(2, 100 + i) for i in range(3)]


def _map(scene, memory, seed=0, cfg=None):
    cfg = cfg or MapConfig()
    pred = memory.predict(scene)
    robot = mg.make_robot("car")
    return motion_map(scene, scene_sdf(scene), robot, pred, np.random.default_rng(seed), cfg), pred


def test_scene_cell_recognises_the_goal_layout(held_out):
    assert scene_cell(mg.load_scene(RANDOM4)) == "random-4"
    assert all(scene_cell(s) == "random-4" for s in held_out)
    assert scene_cell(mg.load_scene(EXAMPLES / "maze-9-001.json")) == "maze-9"
    assert scene_cell(mg.load_scene(EXAMPLES / "storage-16-002.json")) == "storage-16"
    moved = dataclasses.replace(held_out[0], goals=held_out[0].goals + [0.5, 0.0, 0.0, 0.0])
    assert scene_cell(moved) is None


def test_motion_map_connects_every_pair(memory, held_out):
    """On scenes of the memory's cell the map connects the start to every goal and every
    goal to every other over checked edges: no stand-in path, finite costs everywhere."""
    for scene in [mg.load_scene(RANDOM4), *held_out]:
        mmap, pred = _map(scene, memory)
        assert mmap.cut == [] and mmap.stand_ins == []
        rm = mmap.roadmap
        assert np.all(np.isfinite(rm.dist[:, rm.goal_vertex]))
        assert np.all(np.isfinite(rm.dist[:, rm.start_vertex]))
        assert np.all(np.isfinite(mmap.costs)) and np.all(np.isfinite(mmap.start_costs))
        # the costs are the map's distances (>= the straight line), not the predictions
        pts = np.concatenate([scene.start[None, :2], scene.goals[:, :2]])
        line = np.linalg.norm(pts[1:, None] - pts[None, 1:], axis=-1)
        assert np.all(mmap.costs >= line - 1e-6)
        # the map's vertices lie near the retrieved paths, not all over the scene
        paths = np.concatenate([resample_with_heading(p, 0.1)[0]
                                for i in range(4) for j in range(4) if i != j
                                for p in pred.paths(i, j)[: MapConfig().paths]])
        d = np.linalg.norm(rm.xy[:, None] - paths[None], axis=-1).min(axis=1)
        assert np.all(d[: mmap.map_vertices] <= MapConfig().radius + 1e-6)
        assert 0 < mmap.map_vertices <= MapConfig().max_vertices


def _boxed_goal_scene(scene: Scene, goal: int) -> Scene:
    """`scene` with goal `goal` walled in (a closed square of walls 3 m around its centre)."""
    cx, cy = scene.goals[goal, :2]
    walls = [Box(np.array([cx, cy + 3.0]), np.array([3.3, 0.3])),
             Box(np.array([cx, cy - 3.0]), np.array([3.3, 0.3])),
             Box(np.array([cx + 3.0, cy]), np.array([0.3, 3.3])),
             Box(np.array([cx - 3.0, cy]), np.array([0.3, 3.3]))]
    return dataclasses.replace(scene, name=scene.name + "-boxed", obstacles=(*scene.obstacles, *walls))


def test_stand_in_path_where_the_map_is_cut(memory, held_out):
    """A goal walled in: the map cannot reach it, so each pair with that goal is cut, its
    retrieved top-1 path stands in (the map's path and the guide's waypoints then run along
    it), and its cost is the predicted distance."""
    scene = _boxed_goal_scene(held_out[0], 0)
    mmap, pred = _map(scene, memory)
    order = mmap.order
    want = {(0, 1)} | {(1, j) for j in (2, 3)}
    assert set(mmap.cut) == want
    assert len(mmap.stand_ins) == len(want)
    for (i, j), line in zip(mmap.cut, mmap.stand_ins):
        top = resample_with_heading(pred.paths(order[i], order[j])[0], 0.05)[0]
        # the stand-in is the retrieved path, resampled
        d = np.linalg.norm(line[:, None] - top[None], axis=-1).min(axis=1)
        assert d.max() < 0.05
    # cut pairs cost the predicted distance (both directions), the others the map's
    for i in range(4):
        for j in range(1, 4):
            if i == j:
                continue
            c = mmap.costs[i - 1, j - 1] if i else mmap.start_costs[j - 1]
            if 1 in (i, j):
                assert c == pytest.approx(pred.distances[order[i], order[j]])
            else:
                assert np.isfinite(c)
    # with the stand-ins the map reaches the walled goal over a stand-in path, and the
    # guide's first waypoint from the start lies on that path
    rm = mmap.roadmap
    path = rm.path(rm.start_vertex, 0)
    assert np.isfinite(rm.dist[0, rm.start_vertex]) and path[-1] == rm.goal_vertex[0]
    assert any(mmap.map_vertices <= v < rm.start_vertex for v in path.tolist())
    guide = MemoryGuide(mmap, lookahead=5.0)
    wp = guide.waypoint(rm.start_vertex, 0)
    assert np.linalg.norm(rm.xy[path] - wp, axis=1).min() < 1e-9
    np.testing.assert_allclose(guide.goal_distances(), mmap.costs)


class _StraightPaths:
    """A prediction whose only retrieved path of every pair is the straight segment."""

    def __init__(self, pred, scene):
        self._pred, self.memory, self.distances = pred, pred.memory, pred.distances
        self._pts = pred.memory.points

    def paths(self, a, b):
        return [np.stack([self._pts[a], self._pts[b]])]


def test_uniform_fill_connects_a_map_whose_retrieved_paths_are_blocked(memory, held_out):
    """A wall across the start -> goal 0 segment (with a way around it) and straight
    "retrieved" paths: the map around the paths alone is cut there; with the fill's uniform
    samples it connects every pair over checked edges, and no path stands in."""
    base = held_out[0]
    a, b = base.start[:2], base.goals[0, :2]
    mid, d = 0.5 * (a + b), np.abs(b - a)
    half = np.array([0.3, 6.0]) if d[0] >= d[1] else np.array([6.0, 0.3])
    scene = dataclasses.replace(base, name=base.name + "-wall",
                                obstacles=(*base.obstacles, Box(mid, half)))
    pred = _StraightPaths(memory.predict(scene), scene)
    robot, sdf = mg.make_robot("car"), scene_sdf(scene)
    cut = motion_map(scene, sdf, robot, pred, np.random.default_rng(0), MapConfig(fill=0))
    assert (0, 1) in cut.cut and cut.filled == 0
    mmap = motion_map(scene, sdf, robot, pred, np.random.default_rng(0), MapConfig())
    assert mmap.cut == [] and mmap.stand_ins == [] and mmap.filled == MapConfig().fill
    rm = mmap.roadmap
    assert np.all(np.isfinite(rm.dist[:, rm.goal_vertex]))
    assert np.all(np.isfinite(rm.dist[:, rm.start_vertex]))
    # the way to goal 0 goes around the wall: longer than the straight segment
    assert mmap.start_costs[0] > np.linalg.norm(b - a) + 1.0


def test_guide_hands_the_map_costs_to_the_tours(memory, held_out):
    """Without a cut, the map's cost table is what the guide hands the tours."""
    mmap, _ = _map(held_out[1], memory)
    guide = MemoryGuide(mmap)
    np.testing.assert_allclose(guide.goal_distances(), mmap.costs)
    np.testing.assert_allclose(guide.start_costs(mmap.roadmap.start_vertex), mmap.start_costs,
                               rtol=1e-9)


def test_mgmm_plans_verified_solutions(memory, held_out):
    robot = mg.make_robot("car")
    for scene in [mg.load_scene(RANDOM4), *held_out]:
        sol = mg.plan(scene, "car", "mgmm", seed=1, time_limit=120.0, memory=memory)
        assert sol.solved, (scene.name, sol.reason)
        assert sorted(sol.goal_order) == [0, 1, 2]
        assert verify(scene, sol, robot, exact_only=True).ok
        st = sol.stats
        for k in ("time_sdf", "time_memory", "time_map", "time_guide", "time_tours",
                  "time_search", "time_verify"):
            assert k in st, k
        assert "time_roadmap" not in st  # no roadmap: the motion map stands in its place
        assert st["memory_cell"] == "random-4" and st["map_cut"] == 0
        stages = ("time_load", "time_sdf", "time_memory_load", "time_memory", "time_map",
                  "time_guide", "time_tours", "time_search", "time_verify")
        assert sum(st[k] for k in stages) <= sol.runtime_s + 1e-6


@pytest.mark.slow
def test_snake_with_the_car_memory(memory, held_out):
    assert memory.robot == "car"
    scene = held_out[0]
    sol = mg.plan(scene, "snake", "mgmm", seed=0, time_limit=120.0, memory=memory)
    assert sol.solved, sol.reason
    assert verify(scene, sol, mg.make_robot("snake"), exact_only=True).ok


def test_same_seed_same_solution(memory, held_out):
    scene = held_out[2]
    a = mg.plan(scene, "car", "mgmm", seed=4, time_limit=120.0, memory=memory)
    b = mg.plan(scene, "car", "mgmm", seed=4, time_limit=120.0,
                config=MgmmConfig(memory=memory))
    assert a.solved and b.solved
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.controls, b.controls)
    assert a.goal_order == b.goal_order


def test_memory_as_a_bundle_path(memory, held_out, tmp_path):
    path = bundle.save_memory(memory, tmp_path / "r4.npz")
    sol = mg.plan(held_out[0], "car", "mgmm", seed=0, time_limit=120.0, memory=str(path))
    assert sol.solved and sol.stats["memory_cell"] == "random-4"


def test_no_memory_for_the_scene(memory, tmp_path, monkeypatch):
    # a scene whose goals are at no cell's points
    odd = scene_from_json({
        "format": "mgmm-scene/1", "name": "odd", "bounds": [0, 0, 30, 30], "obstacles": [],
        "goals": [{"center": [10, 20], "half_extent": [1, 1]},
                  {"center": [22, 22], "half_extent": [1, 1]}],
        "start": {"state": [5.0, 5.0, 0, 0, 0]}})
    with pytest.raises(mg.MgmmError, match="'odd'.*match the fixed points of no cell"):
        mg.plan(odd, "car", "mgmm")
    # an explicit memory of another cell
    with pytest.raises(mg.MgmmError, match="not a point of memory random-4"):
        mg.plan(odd, "car", "mgmm", memory=memory)
    # a cell with no shipped bundle: the message gives the command that makes it
    monkeypatch.setattr(bundle, "DATA_DIR", tmp_path)
    scene = mg.load_scene(RANDOM4)
    with pytest.raises(mg.MgmmError) as err:
        resolve_memory(scene)
    msg = str(err.value)
    assert "cell random-4" in msg and "python -m mgmm_jax.train --cell random-4" in msg
    with pytest.raises(mg.MgmmError, match="python -m mgmm_jax.train --cell random-4"):
        mg.plan(scene, "car", "mgmm")
    # a missing bundle path
    with pytest.raises(mg.MgmmError, match="no such file"):
        mg.plan(scene, "car", "mgmm", memory=tmp_path / "none.npz")
    # a memory for a planner that reads none
    with pytest.raises(mg.MgmmError, match="only the mgmm planner"):
        mg.plan(scene, "car", "dromos", memory=memory)


def test_cli_without_a_memory_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    from mgmm_jax.plan import main

    monkeypatch.setattr(bundle, "DATA_DIR", tmp_path)
    rc = main([str(RANDOM4), "--planner", "mgmm", "--all-cores"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("error:") and "python -m mgmm_jax.train --cell random-4" in err[0]
    rc = main([str(RANDOM4), "--planner", "mgmm", "--all-cores", "--memory",
               str(tmp_path / "none.npz")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no such file" in err[0], err


def test_cli_plans_with_a_memory_file(memory, tmp_path, capsys):
    from mgmm_jax.plan import main

    path = bundle.save_memory(memory, tmp_path / "random-4.npz")
    rc = main([str(RANDOM4), "--planner", "mgmm", "--all-cores", "--memory", str(path),
               "--time-limit", "120", "--out", str(tmp_path / "sol.json")])
    out = capsys.readouterr().out
    assert rc == 0 and "solved" in out and "memory=" in out and "map=" in out, out
    assert mg.load_solution(tmp_path / "sol.json").solved


# One example in the default run (the others: -m slow; each is a memory of its own cell).
@pytest.mark.parametrize("example", [
    e if e == "random-4-000" else pytest.param(e, marks=pytest.mark.slow)
    for e in sorted(p.stem for p in EXAMPLES.glob("*.json"))])
def test_shipped_memories_connect_the_example_scenes(example):
    """With the shipped bundles (when this checkout has them), the map connects every pair
    of every packaged example scene."""
    scene = mg.load_scene(EXAMPLES / f"{example}.json")
    cell = scene_cell(scene)
    if not (bundle.DATA_DIR / f"{cell}.npz").is_file():
        pytest.skip(f"no shipped memory {cell}.npz in this checkout")
    mem = resolve_memory(scene)
    mmap, _ = _map(scene, mem)
    assert mmap.cut == []
    assert np.all(np.isfinite(mmap.costs))


def test_bench_runs_mgmm_beside_dromos(memory, held_out, tmp_path):
    """`python -m mgmm_jax.bench --planners mgmm dromos --memory FILE`: one row per run, the
    memory and map stage columns filled for mgmm only; a scene of no cell is a refused row."""
    import csv

    from mgmm_jax import bench
    from mgmm_jax.world.scene import save_scene

    path = bundle.save_memory(memory, tmp_path / "random-4.npz")
    d = tmp_path / "scenes"
    d.mkdir()
    save_scene(held_out[0], d / "a.json")
    out = tmp_path / "r.csv"
    argv = ["--scenes", str(d), "--planners", "mgmm", "dromos", "--robots", "car", "--seeds",
            "0", "--time-limit", "120", "--workers", "1", "--no-pin", "--out", str(out),
            "--no-summary", "--memory", str(path)]
    assert bench.main(argv) == 0
    with open(out, newline="") as fh:
        rows = {r["planner"]: r for r in csv.DictReader(fh)}
    assert set(rows) == {"mgmm", "dromos"}
    assert rows["mgmm"]["solved"] == "1" and rows["dromos"]["solved"] == "1"
    assert float(rows["mgmm"]["time_memory"]) > 0 and float(rows["mgmm"]["time_map"]) > 0
    assert rows["dromos"]["time_memory"] == "" and rows["dromos"]["time_map"] == ""


def test_bench_refuses_a_scene_of_another_cell(memory, tmp_path):
    """A memory given for every scene refuses, as a row with the reason, a scene of another
    cell (the run does not crash)."""
    import csv

    from mgmm_jax import bench

    path = bundle.save_memory(memory, tmp_path / "random-4.npz")
    out = tmp_path / "r.csv"
    argv = ["--scenes", str(EXAMPLES / "maze-9-001.json"), "--planners", "mgmm", "--robots",
            "car", "--seeds", "0", "--time-limit", "30", "--workers", "1", "--no-pin",
            "--out", str(out), "--no-summary", "--memory", str(path)]
    assert bench.main(argv) == 0
    with open(out, newline="") as fh:
        (row,) = list(csv.DictReader(fh))
    assert row["reason"] == "refused" and "not a point of memory random-4" in row["error"]


def test_bench_reads_the_published_mgmm_results():
    """The bench's published_* columns for mgmm come from Results-MGMM (instance-named)."""
    import csv

    from conftest import SHARED as root

    from mgmm_jax.bench.tasks import PublishedResults

    path = root / "Results-MGMM" / "MgmmRandomForCar_2.csv"
    if not path.is_file():
        pytest.skip(f"published MGMM results not found at {path} (../shared is missing)")
    with open(path, newline="") as fh:
        line = next(r for r in csv.DictReader(fh) if r["instance"] == "7")
    got = PublishedResults(root).fields("mgmm", "car", "random", 2, 7)
    assert got["published_solved"] == int(float(line["solved"]))
    assert float(got["published_time"]) == pytest.approx(float(line["total_s"]))
    assert PublishedResults(root).fields("mgmm", "snake", "random", 2, 7) == {}


# One cell per goal count in the default run (each compiles its own retrieval); all 12: slow.
@pytest.mark.parametrize("cell", [c if c in ("random-4", "maze-9", "storage-16")
                                  else pytest.param(c, marks=pytest.mark.slow) for c in CELLS])
def test_every_shipped_memory_loads_and_predicts(cell):
    """Each shipped bundle loads from the package and predicts every pair of a generated
    scene of its cell (no ../shared needed)."""
    from mgmm_jax.memory.dataset import parse_cell

    if not (bundle.DATA_DIR / f"{cell}.npz").is_file():
        pytest.skip(f"no shipped memory {cell}.npz in this checkout")
    mem = mg.load_memory(cell)
    family, grid = parse_cell(cell)
    scene = make_family(family).sample(grid, 7)
    pred = mem.predict(scene)
    p = grid * grid
    assert mem.cell == cell and pred.distances.shape == (p, p)
    off = ~np.eye(p, dtype=bool)
    assert np.all(np.isfinite(pred.distances)) and np.all(pred.distances[off] > 0)
    assert all(pred.paths(a, b) for a, b in mem.pairs)


def test_overlapping_paths_are_sampled_once():
    """Above `dedupe_paths` paths the map tries positions around one path point per
    `dedupe` square: 300 copies of one path cost what one does; below it, every copy."""
    from mgmm_jax.memory.guide import _sample_around

    scene = mg.load_scene(RANDOM4)
    robot, sdf = mg.make_robot("car"), scene_sdf(scene)
    line = np.array([[5.0, 2.0], [45.0, 2.0]])
    cfg = MapConfig()
    _, one = _sample_around(sdf, robot, [line], np.random.default_rng(0), cfg)
    kept, many = _sample_around(sdf, robot, [line] * 300, np.random.default_rng(0), cfg)
    assert many == one and len(kept) > 0
    _, all_tried = _sample_around(sdf, robot, [line] * 300, np.random.default_rng(0),
                                  dataclasses.replace(cfg, dedupe=0.0))
    assert all_tried == 300 * one
    n = cfg.dedupe_paths
    _, few = _sample_around(sdf, robot, [line] * n, np.random.default_rng(0), cfg)
    assert few == n * one  # at or below dedupe_paths: no dedupe
    _, over = _sample_around(sdf, robot, [line] * (n + 1), np.random.default_rng(0), cfg)
    assert over == one


def test_map_samples_are_the_first_valid_tries_in_draw_order():
    """`_sample_around` checks the first keep + 1 tries of every point and the others only
    where too few of those passed: it keeps what checking every try would have kept (the
    first `keep` valid ones of each point, in draw order)."""
    from mgmm_jax.memory.guide import _sample_around, _tries

    scene = mg.load_scene(RANDOM4)
    robot, sdf = mg.make_robot("car"), scene_sdf(scene)
    cfg = MapConfig()
    paths = [np.array([[5.0, 5.0], [45.0, 45.0]]), np.array([[5.0, 45.0], [45.0, 8.0]])]
    kept, tried = _sample_around(sdf, robot, paths, np.random.default_rng(3), cfg)
    # the reference: the same draws, every try checked in one call
    s = _tries(robot, paths, np.random.default_rng(3), cfg)
    n, t = s.shape[:2]
    ok = certified_valid(sdf, robot, s.reshape(-1, robot.dx)).reshape(n, t)
    assert 0 < ok.sum() < ok.size  # the scene's obstacles refuse some tries
    ok = ok & (np.cumsum(ok, axis=1) <= cfg.keep)
    assert tried == n * t
    np.testing.assert_array_equal(kept, s[ok][:, :2])

