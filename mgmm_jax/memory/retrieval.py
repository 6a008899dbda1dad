"""A trained memory and its retrieval: every pair of a scene in one call.

`Memory.predict(scene, k, retrieval=...)` returns, per ordered pair, the k best of the
memory's stored paths (clusters) and a predicted a -> b distance. How the paths are found
(`RETRIEVALS`):

* "paper" (the seed's CallMMemory): the scene is encoded once for all K pairs (one jitted
  call, `retrieve_kernel`); each pair's k nearest cluster centroids in its latent space
  (`lax.top_k` over all pairs at once), ranked by latent distance. Nothing is checked in
  the scene. The encoder is the memory's: the seed's image encoder, or (memories trained
  for retrieval, `memory.ranking`) the probe encoder, whose centroids are the keys of the
  stored paths.
* "check-all": no encoder. Every stored path of every pair and each pair's straight
  segment are checked against the scene's own occupancy grid (the image the encoder would
  see, at its fine resolution; `check_all_kernel`); each costs its length plus `detour`
  (2 m by default) per metre that runs through an obstacle, and the paths are ranked by that
  cost (ties: the lower cluster id). On held-out published instances this ranks pairs
  better than the retrieved lengths alone and than the straight line (docs/benchmarks.md,
  "Motion memory").
* "learned": the encoder proposes each pair's `candidates` nearest clusters (8 by default)
  and only those are checked and ranked as "check-all" ranks them (`learned_kernel`: only
  the candidates' check points are gathered, so the check does not grow with the library;
  ties by latent distance).

The predicted distance comes from the ranked paths (`combine`, by default the memory's;
"mean5" in "paper"):

* "top1" or "mean<n>": the length of the best path, or the mean of the n best (the seed's
  published C++ averages the top 5);
* "verified" (the default of new bundles; "check-all" and "learned" only): the cheapest
  check cost of a -> b's and b -> a's paths and of the straight segment. The planned
  lengths are what the memory knows; the check keeps a path that the new layout blocks
  from standing for the pair;
* "geodesic" ("check-all" and "learned" only): the scene's grid geodesic (`planning.geodesic`,
  no learning; "verified"'s distance where the geodesic's graph does not connect a pair).
  It costs P - 1 Dijkstra searches on the scene's SDF (~30 ms for 4 points, ~40 for 9, ~70
  for 16 on one core, the SDF's build not counted) and ranks pairs better than "verified"
  in the 4- and 9-point cells; `train --combine auto` picks it where it scores higher on
  the training environments, 16-point cells excepted (`choose_distances`).

Without `retrieval`, `predict` keeps its older reading of `combine`: "verified" and
"geodesic" are "check-all" ("learned" when `candidates` is given), "top1" and "mean<n>"
are "paper" ("learned" ordered by clear share with `rerank`).

Only the image encoder's forward pass imports Flax (`encoder.encode`, on the first "paper"
or "learned" call of such a memory): a plan with "check-all", or with a probe-encoder
memory in any mode, never imports it.
"""

from __future__ import annotations

import dataclasses
import numbers
import time

import jax
import jax.numpy as jnp
import numpy as np

from mgmm_jax import aot
from mgmm_jax.errors import MgmmError
from mgmm_jax.memory.dataset import POINT_TOL, cell_pairs
from mgmm_jax.memory.encoder_config import EncoderConfig
from mgmm_jax.memory.raster import RasterConfig, rasterize, scene_geometry
from mgmm_jax.planning.geodesic import GeodesicConfig, geodesic_distances
from mgmm_jax.world.polyline import resample
from mgmm_jax.world.scene import Scene


def pair_index(a: int, b: int, n_points: int) -> int:
    """Index of the ordered pair (a, b) in `cell_pairs(n_points)`."""
    if a == b or not (0 <= a < n_points and 0 <= b < n_points):
        raise MgmmError(f"pair ({a}, {b}): expected two different points in 0..{n_points - 1}")
    return a * (n_points - 1) + (b if b < a else b - 1)


def _query(params, geom, enc: EncoderConfig, rcfg: RasterConfig, wins=None):
    """f32[K,D] every pair's latent of the scene (wins: its `_scene_windows`, made here if
    None, to at least the probes' largest radius)."""
    if enc.kind == "probes":  # each pair reads the occupancy at its probes (`probes.py`)
        from mgmm_jax.memory.probes import probe_query

        if wins is None:
            wins = _scene_windows(geom, rcfg, _radius(enc, 0))
        return probe_query(params, wins[:, None], geom.origin, geom.size, enc.levels)[:, 0]
    from mgmm_jax.memory.encoder import encode  # Flax: only where the image encoder runs

    return encode(params, rasterize(geom, rcfg)[None], enc)[:, 0]


def _distances(lat, centroids):
    """f32[K,...] latent distance of lat f32[K,D] to centroids f32[K,...,D] (no [K,C,D]
    temporary: one pass over the centroids)."""
    c2 = jnp.sum(centroids * centroids, axis=-1)
    dot = jnp.einsum("k...d,kd->k...", centroids, lat)
    return jnp.sqrt(jnp.maximum(c2 - 2.0 * dot + jnp.sum(lat * lat, -1).reshape(
        (-1,) + (1,) * (c2.ndim - 1)), 0.0))


def _latent_distances(params, geom, centroids, cvalid, enc: EncoderConfig, rcfg: RasterConfig,
                      wins=None):
    """(f32[K,C] latent distance of the scene to every cluster (inf: padding), f32[K,D])."""
    lat = _query(params, geom, enc, rcfg, wins)
    return jnp.where(cvalid, _distances(lat, centroids), jnp.inf), lat


def _indexed_nearest(params, geom, centroids, cvalid, index, enc, rcfg, cand: int,
                     nprobe: int, wins=None):
    """(i32[K,cand] clusters, f32[K,cand] latent distances (inf: none)) from the `nprobe`
    lists of `index` (`KeyIndex`) nearest to each pair's latent, exact within them."""
    lat = _query(params, geom, enc, rcfg, wins)
    _, lists = jax.lax.top_k(-_distances(lat, index.coarse), nprobe)  # K,np
    ids = jnp.take_along_axis(index.members, lists[..., None], axis=1).reshape(
        lists.shape[0], -1)  # K,np*M (-1: padding)
    safe = jnp.maximum(ids, 0)
    keys = jnp.take_along_axis(centroids, safe[..., None], axis=1)  # K,np*M,D
    ok = (ids >= 0) & jnp.take_along_axis(cvalid, safe, axis=1)
    d = jnp.where(ok, _distances(lat, keys), jnp.inf)
    neg, j = jax.lax.top_k(-d, cand)
    return jnp.take_along_axis(safe, j, axis=1), -neg


@aot.jit(static_argnames=("enc", "rcfg", "k"))
def retrieve_kernel(params, geom, centroids, cvalid, enc: EncoderConfig, rcfg: RasterConfig,
                    k: int):
    """(i32[K,k] nearest clusters, f32[K,k] latent distances, f32[K,D] latents) of a scene.

    centroids f32[K,C,D]; cvalid bool[K,C].
    """
    d, lat = _latent_distances(params, geom, centroids, cvalid, enc, rcfg)
    neg, idx = jax.lax.top_k(-d, k)
    return idx, -neg, lat


COMBINES = ("verified", "geodesic", "top1")  # and "mean<n>"
CHECKED = ("verified", "geodesic")  # the combinations that need the check costs
RETRIEVALS = ("paper", "check-all", "learned")
LEARNED_CANDIDATES = 8  # clusters per pair the encoder proposes in "learned"
PAPER_COMBINE = "mean5"  # "paper"'s distances: the mean of the 5 nearest (the seed's C++)


def _is_mean(combine: str) -> bool:
    """"mean" (of all k) or "mean<n>", n >= 1."""
    n = combine[4:]
    return combine.startswith("mean") and (n == "" or (n.isdigit() and int(n) >= 1))


def check_combine(combine: str, where: str) -> str:
    """`combine` if it names a distance combination, else MgmmError naming `where`."""
    if combine not in COMBINES and not _is_mean(combine):
        raise MgmmError(f"{where}: unknown distance combination {combine!r} "
                        f"({', '.join(COMBINES)} or mean<n>)")
    return combine


def _is_count(value, low: int) -> bool:
    """Whether `value` is an integer (not a bool) >= low."""
    return (isinstance(value, numbers.Integral) and not isinstance(value, bool)
            and value >= low)


def check_retrieval(retrieval, where: str) -> str:
    """`retrieval` if it names a retrieval mode (`RETRIEVALS`), else MgmmError naming `where`."""
    if not isinstance(retrieval, str) or retrieval not in RETRIEVALS:
        raise MgmmError(f"{where}: unknown retrieval {retrieval!r} (one of "
                        f"{', '.join(RETRIEVALS)})")
    return retrieval


CHECK_SPACING = 0.5  # m between the check points of a retrieved path
# Clusters per pair that "verified" checks in the scene without `retrieval`; None: all of
# them ("check-all"). On held-out random-4 (100 clusters per pair) the encoder's nearest
# 16 / 32 ranked pairs at Spearman 0.820 / 0.827, all of them at 0.862
# (experiments/memory_quality.py, docs/benchmarks.md).
VERIFY_CANDIDATES = None
DETOUR = 2.0  # m of predicted detour per metre of a path that runs through an obstacle
CHECK_WINDOW = 1  # fine pixels around a check point that must hold no obstacle sample


def _radius(enc: EncoderConfig, window: int) -> int:
    """The largest window radius a kernel reads: the check's and the probe encoder's."""
    return max(window, max(enc.levels) if enc.kind == "probes" else 0)


def _scene_windows(geom, rcfg: RasterConfig, radius: int):
    """bool[R+1,F,F]: fine pixels with an obstacle sample within r pixels (Chebyshev), r =
    0..radius: made once per scene for the check and the probes alike."""
    from mgmm_jax.memory.augment import windows
    from mgmm_jax.memory.raster import fine_occupancy, identity_moves

    rot, shift = identity_moves(geom)
    return windows(fine_occupancy(geom, rot, shift, rcfg.fine)[None], radius)[:, 0]


def _blocked(win, geom, pts, mask, rcfg: RasterConfig):
    """i32[...]: check points (pts f32[...,L,2], mask bool[...,L]) on a blocked pixel."""
    from mgmm_jax.memory.augment import path_pixels

    ij = path_pixels(pts.reshape((-1,) + pts.shape[-2:]), geom, rcfg.fine).reshape(pts.shape)
    return jnp.sum(win[ij[..., 1], ij[..., 0]] & mask, axis=-1)


def _scene_window(geom, rcfg: RasterConfig, window: int = 1):
    """bool[F,F]: fine pixels with an obstacle sample within `window` pixels (Chebyshev)."""
    return _scene_windows(geom, rcfg, window)[window]


def _cluster_hits(win, geom, pts, owner, n_pairs: int, n_c: int, rcfg: RasterConfig):
    """i32[K,C] blocked check points of every cluster on the window grid win bool[F,F]."""
    from mgmm_jax.memory.augment import path_pixels

    ij = path_pixels(pts, geom, rcfg.fine)
    hit = win[ij[:, 1], ij[:, 0]].astype(jnp.int32)
    # Sorted segment ids: 0.5 ms for 370k points on XLA:CPU, where cumsum took 7.6 ms.
    per = jax.ops.segment_sum(hit, owner, num_segments=n_pairs * n_c + 1,
                              indices_are_sorted=True)
    return per[:-1].reshape(n_pairs, n_c)


@aot.jit(static_argnames=("enc", "rcfg", "k", "out", "by_cost", "window"))
def ranked_kernel(params, geom, centroids, cvalid, lengths, pts, owner, counts, line, lmask,
                  detour, enc: EncoderConfig, rcfg: RasterConfig, k: int, out: int,
                  by_cost: bool, window: int = 1):
    """Retrieval plus the check of the candidates in the scene, in one call.

    Each pair's k nearest clusters in latent space are the candidates (k = C: all of them).
    Every cluster's check points are looked up in one flat array (no padding of short paths
    to the longest: a 16-point cell's paths are 3-120 m) on the scene's own occupancy grid:
    a point is blocked when an obstacle sample lies within `window` fine pixels (window 1:
    a 3 x 3 window, ~0.35-0.7 m on the 144-pixel grid, about the car's half-width). The
    `out` best candidates are returned, by cost (length + detour x blocked length, ties by
    latent distance; by_cost) or by clear share (then latent distance).

    Args:
        lengths: f32[K,C] cluster lengths (0 for padding); detour: f32[] m per blocked m.
        pts: f32[N,2] the check points of every cluster, cluster after cluster (padding
            last); owner: i32[N] their cluster k * C + c (sorted; K * C for padding);
            counts: f32[K,C] check points per cluster.
        line: f32[K,M,2], lmask: bool[K,M] each pair's straight segment's check points.

    Returns:
        (idx i32[K,out], latent distance f32[K,out] (inf: padding), clear share f32[K,out]
        (-1: padding), cost f32[K,out] (inf: padding or not by_cost), i32[K] blocked check
        points of the straight segments).
    """
    n_pairs, n_c = counts.shape
    wins = _scene_windows(geom, rcfg, _radius(enc, window))
    win = wins[window]
    d, _ = _latent_distances(params, geom, centroids, cvalid, enc, rcfg, wins)
    if k < n_c:  # only the k nearest are candidates
        kth = -jax.lax.top_k(-d, k)[0][:, -1:]
        d_cand = jnp.where(d <= kth, d, jnp.inf)
    else:
        d_cand = d
    hits = _cluster_hits(win, geom, pts, owner, n_pairs, n_c, rcfg)
    real = jnp.isfinite(d_cand)
    clear = jnp.where(real, 1.0 - hits / jnp.maximum(counts, 1.0), -1.0)
    if by_cost:
        cost = jnp.where(real, lengths + detour * CHECK_SPACING * hits, jnp.inf)
        # Latent distances are O(1); 1e-4 of one only breaks ties of equal cost.
        key = cost + 1e-4 * jnp.where(real, d_cand, 0.0)
    else:
        cost = jnp.full(d.shape, jnp.inf)
        key = jnp.where(real, -jnp.round(clear, 2) * 1e3 + jnp.minimum(d_cand, 1e2), jnp.inf)
    _, idx = jax.lax.top_k(-key, out)

    def take(a):
        return jnp.take_along_axis(a, idx, axis=1)

    return idx, take(d_cand), take(clear), take(cost), _blocked(win, geom, line, lmask, rcfg)


@aot.jit(static_argnames=("rcfg", "out", "window"))
def check_all_kernel(geom, cvalid, lengths, pts, owner, counts, line, lmask, detour,
                     rcfg: RasterConfig, out: int, window: int = 1):
    """"check-all": every cluster of every pair checked in the scene, no encoder.

    The check of `ranked_kernel` (the same check points, window and cost: length + detour x
    blocked length) over all clusters; the `out` cheapest of each pair are returned (ties:
    the lower cluster id).

    Args:
        cvalid: bool[K,C] real clusters; lengths: f32[K,C] (0 for padding); detour: f32[].
        pts, owner, counts, line, lmask: as `ranked_kernel` takes them.

    Returns:
        (idx i32[K,out], clear share f32[K,out] (-1: padding), cost f32[K,out] (inf:
        padding), i32[K] blocked check points of the straight segments).
    """
    n_pairs, n_c = counts.shape
    win = _scene_windows(geom, rcfg, window)[window]
    hits = _cluster_hits(win, geom, pts, owner, n_pairs, n_c, rcfg)
    clear = jnp.where(cvalid, 1.0 - hits / jnp.maximum(counts, 1.0), -1.0)
    cost = jnp.where(cvalid, lengths + detour * CHECK_SPACING * hits, jnp.inf)
    neg, idx = jax.lax.top_k(-cost, out)
    return (idx, jnp.take_along_axis(clear, idx, axis=1), -neg,
            _blocked(win, geom, line, lmask, rcfg))


@aot.jit(static_argnames=("enc", "rcfg", "cand", "out", "lmax", "window", "nprobe"))
def learned_kernel(params, geom, centroids, cvalid, lengths, pts, starts, counts, line, lmask,
                   detour, enc: EncoderConfig, rcfg: RasterConfig, cand: int, out: int,
                   lmax: int, window: int = 1, index=None, nprobe: int = 0):
    """"learned": the encoder's `cand` nearest clusters of each pair, and only those checked.

    The candidates' check points are gathered from the flat array (cluster k * C + c's run
    from starts[k, c], counts[k, c] of them, at most `lmax`), so the work grows with K x
    cand, not with the library: a pair may store any number of paths. Costs and the check
    are `ranked_kernel`'s; the `out` (<= cand) cheapest are returned, ties by latent
    distance. With `index` (a `KeyIndex`), the candidates are the nearest within its
    `nprobe` lists nearest to the pair's latent (approximate), not over every cluster.

    Returns:
        (idx i32[K,out], latent distance f32[K,out] (inf: padding), clear share f32[K,out],
        cost f32[K,out], i32[K] blocked check points of the straight segments).
    """
    wins = _scene_windows(geom, rcfg, _radius(enc, window))
    if index is None:
        d, _ = _latent_distances(params, geom, centroids, cvalid, enc, rcfg, wins)
        neg, idx = jax.lax.top_k(-d, cand)
        dc = -neg
    else:
        idx, dc = _indexed_nearest(params, geom, centroids, cvalid, index, enc, rcfg, cand,
                                   nprobe, wins)

    def take(a, i=idx):
        return jnp.take_along_axis(a, i, axis=1)

    n = take(counts)
    j = jnp.arange(lmax)
    mask = j < n[..., None]
    p = pts[jnp.where(mask, take(starts)[..., None] + j, 0)]  # K,cand,L,2
    win = wins[window]
    hits = _blocked(win, geom, p, mask, rcfg)
    real = jnp.isfinite(dc)
    clear = jnp.where(real, 1.0 - hits / jnp.maximum(n, 1.0), -1.0)
    cost = jnp.where(real, take(lengths) + detour * CHECK_SPACING * hits, jnp.inf)
    # Latent distances are O(1); 1e-4 of one only breaks ties of equal cost.
    _, o = jax.lax.top_k(-(cost + 1e-4 * jnp.where(real, dc, 0.0)), out)
    return (take(idx, o), take(dc, o), take(clear, o), take(cost, o),
            _blocked(win, geom, line, lmask, rcfg))


@dataclasses.dataclass(frozen=True)
class Prediction:
    """Every pair's retrieval for one scene.

    Attributes:
        distances: f64[P,P] predicted a -> b distance (memory point order), 0 on the diagonal.
        top: i64[K,k] retrieved clusters per pair (pair order of `cell_pairs`), best first
            (-1: fewer than k clusters).
        latent_distance: f64[K,k] their distance in the pair's latent space (inf: padding;
            NaN everywhere in "check-all", which runs no encoder).
        clear: f64[K,k] share of each returned path that is clear in the scene (NaN where
            the prediction did not check it: "paper", and padding).
        seconds: wall time of the prediction (raster, encoder and/or check, ranking).
        ids: i64[P,P,k] the same clusters by point pair (memory point order): ids[a, b] are
            the memory's path ids behind `paths(a, b)`, best first, -1 where fewer (and on
            the diagonal).
        scores: f64[P,P,k] the score each was ranked by, lower first: the check cost (m)
            where the paths were checked ("check-all", "learned"), the latent distance in
            "paper", 1 - the clear share with `rerank`; inf where ids is -1.
        retrieval: the mode that ranked them (`RETRIEVALS`); combine: the distances'
            combination.
    """

    memory: Memory
    distances: np.ndarray
    top: np.ndarray
    latent_distance: np.ndarray
    clear: np.ndarray
    seconds: float
    ids: np.ndarray
    scores: np.ndarray
    retrieval: str
    combine: str

    def paths(self, a: int, b: int) -> list[np.ndarray]:
        """Up to k xy polylines f64[n,2] from point a to point b, best first."""
        k = pair_index(int(a), int(b), len(self.memory.points))
        return [self.memory.path(k, int(c)) for c in self.top[k] if c >= 0]


@dataclasses.dataclass(frozen=True)
class KeyTower:
    """How a memory makes the latent key of a path (`memory.ranking`): an MLP (hidden
    `width`) of the path's footprint (metres of it in each of `grid` x `grid` squares over
    the square of side `size` m from `origin`, from check points every `spacing` m) and its
    length / size. The stored paths' keys are the memory's centroids.

    Attributes:
        params: the MLP's parameter pytree (float32, Flax's Dense layout).
    """

    params: dict
    grid: int
    width: int
    origin: tuple
    size: float
    spacing: float

    def as_dict(self) -> dict:
        """The settings (everything but the parameters), JSON-ready."""
        return {"grid": self.grid, "width": self.width, "origin": list(self.origin),
                "size": self.size, "spacing": self.spacing}


@dataclasses.dataclass
class Memory:
    """A cell's trained motion memory.

    Attributes:
        cell: e.g. "maze-9".
        points: f64[P,2] the cell's points (goalPosition order), the memory's fingerprint.
        robot: the robot the experiences were made with.
        encoder, raster: the settings the parameters belong to.
        params: the encoders' parameter pytree (float32).
        centroids: f32[K,C,D] cluster centroids per pair (C padded).
        cvalid: bool[K,C] real clusters.
        lengths: f32[K,C] mean planned length of each cluster's experiences.
        path_offsets: i64[K*C+1]; path_xy: f32[N,2]: cluster c of pair k's path is
            path_xy[path_offsets[k*C+c]:path_offsets[k*C+c+1]].
        combine: how `predict` makes the distances ("verified", "geodesic", "top1" or
            "mean<n>").
        detour: "verified"'s m of detour per blocked m (chosen on training environments,
            `choose_detour`).
        geodesic: the settings of "geodesic"'s grid geodesic.
        keys: the key tower that made the centroids from the paths (`memory.ranking`;
            None: the centroids are the seed's mean latents of each path's environments).
        index: an approximate index of the centroids that "learned" searches instead of
            all of them (`memory.index.KeyIndex`, for large libraries; not stored in
            bundles).
        meta: free information (training settings, versions, timings).
    """

    cell: str
    points: np.ndarray
    robot: str
    encoder: EncoderConfig
    raster: RasterConfig
    params: dict
    centroids: np.ndarray
    cvalid: np.ndarray
    lengths: np.ndarray
    path_offsets: np.ndarray
    path_xy: np.ndarray
    combine: str = "verified"
    detour: float = DETOUR
    geodesic: GeodesicConfig = dataclasses.field(default_factory=GeodesicConfig)
    meta: dict = dataclasses.field(default_factory=dict)
    keys: KeyTower | None = None
    index: object = None

    def __post_init__(self):
        self._device = None
        self._check = None
        self._start = None
        self._index = None

    def __repr__(self) -> str:
        """One short line (the arrays and parameters are left out), e.g. "Memory(cell='maze-9',
        robot='car', points=9, pairs=72, paths_per_pair=50, combine='geodesic', detour=2)"."""
        per = np.asarray(self.cvalid).sum(axis=1)
        paths = (f"{per.min()}" if per.min() == per.max() else f"{per.min()}-{per.max()}") \
            if per.size else "0"
        return (f"Memory(cell={self.cell!r}, robot={self.robot!r}, points={len(self.points)}, "
                f"pairs={self.n_pairs}, paths_per_pair={paths}, combine={self.combine!r}, "
                f"detour={self.detour:g})")

    @property
    def latent(self) -> int:
        return self.encoder.latent

    @property
    def n_pairs(self) -> int:
        return int(self.centroids.shape[0])

    @property
    def pairs(self) -> np.ndarray:
        return cell_pairs(len(self.points))

    def pruned(self, max_clusters: int) -> Memory:
        """This memory with at most `max_clusters` clusters per pair (the first ones: with
        one cluster per experience, those of the first training environments). The
        parameters are kept; only the library of paths shrinks (a bundle's size budget)."""
        if max_clusters < 1:
            raise MgmmError(f"memory {self.cell}: max_clusters must be >= 1, got {max_clusters}")
        n = min(int(max_clusters), self.centroids.shape[1])
        k = self.n_pairs
        flat = [self.path(i, j) for i in range(k) for j in range(n)]
        off = np.concatenate([[0], np.cumsum([len(q) for q in flat])]).astype(np.int64)
        xy = np.concatenate([q.reshape(-1, 2) for q in flat]).astype(np.float32)
        meta = dict(self.meta, pruned_to=n)
        return dataclasses.replace(self, centroids=self.centroids[:, :n], cvalid=self.cvalid[:, :n],
                                   lengths=self.lengths[:, :n], path_offsets=off, path_xy=xy,
                                   meta=meta, index=None)  # an index names the dropped too

    def path(self, k: int, c: int) -> np.ndarray:
        n = self.centroids.shape[1]
        i = k * n + c
        return np.asarray(self.path_xy[self.path_offsets[i]:self.path_offsets[i + 1]],
                          np.float64)

    def _dev(self):
        if self._device is None:
            self._device = jax.device_put((self.params, np.asarray(self.centroids, np.float32),
                                           np.asarray(self.cvalid, bool)))
        return self._device

    def match(self, scene: Scene) -> np.ndarray:
        """i64[P]: the memory point of the scene's start and each goal; MgmmError naming the
        scene, the cell and the first point that matches none."""
        pos = np.concatenate([np.asarray(scene.start, np.float64)[None, :2],
                              np.asarray(scene.goals, np.float64)[:, :2]])
        out = []
        for i, p in enumerate(pos):
            d = np.linalg.norm(self.points - p, axis=1)
            if d.min() > POINT_TOL:
                what = "start" if i == 0 else f"goal {i - 1}"
                raise MgmmError(f"scene {scene.name!r}: {what} at {np.round(p, 3).tolist()} is "
                                f"not a point of memory {self.cell} (nearest "
                                f"{np.round(self.points[d.argmin()], 3).tolist()}, "
                                f"{d.min():.2f} m away)")
            out.append(int(d.argmin()))
        out = np.asarray(out)
        if len(set(out.tolist())) != len(self.points):
            missing = sorted(set(range(len(self.points))) - set(out.tolist()))
            raise MgmmError(f"scene {scene.name!r}: {len(pos)} start/goal positions do not "
                            f"cover the {len(self.points)} points of memory {self.cell} "
                            f"(point {missing[0] if missing else '?'} "
                            f"{self.points[missing[0]].tolist() if missing else ''} missing)")
        return out

    def combined(self, top: np.ndarray, combine: str | None = None) -> np.ndarray:
        """f64[K] predicted distance of each pair from its retrieved clusters."""
        combine = combine or self.combine
        lens = np.where(top >= 0, self.lengths[np.arange(len(top))[:, None],
                                               np.maximum(top, 0)], np.nan)
        if combine == "top1":
            return lens[:, 0].astype(np.float64)
        if _is_mean(combine):
            n = int(combine[4:] or top.shape[1])
            return np.nanmean(lens[:, :n], axis=1).astype(np.float64)
        raise MgmmError(f"memory {self.cell}: unknown distance combination {combine!r} "
                        f"({', '.join(COMBINES)} or mean<n>)")

    def _checks(self):
        """The check points, every `CHECK_SPACING` m, of every cluster path (flat: f32[N,2],
        their cluster i32[N], sorted, K * C for padding; counts f32[K,C]) and of every pair's
        straight segment (f32[K,M,2], bool[K,M]), the cluster lengths f32[K,C] (0 for
        padding) and bool[K,C] real clusters, on the device."""
        if getattr(self, "_check", None) is None:
            k, c = self.cvalid.shape
            res = [resample(self.path(i, j), CHECK_SPACING) if self.cvalid[i, j]
                   else np.zeros((0, 2)) for i in range(k) for j in range(c)]
            n = np.array([len(r) for r in res], np.int64)
            counts = n.astype(np.float32).reshape(k, c)
            m = int(n.sum())  # not counts.sum(): float32 miscounts past 2^24 points
            pts = np.zeros((max(-(-m // 8192), 1) * 8192, 2), np.float32)
            if m:
                pts[:m] = np.concatenate([r for r in res if len(r)])
            owner = np.full(len(pts), k * c, np.int32)
            owner[:m] = np.repeat(np.arange(k * c), n)
            pr = self.pairs
            lines = [resample(self.points[[a, b]], CHECK_SPACING) for a, b in pr]
            n_l = max(64, -(-max(len(r) for r in lines) // 64) * 64)
            line = np.zeros((k, n_l, 2), np.float32)
            lm = np.zeros((k, n_l), bool)
            for i, r in enumerate(lines):
                line[i, :len(r)], lm[i, :len(r)] = r, True
            lens = np.nan_to_num(np.asarray(self.lengths, np.float32), nan=0.0)
            self._check = jax.device_put((pts, owner, counts, line, lm, lens,
                                          np.asarray(self.cvalid, bool)))
        return self._check

    def _mode(self, retrieval, combine, candidates, rerank) -> tuple[str, str, bool]:
        """(retrieval mode, distance combination, ordered by clear share) of a `predict`
        call; MgmmError for a combination the mode cannot make."""
        where = f"memory {self.cell}"
        if retrieval is None:  # the older reading of `combine` alone
            how = check_combine(combine or self.combine, where)
            if how in CHECKED:
                return ("check-all" if candidates is None else "learned"), how, False
            return ("learned", how, True) if rerank else ("paper", how, False)
        mode = check_retrieval(retrieval, where)
        how = check_combine(combine or (PAPER_COMBINE if mode == "paper" else self.combine),
                            where)
        if rerank:
            raise MgmmError(f"{where}: rerank orders the encoder's nearest clusters by their "
                            f"clear share, without retrieval=; with retrieval={mode!r} give "
                            "rerank=0 (retrieval='learned' checks the encoder's candidates)")
        if mode == "paper" and how in CHECKED:
            raise MgmmError(f"{where}: retrieval 'paper' checks nothing in the scene, so its "
                            f"distances are top1 or mean<n>, not {how!r} (use 'check-all' "
                            "or 'learned')")
        if mode == "check-all" and candidates is not None:
            raise MgmmError(f"{where}: candidates={candidates!r} is the encoder's proposals "
                            "of retrieval 'learned'; 'check-all' checks every stored path")
        return mode, how, False

    def _starts(self):
        """(i32[K,C] where each cluster's check points start in `_checks`' flat array, on
        the device; the most check points of any cluster, rounded up to 64)."""
        if getattr(self, "_start", None) is None:
            counts = np.asarray(self._checks()[2]).astype(np.int64)
            starts = (np.cumsum(counts.reshape(-1)) - counts.reshape(-1)).reshape(counts.shape)
            lmax = max(64, -(-int(counts.max(initial=1)) // 64) * 64)
            self._start = (jax.device_put(starts.astype(np.int32)), lmax)
        return self._start

    def predict(self, scene: Scene, k: int | None = 5, combine: str | None = None,
                rerank: int = 0, candidates: int | None = VERIFY_CANDIDATES,
                detour: float | None = None, window: int = CHECK_WINDOW,
                retrieval: str | None = None) -> Prediction:
        """Retrieve every pair's k best stored paths for a scene (see the module doc).

        Args:
            k: paths returned per pair (None: every stored path of each pair).
            retrieval: "paper" (the encoder's nearest, nothing checked), "check-all" (every
                stored path checked in the scene, no encoder) or "learned" (the encoder's
                `candidates` nearest checked); None: from `combine`, as the module doc says.
            combine: the distances (None: the memory's; "mean5" in "paper"): "top1",
                "mean<n>" (the lengths of the best paths), "verified" (the cheapest check
                cost of a -> b's and b -> a's paths and the straight segment, a reversed
                path being the same geometry) or "geodesic" (the scene's grid geodesic, the
                memory's `geodesic` settings, the scene's SDF grid built once per scene and
                cached; "verified"'s where the geodesic does not connect a pair).
            candidates: the clusters per pair the encoder proposes in "learned" (None: 8,
                `LEARNED_CANDIDATES`; raised to k where k is larger; with k None all of them
                are returned, -1 after); without `retrieval`, giving it with
                "verified"/"geodesic" means "learned".
            detour: m of predicted detour per metre of a checked path that runs through an
                obstacle (None: the memory's).
            rerank: without `retrieval`, with "top1"/"mean<n>": if > k, take that many
                nearest clusters and order them by how clear their path is in the scene
                (then by latent distance).

        Raises:
            MgmmError: a scene of another cell (`match`), k < 1, an unknown retrieval or
                combination, a combination its mode cannot make ("paper" with "verified" or
                "geodesic"), candidates with "check-all", rerank with a retrieval.
        """
        t0 = time.perf_counter()
        self.match(scene)
        where = f"memory {self.cell}"
        detour = self.detour if detour is None else float(detour)
        n_c = self.centroids.shape[1]
        if k is not None and not _is_count(k, 1):
            raise MgmmError(f"{where}: k must be an integer >= 1 or None (every stored "
                            f"path), got {k!r}")
        if candidates is not None and not _is_count(candidates, 1):
            raise MgmmError(f"{where}: candidates must be an integer >= 1, got {candidates!r}")
        if not _is_count(rerank, 0):
            raise MgmmError(f"{where}: rerank must be an integer >= 0, got {rerank!r}")
        mode, how, by_clear = self._mode(retrieval, combine, candidates, rerank)
        width = n_c if k is None else int(k)  # the columns returned (-1 beyond n_c)
        kk = min(width, n_c)
        if _is_mean(how):
            n_comb = int(how[4:] or kk)  # "mean": of the k returned
        else:
            n_comb = 1 if how == "top1" else kk
        need = min(max(kk, n_comb), n_c)  # the columns the distances read
        if by_clear:
            kq = out = min(max(kk, n_comb, int(rerank)), n_c)
        elif mode == "learned":
            cand = LEARNED_CANDIDATES if candidates is None else int(candidates)
            # at least k candidates; with k None, the candidates are what is returned
            kq, out = min(max(1 if k is None else kk, cand), n_c), need
        else:
            kq = out = need
        geom = scene_geometry(scene, self.raster)
        nan = np.full((self.n_pairs, out), np.nan)
        if mode == "paper":
            params, cents, cvalid = self._dev()
            idx, dist, _ = retrieve_kernel(params, geom, cents, cvalid, self.encoder,
                                           self.raster, kq)
            dist = np.asarray(dist, np.float64)
            score, clear, cost, line_hits = dist, nan, None, None
        else:
            pts, owner, counts, line, lmask, lens, valid = self._checks()
            if mode == "check-all":
                idx, clear, cost, line_hits = check_all_kernel(
                    geom, valid, lens, pts, owner, counts, line, lmask, np.float32(detour),
                    self.raster, out, int(window))
                cost = np.asarray(cost, np.float64)
                dist, score = nan, cost
            elif by_clear:
                params, cents, cvalid = self._dev()
                idx, dist, clear, cost, line_hits = ranked_kernel(
                    params, geom, cents, cvalid, lens, pts, owner, counts, line, lmask,
                    np.float32(detour), self.encoder, self.raster, kq, out, False,
                    int(window))
                dist, cost = np.asarray(dist, np.float64), np.asarray(cost, np.float64)
                score = cost
            else:
                params, cents, cvalid = self._dev()
                starts, lmax = self._starts()
                if self.index is not None and self._index is None:
                    self._index = jax.device_put(self.index)
                got = learned_kernel(params, geom, cents, cvalid, lens, pts, starts, counts,
                                     line, lmask, np.float32(detour), self.encoder,
                                     self.raster, kq, min(out, kq), lmax, int(window),
                                     self._index,
                                     0 if self.index is None else self.index.nprobe)
                pad = out - min(out, kq)  # k None: the candidates, then -1
                idx, dist, clear, cost = (np.pad(np.asarray(a, np.float64), ((0, 0), (0, pad)),
                                                 constant_values=v)
                                          for a, v in zip(got[:4], (0, np.inf, -1.0, np.inf)))
                line_hits = got[4]
                score = cost
            clear = np.asarray(clear, np.float64)
            if by_clear:
                score = 1.0 - clear
        real = np.isfinite(cost if mode == "check-all" else dist)
        idx = np.where(real, np.asarray(idx).astype(np.int64), -1)
        clear = np.where(real, clear, np.nan)
        score = np.where(real, score, np.inf)
        pr = self.pairs
        if how in CHECKED:
            straight = (np.linalg.norm(self.points[pr[:, 1]] - self.points[pr[:, 0]], axis=1)
                        + detour * CHECK_SPACING * np.asarray(line_hits, np.float64))
            flat = np.minimum(cost[:, 0], straight)
        else:
            flat = self.combined(idx, how)
        p = len(self.points)
        d = np.zeros((p, p))
        d[pr[:, 0], pr[:, 1]] = flat
        if how in CHECKED:
            # A path reversed is the same geometry, so b -> a's candidates bound a -> b too;
            # our planned lengths differ by direction only through the planner's noise.
            d = np.minimum(d, d.T)
        if how == "geodesic":
            from mgmm_jax.world.sdf import scene_sdf

            g = geodesic_distances(scene_sdf(scene), self.points, self.geodesic)
            d = np.where(np.isfinite(g), g, d)

        def cols(a, fill):  # the first kk columns, padded to `width`
            a = a[:, :kk]
            return np.pad(a, ((0, 0), (0, width - a.shape[1])), constant_values=fill)

        top, score = cols(idx, -1), cols(score, np.inf)
        ids = np.full((p, p, width), -1, np.int64)
        scores = np.full((p, p, width), np.inf)
        ids[pr[:, 0], pr[:, 1]], scores[pr[:, 0], pr[:, 1]] = top, score
        return Prediction(memory=self, distances=d, top=top,
                          latent_distance=cols(dist, np.inf), clear=cols(clear, np.nan),
                          seconds=time.perf_counter() - t0, ids=ids, scores=scores,
                          retrieval=mode, combine=how)


# --------------------------------------------------------------------------- building

# m of detour per blocked m that `choose_detour` tries. 0.25 and 0.5 joined when three of
# the four 4-point memories chose 1, the grid's end.
DETOURS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)
DETOUR_FOLDS = 5


def _with_experiences(exps) -> list:
    return [x for x in exps if x.ok.any()]


def _detour_scores(mem: Memory, exps, folds: int, detours) -> dict | None:
    """{detour: cross-validated Spearman median} (`choose_detour`) over `exps` (environments
    with experiences); None when there are fewer than 2 * `folds` of them."""
    from mgmm_jax.memory.metrics import planned_lengths, spearman_median

    if folds < 2 or len(exps) < 2 * folds:
        return None
    ok = np.stack([x.ok for x in exps])  # E,K
    n_c = mem.cvalid.shape[1]
    # env[k, c]: the environment of cluster c of pair k (-1: none).
    env = np.full(mem.cvalid.shape, -1)
    for k in range(ok.shape[1]):
        own = np.flatnonzero(ok[:, k])[:n_c]
        env[k, :len(own)] = own
    fold = np.arange(len(exps)) * folds // len(exps)
    truth = planned_lengths(exps)
    pr = mem.pairs
    pred = {d: np.zeros(truth.shape) for d in detours}
    for f in range(folds):
        keep = mem.cvalid & (env >= 0) & (fold[np.maximum(env, 0)] != f)
        lib = dataclasses.replace(mem, cvalid=keep)
        for i in np.flatnonzero(fold == f):
            for d in detours:
                pred[d][i] = lib.predict(exps[i].scene, combine="verified",
                                         detour=d).distances[pr[:, 0], pr[:, 1]]
    return {d: spearman_median(pred[d], truth) for d in detours}


def choose_detour(mem: Memory, exps, folds: int = DETOUR_FOLDS, detours=DETOURS,
                  log=None) -> float:
    """The "verified" detour that ranks pairs best on the memory's own training environments,
    by cross-validation: `exps` (the environments the memory was built from, in its order;
    with one cluster per experience, cluster c of a pair is its c-th environment with an
    experience) are split into `folds` contiguous folds, and each fold is scored against a
    copy of `mem` whose library lacks that fold's clusters, by the Spearman median (of
    `metrics`) over every environment of every fold.

    Returns the best detour (ties: the smaller); `mem.detour` when there are fewer than
    2 * `folds` environments with experiences.
    """
    exps = _with_experiences(exps)
    scores = _detour_scores(mem, exps, folds, detours)
    return mem.detour if scores is None else _best_detour(scores, len(exps), folds, log)


def _best_detour(scores: dict, n_env: int, folds: int, log) -> float:
    """The best-scoring detour (ties: the smaller), logged with every score."""
    best = max(scores, key=lambda d: (scores[d], -d))
    if log:
        log(f"detour: {best:g} (Spearman over {n_env} training environments, {folds} folds "
            "each against a library of the others: "
            + ", ".join(f"{d:g}: {v:.3f}" for d, v in scores.items()) + ")")
    return float(best)


# `choose_distances` considers the geodesic only for cells of at most this many points.
# Warm medians on one core, the scene's SDF already built: the 4-point predict with the
# geodesic 27-37 ms against 3.5-4.3 ms "verified" (published 100-129); the geodesic alone
# 39-44 ms for 9 points and 65-71 ms for 16 (generated scenes); a 16-point predict has a
# 20 ms budget (all 240 pairs), so 16-point cells keep "verified".
GEODESIC_AUTO_POINTS = 9


def choose_distances(mem: Memory, exps, folds: int = DETOUR_FOLDS, detours=DETOURS,
                     log=None) -> tuple[str, float]:
    """(combine, detour) for a memory, chosen on its own training environments `exps`.

    The detour as `choose_detour` chooses it; then "geodesic" if the cell has at most
    `GEODESIC_AUTO_POINTS` points and the geodesic's Spearman median over the same
    environments is higher than "verified"'s cross-validated one at that detour (the
    geodesic learns nothing from them, so it needs no folds), else "verified". With fewer
    than 2 * `folds` environments: (mem.combine, mem.detour).
    """
    from mgmm_jax.memory.metrics import planned_lengths, spearman_median
    from mgmm_jax.world.sdf import scene_sdf

    exps = _with_experiences(exps)
    scores = _detour_scores(mem, exps, folds, detours)
    if scores is None:
        return mem.combine, mem.detour
    best = _best_detour(scores, len(exps), folds, log)
    if len(mem.points) > GEODESIC_AUTO_POINTS:
        return "verified", best
    pr = mem.pairs
    truth = planned_lengths(exps)
    geo = np.stack([geodesic_distances(scene_sdf(x.scene), mem.points, mem.geodesic)
                    [pr[:, 0], pr[:, 1]] for x in exps])
    g = spearman_median(np.where(np.isfinite(geo), geo, 1e3), truth)  # unconnected: last
    how = "geodesic" if g > scores[best] else "verified"
    if log:
        log(f"distances: {how} (Spearman over the training environments: geodesic {g:.3f}, "
            f"verified {scores[best]:.3f} cross-validated)")
    return how, best


def simplify(xy: np.ndarray, tol: float = 0.05) -> np.ndarray:
    """Douglas-Peucker: the fewest vertices of xy f64[n,2] within tol metres (ends kept)."""
    xy = np.asarray(xy, np.float64)
    if len(xy) <= 2:
        return xy.copy()
    keep = np.zeros(len(xy), bool)
    keep[[0, -1]] = True
    stack = [(0, len(xy) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, b = xy[i], xy[j]
        ab = b - a
        q = xy[i + 1:j] - a
        n = np.hypot(*ab)
        d = (np.abs(ab[0] * q[:, 1] - ab[1] * q[:, 0]) / n if n > 0
             else np.linalg.norm(q, axis=1))
        m = int(d.argmax())
        if d[m] > tol:
            keep[i + 1 + m] = True
            stack += [(i, i + 1 + m), (i + 1 + m, j)]
    return xy[keep]


def build_memory(exps, labels: np.ndarray, cent: np.ndarray, params, cfg, cell: str,
                 robot: str = "car", combine: str = "verified", path_tol: float = 0.05,
                 meta: dict | None = None) -> Memory:
    """A Memory from training: one cluster per label of each pair.

    Args:
        exps: the training `EnvExperiences`.
        labels: i32[E,K] cluster labels (`training.cluster_labels`).
        cent: f32[E,K,D] experience centroids (`training.centroids`).
        params: trained parameters; cfg: their `TrainConfig`.
    """
    e, k = labels.shape
    n_c = max(int(labels.max()) + 1, 1)
    d = cent.shape[-1]
    cents = np.zeros((k, n_c, d), np.float32)
    cvalid = np.zeros((k, n_c), bool)
    lengths = np.full((k, n_c), np.nan, np.float32)
    paths = [[np.zeros((0, 2))] * n_c for _ in range(k)]
    for j in range(k):
        for c in range(int(labels[:, j].max()) + 1):
            mem = np.flatnonzero(labels[:, j] == c)
            if not len(mem):
                continue
            ln = np.array([exps[i].length[j] for i in mem], np.float64)
            cents[j, c] = cent[mem, j].mean(axis=0)
            cvalid[j, c] = True
            lengths[j, c] = ln.mean()
            rep = mem[int(np.argmin(np.abs(ln - ln.mean())))]
            paths[j][c] = simplify(exps[rep].paths[j], path_tol)
    flat = [p for row in paths for p in row]
    off = np.concatenate([[0], np.cumsum([len(p) for p in flat])]).astype(np.int64)
    xy = np.concatenate([p.reshape(-1, 2) for p in flat]).astype(np.float32)
    return Memory(cell=cell, points=np.asarray(exps[0].points, np.float64), robot=robot,
                  encoder=cfg.encoder, raster=cfg.raster,
                  params=jax.tree_util.tree_map(np.asarray, params), centroids=cents,
                  cvalid=cvalid, lengths=lengths, path_offsets=off, path_xy=xy,
                  combine=combine, meta=dict(meta or {}))
