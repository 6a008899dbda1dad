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

How it is computed: the (tile, segment) pairs whose 8 x 8-node tile lies within BAND of the
segment are evaluated by one jitted kernel in fixed chunks of `PAIR_CHUNK` pairs (one
compiled shape for every scene) and scatter-min'ed into the tiles; the sign comes
from one scanline pass over all polygons (the host finds where each edge crosses each grid
row; a kernel scatters the crossings and sums them along the rows, `_finish`). A pair whose
segment is, at the tile's centre, more than a tile diagonal farther than the tile's nearest
segment cannot hold any node's minimum and is dropped (15-20 % of the pairs on published
scenes, whose curved polygons come in 2-3 cm edges). Measured on published scenes of 6 cells
at h = 0.05 (1088^2 nodes), two processes pinned one per core: median 23 ms per scene
(35.5 ms before the culling and the flat [pairs, 64] kernel layout).

Why not rasterize + `scipy.ndimage.distance_transform_edt`: measured on a curve-16 scene it
took 57 ms at h = 0.1 and 175 ms at h = 0.05, and the raster adds up to h/sqrt(2) + h/8 to
the error, which made the check refuse 7-10 % of free car states at h = 0.05; the exact band
has half the error at a fraction of the cost.
"""

from __future__ import annotations

import math
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from mgmm_jax import aot, pytree
from mgmm_jax.errors import RobotError
from mgmm_jax.robots.models import Robot, body_frames, circle_centers
from mgmm_jax.world.scene import Scene

DEFAULT_CELL = 0.05
BAND = 0.65  # metres; beyond this the grid holds BAND (enough for footprints + margins)
_BUCKET = 64  # grid sides are rounded up to a multiple of this, so shapes stay few


@pytree.dataclass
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


_TILE = 8  # nodes per tile side; grid sides are multiples of it


def _segments(scene: Scene) -> np.ndarray:
    """All polygon boundary segments: f64[E, 2, 2]."""
    a, b, _ = scene.polygon_edges
    return np.stack([a, b], axis=1)


def _tile_pairs(segs: np.ndarray, origin, cell: float, n_tiles_xy):
    """The (tile, segment) pairs whose tile lies within BAND of the segment: tile index
    int[K], node (0, 0) of the tile minus the segment's start f64[K, 2], and the segment's
    direction f64[K, 2]."""
    tx, ty = n_tiles_xy
    span = _TILE * cell
    lo = np.minimum(segs[:, 0], segs[:, 1]) - BAND - origin
    hi = np.maximum(segs[:, 0], segs[:, 1]) + BAND - origin
    i0 = np.clip(np.floor(lo / span).astype(int), 0, [tx - 1, ty - 1])
    i1 = np.clip(np.floor(hi / span).astype(int), 0, [tx - 1, ty - 1])
    nx, ny = i1[:, 0] - i0[:, 0] + 1, i1[:, 1] - i0[:, 1] + 1
    counts = nx * ny
    seg = np.repeat(np.arange(len(segs)), counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    gx = i0[seg, 0] + k % nx[seg]
    gy = i0[seg, 1] + k // nx[seg]
    # Keep tiles whose centre is within BAND + hd of the segment, hd the half-diagonal of
    # the tile's nodes (a pair beyond that only holds distances >= BAND, the grid's clamp:
    # dropping it changes nothing).
    a = segs[:, 0] - origin
    d = segs[:, 1] - segs[:, 0]
    inv = 1.0 / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
    ox = span * gx - a[seg, 0]  # node (0, 0) of the tile, from the segment's start
    oy = span * gy - a[seg, 1]
    dx, dy = d[seg, 0], d[seg, 1]
    half = 0.5 * (span - cell)  # the tile's centre, from its node (0, 0)
    px, py = ox + half, oy + half
    t = np.clip((px * dx + py * dy) * inv[seg], 0.0, 1.0)
    px -= t * dx
    py -= t * dy
    e2 = px * px + py * py
    hd = (span - cell) / math.sqrt(2)
    near = np.flatnonzero(e2 <= (BAND + hd + 1e-6) ** 2)
    tile, e = gy[near] * tx + gx[near], np.sqrt(e2[near])
    # Drop the pairs that cannot hold a tile node's minimum: every node lies within `hd`
    # of the tile's centre, so a segment whose centre distance exceeds the tile's nearest
    # by more than 2 hd is farther than that one from every node (published polygons are
    # tessellated in 2-3 cm edges, so a tile near a curve sees dozens of them: 15-20 % of
    # the pairs go).
    nearest = np.full(tx * ty, np.inf)
    np.minimum.at(nearest, tile, e)
    keep = e <= nearest[tile] + 2 * hd + 1e-6
    near = near[keep]
    offset = np.stack([ox[near], oy[near]], axis=1)
    return tile[keep], offset, np.stack([dx[near], dy[near]], axis=1)


PAIR_CHUNK = 8192  # (tile, segment) pairs per kernel call: one compiled shape for every scene


@aot.jit(donate_argnums=(3,))
def _tile_sq_distances(offset, seg_d, tile_id, acc, cell):
    """Fold one chunk of (tile, segment) pairs into the per-node squared minimum distance.

    Args:
        offset: f32[C,2] node (0, 0) of each pair's tile minus its segment's start.
        seg_d: f32[C,3] the segment's direction (dx, dy) and 1 / |d|^2.
        tile_id: i32[C] tile index; index n_tiles marks padding.
        acc: f32[n_tiles + 1, T*T] squared distances so far (BAND squared at first);
            donated, so the update is in place.
        cell: f32[] node spacing.

    Returns:
        f32[n_tiles + 1, T*T].
    """
    # Nodes flattened row by row (x fastest): one [C, 64] layout for every intermediate,
    # which XLA:CPU fuses and vectorizes ~1.3x faster than [C, 8, 8] broadcasts.
    j = jnp.arange(_TILE * _TILE)
    px = offset[:, 0, None] + (j % _TILE).astype(jnp.float32) * cell
    py = offset[:, 1, None] + (j // _TILE).astype(jnp.float32) * cell
    dx, dy = seg_d[:, 0, None], seg_d[:, 1, None]
    t = jnp.clip((px * dx + py * dy) * seg_d[:, 2, None], 0.0, 1.0)
    qx = px - t * dx
    qy = py - t * dy
    # Squared distances: the square root is taken once per node, at the end.
    return acc.at[tile_id].min(qx * qx + qy * qy)


def _crossings(scene: Scene, origin, cell: float, shape):
    """The scanline crossings of all polygon edges: (flat index row * W + column i64[N],
    sign +1 / -1 f32[N]); a crossing right of a row's last node is left out (it toggles
    no node), one left of its first counts at column 0.

    Every polygon is taken counter-clockwise, so along a grid row the signed edge crossings
    (+1 down, -1 up) sum, left to right, to the number of polygons containing the node;
    overlapping polygons are handled and a single cumulative sum serves them all.
    """
    h, w = shape
    a, b, starts = scene.polygon_edges
    if not len(a):
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    sizes = np.diff(np.append(starts, len(a)))
    # Twice each polygon's signed area (shoelace over its edges): negative when clockwise.
    clockwise = np.add.reduceat(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1], starts) < 0
    # A clockwise polygon is walked backwards: each of its edges from its end to its start.
    flip = np.repeat(clockwise, sizes)[:, None]
    a, b = np.where(flip, b, a), np.where(flip, a, b)
    r0 = np.ceil((np.minimum(a[:, 1], b[:, 1]) - origin[1]) / cell).astype(np.int64)
    r1 = np.ceil((np.maximum(a[:, 1], b[:, 1]) - origin[1]) / cell).astype(np.int64)
    r0, r1 = np.clip(r0, 0, h), np.clip(r1, 0, h)
    n = r1 - r0  # rows y_r with min <= y_r < max cross this edge (half-open: no double count)
    edge = np.repeat(np.arange(len(a)), n)
    row = r0[edge] + np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    yr = origin[1] + cell * row
    ya, yb = a[edge, 1], b[edge, 1]
    xc = a[edge, 0] + (yr - ya) * (b[edge, 0] - a[edge, 0]) / (yb - ya)
    col = np.clip(np.ceil((xc - origin[0]) / cell).astype(np.int64), 0, w)
    sign = np.where(yb < ya, 1.0, -1.0).astype(np.float32)
    inside = col < w
    return (row * w + col)[inside], sign[inside]


def _inside_polygons(scene: Scene, origin, cell: float, shape) -> np.ndarray:
    """bool[H,W]: node inside some polygon (the host reference of `_finish`'s sign)."""
    h, w = shape
    idx, sign = _crossings(scene, origin, cell, shape)
    toggles = np.bincount(idx, weights=sign, minlength=h * w)
    return np.cumsum(toggles.reshape(h, w), axis=1) > 0.5


@aot.jit(static_argnums=0)
def _full_acc(rows):
    """f32[rows, T*T] of BAND squared, made by one compiled call (an eager `jnp.full` costs
    a few dispatches more)."""
    return jnp.full((rows, _TILE * _TILE), BAND * BAND, dtype=jnp.float32)


@aot.jit(static_argnums=(0, 1))
def _zero_toggles(h, w):
    return jnp.zeros((h, w), jnp.float32)


CROSS_CHUNK = 32768  # scanline crossings per scatter call: one compiled shape


@aot.jit(donate_argnums=(0,))
def _add_crossings(toggles, idx, sign):
    """Scatter-add one chunk of crossings into f32[H,W] in place (padding: an index past
    the end, dropped)."""
    flat = toggles.reshape(-1).at[idx].add(sign, mode="drop")
    return flat.reshape(toggles.shape)


# `toggles` is donated: the grid is written into its buffer, not into fresh memory (the
# previous scene's grid is still alive while the next one is built, and first-touch page
# faults cost this VM ~0.7 ms per MB). In `python -m mgmm_jax.bench` (published 100-149 of
# six cells, the commits before and after side by side, one core each, then swapped): the
# SDF stage 0.2-0.8 ms less per cell (10.2-11.3 -> 9.4-10.8 ms); in a loop that kept every
# scene's grid alive, 2.7 against 5.4-6.4 ms for this kernel.
@aot.jit(static_argnames=("shape",), donate_argnums=(1,))
def _finish(acc, toggles, shape):
    """f32[H,W] signed distance from the per-tile squared distances and the crossings."""
    h, w = shape
    tx, ty = w // _TILE, h // _TILE
    dist = jnp.sqrt(acc[: tx * ty]).reshape(ty, tx, _TILE, _TILE).transpose(0, 2, 1, 3)
    dist = dist.reshape(h, w)
    # The depth (polygons containing a node) is the prefix sum of the crossings along each
    # row, taken as two matrix products: within each 8-node piece of a row, then over the
    # pieces (1.8 ms for 1088 x 1088 on this CPU; associative_scan 4.4, cumsum 12). Small
    # integers: exact in float32.
    pieces = toggles.reshape(h, tx, _TILE)
    hi = jax.lax.Precision.HIGHEST
    inner = jnp.matmul(pieces, jnp.triu(jnp.ones((_TILE, _TILE), jnp.float32)), precision=hi)
    before = jnp.matmul(inner[:, :, -1], jnp.triu(jnp.ones((tx, tx), jnp.float32), 1),
                        precision=hi)
    depth = (inner + before[:, :, None]).reshape(h, w)
    return jnp.where(depth > 0.5, -dist, dist)


def distance_grid(scene: Scene, origin: np.ndarray, cell: float, shape) -> jax.Array:
    """Exact signed distance to the obstacles at the grid nodes, clamped: f32[H,W] (a
    device array: the distances, their sign and the tile layout are made by kernels)."""
    h, w = shape
    tx, ty = w // _TILE, h // _TILE
    n_tiles = tx * ty
    segs = _segments(scene)
    tile, offset_k, d = _tile_pairs(segs, origin, cell, (tx, ty))
    # The pairs go through the kernel in chunks of one fixed size: the pair count differs
    # from scene to scene (20-50k on published scenes), and padding it to buckets compiled
    # a new shape for about one scene in ten (0.5 s each).
    k = len(tile)
    n = max(-(-k // PAIR_CHUNK), 1) * PAIR_CHUNK
    tile_id = np.full(n, n_tiles, dtype=np.int32)
    tile_id[:k] = tile
    offset = np.zeros((n, 2), dtype=np.float32)  # local to the segment: float32 stays precise
    offset[:k] = offset_k
    seg_d = np.zeros((n, 3), dtype=np.float32)
    seg_d[:k, :2] = d
    seg_d[:k, 2] = 1.0 / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    acc = _full_acc(n_tiles + 1)
    c = np.float32(cell)
    for a in range(0, n, PAIR_CHUNK):
        b = a + PAIR_CHUNK
        acc = _tile_sq_distances(offset[a:b], seg_d[a:b], tile_id[a:b], acc, c)
    # The sign: scanline crossings scattered on the device, in chunks of one size too.
    idx, sign = _crossings(scene, origin, cell, shape)
    m = max(-(-len(idx) // CROSS_CHUNK), 1) * CROSS_CHUNK
    idx_p = np.full(m, h * w, dtype=np.int32)
    idx_p[: len(idx)] = idx
    sign_p = np.zeros(m, dtype=np.float32)
    sign_p[: len(sign)] = sign
    toggles = _zero_toggles(h, w)
    for a in range(0, m, CROSS_CHUNK):
        b = a + CROSS_CHUNK
        toggles = _add_crossings(toggles, idx_p[a:b], sign_p[a:b])
    signed = _finish(acc, toggles, (h, w))
    if len(scene.circles):
        signed = np.array(signed)
        for cx, cy, r in scene.circles:
            gx = origin[0] + cell * np.arange(w)
            gy = origin[1] + cell * np.arange(h)
            e = np.clip(np.hypot(gx[None, :] - cx, gy[:, None] - cy) - r, -BAND, BAND)
            np.minimum(signed, e, out=signed)
        signed = pytree.device(signed, np.float32)
    return signed


def build_sdf(scene: Scene, cell: float = DEFAULT_CELL) -> SdfGrid:
    """The signed-distance grid of `scene` (host numpy, once per scene)."""
    origin, shape = grid_geometry(scene.bounds, cell)
    # Wait for the kernels: the grid's time is the SDF stage's, not its first reader's.
    values = distance_grid(scene, origin, cell, shape).block_until_ready()
    origin, cell_, error, bounds = pytree.device(
        (origin, cell, grid_error(cell), scene.bounds), np.float32)
    return SdfGrid(values=values, origin=origin, cell=cell_, error=error, bounds=bounds)


_SDF_CACHE: weakref.WeakKeyDictionary[Scene, dict] = weakref.WeakKeyDictionary()


def scene_sdf(scene: Scene, cell: float = DEFAULT_CELL) -> SdfGrid:
    """`build_sdf` memoized per scene object (scenes are immutable)."""
    per_scene = _SDF_CACHE.setdefault(scene, {})
    if cell not in per_scene:
        per_scene[cell] = build_sdf(scene, cell)
    return per_scene[cell]


# --------------------------------------------------------------------------- kernels


def sdf_lookup(sdf: SdfGrid, points, xp=jnp):
    """Bilinear interpolation of the grid at world points.

    Args:
        points: f32[..., 2].
        xp: array namespace: jnp (traced or eager), or np for host-side loops of many
            small, differently shaped lookups (no compile per shape).

    Returns:
        f32[...]; outside the grid the edge value is used (bounds are tested apart).
    """
    h, w = sdf.values.shape
    g = (points - xp.asarray(sdf.origin)) / xp.asarray(sdf.cell)
    gx = xp.clip(g[..., 0], 0.0, w - 1.001)
    gy = xp.clip(g[..., 1], 0.0, h - 1.001)
    x0 = xp.floor(gx)
    y0 = xp.floor(gy)
    fx, fy = gx - x0, gy - y0
    i = y0.astype(xp.int32) * w + x0.astype(xp.int32)
    flat = xp.asarray(sdf.values).reshape(-1)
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
    walls = (
        jnp.minimum(
            jnp.minimum(centers[..., 0] - b[0], b[2] - centers[..., 0]),
            jnp.minimum(centers[..., 1] - b[1], b[3] - centers[..., 1]),
        )
        - r
    )
    return jnp.minimum(obst, walls)


def body_pairs(robot: Robot) -> list[tuple[int, int]]:
    """(i, j) of every body pair |i - j| >= 2, in the order of `robot.self_pairs`."""
    nb = robot.n_bodies
    return [(i, j) for i in range(nb) for j in range(i + 2, nb)]


def body_pair_slices(robot: Robot) -> list[tuple[slice, slice]]:
    """Circle slices (body i, body j) of every `body_pairs` pair. Circles are stored body by
    body, so static slices and an all-pairs broadcast replace a gather of index pairs (which
    lowered ~20x slower on XLA:CPU)."""
    per = robot.n_circles // robot.n_bodies
    return [(slice(i * per, (i + 1) * per), slice(j * per, (j + 1) * per))
            for i, j in body_pairs(robot)]


def self_clearance(robot: Robot, centers):
    """Clearance between the circles of non-adjacent bodies: f32[..., Q] (Q = 0: the car)."""
    out = []
    for si, sj in body_pair_slices(robot):
        d = jnp.sqrt(jnp.sum((centers[..., si, None, :] - centers[..., None, sj, :]) ** 2, -1))
        out.append(d.reshape(*d.shape[:-2], -1))
    if not out:
        return jnp.zeros(centers.shape[:-2] + (0,), centers.dtype)
    return jnp.concatenate(out, axis=-1) - 2.0 * robot.circle_radius


def pair_sum(robot: Robot, x):
    """x_p + x_q over the same circle pairs as `self_clearance`: f32[..., Q] from f32[..., P]."""
    out = [(x[..., si, None] + x[..., None, sj]).reshape(*x.shape[:-1], -1)
           for si, sj in body_pair_slices(robot)]
    return jnp.concatenate(out, axis=-1) if out else jnp.zeros(x.shape[:-1] + (0,), x.dtype)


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


_valid_jit = aot.jit(valid_kernel)


@aot.jit
def _certify_kernel(sdf: SdfGrid, robot: Robot, states):
    """(state certified valid bool[...], body certified free of obstacles bool[..., NB]).

    The footprint work repeats `valid_kernel`'s; XLA merges the two within this one jit.
    """
    clear = circle_clearance(sdf, robot, circle_centers(robot, states)) > 0.0  # [..., P]
    # Circles are stored body by body: one row per body.
    body = jnp.all(clear.reshape(*clear.shape[:-1], robot.n_bodies, -1), axis=-1)
    return valid_kernel(sdf, robot, states), body


def certify(sdf: SdfGrid, robot: Robot, states: np.ndarray):
    """Host wrapper of the certification: (bool[B], bool[B, NB]) for states f[B, dx]."""
    states = np.asarray(states, dtype=np.float32)
    return map_rows(lambda s: _certify_kernel(sdf, robot, s), states)


SWEEP_MARGIN = 1e-3  # metres kept back in `certify_swept` (float32 states and clearances)


def _min_last(x):
    """min over the last axis by halving (jnp.min fused with the grid gathers ran ~4x
    slower on XLA:CPU than the whole clearance kernel without it)."""
    while x.shape[-1] > 1:
        h = x.shape[-1] // 2
        x = jnp.concatenate([jnp.minimum(x[..., :h], x[..., h:2 * h]), x[..., 2 * h:]], axis=-1)
    return x[..., 0]


@aot.jit
def _clearance_kernel(sdf: SdfGrid, robot: Robot, states):
    """(least certified clearance of each body's circles f32[..., NB], least clearance
    between the circles of each body pair |i - j| >= 2 f32[..., NPAIR]) of states f32[..., dx]."""
    centers = circle_centers(robot, states)
    lead = states.shape[:-1]
    body = _min_last(circle_clearance(sdf, robot, centers).reshape(*lead, robot.n_bodies, -1))
    n_pairs = len(body_pairs(robot))
    # `self_clearance` lays the pairs' circle-pair blocks side by side, all of one size.
    pair = (_min_last(self_clearance(robot, centers).reshape(*lead, n_pairs, -1)) if n_pairs
            else jnp.zeros((*lead, 0), states.dtype))
    return body, pair


def clearances(sdf: SdfGrid, robot: Robot, states: np.ndarray):
    """Host wrapper of `_clearance_kernel`, in row buckets: (f32[B, NB], f32[B, NPAIR])."""
    states = np.asarray(states, dtype=np.float32)
    return map_rows(lambda s: _clearance_kernel(sdf, robot, s), states)


def _circle_reach(robot: Robot) -> float:
    """The farthest footprint circle centre from its body's reference point (m)."""
    return float(np.max(np.linalg.norm(np.asarray(robot.circle_offsets, np.float64), axis=-1)))


def certify_swept(sdf: SdfGrid, robot: Robot, knots: np.ndarray, sub: np.ndarray,
                  step_start: np.ndarray | None = None) -> np.ndarray:
    """bool[n, T]: the sub-states of every step that the grid certifies valid through the
    clearance of the step's two end states alone.

    The clamped distance is 1-Lipschitz (module docstring), so a circle with certified
    clearance c at one place is still free anywhere less than c from it. A body's circles
    move at most |dp| + rho |dtheta| (the body's reference point and heading; rho the
    farthest circle centre from the reference point), and two bodies' circles come at most
    the sum of their moves closer. A sub-state is certified when, from either end of its
    step, every body's clearance and every non-adjacent pair's clearance exceed those
    moves by SWEEP_MARGIN, and |v|, |psi| are within bounds. One kernel call on the T + 1
    end states instead of one on the n T sub-states (20x fewer rows in `verify`); what it
    does not certify goes to `certify`, and from there to pymunk, as before.

    Args:
        knots: f64[K, dx] end states; step t runs from knots[i] to knots[i + 1] with
            i = step_start[t] (default: t, one chain of K = T + 1 states).
        sub: f64[n, T, dx] sub-states of each step (`solution.substates`), integrated from
            knots[i] (headings continuous: `verify` has checked sub[-1] against knots[i + 1]).
    """
    knots = np.asarray(knots, dtype=np.float64)
    sub = np.asarray(sub, dtype=np.float64)
    i0 = np.arange(sub.shape[1]) if step_start is None else np.asarray(step_start)
    body_c, pair_c = clearances(sdf, robot, knots)
    body_c = body_c.astype(np.float64) - SWEEP_MARGIN  # [K, NB]
    pair_c = pair_c.astype(np.float64) - SWEEP_MARGIN  # [K, NPAIR]
    rho = _circle_reach(robot)
    heading = [2, *range(5, 5 + robot.n_trailers)]  # each body's heading in the state
    k_pos, k_head = body_frames(robot, knots, np)[0], knots[:, heading]  # [K, NB, (2)]
    s_pos, s_head = body_frames(robot, sub, np)[0], sub[..., heading]  # [n, T, NB, (2)]
    ok = np.zeros(sub.shape[:2], bool)
    for end in (i0, i0 + 1):
        d = s_pos - k_pos[end]
        move = np.hypot(d[..., 0], d[..., 1]) + rho * np.abs(s_head - k_head[end])  # [n, T, NB]
        good = np.all(body_c[end] > move, axis=-1)
        for q, (i, j) in enumerate(body_pairs(robot)):
            good &= pair_c[end, q] > move[..., i] + move[..., j]
        ok |= good
    v_max, psi_max = float(robot.v_max), float(robot.psi_max)
    return ok & (np.abs(sub[..., 4]) <= v_max) & (np.abs(sub[..., 3]) <= psi_max)


def certify_motion(sdf: SdfGrid, robot: Robot, knots: np.ndarray, step_start: np.ndarray,
                   controls: np.ndarray, dt: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """bool[T]: the steps whose whole motion, every instant of it, the grid certifies valid
    from the clearance of their two end states (robots without trailers).

    Within a step, v and psi change linearly, so |v| <= V (its larger end value) and
    |psi| <= Psi. The reference point moves at |v cos psi| <= V and the heading turns at
    |v sin psi| / L <= V sin(min(Psi, pi/2)) / L = W, so every footprint circle moves at
    most S = V + rho W per second (rho: the farthest circle from the reference point). A
    circle with certified clearance c is free anywhere less than c from where it was
    (`certify_swept`): from the step's start (clearance c0) while S t < c0, from its end
    while S (dt - t) < c1 - d, where c1 is the clearance at the recorded next state and d
    bounds how far the integrated end's circles are from it. The step is certified when
    c0 + c1 - d > S dt (less 2 SWEEP_MARGIN) and v, psi are within bounds at both ends.

    Since this covers the continuous motion, it holds at whatever sub-steps a checker
    integrates with: even one RK4 sub-step per 0.2 s step lands within 3e-5 m of the
    motion (measured at full controls), well inside SWEEP_MARGIN.

    Args:
        knots: f64[K, dx] recorded states; step t starts at knots[i], i = step_start[t],
            and was recorded as ending at knots[i + 1].
        controls: f64[T, 2] (a, omega); dt: f64[T].
        ends: f64[T, dx] the RK4 integration of each step from its start.
    """
    if robot.n_trailers:
        raise RobotError(f"certify_motion covers robots without trailers, not the {robot.name}")
    knots = np.asarray(knots, dtype=np.float64)
    i0 = np.asarray(step_start)
    dt = np.asarray(dt, dtype=np.float64)
    ends = np.asarray(ends, dtype=np.float64)
    clear, _ = clearances(sdf, robot, knots)
    clear = clear[:, 0].astype(np.float64)
    rho = _circle_reach(robot)
    start, nxt = knots[i0], knots[i0 + 1]
    v = np.maximum(np.abs(start[:, 4]), np.abs(ends[:, 4]))
    psi = np.maximum(np.abs(start[:, 3]), np.abs(ends[:, 3]))
    speed = v + rho * v * np.sin(np.minimum(psi, 0.5 * np.pi)) / float(robot.wheelbase)
    off = (np.hypot(ends[:, 0] - nxt[:, 0], ends[:, 1] - nxt[:, 1])
           + rho * np.abs(ends[:, 2] - nxt[:, 2]))
    return ((clear[i0] + clear[i0 + 1] - off > speed * dt + 2.0 * SWEEP_MARGIN)
            & (v <= float(robot.v_max)) & (psi <= float(robot.psi_max)))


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
    out = certified_valid(scene_sdf(scene), robot, states.reshape(-1, robot.dx))
    return out[0] if single else out


def pad_pow2(x: np.ndarray, minimum: int = 64) -> np.ndarray:
    """Pad the leading axis to a power of two (repeating row 0). The powers grow with the
    input, so a new scene can still meet a new shape: prefer `map_rows`, whose shapes are
    fixed."""
    n = len(x)
    m = max(minimum, 1 << max(n - 1, 0).bit_length())
    if m == n:
        return x
    return (
        np.concatenate([x, np.repeat(x[:1], m - n, axis=0)])
        if n
        else np.zeros((m, *x.shape[1:]), x.dtype)
    )


# Row counts of the host batches the kernels see: a batch goes through in full chunks of the
# largest bucket and one rest padded to the smallest bucket that holds it, so every batch size
# maps to one of two compiled shapes per kernel (published scenes used to compile a new power
# of two now and then: 0.4-0.5 s inside a run). Two buckets keep the warm-up short; the
# padding costs at most one chunk per call (measured ~3 ms car, ~10 ms snake for 4096 rows of
# certification on the 2-core VM), and 4096-row chunks run no slower per row than 16384.
ROW_BUCKETS = (64, 4096)


def row_chunks(n: int, buckets=ROW_BUCKETS) -> list[tuple[int, int, int]]:
    """(start, stop, padded rows) pieces covering rows 0..n (one empty piece when n = 0)."""
    top = buckets[-1]
    out = [(a, a + top, top) for a in range(0, n - n % top, top)]
    rest = n % top
    if rest or not out:
        out.append((n - rest, n, next(b for b in buckets if b >= rest)))
    return out


def pad_rows(x: np.ndarray, m: int) -> np.ndarray:
    """x padded to m rows by repeating row 0 (a valid row keeps padded lanes cheap)."""
    n = len(x)
    if n == m:
        return x
    if n == 0:
        return np.zeros((m, *x.shape[1:]), x.dtype)
    return np.concatenate([x, np.repeat(x[:1], m - n, axis=0)])


def map_rows(fn, *arrays, buckets=ROW_BUCKETS):
    """`fn` over the leading axis of `arrays` in bucket-shaped pieces (`row_chunks`).

    Args:
        fn: a row-wise (jitted) function of the arrays; it returns an array or a tuple of
            arrays whose leading axis is the row axis.
        arrays: host arrays with the same number of rows n.

    Returns:
        fn's outputs for the n rows, as numpy arrays, padding removed.
    """
    n = len(arrays[0])
    pieces = []
    for a, b, m in row_chunks(n, buckets):
        out = fn(*(pad_rows(x[a:b], m) for x in arrays))
        pieces.append(jax.tree_util.tree_map(lambda y, k=b - a: np.asarray(y)[:k], out))
    if len(pieces) == 1:
        return pieces[0]
    return jax.tree_util.tree_map(lambda *ys: np.concatenate(ys), *pieces)


def certified_valid(sdf: SdfGrid, robot: Robot, states: np.ndarray) -> np.ndarray:
    """`valid_kernel` on a host batch f[B, dx], in row buckets: bool[B]."""
    states = np.asarray(states, dtype=np.float32)
    return map_rows(lambda s: _valid_jit(sdf, robot, s), states)
