"""Training of all pairs' encoders of a cell with the triplet loss, and their centroids.

One step (`train_step`, jitted) takes a batch of environments, makes `variants`
hallucinated variants of each on the fly (`augment.batch_variants`: one image serves every
pair whose path it keeps clear), encodes all images for all K pairs in one call
(`encoder.encode`) and minimises, per pair, the seed's triplet loss
(`optax.losses.triplet_margin_loss`, margin 1.0): the anchor is the environment itself, the
positives its variants, the negatives every image of the batch whose experience belongs to
another cluster (batch-all; the mean over the triplets that still violate the margin). Variants in which a pair's path
collides are masked out of that pair's loss. The pairs' losses are summed, so every
pair's head gets exactly the gradient of its own loss.

Experiences whose paths are near-identical share one cluster (`cluster_labels`: paths
resampled to 16 points by arc length; mean point distance below `merge` metres, joined
transitively), both as triplet labels and in the memory.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from mgmm_jax import pytree
from mgmm_jax.memory.augment import AugmentConfig, batch_variants, env_variants
from mgmm_jax.memory.dataset import resample
from mgmm_jax.memory.encoder import EncoderConfig, encode, init_params
from mgmm_jax.memory.raster import RasterConfig, SceneGeom, stack_geometries

MERGE = 1.0  # m, mean distance under which two experiences' paths are one cluster
SHAPE_POINTS = 16


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static settings of training (a change recompiles).

    Attributes:
        encoder, augment, raster: the parts' settings.
        lr: Adam learning rate.
        margin: triplet margin (the seed's delta).
        env_batch: environments per step.
        variants: hallucinated variants per environment and step (the positives; the
            environment itself is the anchor).
        focus: variants focus on one random pair's path per environment (obstacles near it
            only jittered, the rest shuffled); False: no focus, one variant for all pairs.
    """

    encoder: EncoderConfig = EncoderConfig()
    augment: AugmentConfig = AugmentConfig()
    raster: RasterConfig = RasterConfig()
    lr: float = 2e-3
    margin: float = 1.0
    env_batch: int = 16
    variants: int = 3
    focus: bool = False


@pytree.dataclass
class TrainData:
    """A cell's training environments on the device.

    Attributes:
        geom: SceneGeom with leading axis E.
        paths: f32[E,K,L,2] check points of every experience's path.
        pmask: bool[E,K,L] real check points.
        ok: bool[E,K] the experience exists.
        labels: i32[E,K] its cluster within the pair (-1 where not ok).
        near: f32[E,K,O] obstacles near each experience's path (the focus of a variant).
    """

    geom: SceneGeom
    paths: jax.Array
    pmask: jax.Array
    ok: jax.Array
    labels: jax.Array
    near: jax.Array


# --------------------------------------------------------------------------- host preparation


def path_shape(xy: np.ndarray, n: int = SHAPE_POINTS) -> np.ndarray:
    """f64[n,2] a path at n evenly spaced fractions of its length."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    t = np.linspace(0.0, max(s[-1], 1e-9), n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1)


def cluster_labels(exps, merge: float = MERGE) -> np.ndarray:
    """i32[E,K] cluster of each experience within its pair (-1 where not ok)."""
    e, k = len(exps), len(exps[0].ok)
    labels = np.full((e, k), -1, np.int32)
    for j in range(k):
        idx = [i for i in range(e) if exps[i].ok[j] and len(exps[i].paths[j]) >= 1]
        if not idx:
            continue
        shapes = np.stack([path_shape(exps[i].paths[j]) for i in idx])
        d = np.linalg.norm(shapes[:, None] - shapes[None], axis=-1).mean(-1)
        a, b = np.nonzero(d < merge)
        _, lab = connected_components(coo_matrix((np.ones(len(a)), (a, b)),
                                                 shape=(len(idx), len(idx))), directed=False)
        labels[idx, j] = lab
    return labels


def check_points(exps, spacing: float):
    """(f32[E,K,L,2], bool[E,K,L]) every experience's path resampled for the check."""
    res = [[resample(p, spacing) if ok else np.zeros((0, 2)) for p, ok in zip(x.paths, x.ok)]
           for x in exps]
    n = max([len(p) for r in res for p in r] + [1])
    length = max(64, -(-n // 64) * 64)  # buckets of 64 points
    pts = np.zeros((len(exps), len(exps[0].ok), length, 2), np.float32)
    mask = np.zeros(pts.shape[:3], bool)
    for i, r in enumerate(res):
        for j, p in enumerate(r):
            pts[i, j, :len(p)] = p
            mask[i, j, :len(p)] = True
    return pts, mask


def near_obstacles(geom: SceneGeom, pts, mask, near: float = 3.0) -> np.ndarray:
    """f32[E,K,O] 1 where an obstacle's bounding disc comes within `near` m of the path."""
    c = np.asarray(geom.center)[:, None, None, :, :]  # E,1,1,O,2
    r = np.asarray(geom.radius)[:, None, :]
    out = np.zeros((pts.shape[0], pts.shape[1], c.shape[3]), np.float32)
    for e in range(pts.shape[0]):  # one environment at a time bounds the memory
        d = np.linalg.norm(pts[e][:, :, None, :] - c[e, 0], axis=-1)  # K,L,O
        d = np.where(mask[e][:, :, None], d, np.inf).min(axis=1)
        out[e] = (d - r[e] < near) & (r[e] > 0)
    return out


def prepare(exps, cfg: TrainConfig = TrainConfig(), merge: float = MERGE) -> TrainData:
    """The device arrays of a cell's experiences (list of `EnvExperiences`)."""
    geom = stack_geometries([x.scene for x in exps], cfg.raster)
    pts, mask = check_points(exps, cfg.augment.check_spacing)
    labels = cluster_labels(exps, merge)
    near = near_obstacles(geom, pts, mask)
    ok = np.stack([x.ok for x in exps]) & (labels >= 0)
    return jax.device_put(TrainData(geom=geom, paths=pts, pmask=mask, ok=ok, labels=labels,
                                    near=near))


# --------------------------------------------------------------------------- loss and step


def pair_loss(lat, labels, valid, margin: float):
    """The triplet loss of one pair over a batch.

    Args:
        lat: f32[B,V,D] latents of V views per environment: view 0 is the environment
            itself (the anchor), views 1.. its variants (the positives).
        labels: i32[B] the cluster of each environment's experience (-1: none).
        valid: bool[B,V] the view keeps this pair's path clear and the experience exists.
        margin: triplet margin.

    Returns:
        (f32[] mean loss over the triplets that violate the margin, i32[] triplets).
    """
    a, p = lat[:, :1, None, None, :], lat[:, 1:, None, None, :]
    loss = optax.losses.triplet_margin_loss(a, p, lat[None, None], margin=margin)  # B,V-1,B,V
    m = (valid[:, :1, None, None] & valid[:, 1:, None, None]
         & (labels[:, None, None, None] != labels[None, None, :, None]))
    m = jnp.broadcast_to(m, loss.shape)
    active = m & (loss > 0)
    total = jnp.sum(jnp.where(m, loss, 0.0))
    return total / jnp.maximum(jnp.sum(active), 1), jnp.sum(m)


def objective(params, images, labels, valid, cfg: TrainConfig):
    """Sum of every pair's triplet loss: (f32[], (f32[K] losses, i32[K] triplets)).

    images f32[B,V,R,R]; labels i32[K,B]; valid bool[K,B,V].
    """
    b, v = images.shape[:2]
    lat = encode(params, images.reshape((b * v,) + images.shape[2:]), cfg.encoder)
    lat = lat.reshape(lat.shape[0], b, v, lat.shape[-1])
    losses, counts = jax.vmap(lambda l, y, m: pair_loss(l, y, m, cfg.margin))(lat, labels,
                                                                             valid)
    return jnp.sum(losses), (losses, counts)


def batch_images(key, data: TrainData, env_idx, focus_pair, cfg: TrainConfig):
    """Each batch environment and `cfg.variants` variants of it: (images f32[B,V,R,R],
    labels i32[K,B], valid bool[K,B,V]), V = variants + 1."""
    take = lambda t: jax.tree_util.tree_map(lambda x: x[env_idx], t)
    geom, paths, pmask = take(data.geom), data.paths[env_idx], data.pmask[env_idx]
    ok = data.ok[env_idx]
    near = data.near[env_idx, focus_pair] * (1.0 if cfg.focus else 0.0)
    keys = jax.random.split(key, env_idx.shape[0])
    images, valid = batch_variants(keys, geom, paths, pmask, near, cfg.variants, cfg.augment,
                                   cfg.raster)  # [B,V,R,R], [B,V,K]
    valid = jnp.transpose(valid & ok[:, None, :], (2, 0, 1))
    return images, data.labels[env_idx].T, valid


def make_optimizer(cfg: TrainConfig):
    return optax.adam(cfg.lr)


def _train_step(params, opt_state, key, data: TrainData, env_idx, focus_pair, cfg: TrainConfig):
    images, labels, valid = batch_images(key, data, env_idx, focus_pair, cfg)
    grad_fn = jax.value_and_grad(objective, has_aux=True)
    (loss, (losses, counts)), grads = grad_fn(params, images, labels, valid, cfg)
    updates, opt_state = make_optimizer(cfg).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, losses, counts


train_step = jax.jit(_train_step, static_argnames=("cfg",), donate_argnums=(0, 1))


# --------------------------------------------------------------------------- centroids


def _env_centroids(params, key, geom, paths, pmask, ok, cfg: TrainConfig, n: int):
    """f32[K,D] mean latent over the environment itself and its n variants that keep the
    pair's path clear."""
    o = geom.center.shape[0]
    images, valid = env_variants(key, geom, paths, pmask, jnp.zeros(o), n, cfg.augment,
                                 cfg.raster)  # [n+1,R,R], [n+1,K]
    lat = encode(params, images, cfg.encoder)  # K,n+1,D
    w = valid.T.astype(jnp.float32)[..., None]
    return jnp.sum(lat * w, axis=1) / jnp.sum(w, axis=1)


env_centroids = jax.jit(_env_centroids, static_argnames=("cfg", "n"))


def centroids(params, data: TrainData, key, cfg: TrainConfig, n: int = 32) -> np.ndarray:
    """f32[E,K,D] every experience's centroid (the seed's c_i)."""
    e = data.ok.shape[0]
    out = []
    for i in range(e):
        take = lambda t: jax.tree_util.tree_map(lambda x: x[i], t)
        out.append(env_centroids(params, jax.random.fold_in(key, i), take(data.geom),
                                 data.paths[i], data.pmask[i], data.ok[i], cfg, n))
    return np.asarray(jnp.stack(out))


# --------------------------------------------------------------------------- the loop


@dataclasses.dataclass
class TrainResult:
    params: dict
    losses: list
    seconds: float
    images_per_second: float
    history: list  # (step, loss, held-out score) rows


def train(data: TrainData, cfg: TrainConfig, steps: int, seed: int = 0, progress: bool = True,
          evaluate=None, eval_every: int = 0, log=print) -> TrainResult:
    """Train every pair's encoder for `steps` steps.

    Args:
        data: `prepare` output.
        evaluate: optional callable(params) -> float (a held-out retrieval score), logged
            every `eval_every` steps and at the end.
    """
    n_env, k = data.ok.shape
    key = jax.random.PRNGKey(seed)
    params = init_params(jax.random.fold_in(key, 1), cfg.encoder, k, cfg.raster.image)
    opt_state = make_optimizer(cfg).init(params)
    rng = np.random.default_rng(seed)
    b = cfg.env_batch
    bar = range(steps)
    if progress:
        from tqdm import tqdm

        bar = tqdm(bar, desc="training", unit="step")
    losses, history = [], []
    t0 = time.perf_counter()
    t_warm, n_warm = None, 0
    for step in bar:
        env_idx = rng.choice(n_env, b, replace=n_env < b).astype(np.int32)
        focus = rng.integers(k, size=b).astype(np.int32)
        params, opt_state, loss, _, _ = train_step(params, opt_state,
                                                   jax.random.fold_in(key, 100 + step), data,
                                                   env_idx, focus, cfg)
        if step == 0:
            loss.block_until_ready()
            t_warm = time.perf_counter()
        else:
            n_warm += 1
        if step % 10 == 0 or step == steps - 1:
            lv = float(loss) / k
            losses.append((step, lv))
            if progress:
                bar.set_postfix(loss=f"{lv:.3f}")
        if evaluate is not None and eval_every and (step + 1) % eval_every == 0 \
                and step + 1 < steps:
            score = evaluate(params)
            history.append((step + 1, losses[-1][1], score))
            log(f"step {step + 1}: loss {losses[-1][1]:.3f}, held-out score {score:.3f}")
    jax.block_until_ready(params)
    t1 = time.perf_counter()
    rate = (cfg.variants + 1) * b * n_warm / max(t1 - (t_warm or t1), 1e-9)
    if evaluate is not None:
        score = evaluate(params)
        history.append((steps, losses[-1][1] if losses else float("nan"), score))
        log(f"step {steps}: loss {history[-1][1]:.3f}, held-out score {score:.3f}")
    return TrainResult(params=params, losses=losses, seconds=t1 - t0,
                       images_per_second=rate, history=history)
