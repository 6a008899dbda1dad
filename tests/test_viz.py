"""Tests of mgmm_jax.viz: PNGs are written atomically, valid, sized and show the scene."""

from __future__ import annotations

import threading
import types

import matplotlib.image as mpimg
import numpy as np
import pytest

from mgmm_jax import viz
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
    return dict(tree=(tree_states, parent), roadmap=(verts, edges), trajectory=solution,
                tour=tour)


def _pixel(fig_ax, x, y, height):
    """PNG (row, col) of scene point (x, y) for a figure laid out like `render`'s."""
    fig, ax = fig_ax
    fig.canvas.draw()
    px, py = ax.transData.transform((x, y))
    return int(round(height - py)), int(round(px))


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

    monkeypatch.setattr(viz.Figure, "savefig", boom)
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
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    for k in range(4):
        assert mpimg.imread(tmp_path / f"t{k}.png").shape[:2] == (240, 240)
