"""Tests of mgmm_jax.viz: PNGs are written atomically, valid, sized and show the scene; big
trees are thinned; layers, legend and tour paths."""

from __future__ import annotations

import subprocess
import sys
import threading
import types

import matplotlib.figure
import matplotlib.image as mpimg
import numpy as np
import pytest

from mgmm_jax import viz
from mgmm_jax.errors import MgmmError
from mgmm_jax.robots.models import make_robot
from mgmm_jax.world.scene import Box, Circle, Polygon, Scene


def _scene() -> Scene:
    """20 x 20 m: a big box on the right half, a triangle and a disc; free corner lower left."""
    return Scene(
        name="viz-test",
        bounds=np.array([0.0, 0.0, 20.0, 20.0]),
        obstacles=(
            Box(np.array([15.0, 10.0]), np.array([3.0, 6.0]), 0.0),
            Polygon(np.array([[2.0, 14.0], [7.0, 14.0], [4.5, 18.0]])),
            Circle(np.array([9.0, 4.0]), 1.5),
        ),
        goals=np.array([[3.0, 10.0, 1.0, 1.0], [10.0, 17.0, 1.0, 1.0], [18.0, 2.0, 1.0, 1.0]]),
        start=np.array([3.0, 3.0, 0.3, 0.0, 0.0]),
        family=None,
    )


def _layers(robot):
    rng = np.random.default_rng(0)
    n = 500
    tree_states = np.zeros((n, robot.dx))
    tree_states[:, :2] = rng.uniform(0.5, 19.5, (n, 2))
    parent = np.concatenate([[-1], rng.integers(0, np.arange(1, n))])
    verts = rng.uniform(0.5, 19.5, (40, 2))
    edges = rng.integers(0, 40, (60, 2))
    t = np.linspace(0.0, 1.0, 60)
    traj = np.zeros((60, robot.dx))
    traj[:, 0] = 3.0 + 7.0 * t
    traj[:, 1] = 3.0 + 7.0 * t
    traj[:, 2] = np.pi / 4
    traj[:, 5:] = np.pi / 4
    solution = types.SimpleNamespace(states=traj, goal_reached_at=[30, 59])
    tour = np.array([[3.0, 3.0], [3.0, 10.0], [10.0, 17.0], [18.0, 2.0]])
    return {"tree": (tree_states, parent), "roadmap": (verts, edges), "trajectory": solution,
                "tour": tour}


def _pixel(fig_ax, x, y, height):
    """PNG (row, col) of scene point (x, y) for a figure laid out like `render`'s."""
    fig, ax = fig_ax
    fig.canvas.draw()
    px, py = ax.transData.transform((x, y))
    return round(height - py), round(px)


@pytest.mark.parametrize("robot_name", ["car", "snake"])
def test_render_every_layer(tmp_path, robot_name):
    scene, robot = _scene(), make_robot(robot_name)
    out = viz.render(tmp_path / "sub" / "all.png", scene, robot, dpi=50, **_layers(robot))
    assert out == tmp_path / "sub" / "all.png" and out.is_file()
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(out)
    assert img.shape[:2] == (400, 400)
    gray = img[..., :3].mean(axis=2)
    assert gray.var() > 0
    fig_ax = viz.make_figure(scene, dpi=50)
    r_obs, c_obs = _pixel(fig_ax, 16.5, 13.5, 400)  # inside the box, off the layers
    r_free, c_free = _pixel(fig_ax, 1.0, 18.5, 400)  # free, top-left corner
    assert gray[r_obs, c_obs] < 0.5 < gray[r_free, c_free]
    assert list(tmp_path.glob("sub/.*.tmp")) == []
    assert out.stat().st_mode & 0o777 == 0o644


def test_render_scene_only_and_defaults(tmp_path):
    scene = _scene()
    out = viz.render(tmp_path / "plain.png", scene)
    img = mpimg.imread(out)
    side = round(viz.DEFAULT_SIZE_IN * viz.DEFAULT_DPI)
    assert img.shape[:2] == (side, side)
    fig_ax = viz.make_figure(scene)
    r, c = _pixel(fig_ax, 15.0, 10.0, side)
    assert img[r, c, :3].mean() < 0.5
    # Goal 0 is green: more green than red or blue at its centre (outside the number).
    r, c = _pixel(fig_ax, 3.0, 9.3, side)
    red, green, blue = img[r, c, :3]
    assert green > red and green > blue


def test_render_overwrites_and_accepts_arrays_and_dicts(tmp_path):
    scene, robot = _scene(), make_robot("car")
    path = tmp_path / "x.png"
    path.write_bytes(b"old")
    traj = np.column_stack([np.linspace(3, 10, 20), np.linspace(3, 10, 20), np.zeros((20, 3))])
    viz.render(path, scene, robot, trajectory=traj, dpi=30, title="custom")
    assert mpimg.imread(path).shape[:2] == (240, 240)
    viz.render(path, scene, robot, trajectory={"states": traj.tolist(), "goal_reached_at": [5]},
               roadmap=(traj[:, :2], None), dpi=30)
    viz.render(path, scene, robot, trajectory={"states": [], "goal_reached_at": []}, dpi=30)
    assert mpimg.imread(path).shape[:2] == (240, 240)


def test_failed_render_leaves_no_temp_file(tmp_path, monkeypatch):
    scene = _scene()
    # The target is an existing folder: the final os.replace fails after the temp file exists.
    target = tmp_path / "taken"
    target.mkdir()
    (target / "keep").write_text("x")
    with pytest.raises(OSError):
        viz.render(target, scene, dpi=20)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]

    # Drawing into the temp file fails.
    def boom(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        viz.render(tmp_path / "a.png", scene, dpi=20)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]
    monkeypatch.undo()

    # Unwritable location: the parent "folder" is a file.
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OSError):
        viz.render(blocker / "a.png", scene, dpi=20)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "taken"]


def test_tree_with_many_nodes_and_roots(tmp_path):
    scene = _scene()
    n = 100_000
    rng = np.random.default_rng(1)
    states = rng.uniform(0, 20, (n, 5))
    parent = np.concatenate([[-1, 1], rng.integers(0, np.arange(2, n))])  # node 1: own parent
    out = viz.render(tmp_path / "tree.png", scene, tree=(states, parent), dpi=30)
    assert mpimg.imread(out).shape[:2] == (240, 240)
    with pytest.raises(ValueError, match="parents"):
        viz.render(tmp_path / "bad.png", scene, tree=(states, parent[:-1]), dpi=30)
    assert not (tmp_path / "bad.png").exists()


def test_render_in_threads(tmp_path):
    scene, robot = _scene(), make_robot("snake")
    errors = []

    def work(k):
        try:
            viz.render(tmp_path / f"t{k}.png", scene, robot, dpi=30, **_layers(robot))
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    for k in range(4):
        assert mpimg.imread(tmp_path / f"t{k}.png").shape[:2] == (240, 240)


# --------------------------------------------------------------------------- thinning


def test_thin_segments_merges_subpixel_chains_and_repeats():
    # A straight chain of 1000 steps of 0.01 m (a tenth of a pixel) over 10 m: it crosses 100
    # pixels, so 100 pixel-to-pixel segments remain (none is lost, none is sub-pixel).
    x = 0.005 + np.arange(1001) * 0.01
    pts = np.column_stack([x, np.full_like(x, 0.05)])
    segs = np.stack([pts[:-1], pts[1:]], axis=1)
    out = viz.thin_segments(segs, pixel=0.1)
    assert len(out) == 100
    np.testing.assert_allclose(out[[0, -1]].reshape(-1, 2)[[0, -1], 0], [0.05, 10.05])
    np.testing.assert_allclose(out[:, 0, 1], 0.05)
    assert np.all(np.abs(out[:, 1, 0] - out[:, 0, 0]) > 0.09)
    # Repeats, either direction, are one segment; a segment inside one pixel is dropped.
    seg = np.array([[[0.05, 0.05], [0.95, 0.05]]])
    twice = np.concatenate([seg, seg[:, ::-1], [[[0.31, 0.31], [0.32, 0.33]]]])
    assert len(viz.thin_segments(twice, pixel=0.1)) == 1
    assert viz.thin_segments(np.zeros((0, 2, 2)), pixel=0.1).shape == (0, 2, 2)


def test_thin_segments_is_bounded_and_deterministic():
    rng = np.random.default_rng(3)
    segs = rng.uniform(0, 50, (50_000, 2, 2))
    out = viz.thin_segments(segs, pixel=0.05, max_segments=1000)
    assert 0 < len(out) <= 1000
    np.testing.assert_array_equal(out, viz.thin_segments(segs, pixel=0.05, max_segments=1000))
    # Snapped to pixel centres: within half a pixel (each axis) of an input endpoint.
    ends = segs.reshape(-1, 2)
    d = np.abs(out[:5].reshape(-1, 1, 2) - ends[None]).max(axis=2).min(axis=1)
    assert np.all(d <= 0.025 + 1e-12)


def test_join_segments_makes_polylines():
    segs = np.array([[[0, 0], [1, 0]], [[1, 0], [1, 1]], [[5, 5], [6, 5]]], dtype=float)
    lines = viz.join_segments(segs)
    assert [len(line) for line in lines] == [3, 2]
    np.testing.assert_array_equal(lines[0], [[0, 0], [1, 0], [1, 1]])


def _big_tree(n=600_000, k=40, seed=0):
    """A synthetic DROMOS-like tree: chains of k short steps from random earlier nodes."""
    rng = np.random.default_rng(seed)
    chains = n // k
    parent = np.empty(n, dtype=np.int64)
    parent[0] = -1
    ids = np.arange(1, n).reshape(-1)
    first = ids[(ids - 1) % k == 0]
    parent[1:] = ids - 1
    parent[first] = (rng.random(len(first)) * first).astype(np.int64)
    heads = rng.uniform(0, 2 * np.pi, chains + 1)[(np.arange(n) - 1) // k + 1]
    heads += np.cumsum(rng.normal(0, 0.15, n))
    starts = rng.uniform(1, 19, (chains + 1, 2))[(np.arange(n) - 1) // k + 1]
    steps = 0.3 * np.column_stack([np.cos(heads), np.sin(heads)])
    within = (np.arange(n) - 1) % k
    xy = starts + steps * within[:, None]
    states = np.zeros((n, 5), dtype=np.float32)
    states[:, :2] = np.clip(xy, 0, 20)
    return states, parent


def test_600k_node_tree_is_drawn_thinned(tmp_path):
    """The 600k-node case: one LineCollection, at most DEFAULT_MAX_SEGMENTS segments
    (timing lives in the report, not in this test)."""
    scene = _scene()
    states, parent = _big_tree()
    fig, counts = viz.figure(scene, tree=(states, parent), size_in=10, dpi=100)
    assert 0 < counts["tree"] <= viz.DEFAULT_MAX_SEGMENTS
    ax = fig.axes[0]
    from matplotlib.collections import LineCollection

    trees = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert len(trees) == 1
    n_seg = sum(len(p.vertices) - 1 for p in trees[0].get_paths())
    assert n_seg == counts["tree"]
    out = viz.render(tmp_path / "big.png", scene, tree=(states, parent), dpi=40,
                     max_segments=5000)
    assert mpimg.imread(out).shape[:2] == (320, 320)


# --------------------------------------------------------------------------- layers, legend, tour


def _legend_texts(fig):
    return [t.get_text() for t in fig.axes[0].get_legend().get_texts()]


def test_layers_pick_what_is_drawn_and_the_legend_says_so():
    scene, robot = _scene(), make_robot("car")
    everything = _layers(robot)
    fig, counts = viz.figure(scene, robot, **everything)
    texts = _legend_texts(fig)
    assert counts["tree"] > 0 and counts["roadmap"] > 0
    for word in ("obstacle", "goal", "start", "search tree", "roadmap", "tour", "trajectory"):
        assert any(word in t for t in texts), (word, texts)
    fig, counts = viz.figure(scene, robot, layers="trajectory, tour", **everything)
    texts = _legend_texts(fig)
    assert counts == {"tree": 0, "roadmap": 0}
    assert "search tree" not in texts and "roadmap" not in texts
    assert any("trajectory" in t for t in texts)
    fig, _ = viz.figure(scene, robot, layers=["tree"], legend=False, **everything)
    assert fig.axes[0].get_legend() is None
    assert viz.parse_layers(None) == viz.LAYERS
    assert viz.parse_layers("trajectory,tree") == ("tree", "trajectory")
    with pytest.raises(MgmmError, match="unknown layer 'trees'.*tree, roadmap, tour"):
        viz.parse_layers("trees")


def test_tour_follows_the_roadmap_paths():
    scene = _scene()
    # A roadmap whose path from the start (vertex 0) to goal 0 (vertex 3) bends via 1 and 2.
    xy = np.array([[3.0, 3.0], [1.0, 6.0], [1.0, 10.0], [3.0, 10.0], [10.0, 17.0],
                   [18.0, 2.0]])
    rm = types.SimpleNamespace(
        xy=xy, start_vertex=0, goal_vertex=np.array([3, 4, 5]),
        path=lambda v, g: {(0, 0): [0, 1, 2, 3], (3, 2): [3, 5], (5, 1): [5, 4]}[(v, g)])
    legs = viz.tour_paths(rm, [0, 2, 1], scene)
    assert [len(leg) for leg in legs] == [4, 2, 2]
    np.testing.assert_array_equal(legs[0], xy[[0, 1, 2, 3]])
    straight = viz.tour_paths(None, [1], scene)
    np.testing.assert_array_equal(straight[0], [[3.0, 3.0], [10.0, 17.0]])
    assert viz.tour_paths(rm, [], scene) == []
    _, ax = viz.make_figure(scene)
    viz.draw_tour(ax, legs)
    drawn = [line for line in ax.get_lines() if line.get_linestyle() == "--"]
    assert [len(line.get_xdata()) for line in drawn] == [4, 2, 2]


def test_render_takes_the_planner_debug_objects(tmp_path):
    from mgmm_jax.planning.tree import MotionTree

    scene, robot = _scene(), make_robot("car")
    tree = MotionTree(np.array([3.0, 3.0, 0, 0, 0]))
    chain = np.linspace([3.0, 3.0, 0, 0, 0], [9.0, 3.0, 0, 0, 0], 11)[None]
    tree.add_chains(np.array([0]), chain, np.zeros((1, 10, 2)), np.full((1, 10), 0.2),
                    np.array([10]), np.zeros((1, 10), dtype=np.int64))
    rm = types.SimpleNamespace(xy=np.array([[3.0, 3.0], [9.0, 3.0]]), edges=np.array([[0, 1]]))
    _, counts = viz.figure(scene, robot, tree=tree, roadmap=rm)
    assert counts["tree"] > 0 and counts["roadmap"] == 1


def test_matplotlib_is_imported_lazily():
    code = "import sys, mgmm_jax.viz; print('matplotlib' in sys.modules)"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "False"


def test_plan_cli_refuses_an_unknown_layer():
    # In a subprocess: importing the module mgmm_jax.plan here would rebind the package
    # attribute `mgmm_jax.plan` (the function) to the module for every later test.
    run = subprocess.run([sys.executable, "-m", "mgmm_jax.plan", "--layers", "tree,shelves",
                          "--png", "x.png", "--all-cores"],
                         capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 2, run.stderr
    assert run.stderr.count("\n") == 1 and "--layers: unknown layer 'shelves'" in run.stderr
