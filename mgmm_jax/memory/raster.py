"""The encoder's input: an occupancy image of the whole world, from a fixed-shape,
padded point representation of a scene's obstacles.

Every obstacle (polygon, box, or circle as a 32-gon) becomes a cloud of sample points in its
own frame: a grid of `spacing` metres over its interior plus its boundary densified at the
same spacing. A rigid move of an obstacle is then a rotation and translation of its points,
and an image is one scatter of all points into a fine grid (a pixel is occupied when a
point falls in it) followed by an average pool down to the encoder's resolution. This one
jitted function makes both the scene's own image (identity moves) and every hallucinated
variant (`augment.py`), so the two can never disagree on how a shape is drawn.

Why points and not polygon edge tests: a 48 x 48 even-odd test over ~2,000 padded edges costs
~40 ms per image on this CPU; the scatter of ~20k points costs ~0.1 ms, so variants can be
made on the fly while training (no variant images on disk).

Shapes are padded to buckets (obstacles to a power of two >= 64, points to a power of two
>= 16384; padded points carry weight 0) so one compile serves every published scene.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from mgmm_jax import aot, pytree
from mgmm_jax.world.scene import Circle, Scene, edge_arrays

CIRCLE_SIDES = 32
POINT_BUCKET = 16384
BIG_RADIUS = 6.0  # m: obstacles this large (rings, long walls) are only jittered, never shuffled
WALL_TOL = 1e-3


@dataclasses.dataclass(frozen=True)
class RasterConfig:
    """How a scene becomes an image (static: a change recompiles).

    Attributes:
        fine: pixels per side of the fine occupancy grid over the bounds (the collision
            check of augmentation runs on it).
        image: pixels per side of the encoder's image; `fine` must be a multiple of it.
        spacing: metres between an obstacle's interior sample points; its boundary is
            sampled twice as densely (the clearance check sees the boundary; an interior
            pixel missed at some rotation only dims the pooled image a little).
    """

    fine: int = 144
    image: int = 48
    spacing: float = 0.3

    def __post_init__(self):
        if self.fine % self.image:
            raise ValueError(f"RasterConfig: fine {self.fine} is not a multiple of image "
                             f"{self.image}")


@pytree.dataclass
class SceneGeom:
    """A scene's obstacles as padded point clouds (one environment; stack for many).

    Attributes:
        local: f32[N,2] sample points in their obstacle's frame (relative to its centre).
        owner: i32[N] obstacle index of each point.
        weight: f32[N] 1 for a real point, 0 for padding.
        center: f32[O,2] obstacle centres (bounding-box centre).
        radius: f32[O] bounding radius of each obstacle (0 for padding).
        movable: f32[O] 1 where augmentation may move the obstacle (0: fixed walls, padding).
        big: f32[O] 1 for obstacles that are only jittered, never shuffled.
        origin: f32[2] lower-left corner of the bounds.
        size: f32[] side of the (square) world in metres.
    """

    local: jax.Array
    owner: jax.Array
    weight: jax.Array
    center: jax.Array
    radius: jax.Array
    movable: jax.Array
    big: jax.Array
    origin: jax.Array
    size: jax.Array

    @property
    def n_obstacles(self) -> int:
        return int(self.center.shape[-2])


def _pow2(n: int, minimum: int) -> int:
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())


def obstacle_polygons(scene: Scene) -> list[np.ndarray]:
    """Every obstacle as a vertex array f64[n,2] in file order (circles as 32-gons)."""
    out = []
    for o in scene.obstacles:
        if isinstance(o, Circle):
            a = np.linspace(0.0, 2 * np.pi, CIRCLE_SIDES, endpoint=False)
            out.append(np.asarray(o.center) + o.radius * np.stack([np.cos(a), np.sin(a)], 1))
        else:
            out.append(np.asarray(o.to_polygon(), dtype=np.float64))
    return out


def sample_polygons(polys, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Every polygon's sample points, all polygons in one numpy pass.

    Per polygon: the centres of an h-metre grid that lie inside it (even-odd along each
    grid row, the arithmetic of `families.raster_window` on the polygon shifted next to the
    origin), row by row, then its boundary every <= h/2 metres, edge by edge; polygons in
    order.

    Returns:
        (points f64[N,2], owner int[N]) with owner the polygon index of each point.
    """
    if not len(polys):
        return np.zeros((0, 2)), np.zeros(0, dtype=np.intp)
    a, b, sizes = edge_arrays(polys)
    first = np.cumsum(sizes) - sizes
    poly_of = np.repeat(np.arange(len(polys)), sizes)
    lo = np.minimum.reduceat(a, first, axis=0)
    # The grid is anchored at 0 after shifting each polygon next to the origin.
    base = np.floor(lo / h) * h - h
    q = a - base[poly_of]
    qb = b - base[poly_of]
    qlo = np.minimum.reduceat(q, first, axis=0)
    qhi = np.maximum.reduceat(q, first, axis=0)
    npix = np.ceil(qhi.max(axis=1) / h).astype(np.int64) + 2
    i0 = np.maximum(np.ceil(qlo[:, 1] / h - 0.5), 0).astype(np.int64)
    i1 = np.minimum(np.floor(qhi[:, 1] / h - 0.5).astype(np.int64), npix - 1)
    j0 = np.maximum(np.ceil(qlo[:, 0] / h - 0.5), 0).astype(np.int64)
    j1 = np.minimum(np.floor(qhi[:, 0] / h - 0.5).astype(np.int64), npix - 1)
    rows = np.where(j1 >= j0, np.maximum(i1 - i0 + 1, 0), 0)

    # Every (grid row, edge) of each polygon where the edge crosses the row: per edge, only
    # the rows its y range spans (one row either side for rounding), tested exactly
    # (`(ay > yc) != (by > yc)`, half-open) and kept within the polygon's rows. Per row
    # and edge of the polygon was ~4x the work (published polygons: up to ~200 edges).
    ey0, ey1 = np.minimum(q[:, 1], qb[:, 1]), np.maximum(q[:, 1], qb[:, 1])
    r0 = np.maximum(np.ceil(ey0 / h - 0.5).astype(np.int64) - 1, i0[poly_of])
    r1 = np.minimum(np.ceil(ey1 / h - 0.5).astype(np.int64), i1[poly_of])
    live = rows[poly_of] > 0
    n = np.where(live, np.maximum(r1 - r0 + 1, 0), 0)
    e = np.repeat(np.arange(len(a)), n)
    row = r0[e] + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    k = poly_of[e]
    yc = (row + 0.5) * h
    ay, by = q[e, 1], qb[e, 1]
    cross = (ay > yc) != (by > yc)
    k, row, e, yc = k[cross], row[cross], e[cross], yc[cross]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = q[e, 0] + (yc - q[e, 1]) * (qb[e, 0] - q[e, 0]) / (qb[e, 1] - q[e, 1])
    # Sorted along each (polygon, row), consecutive crossings bound the inside spans (a
    # closed polygon crosses a row an even number of times); equal x in edge order.
    order = np.lexsort((e, x, row, k))
    k, row, x = k[order], row[order], x[order]
    k, row, xs, xe = k[0::2], row[0::2], x[0::2], x[1::2]
    # Candidate columns with a margin of one, then the exact test xs <= centre < xe.
    c0 = np.maximum(np.ceil(xs / h - 0.5).astype(np.int64) - 1, j0[k])
    c1 = np.minimum(np.floor(xe / h - 0.5).astype(np.int64) + 1, j1[k])
    width = np.maximum(c1 - c0 + 1, 0)
    span = np.repeat(np.arange(len(k)), width)
    col = c0[span] + np.arange(width.sum()) - np.repeat(np.cumsum(width) - width, width)
    xc = (col + 0.5) * h
    inside = (xc >= xs[span]) & (xc < xe[span])
    span, col = span[inside], col[inside]
    ki = k[span]
    inner = np.stack([(col + 0.5) * h, (row[span] + 0.5) * h], axis=1) + base[ki]

    # The boundary, every <= h/2 metres, in world coordinates.
    n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / (0.5 * h)).astype(int), 1)
    i = np.repeat(np.arange(len(a)), n)
    t = np.arange(len(i)) - np.repeat(np.cumsum(n) - n, n)
    edge = a[i] + (t / n[i])[:, None] * (b[i] - a[i])

    # Polygon by polygon: its inner points, then its boundary points.
    owner = np.concatenate([ki, poly_of[i]])
    part = np.concatenate([np.zeros(len(ki), np.intp), np.ones(len(i), np.intp)])
    order = np.lexsort((part, owner))  # stable: rows and edges keep their order
    return np.concatenate([inner, edge])[order], owner[order]


_WALL_SAMPLES: dict = {}  # (vertex bytes, h) -> sample points of a family's fixed wall


def _samples(polys, fixed, h: float) -> tuple[np.ndarray, np.ndarray]:
    """`sample_polygons` of polys, the family's fixed walls (`fixed[i]`) read from a cache:
    they are the same in every scene of a cell, and big."""
    keys = [(p.tobytes(), float(h)) if f else None for p, f in zip(polys, fixed)]
    todo = [i for i, key in enumerate(keys) if key is None or key not in _WALL_SAMPLES]
    pts, own = sample_polygons([polys[i] for i in todo], h)
    fresh = np.split(pts, np.cumsum(np.bincount(own, minlength=len(todo)))[:-1])
    parts = dict(zip(todo, fresh))
    for i in todo:
        if keys[i] is not None:
            if len(_WALL_SAMPLES) > 1024:
                _WALL_SAMPLES.clear()
            _WALL_SAMPLES[keys[i]] = parts[i]
    out = [parts[i] if i in parts else _WALL_SAMPLES[keys[i]] for i in range(len(polys))]
    if not out:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.intp)
    return (np.concatenate(out),
            np.repeat(np.arange(len(polys)), [len(x) for x in out]))


def _wall_keys(scene: Scene) -> frozenset:
    """Rounded bounding boxes of the family's fixed walls (empty if none or unknown)."""
    grid = math.isqrt(scene.n_goals + 1)
    if (scene.family not in ("maze", "storage") or grid * grid != scene.n_goals + 1
            or grid not in (2, 3, 4)):
        return frozenset()
    return _family_wall_keys(scene.family, grid)


@functools.lru_cache(maxsize=16)
def _family_wall_keys(family: str, grid: int) -> frozenset:
    """`_box_keys` of a family's fixed walls (the same for every scene of a cell)."""
    from mgmm_jax.world.families import make_family

    return frozenset(_box_keys(make_family(family).walls(grid)))


def _boxes(polys):
    """Every polygon's vertices f64[V,2], vertex counts int[P] and bounding box corners
    (lo, hi f64[P,2]), all polygons at once (polys not empty)."""
    a, _, sizes = edge_arrays(polys)
    first = np.cumsum(sizes) - sizes
    return a, sizes, np.minimum.reduceat(a, first, axis=0), np.maximum.reduceat(a, first, axis=0)


def _box_keys(polys, boxes=None) -> list[tuple]:
    """Per polygon: its bounding box rounded to 1 cm and its vertex count (a wall's key);
    `boxes`: `_boxes(polys)` when already made."""
    if not len(polys):
        return []
    _, sizes, lo, hi = boxes or _boxes(polys)
    box = np.round(np.concatenate([lo, hi], axis=1), 2)
    return [(*row, n) for row, n in zip(box.tolist(), sizes.tolist())]


def scene_geometry(scene: Scene, cfg: RasterConfig = RasterConfig(),
                   n_obstacles: int | None = None, n_points: int | None = None) -> SceneGeom:
    """The padded point representation of a scene (host numpy, then device arrays).

    Args:
        scene: the scene (its bounds must be square, as every published world is).
        cfg: raster settings (only `spacing` is used here).
        n_obstacles, n_points: pad to these sizes (default: the buckets of this scene);
            pass a cell's common sizes to stack many environments.
    """
    polys = obstacle_polygons(scene)
    walls = _wall_keys(scene)
    # Per obstacle, all at once: bounding-box centre, bounding radius, fixed wall or not.
    center, radius, boxes = np.zeros((0, 2)), np.zeros(0), None
    if polys:
        boxes = a, sizes, lo, hi = _boxes(polys)
        center = 0.5 * (lo + hi)
        radius = np.maximum.reduceat(
            np.linalg.norm(a - np.repeat(center, sizes, axis=0), axis=1),
            np.cumsum(sizes) - sizes)
    movable = np.array([0.0 if k in walls else 1.0 for k in _box_keys(polys, boxes)])
    big = (radius > BIG_RADIUS).astype(np.float64)
    samples, sample_owner = _samples(polys, [m == 0.0 for m in movable], cfg.spacing)
    n = len(samples)
    o = len(polys)
    no = n_obstacles or _pow2(o, 64)
    # One bucket holds every published scene (5.6k-12.5k points): a warm process never
    # recompiles the retrieval for a new scene; padding costs ~0.1 ms per image.
    npt = n_points or _pow2(n, POINT_BUCKET)
    if o > no or n > npt:
        raise ValueError(f"scene {scene.name!r}: {o} obstacles / {n} points exceed the "
                         f"padding {no} / {npt}")
    local = np.zeros((npt, 2), np.float32)
    own = np.full(npt, no - 1, np.int32)
    w = np.zeros(npt, np.float32)
    if n:
        local[:n] = samples - np.asarray(center)[sample_owner]
        own[:n] = sample_owner
        w[:n] = 1.0

    def padded(v, fill=0.0, shape=()):
        out = np.full((no,) + shape, fill, np.float32)
        if o:
            out[:o] = np.asarray(v, np.float32).reshape((o,) + shape)
        return out

    xmin, ymin, xmax, ymax = np.asarray(scene.bounds, np.float64)
    return SceneGeom(local=local, owner=own, weight=w, center=padded(center, shape=(2,)),
                     radius=padded(radius), movable=padded(movable), big=padded(big),
                     origin=np.array([xmin, ymin], np.float32),
                     size=np.float32(max(xmax - xmin, ymax - ymin)))


def geometry_sizes(geoms) -> tuple[int, int]:
    """The common (obstacle, point) padding of many environments' geometries."""
    return (max(g.center.shape[0] for g in geoms), max(g.local.shape[0] for g in geoms))


def stack_geometries(scenes, cfg: RasterConfig = RasterConfig()) -> SceneGeom:
    """One SceneGeom with a leading environment axis [E, ...], padded to common sizes."""
    first = [scene_geometry(s, cfg) for s in scenes]
    no, npt = geometry_sizes(first)
    geoms = [g if (g.center.shape[0], g.local.shape[0]) == (no, npt)
             else scene_geometry(s, cfg, no, npt) for g, s in zip(first, scenes)]
    return jax.tree_util.tree_map(lambda *x: np.stack(x), *geoms)


def identity_moves(geom: SceneGeom):
    """(rot f32[O,2] = (cos, sin), shift f32[O,2]) of no move."""
    o = geom.center.shape[-2]
    rot = jnp.zeros(geom.center.shape[:-2] + (o, 2)).at[..., 0].set(1.0)
    return rot, jnp.zeros(geom.center.shape[:-2] + (o, 2))


def point_pixels(geom: SceneGeom, rot, shift, fine: int):
    """i32[V,N] fine pixel (row-major, y then x) of every moved sample point in each of V
    move sets; `fine * fine` for padding and points outside the world.

    Args:
        geom: one environment.
        rot: f32[V,O,2] (cos, sin) of each obstacle's rotation about its centre.
        shift: f32[V,O,2] translation of each obstacle.
        fine: pixels per side (static).
    """
    # One `take` along the obstacle axis for all V move sets: a vmapped gather from the
    # small per-obstacle table was ~4x slower on XLA:CPU.
    table = jnp.concatenate([rot, geom.center + shift], axis=-1)  # [V,O,4]
    per = jnp.take(table, geom.owner, axis=1)  # [V,N,4]
    c, s = per[..., 0], per[..., 1]
    lx, ly = geom.local[:, 0], geom.local[:, 1]
    xy = per[..., 2:] + jnp.stack([c * lx - s * ly, s * lx + c * ly], axis=-1)
    ij = jnp.floor((xy - geom.origin) * (fine / geom.size)).astype(jnp.int32)
    inside = jnp.all((ij >= 0) & (ij < fine), axis=-1) & (geom.weight > 0)
    return jnp.where(inside, ij[..., 1] * fine + ij[..., 0], fine * fine)


def occupancy(pixels, fine: int):
    """f32[M,fine,fine] occupancy from i32[M,N] `point_pixels` of M images.

    One flat scatter for all images: a vmapped (batched) scatter is ~3x slower on XLA:CPU,
    and `set` (every write is 1) ~2x faster than `add`.
    """
    m = pixels.shape[0]
    size = fine * fine + 1  # the last cell of each image swallows padding
    flat = (pixels + (jnp.arange(m, dtype=jnp.int32) * size)[:, None]).reshape(-1)
    occ = jnp.zeros(m * size, jnp.float32).at[flat].set(1.0, mode="drop")
    return occ.reshape(m, size)[:, :-1].reshape(m, fine, fine)


def fine_occupancy(geom: SceneGeom, rot, shift, fine: int):
    """f32[fine,fine] occupancy (row = y, column = x) of one environment's moved obstacles."""
    return occupancy(point_pixels(geom, rot[None], shift[None], fine), fine)[0]


def pool_image(occ, image: int):
    """f32[image,image] mean of the fine occupancy over image-pixel blocks."""
    fine = occ.shape[-1]
    f = fine // image
    return occ.reshape(occ.shape[:-2] + (image, f, image, f)).mean(axis=(-3, -1))


@aot.jit(static_argnames=("cfg",))
def _raster_kernel(geom: SceneGeom, cfg: RasterConfig):
    rot, shift = identity_moves(geom)
    return pool_image(fine_occupancy(geom, rot, shift, cfg.fine), cfg.image)


def rasterize(geom: SceneGeom, cfg: RasterConfig = RasterConfig()):
    """f32[image,image] the occupancy image of an environment as it is (jitted, pure)."""
    return _raster_kernel(geom, cfg)


def raster_scene(scene: Scene, cfg: RasterConfig = RasterConfig()) -> np.ndarray:
    """f32[image,image] the encoder image of a scene (host wrapper)."""
    return np.asarray(rasterize(scene_geometry(scene, cfg), cfg))
