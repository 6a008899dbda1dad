"""Exact polygon geometry (pymunk): the referee for every state a planner returns.

Obstacle polygons, which may be non-convex, enter pymunk as their boundary segments
(radius 0); a body rectangle is a solid convex `pymunk.Poly`. A body touches a polygon when
it meets one of its segments or lies wholly inside it (a corner-in-polygon test); circles
are solid `pymunk.Circle` shapes. Self-collision between bodies |i - j| >= 2 of the snake is
an exact separating-axis test of their rectangles.
"""

from __future__ import annotations

import weakref

import numpy as np

from mgmm_jax.robots.models import Robot, body_corners
from mgmm_jax.world.scene import Scene, points_in_obstacles


class ExactWorld:
    """A scene's obstacles in a pymunk space, for exact overlap queries."""

    def __init__(self, scene: Scene):
        # pymunk (~0.1-0.3 s to import) loads with the first exact check, not with the package.
        import pymunk

        self.scene = scene
        self.space = pymunk.Space()
        body = self.space.static_body
        shapes = []
        starts, ends, _ = scene.polygon_edges
        for a, b in zip(starts, ends):
            shapes.append(pymunk.Segment(body, tuple(a), tuple(b), 0.0))
        for cx, cy, r in scene.circles:
            shapes.append(pymunk.Circle(body, r, (cx, cy)))
        self.space.add(*shapes)
        self.bounds = np.asarray(scene.bounds, dtype=np.float64)

    def rect_free(self, corners: np.ndarray) -> bool:
        """True if the rectangle (f64[4,2] corners) touches no obstacle."""
        import pymunk

        shape = pymunk.Poly(None, [tuple(c) for c in corners])
        # A body-less shape has no bounding box until it is updated; without this the
        # space's spatial index would find nothing.
        shape.update(pymunk.Transform.identity())
        return not self.space.shape_query(shape)

    def bodies_free(self, corners: np.ndarray) -> np.ndarray:
        """bool[M] for rectangles f64[M,4,2]: inside the bounds and touching no obstacle."""
        corners = np.asarray(corners, dtype=np.float64)
        b = self.bounds
        inside = np.all(
            (corners[..., 0] >= b[0]) & (corners[..., 0] <= b[2])
            & (corners[..., 1] >= b[1]) & (corners[..., 1] <= b[3]),
            axis=-1,
        )
        # A body wholly inside an obstacle meets no segment: test one corner.
        inside &= ~points_in_obstacles(corners[:, 0], self.scene)
        out = np.zeros(len(corners), dtype=bool)
        for k in np.flatnonzero(inside):
            out[k] = self.rect_free(corners[k])
        return out


def rects_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of rectangles a, b f64[M,4,2] (touching counts): bool[M]."""
    separated = np.zeros(a.shape[0], dtype=bool)
    for rect in (a, b):
        for k in range(2):
            edge = rect[:, k + 1] - rect[:, k]
            axis = np.stack([-edge[:, 1], edge[:, 0]], axis=-1)
            pa = np.einsum("mcd,md->mc", a, axis)
            pb = np.einsum("mcd,md->mc", b, axis)
            separated |= (pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1))
    return ~separated


_WORLDS: weakref.WeakKeyDictionary[Scene, ExactWorld] = weakref.WeakKeyDictionary()


def exact_world(scene: Scene) -> ExactWorld:
    """The scene's `ExactWorld`, built once per scene object."""
    if scene not in _WORLDS:
        _WORLDS[scene] = ExactWorld(scene)
    return _WORLDS[scene]


def is_valid_exact(scene: Scene, robot: Robot, states, known_free=None) -> np.ndarray:
    """Exact validity (docs/formats.md): speed and steering bounds, bodies inside the bounds,
    no body touching an obstacle, no overlap of snake bodies |i - j| >= 2.

    Args:
        states: f[B, dx] (or f[dx]).
        known_free: optional bool[B, NB], bodies already proven inside the bounds and clear
            of obstacles (by the certified SDF bound); they skip the pymunk query. The
            speed, steering and self-overlap tests always run.

    Returns:
        bool[B] (numpy).
    """
    states = np.asarray(states, dtype=np.float64)
    single = states.ndim == 1
    states = states.reshape(-1, robot.dx)
    ok = (np.abs(states[:, 4]) <= float(robot.v_max)) & (
        np.abs(states[:, 3]) <= float(robot.psi_max)
    )
    corners = body_corners(robot, states)  # [B, NB, 4, 2]
    nb = robot.n_bodies
    for i in range(nb):
        for j in range(i + 2, nb):
            ok &= ~rects_overlap(corners[:, i], corners[:, j])
    world = exact_world(scene)
    todo = ok[:, None] & ~(np.zeros((len(ok), nb), bool) if known_free is None
                           else np.asarray(known_free, bool).reshape(len(ok), nb))
    b, k = np.nonzero(todo)
    if len(b):
        free = world.bodies_free(corners[b, k])
        ok[b[~free]] = False
    return ok[0] if single else ok
