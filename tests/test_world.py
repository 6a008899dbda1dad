"""Scenes: io, every rejection of docs/formats.md, the published importer, SDF values,
conservativeness of the fast check against exact geometry."""

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

import mgmm_jax as mg
from mgmm_jax.robots import models
from mgmm_jax.world.published import (
    convert_folder,
    goal_points,
    load_published_instance,
)
from mgmm_jax.world.published import main as convert_main
from mgmm_jax.world.scene import scene_from_json
from mgmm_jax.world.sdf import BAND, build_sdf, grid_error, sdf_lookup


def base_scene_json():
    return {
        "format": "mgmm-scene/1",
        "name": "unit",
        "family": "any",
        "bounds": [0.0, 0.0, 20.0, 20.0],
        "obstacles": [
            {"polygon": [[2, 2], [4, 2], [4, 4], [2, 4]]},
            {"box": {"center": [10, 10], "half_extent": [1, 1], "angle": 0.0}},
            {"circle": {"center": [15, 5], "radius": 1.0}},
        ],
        "goals": [{"center": [17, 17], "half_extent": [1, 1]}],
        "start": {"state": [6, 6, 0, 0, 0]},
    }


def test_roundtrip(tmp_path):
    scene = scene_from_json(base_scene_json())
    mg.save_scene(scene, tmp_path / "s.json")
    again = mg.load_scene(tmp_path / "s.json")
    assert again.to_json() == scene.to_json()
    assert len(again.polygons) == 2 and again.circles.shape == (1, 3)


def _mut(path, value):
    data = base_scene_json()
    node = data
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return data


REJECTIONS = [
    ("unknown format", ("format",), "mgmm-scene/2", "format"),
    ("missing field", ("goals",), KeyError, "goals: missing field"),
    ("missing start", ("start",), KeyError, "start: missing field"),
    ("non-finite", ("bounds",), [0, 0, float("nan"), 20], "bounds: non-finite"),
    ("few points", ("obstacles", 0, "polygon"), [[1, 1], [2, 2]], "at least 3"),
    ("self-intersecting", ("obstacles", 0, "polygon"), [[0, 0], [2, 2], [2, 0], [0, 2]],
     "intersects itself"),
    ("goal outside", ("goals", 0, "center"), [19.5, 17], "goals[0]: region"),
    ("start outside", ("start", "state"), [25, 6, 0, 0, 0], "outside the bounds"),
    ("start in obstacle", ("start", "state"), [3, 3, 0, 0, 0], "inside an obstacle"),
    ("goal covered", ("goals", 0, "center"), [10, 10], "entirely covered"),
    ("wrong state length", ("start", "state"), [6, 6, 0], "start.state: has 3 entries"),
    ("unknown obstacle", ("obstacles", 1), {"blob": {}},
     "obstacles[1]: unknown key 'blob' (known: polygon, box, circle)"),
    ("bad radius", ("obstacles", 2, "circle", "radius"), -1, "must be positive"),
]


@pytest.mark.parametrize("what,path,value,message", REJECTIONS, ids=[r[0] for r in REJECTIONS])
def test_every_rejection_names_file_and_field(tmp_path, what, path, value, message):
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(_mut(path, value)))
    with pytest.raises(mg.SceneError) as info:
        mg.load_scene(f)
    assert str(f) in str(info.value) and message in str(info.value)
    assert isinstance(info.value, ValueError) and isinstance(info.value, mg.MgmmError)


def test_unreadable_and_invalid_json(tmp_path):
    with pytest.raises(mg.SceneError, match="cannot read"):
        mg.load_scene(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(mg.SceneError, match="invalid JSON at line 1"):
        mg.load_scene(tmp_path / "x.json")


def test_save_is_atomic(tmp_path, monkeypatch):
    scene = scene_from_json(base_scene_json())
    target = tmp_path / "s.json"
    mg.save_scene(scene, target)
    before = target.read_text()

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    # The new text is written to the temporary file; the failure comes before the rename.
    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError):
        mg.save_scene(dataclasses.replace(scene, name="other"), target)
    assert target.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["s.json"]


def test_importer_on_real_published_files(published_root):
    scene = load_published_instance(published_root, "maze", 3, 1)
    assert scene.name == "maze-9-001" and scene.family == "maze"
    assert scene.n_goals == 8 and scene.goals[:, 2:].tolist() == [[1.0, 1.0]] * 8
    first = (published_root / "Obstacles" / "Maze_3" / "1.txt").read_text().split()
    assert len(scene.obstacles) == int(first[0])
    pts = goal_points(published_root, "maze", 3)
    centres = {tuple(c) for c in scene.goals[:, :2]} | {tuple(scene.start[:2])}
    assert centres == {tuple(p) for p in pts}
    np.testing.assert_array_equal(scene.start[2:], [0, 0, 0])
    # storage polygons repeat a vertex; the importer drops it rather than failing
    storage = load_published_instance(published_root, "storage", 4, 2)
    assert storage.n_goals == 15


def test_convert_command(published_root, tmp_path, capsys):
    n = len(list(Path(published_root).glob("Instances/*/*.txt")))
    assert n >= 6
    assert convert_main([str(published_root), str(tmp_path / "out")]) == 0
    files = sorted((tmp_path / "out").rglob("*.json"))
    assert len(files) == n and f"wrote {n} scenes" in capsys.readouterr().out
    for f in files:
        mg.load_scene(f)  # every converted file passes the loader's validation
    assert convert_main([str(tmp_path), str(tmp_path / "o2")]) == 2


def test_convert_module_runs_without_warnings(published_root, tmp_path):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-m", "mgmm_jax.convert",
                          str(published_root), str(tmp_path / "out")],
                         capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    n = len(list(Path(published_root).glob("Instances/*/*.txt")))
    assert f"wrote {n} scenes" in out.stdout and "RuntimeWarning" not in out.stderr


@pytest.mark.slow
def test_convert_full_published_folder(shared_root, tmp_path):
    written = convert_folder(shared_root, tmp_path, families=["storage"], grids=[4])
    assert len(written) == 200


def test_published_bad_file(tmp_path):
    (tmp_path / "o.txt").write_text("2\n3\n0 0 1 0 1 1\n")
    (tmp_path / "i.txt").write_text("CurrentState [ 1 1 ]\nNrGoals 0\n")
    with pytest.raises(mg.SceneError, match="polygon 1"):
        mg.load_published(tmp_path / "o.txt", tmp_path / "i.txt")


# --------------------------------------------------------------------------- SDF


def box_scene():
    data = base_scene_json()
    data["obstacles"] = [{"box": {"center": [10, 10], "half_extent": [1, 1]}}]
    return scene_from_json(data)


def test_sdf_values_at_hand_computed_nodes():
    scene = box_scene()
    sdf = build_sdf(scene, cell=0.05)
    vals = np.asarray(sdf.values)
    origin = np.asarray(sdf.origin, dtype=np.float64)

    def node(x, y):
        i, j = np.round((np.array([x, y]) - origin) / 0.05).astype(int)
        return vals[j, i]

    assert node(11.5, 10.0) == pytest.approx(0.5, abs=1e-5)  # right of the box
    assert node(10.0, 8.7) == pytest.approx(0.3, abs=1e-5)  # below
    assert node(11.3, 11.4) == pytest.approx(math.hypot(0.3, 0.4), abs=1e-5)  # off a corner
    assert node(10.0, 10.8) == pytest.approx(-0.2, abs=1e-5)  # inside, 0.2 from the top
    assert node(10.0, 10.0) == pytest.approx(-BAND)  # deep inside: clamped
    assert node(3.0, 3.0) == pytest.approx(BAND)  # far away: clamped
    # interpolation between nodes stays within the stated error of the true distance
    rng = np.random.default_rng(0)
    p = rng.uniform(8.0, 12.0, (2000, 2)).astype(np.float32)
    d_true = np.hypot(np.maximum(np.abs(p[:, 0] - 10) - 1, 0), np.maximum(np.abs(p[:, 1] - 10) - 1, 0))
    got = np.asarray(sdf_lookup(sdf, p))
    out = d_true > 0
    assert np.all(got[out] - np.minimum(d_true[out], BAND) <= grid_error(0.05))
    # The host (numpy) lookup is the same interpolation.
    import jax

    host = jax.tree_util.tree_map(np.asarray, sdf)
    np.testing.assert_allclose(sdf_lookup(host, p, xp=np), got, rtol=0, atol=1e-5)


def test_sdf_sign_is_the_host_scanline_on_the_example_scenes(example_scenes):
    """The device-side sign (crossings scattered and summed along the rows) is the host
    scanline's inside test at every node off the boundary, overlapping obstacles included."""
    from mgmm_jax.world.sdf import _inside_polygons, grid_geometry

    for scene in example_scenes.values():
        vals = np.asarray(build_sdf(scene, cell=0.05).values)
        origin, shape = grid_geometry(scene.bounds, 0.05)
        inside = _inside_polygons(scene, origin, 0.05, shape)
        off = np.abs(vals) > 1e-6
        np.testing.assert_array_equal(vals[off] < 0, inside[off], err_msg=scene.name)
        assert inside.any() and not inside.all()


def test_empty_scene_sdf():
    data = base_scene_json()
    data["obstacles"] = []
    sdf = build_sdf(scene_from_json(data))
    np.testing.assert_allclose(np.asarray(sdf.values), BAND, rtol=1e-6)


def random_states(robot, scene, n, rng):
    return models.random_states(robot, scene.bounds, n, rng)


@pytest.mark.parametrize("robot_name", mg.ROBOT_NAMES)
def test_fast_check_is_conservative_on_published(example_scenes, robot_name):
    robot = mg.make_robot(robot_name)
    rng = np.random.default_rng(7)
    rates = []
    for scene in example_scenes.values():
        s = random_states(robot, scene, 3000, rng)
        fast = mg.is_valid(scene, robot, s)
        exact = mg.is_valid_exact(scene, robot, s)
        assert not np.any(fast & ~exact), "the fast check called a colliding state valid"
        rates.append(np.sum(~fast & exact) / max(exact.sum(), 1))
    # at most 5 % of truly free states are refused
    assert max(rates) <= 0.05, rates


def test_exact_check_known_cases():
    scene = box_scene()
    car = mg.make_robot("car")
    free = [5.0, 5.0, 0, 0, 0]
    touching = [7.0, 10.0, 0, 0, 0]  # front bumper at x = 8.6 < 9: free
    hit = [7.5, 10.0, 0, 0, 0]  # front bumper at 9.1 > 9: overlaps the box
    inside_wall = [0.2, 5.0, 0, 0, 0]  # rear bumper outside the bounds
    too_fast = [5.0, 5.0, 0, 0, 2.3]
    got = mg.is_valid_exact(scene, car, np.array([free, touching, hit, inside_wall, too_fast]))
    assert got.tolist() == [True, True, False, False, False]
    snake = mg.make_robot("snake")
    folded = [5.0, 5.0, 0.0, 0, 0, math.pi, math.pi, 0.0]  # body 2 folds back onto body 0
    straight = [5.0, 5.0, 0.0, 0, 0, 0.0, 0.0, 0.0]
    assert mg.is_valid_exact(scene, snake, np.array([folded, straight])).tolist() == [False, True]
    assert mg.is_valid(scene, snake, np.array([folded, straight])).tolist() == [False, True]


@pytest.mark.parametrize("family", ["random", "curve", "maze", "storage"])
def test_fast_check_is_conservative_on_generated_families(family):
    scene = mg.make_family(family).sample(3, 11)
    rng = np.random.default_rng(8)
    for name in mg.ROBOT_NAMES:
        robot = mg.make_robot(name)
        s = random_states(robot, scene, 2000, rng)
        fast = mg.is_valid(scene, robot, s)
        exact = mg.is_valid_exact(scene, robot, s)
        assert not np.any(fast & ~exact)
        assert np.sum(~fast & exact) <= 0.05 * exact.sum()


def _segments_meet(p, p2, q, q2) -> bool:
    """Exact (integer) test whether closed segments p-p2 and q-q2 share a point."""
    def orient(a, b, c):
        return int(np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])))

    def on(a, b, c):  # c on segment a-b, given collinear
        return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])

    o1, o2, o3, o4 = orient(p, p2, q), orient(p, p2, q2), orient(q, q2, p), orient(q, q2, p2)
    if o1 != o2 and o3 != o4 and 0 not in (o1, o2, o3, o4):
        return True
    return ((o1 == 0 and on(p, p2, q)) or (o2 == 0 and on(p, p2, q2))
            or (o3 == 0 and on(q, q2, p)) or (o4 == 0 and on(q, q2, p2)))


def test_polygons_self_intersect_against_brute_force():
    """The sweep over all polygons at once agrees with every pair of non-adjacent edges
    tested one by one, on integer polygons full of touching and collinear edges."""
    from mgmm_jax.world.scene import (
        dedupe_vertices,
        polygon_self_intersects,
        polygons_self_intersect,
    )

    rng = np.random.default_rng(3)
    polys = [p for p in (dedupe_vertices(rng.integers(0, 5, (n, 2)).astype(float))
                         for n in (4, 5, 6, 7, 9) for _ in range(120)) if len(p) >= 3]
    want = []
    for p in polys:
        n = len(p)
        want.append(any(_segments_meet(p[i], p[(i + 1) % n], p[j], p[(j + 1) % n])
                        for i in range(n) for j in range(i + 2, n) if not (i == 0 and j == n - 1)))
    got = polygons_self_intersect(polys)
    assert 0.2 < np.mean(want) < 0.9  # both kinds are well represented
    assert got.tolist() == want
    assert [polygon_self_intersects(p) for p in polys[:50]] == want[:50]


def test_points_in_obstacles_few_points_path_matches_per_polygon_path():
    """<= 64 points go through one pass over every edge; more through the per-polygon loop:
    the same answers, including points on vertices and edges."""
    from mgmm_jax.world.scene import points_in_obstacles

    rng = np.random.default_rng(4)
    for scene in (mg.make_family(f).sample(3, 11) for f in ("random", "curve", "maze", "storage")):
        verts = np.concatenate(scene.polygons)
        pts = np.concatenate([rng.uniform(0, 50, (150, 2)), verts[rng.integers(0, len(verts), 40)],
                              (verts[:10] + verts[1:11]) / 2])
        many = points_in_obstacles(pts, scene)  # the loop
        few = np.concatenate([points_in_obstacles(pts[k:k + 50], scene)
                              for k in range(0, len(pts), 50)])
        assert many.any() and not many.all()
        assert few.tolist() == many.tolist()
