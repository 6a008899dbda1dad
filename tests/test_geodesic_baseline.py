"""experiments/geodesic_baseline.py: the grid-geodesic distance baseline is a shortest path
around obstacles, within the 8-connected grid's known overestimate of the Euclidean one."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from mgmm_jax.world.scene import Box, Scene

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def geo():
    spec = importlib.util.spec_from_file_location(
        "geodesic_baseline", ROOT / "experiments" / "geodesic_baseline.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _scene(obstacles) -> Scene:
    return Scene(name="geo", bounds=np.array([0.0, 0.0, 50.0, 50.0]), obstacles=tuple(obstacles),
                 goals=np.array([[40.0, 25.0, 1.0, 1.0]]), start=np.array([10.0, 25, 0, 0, 0]))


def test_open_field_is_the_straight_line_up_to_the_grid(geo):
    pts = np.array([[10.0, 25.0], [40.0, 25.0], [30.0, 40.0]])
    d = geo.geodesic_distances(_scene([]), pts, 0.45)
    np.testing.assert_allclose(d, d.T)
    assert np.all(np.diag(d) == 0)
    euclid = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    off = ~np.eye(3, dtype=bool)
    # 8-connected paths are at most 1/cos(22.5 deg) = 1.082x the straight line (+ a node).
    assert np.all(d[off] >= euclid[off] - 0.15)
    assert np.all(d[off] <= 1.083 * euclid[off] + 0.3)
    assert d[0, 1] == pytest.approx(30.0, abs=0.15)  # along a grid axis: exact


def test_a_wall_is_walked_around_and_a_closed_one_is_unreachable(geo):
    pts = np.array([[10.0, 25.0], [40.0, 25.0]])
    wall = Box(np.array([25.0, 25.0]), np.array([0.5, 10.0]))  # x 24.5-25.5, y 15-35
    d = geo.geodesic_distances(_scene([wall]), pts, 0.45)[0, 1]
    around = 2 * np.hypot(15.0, 10.45)  # via a corner of the wall, clearance 0.45
    assert around - 0.5 <= d <= 1.083 * around + 0.5
    closed = Box(np.array([25.0, 25.0]), np.array([0.5, 30.0]))  # wall to wall
    assert geo.geodesic_distances(_scene([closed]), pts, 0.45)[0, 1] == 1e3
    # A clearance the clamped SDF never reaches: no free node, every pair unreachable.
    far = geo.geodesic_distances(_scene([wall]), pts, 5.0)
    assert far[0, 1] == 1e3 and far[0, 0] == 0


def test_the_script_scores_shards_and_refuses_missing_ones(geo, tmp_path, capsys):
    import json

    from memory_fixture import fixture_experiences

    for x in fixture_experiences("random-4", n=3):
        x.save(tmp_path / "shards")
    out = tmp_path / "geo.json"
    assert geo.main(["--shards", str(tmp_path / "shards"), "--envs", "0-2", "--clearance",
                     "0.45", "--stride", "4", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["n"] == 3 and set(res["geodesic"]) == {"0.45"}
    # The fixture's lengths are roadmap shortest paths: the geodesic ranks them well.
    assert res["geodesic"]["0.45"]["spearman"] > 0.8
    assert geo.main(["--shards", str(tmp_path / "shards"), "--envs", "7-8"]) == 2
    assert "env-00007.npz" in capsys.readouterr().err
