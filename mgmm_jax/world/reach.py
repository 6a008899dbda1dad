"""A necessary condition for reaching the goals: connectivity of the free space eroded by
the largest disc that every robot state contains.

Every body rectangle contains the disc of radius w (its half-width) centred w in front of
its rear edge, so along any valid motion that disc's centre keeps a distance >= w from the
obstacles and stays within `offset` = |rear + w| of the reference point. On the grid, whose
node values are exact distances, such a path keeps to nodes with value > w - h/sqrt(2)
(1-Lipschitz), 8-connected. If no such node of the start's component lies within
`offset + h` of a goal square, that goal is unreachable: no planner can reach it.
"""

from __future__ import annotations

import math

import numpy as np

from mgmm_jax.robots.models import Robot
from mgmm_jax.world.scene import Scene
from mgmm_jax.world.sdf import SdfGrid


def unreachable_goals(scene: Scene, sdf: SdfGrid, robot: Robot) -> list[int]:
    """Indices of the goals that are certainly unreachable from the start (often empty)."""
    from scipy import ndimage

    values = np.asarray(sdf.values)
    origin = np.asarray(sdf.origin, dtype=np.float64)
    h = float(sdf.cell)
    rect = np.asarray(robot.rect, dtype=np.float64)
    w = 0.5 * (rect[3] - rect[2])
    offset = abs(rect[0] + w)
    free = values > w - h / math.sqrt(2.0) - 1e-4
    b = np.asarray(scene.bounds, dtype=np.float64)
    ys = origin[1] + h * np.arange(values.shape[0])
    xs = origin[0] + h * np.arange(values.shape[1])
    # The disc stays inside the bounds too.
    free &= ((ys[:, None] >= b[1] + w - h) & (ys[:, None] <= b[3] - w + h)
             & (xs[None, :] >= b[0] + w - h) & (xs[None, :] <= b[2] - w + h))
    labels, _ = ndimage.label(free, structure=np.ones((3, 3), dtype=bool))
    start = np.asarray(scene.start[:2], dtype=np.float64)
    th = float(scene.start[2])
    centre = start + (rect[0] + w) * np.array([math.cos(th), math.sin(th)])
    i, j = np.round((centre[::-1] - origin[::-1]) / h).astype(int)
    win = labels[max(i - 2, 0):i + 3, max(j - 2, 0):j + 3]
    comps = set(win[win > 0].tolist())
    if not comps:
        return list(range(scene.n_goals))
    ok = np.isin(labels, list(comps))
    out = []
    for g, (cx, cy, hx, hy) in enumerate(scene.goals):
        r = offset + h
        x0, x1 = np.searchsorted(xs, [cx - hx - r, cx + hx + r])
        y0, y1 = np.searchsorted(ys, [cy - hy - r, cy + hy + r])
        if not ok[y0:y1, x0:x1].any():
            out.append(g)
    return out
