"""Hallucinated variants of an environment (the seed's augmentation), jitted and keyed.

A variant moves every movable obstacle: obstacles near the focus path (or all of them, when
one variant serves every pair of the environment) are moved slightly (a Gaussian shift and
turn), the others are shuffled at random with probability `shuffle` (a uniform shift within
`reach` metres, kept inside the world, and a uniform turn). Fixed walls never move; very
large obstacles (rings, long walls) are only jittered.

A variant is valid for a pair when the moved obstacles come no closer to the pair's path than
the original obstacles did, measured on the fine occupancy grid at three levels: a path point
whose (2r+1)^2 pixel window (r = 0, 1, ..., ceil(clear / cell)) held no obstacle sample in the
original must hold none in the variant. With the default grid (0.26 m pixels) and sample
spacing (0.15 m) that means: where the original path had >= ~1.1 m of clearance, the
variant keeps >= ~0.44 m (the car's half-width, 0.45 m); nowhere does an obstacle move onto
the path. Invalid variants are not dropped (fixed shapes) but flagged per pair in `valid`,
so one image can serve every pair whose path it keeps clear.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from mgmm_jax.memory.raster import (
    RasterConfig,
    SceneGeom,
    identity_moves,
    occupancy,
    point_pixels,
    pool_image,
)


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Attributes:
        jitter: m, standard deviation of the slight shift of near obstacles.
        turn: rad, standard deviation of their slight turn.
        shuffle: probability that an obstacle that is not near (and not big) is shuffled.
        reach: m, a shuffled obstacle's shift is uniform in [-reach, reach]^2.
        clear: m, the clearance the check protects (the car's half-width).
        check_spacing: m between the path points the check looks at.
    """

    jitter: float = 0.2
    turn: float = 0.05
    shuffle: float = 0.2
    reach: float = 12.0
    clear: float = 0.45
    check_spacing: float = 0.3


def check_levels(cfg: AugmentConfig, rcfg: RasterConfig, size: float = 50.0) -> int:
    """Largest window radius (pixels) of the clearance check."""
    return max(1, math.floor(cfg.clear / (size / rcfg.fine)))


def sample_moves(key, geom: SceneGeom, near, cfg: AugmentConfig):
    """(rot f32[O,2], shift f32[O,2]) of one variant.

    Args:
        key: PRNG key.
        geom: one environment.
        near: f32[O] 1 for obstacles near the focus path (only jittered), else 0.
        cfg: settings.
    """
    o = geom.center.shape[0]
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    small_shift = cfg.jitter * jax.random.normal(k1, (o, 2))
    small_turn = cfg.turn * jax.random.normal(k2, (o,))
    shuffled = ((jax.random.uniform(k3, (o,)) < cfg.shuffle) & (near < 0.5)
                & (geom.big < 0.5))
    far_shift = jax.random.uniform(k4, (o, 2), minval=-cfg.reach, maxval=cfg.reach)
    far_turn = jax.random.uniform(k5, (o,), minval=-jnp.pi, maxval=jnp.pi)
    shift = jnp.where(shuffled[:, None], far_shift, small_shift) * geom.movable[:, None]
    turn = jnp.where(shuffled, far_turn, small_turn) * geom.movable
    # Keep every centre inside the world, so nothing is shuffled out of sight.
    new = jnp.clip(geom.center + shift, geom.origin, geom.origin + geom.size)
    return jnp.stack([jnp.cos(turn), jnp.sin(turn)], axis=-1), new - geom.center


def windows(occ, levels: int):
    """bool[levels+1,M,F,F]: any occupied pixel within Chebyshev radius r, r = 0..levels.

    Each level dilates the previous one by one pixel with shifted maxima along each axis
    (separable; `lax.reduce_window` was ~5x slower on XLA:CPU).
    """
    out = [occ]
    cur = occ
    for _ in range(levels):
        p = jnp.pad(cur, ((0, 0), (1, 1), (0, 0)))
        cur = jnp.maximum(jnp.maximum(p[:, :-2], p[:, 1:-1]), p[:, 2:])
        p = jnp.pad(cur, ((0, 0), (0, 0), (1, 1)))
        cur = jnp.maximum(jnp.maximum(p[:, :, :-2], p[:, :, 1:-1]), p[:, :, 2:])
        out.append(cur)
    return jnp.stack(out) > 0


def path_pixels(paths, geom: SceneGeom, fine: int):
    """i32[...,K,L,2] (column, row) fine pixel of each check point f32[...,K,L,2]."""
    scale = fine / geom.size
    origin = geom.origin
    if paths.ndim == 4:  # a batch of environments
        scale, origin = scale[:, None, None, None], origin[:, None, None, :]
    return jnp.clip(jnp.floor((paths - origin) * scale).astype(jnp.int32), 0, fine - 1)


def batch_variants(keys, geom: SceneGeom, paths, pmask, near, n: int, cfg: AugmentConfig,
                   rcfg: RasterConfig):
    """n variants of each of B environments in one go.

    Args:
        keys: u32[B,2] one key per environment.
        geom: SceneGeom with leading axis B.
        paths: f32[B,K,L,2] check points; pmask: bool[B,K,L] real ones.
        near: f32[B,O] obstacles near the focus path (only jittered).
        n: variants per environment (static).

    Returns:
        images f32[B,n+1,R,R]: image 0 is the environment itself, 1..n its variants;
        valid bool[B,n+1,K]: the image keeps pair k's path as clear as the original
        environment did (see the module doc; always True for image 0).
    """
    b, o = near.shape
    f = rcfg.fine
    levels = check_levels(cfg, rcfg)

    def one_env(key, g, nr):
        ks = jax.random.split(key, n)
        rot, shift = jax.vmap(lambda k: sample_moves(k, g, nr, cfg))(ks)
        r0, s0 = identity_moves(g)
        rot = jnp.concatenate([r0[None], rot])
        shift = jnp.concatenate([s0[None], shift])
        return point_pixels(g, rot, shift, f)  # [n+1,N]

    pix = jax.vmap(one_env)(keys, geom, near)  # [B,n+1,N]
    occ = occupancy(pix.reshape(b * (n + 1), -1), f)  # [B(n+1),F,F]
    win = windows(occ, levels).reshape(levels + 1, b, n + 1, f, f)
    ij = path_pixels(paths, geom, f)  # [B,K,L,2]
    bi = jnp.arange(b)[:, None, None, None]
    vi = jnp.arange(n + 1)[None, :, None, None]
    hits = win[:, bi, vi, ij[:, None, ..., 1], ij[:, None, ..., 0]]  # [lev,B,n+1,K,L]
    new = hits[:, :, 1:] & ~hits[:, :, :1] & pmask[None, :, None]
    valid = ~jnp.any(new, axis=(0, 4))  # [B,n,K]
    valid = jnp.concatenate([jnp.ones_like(valid[:, :1]), valid], axis=1)
    images = pool_image(occ.reshape(b, n + 1, f, f), rcfg.image)
    return images, valid


def env_variants(key, geom: SceneGeom, paths, pmask, near, n: int, cfg: AugmentConfig,
                 rcfg: RasterConfig):
    """The environment and n variants: (images f32[n+1,R,R], valid bool[n+1,K]).

    near: f32[O] obstacles near the focus path (zeros: no focus). Variant i (image i + 1)
    is made by `sample_moves(variant_keys(key, n)[i], ...)`.
    """
    add = lambda x: jnp.asarray(x)[None]
    images, valid = batch_variants(key[None], jax.tree_util.tree_map(add, geom), paths[None],
                                   pmask[None], jnp.asarray(near)[None], n, cfg, rcfg)
    return images[0], valid[0]


def variant_keys(key, n: int):
    """The n keys whose `sample_moves` make `env_variants(key, ...)`'s variants."""
    return jax.random.split(key, n)


make_variants = jax.jit(env_variants, static_argnames=("n", "cfg", "rcfg"))
make_variants.__doc__ = "Jitted `env_variants` (n, cfg and rcfg static)."


def moved_polygons(polys: list[np.ndarray], geom: SceneGeom, rot, shift) -> list[np.ndarray]:
    """The exact polygons of a variant (host numpy; for tests and pictures)."""
    rot, shift = np.asarray(rot, np.float64), np.asarray(shift, np.float64)
    center = np.asarray(geom.center, np.float64)
    out = []
    for i, p in enumerate(polys):
        c, s = rot[i]
        q = p - center[i]
        out.append(center[i] + shift[i] + np.stack([c * q[:, 0] - s * q[:, 1],
                                                    s * q[:, 0] + c * q[:, 1]], axis=1))
    return out


@functools.partial(jax.jit, static_argnames=("cfg",))
def variant_moves(key, geom: SceneGeom, near, cfg: AugmentConfig):
    """Jitted `sample_moves` (the exact moves behind `variant` for the same key)."""
    return sample_moves(key, geom, near, cfg)
