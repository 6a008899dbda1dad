"""The probe encoder and the key tower: pure JAX (no Flax), so planning with any memory
imports no Flax.

* Query (encoder kind "probes"): each pair reads the scene's fine occupancy grid at its own
  probe points (`probe_points`: the squares its stored paths visit most), as the share of
  obstacle samples within a few window radii (`windows`), and a small MLP of its own maps
  those readings to its latent. Probe reads cost K x P lookups (240 pairs x 128 probes: 31k),
  the MLP K x (P L H + H D) multiply-adds: no image and no convolution.
* Keys (`KeyTower`): one MLP, shared by every pair, of a path's footprint (metres of it in
  each square of a coarse grid over the scene's bounds) and its length.

MLP parameters use Flax's Dense layout ({"Dense_0": {"kernel", "bias"}, "Dense_1": ...}), the
probe encoder's stacked over pairs, so bundles store them as any other parameters.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def mlp(params, x):
    """relu(x W0 + b0) W1 + b1: f32[..., F] -> f32[..., D]."""
    h = jax.nn.relu(x @ params["Dense_0"]["kernel"] + params["Dense_0"]["bias"])
    return h @ params["Dense_1"]["kernel"] + params["Dense_1"]["bias"]


def pair_mlp(params, x):
    """Every pair's own MLP: params stacked over K, x f32[K,M,F] -> f32[K,M,D]."""
    h = jax.nn.relu(jnp.einsum("kmf,kfh->kmh", x, params["Dense_0"]["kernel"])
                    + params["Dense_0"]["bias"][:, None, :])
    return (jnp.einsum("kmh,khd->kmd", h, params["Dense_1"]["kernel"])
            + params["Dense_1"]["bias"][:, None, :])


def init_mlp(key, n_in: int, hidden: int, out: int, stack: tuple = ()):
    """Lecun-normal kernels and zero biases (Flax's Dense defaults), stacked over `stack`."""
    k0, k1 = jax.random.split(key)
    w0 = jax.random.normal(k0, (*stack, n_in, hidden)) / np.sqrt(max(n_in, 1))
    w1 = jax.random.normal(k1, (*stack, hidden, out)) / np.sqrt(hidden)
    return {"Dense_0": {"kernel": w0, "bias": jnp.zeros((*stack, hidden))},
            "Dense_1": {"kernel": w1, "bias": jnp.zeros((*stack, out))}}


# --------------------------------------------------------------------------- probes


def probe_points(pts, owner, n_pairs: int, n_c: int, m: int, cell: float = 1.0) -> np.ndarray:
    """f32[K,m,2] per pair, the centres of the m `cell`-m squares that its stored paths'
    check points (pts f32[N,2], owner i32[N] = k * C + c, K * C for padding) visit most
    (ties: the lower square; repeated where the pair visits fewer; zeros for a pair with no
    path)."""
    out = np.zeros((n_pairs, m, 2), np.float32)
    pts, owner = np.asarray(pts, np.float64), np.asarray(owner)
    pair = owner // max(n_c, 1)
    for k in range(n_pairs):
        q = pts[pair == k]
        if not len(q):
            continue
        sq = np.floor(q / cell).astype(np.int64)
        u, cnt = np.unique(sq, axis=0, return_counts=True)
        top = u[np.argsort(-cnt, kind="stable")[:m]]
        out[k] = (np.resize(top, (m, 2)) + 0.5) * cell
    return out


def readings(win, probe_xy, origin, size, levels: tuple):
    """f32[M,K,P*L] the window grids win bool[R+1,M,F,F] (radius 0..R, `augment.windows`) of
    M scenes at every pair's probes f32[K,P,2], at the radii `levels`."""
    fine = win.shape[-1]
    ij = jnp.clip(jnp.floor((probe_xy.reshape(-1, 2) - origin) * (fine / size)).astype(jnp.int32),
                  0, fine - 1)
    r = win[jnp.asarray(levels)][:, :, ij[:, 1], ij[:, 0]]  # L,M,K*P
    k, p = probe_xy.shape[:2]
    r = r.reshape(len(levels), r.shape[1], k, p)
    return jnp.transpose(r, (1, 2, 3, 0)).reshape(r.shape[1], k, p * len(levels)).astype(
        jnp.float32)


def probe_query(params, win, origin, size, levels: tuple):
    """f32[K,M,D] every pair's latent of M scenes (win as `readings` takes it)."""
    x = readings(win, params["probe_xy"], origin, size, levels)  # M,K,F
    return pair_mlp(params["heads"], jnp.transpose(x, (1, 0, 2)))


def init_probe_params(key, probe_xy: np.ndarray, levels: tuple, hidden: int, latent: int):
    """The probe encoder's parameters for probes f32[K,P,2]."""
    k, p = probe_xy.shape[:2]
    return {"probe_xy": jnp.asarray(probe_xy, jnp.float32),
            "heads": init_mlp(key, p * len(levels), hidden, latent, (k,))}


# --------------------------------------------------------------------------- keys


def path_features(pts, owner, lengths, origin, size: float, grid: int,
                  spacing: float) -> np.ndarray:
    """f32[K*C, grid*grid+1] each path's footprint (metres of it in each grid square over the
    square of side `size` from `origin`, from its check points every `spacing` m: pts
    f32[N,2] owned by owner i32[N], K*C for padding) and its length / size (lengths f[K,C],
    NaN or 0 for padding)."""
    lengths = np.asarray(lengths, np.float32)
    n_paths = lengths.size
    ij = np.clip(np.floor((np.asarray(pts, np.float64) - np.asarray(origin, np.float64))
                          / size * grid), 0, grid - 1).astype(np.int64)
    out = np.zeros((n_paths + 1, grid * grid + 1), np.float32)
    np.add.at(out, (np.asarray(owner), ij[:, 1] * grid + ij[:, 0]), spacing)
    out[:-1, -1] = np.nan_to_num(lengths.reshape(-1)) / size
    return out[:-1]


def tower_keys(tower, paths, lengths) -> np.ndarray:
    """f32[N,D] the keys of N paths (xy polylines f[n,2]) of lengths f[N] by a memory's
    `KeyTower`."""
    from mgmm_jax.world.polyline import resample

    res = [resample(p, tower.spacing) for p in paths]
    pts = np.concatenate([*res, np.zeros((0, 2))])
    owner = np.repeat(np.arange(len(res)), [len(r) for r in res])
    feats = path_features(pts, owner, np.asarray(lengths, np.float32).reshape(1, -1),
                          tower.origin, tower.size, tower.grid, tower.spacing)
    return np.asarray(mlp(tower.params, jnp.asarray(feats)))
