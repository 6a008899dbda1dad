"""Signed-distance grid of a scene and the fast, conservative validity check.

The grid holds, at every node, the exact signed distance to the obstacle boundaries,
clamped to [-BAND, BAND]: for every polygon edge (split into pieces of at most 1 m) the
point-segment distance is evaluated on the patch of nodes within BAND of it, and nodes
inside an obstacle get the negated distance. Bilinear interpolation `I(p)` of the grid then
bounds the true distance `d(p)` from below,

    min(d(p), BAND) >= I(p) - error,   error = h / sqrt(2) + 1e-4,

because the clamped distance is 1-Lipschitz (h/sqrt(2) is the largest interpolation error
of such a function on cells of side h; 1e-4 covers float32). A footprint circle of radius r
is therefore certainly free when `I(c) > r + error`, which is what `is_valid` tests. Scene
bounds are tested analytically.

Why not rasterize + `scipy.ndimage.distance_transform_edt`: measured on a curve-16 scene it
took 57 ms at h = 0.1 and 175 ms at h = 0.05, and the raster adds up to h/sqrt(2) + h/8 to
the error, which made the check refuse 7-10 % of free car states at h = 0.05. The exact band
costs ~25 ms at h = 0.05 with half the error.
"""

from __future__ import annotations

import math
import weakref

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from matplotlib.path import Path as MplPath

from mgmm_jax.robots.models import Robot, circle_centers
from mgmm_jax.world.scene import Scene

DEFAULT_CELL = 0.05
BAND = 1.0  # metres; beyond this the grid holds BAND (enough for footprints + margins)
_PIECE = 1.0  # longest edge piece evaluated as one patch
_BUCKET = 64  # grid sides are rounded up to a multiple of this, so shapes stay few


@struct.dataclass
class SdfGrid:
    """A scene's signed-distance grid (positive outside obstacles), sampled at nodes.

    Attributes:
        values: f32[H,W] signed distance clamped to [-BAND, BAND]; row = y, column = x.
        origin: f32[2] world (x, y) of node [0, 0].
        cell: f32[] node spacing h.
        error: f32[] bound on I(p) - min(d(p), BAND) (see the module docstring).
        bounds: f32[4] the scene bounds (xmin, ymin, xmax, ymax).
    """

    values: jax.Array
    origin: jax.Array
    cell: jax.Array
    error: jax.Array
    bounds: jax.Array

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.values.shape)


def grid_error(cell: float) -> float:
    """Worst-case overestimate of the clamped obstacle distance by the interpolated grid."""
    return cell / math.sqrt(2.0) + 1e-4


def grid_geometry(bounds, cell: float, pad: float = 1.0):
    """Origin f64[2] and shape (H, W) of the grid covering bounds plus `pad` on each side."""
    bounds = np.asarray(bounds, dtype=np.float64)
    ext = bounds[2:] - bounds[:2] + 2 * pad
    n = np.ceil(ext / cell).astype(int) + 1
    n = (np.ceil(n / _BUCKET) * _BUCKET).astype(int)
    origin = bounds[:2] - pad
    return origin, (int(n[1]), int(n[0]))


def _edge_pieces(scene: Scene) -> np.ndarray:
    """All obstacle boundary segments, split to at most _PIECE long: f64[E, 2, 2]."""
    segs = []
    for poly in scene.polygons:
        a, b = poly, np.roll(poly, -1, axis=0)
        n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / _PIECE).astype(int), 1)
        seg = np.repeat(np.arange(len(a)), n)
        k = np.concatenate([np.arange(m) for m in n])
        t0 = (k / n[seg])[:, None]
        t1 = ((k + 1) / n[seg])[:, None]
        d = b[seg] - a[seg]
        segs.append(np.stack([a[seg] + t0 * d, a[seg] + t1 * d], axis=1))
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))


def distance_grid(scene: Scene, origin: np.ndarray, cell: float, shape) -> np.ndarray:
    """Exact signed distance to the obstacles at the grid nodes, clamped: f32[H,W]."""
    h, w = shape
    dist = np.full((h, w), BAND, dtype=np.float64)
    pad = BAND + cell

    def patch(lo, hi):
        i0 = np.clip(np.floor((lo - pad - origin) / cell).astype(int), 0, [w, h])
        i1 = np.clip(np.ceil((hi + pad - origin) / cell).astype(int) + 1, 0, [w, h])
        return i0, i1

    for (a, b) in _edge_pieces(scene):
        (x0, y0), (x1, y1) = patch(np.minimum(a, b), np.maximum(a, b))
        if x1 <= x0 or y1 <= y0:
            continue
        px = origin[0] + cell * np.arange(x0, x1) - a[0]
        py = origin[1] + cell * np.arange(y0, y1) - a[1]
        d = b - a
        dd = max(float(d @ d), 1e-300)
        t = np.clip((px[None, :] * d[0] + py[:, None] * d[1]) / dd, 0.0, 1.0)
        e = np.hypot(px[None, :] - t * d[0], py[:, None] - t * d[1])
        np.minimum(dist[y0:y1, x0:x1], e, out=dist[y0:y1, x0:x1])
    inside = np.zeros((h, w), dtype=bool)
    for poly in scene.polygons:
        (x0, y0), (x1, y1) = patch(poly.min(axis=0), poly.max(axis=0))
        if x1 <= x0 or y1 <= y0:
            continue
        gx, gy = np.meshgrid(origin[0] + cell * np.arange(x0, x1),
                             origin[1] + cell * np.arange(y0, y1))
        pts = np.stack([gx.ravel(), gy.ravel()], 1)
        inside[y0:y1, x0:x1] |= MplPath(poly).contains_points(pts).reshape(gx.shape)
    signed = np.where(inside, -dist, dist)
    for cx, cy, r in scene.circles:
        (x0, y0), (x1, y1) = patch(np.array([cx - r, cy - r]), np.array([cx + r, cy + r]))
        gx, gy = np.meshgrid(origin[0] + cell * np.arange(x0, x1),
                             origin[1] + cell * np.arange(y0, y1))
        e = np.clip(np.hypot(gx - cx, gy - cy) - r, -BAND, BAND)
        np.minimum(signed[y0:y1, x0:x1], e, out=signed[y0:y1, x0:x1])
    return signed.astype(np.float32)


def build_sdf(scene: Scene, cell: float = DEFAULT_CELL) -> SdfGrid:
    """The signed-distance grid of `scene` (host numpy, once per scene)."""
    origin, shape = grid_geometry(scene.bounds, cell)
    values = distance_grid(scene, origin, cell, shape)
    return SdfGrid(
        values=jnp.asarray(values),
        origin=jnp.asarray(origin, dtype=jnp.float32),
        cell=jnp.asarray(cell, dtype=jnp.float32),
        error=jnp.asarray(grid_error(cell), dtype=jnp.float32),
        bounds=jnp.asarray(scene.bounds, dtype=jnp.float32),
    )


_SDF_CACHE: "weakref.WeakKeyDictionary[Scene, dict]" = weakref.WeakKeyDictionary()


def scene_sdf(scene: Scene, cell: float = DEFAULT_CELL) -> SdfGrid:
    """`build_sdf` memoized per scene object (scenes are immutable)."""
    per_scene = _SDF_CACHE.setdefault(scene, {})
    if cell not in per_scene:
        per_scene[cell] = build_sdf(scene, cell)
    return per_scene[cell]


# --------------------------------------------------------------------------- kernels


def sdf_lookup(sdf: SdfGrid, points):
    """Bilinear interpolation of the grid at world points.

    Args:
        points: f32[..., 2].

    Returns:
        f32[...]; outside the grid the edge value is used (bounds are tested apart).
    """
    h, w = sdf.values.shape
    g = (points - sdf.origin) / sdf.cell
    gx = jnp.clip(g[..., 0], 0.0, w - 1.001)
    gy = jnp.clip(g[..., 1], 0.0, h - 1.001)
    x0 = jnp.floor(gx)
    y0 = jnp.floor(gy)
    fx, fy = gx - x0, gy - y0
    i = y0.astype(jnp.int32) * w + x0.astype(jnp.int32)
    flat = sdf.values.reshape(-1)
    v00 = flat[i]
    v01 = flat[i + 1]
    v10 = flat[i + w]
    v11 = flat[i + w + 1]
    top = v00 + fx * (v01 - v00)
    bot = v10 + fx * (v11 - v10)
    return top + fy * (bot - top)


def circle_clearance(sdf: SdfGrid, robot: Robot, centers):
    """Certified clearance of every footprint circle: f32[..., P].

    Positive means the circle is certainly free of obstacles and inside the bounds.

    Args:
        centers: f32[..., P, 2] circle centres (`circle_centers`).
    """
    r = robot.circle_radius
    obst = sdf_lookup(sdf, centers) - r - sdf.error
    b = sdf.bounds
    walls = jnp.minimum(
        jnp.minimum(centers[..., 0] - b[0], b[2] - centers[..., 0]),
        jnp.minimum(centers[..., 1] - b[1], b[3] - centers[..., 1]),
    ) - r
    return jnp.minimum(obst, walls)


def self_clearance(robot: Robot, centers):
    """Clearance of the circle pairs of non-adjacent bodies: f32[..., Q] (Q = 0 for the car)."""
    p = centers[..., robot.self_pairs[:, 0], :]
    q = centers[..., robot.self_pairs[:, 1], :]
    return jnp.sqrt(jnp.sum((p - q) ** 2, axis=-1)) - 2.0 * robot.circle_radius


def bounds_ok(robot: Robot, states):
    """bool[...]: |v| and |psi| within their bounds."""
    return (jnp.abs(states[..., 4]) <= robot.v_max) & (jnp.abs(states[..., 3]) <= robot.psi_max)


def valid_kernel(sdf: SdfGrid, robot: Robot, states):
    """Conservative validity of states f32[..., dx] -> bool[...] (pure, jittable)."""
    centers = circle_centers(robot, states)
    ok = jnp.all(circle_clearance(sdf, robot, centers) > 0.0, axis=-1)
    if robot.self_pairs.shape[0]:
        ok &= jnp.all(self_clearance(robot, centers) > 0.0, axis=-1)
    return ok & bounds_ok(robot, states)


_valid_jit = jax.jit(valid_kernel)


def is_valid(scene: Scene, robot: Robot, states) -> np.ndarray:
    """Fast conservative validity check; never calls a colliding state valid.

    Args:
        scene: the scene (its SDF grid is built once and cached).
        robot: from `make_robot`.
        states: f[B, dx] (or f[dx]).

    Returns:
        bool[B] (numpy).
    """
    states = np.asarray(states, dtype=np.float32)
    single = states.ndim == 1
    states = states.reshape(-1, robot.dx)
    out = np.asarray(_valid_jit(scene_sdf(scene), robot, states))
    return out[0] if single else out
