"""An encoder trained for retrieval: nearness in a pair's latent space predicts which of its
stored paths are clear and short in a new environment.

Two towers share each pair's latent space:

* the query: by default the probe encoder (`probes.py`, encoder kind "probes": each pair's
  MLP of the scene's occupancy at the squares its stored paths visit most); or the seed's
  image encoder (`encoder.encode`, kind "shared": the scene's image through one trunk and a
  small head per pair);
* the keys: every stored path through one small MLP of its footprint and length
  (`probes.path_features`, the memory's `KeyTower`). A new path (a grown memory, a
  perturbed copy) gets its key without training.

The training signal is each stored path's check cost (`retrieval`'s: length + detour x
blocked length on the fine occupancy grid) in the training environments and in hallucinated
variants of them (`augment.sample_moves`), made and checked on the fly in the jitted step.
The loss is listwise: per pair and image, the softmax cross-entropy
(`optax.softmax_cross_entropy`) of the negative squared latent distances against a target
that weighs each path by exp(-(cost / cheapest - 1) / tol) (`graded`; else uniform over the
paths within tol of the cheapest); or the seed's triplet loss
(`optax.losses.triplet_margin_loss`'s hinge, every positive against every negative, both
chosen by cost: `loss="triplet"`).

After training, the keys of the stored paths are the memory's centroids, so the retrieval
kernels rank by them unchanged.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mgmm_jax.memory.augment import AugmentConfig, path_pixels, sample_moves, windows
from mgmm_jax.memory.encoder_config import EncoderConfig
from mgmm_jax.memory.probes import (
    init_mlp,
    init_probe_params,
    mlp,
    path_features,
    probe_points,
    probe_query,
)
from mgmm_jax.memory.raster import RasterConfig, identity_moves, occupancy, point_pixels, pool_image

LOSSES = ("softmax", "triplet")
PROBES = EncoderConfig(kind="probes", latent=30, hidden=16, probes=128, levels=(1, 3))


@dataclasses.dataclass(frozen=True)
class RankConfig:
    """Static settings of retrieval training (a change recompiles).

    Attributes:
        encoder: the query ("probes", or the image encoder "shared"); raster: the image's
            and the fine grid's settings; augment: the variants'.
        grid: squares per side of the key's footprint grid; width: the key tower's hidden
            width.
        tol: a path within this share of the cheapest check cost is a positive.
        graded: the softmax's target weighs every path by exp(-(cost / cheapest - 1) / tol)
            (False: uniform over the positives).
        window: fine pixels around a check point that must hold no obstacle sample (the
            check's, `retrieval.CHECK_WINDOW`); spacing: m between check points
            (`retrieval.CHECK_SPACING`).
        loss: "softmax" (listwise) or "triplet"; margin: the triplet margin.
        lr: Adam learning rate; env_batch: environments per step; variants: hallucinated
            variants per environment and step (the environment itself is one more image).
    """

    encoder: EncoderConfig = PROBES
    raster: RasterConfig = RasterConfig()  # noqa: RUF009 (frozen)
    augment: AugmentConfig = AugmentConfig()  # noqa: RUF009 (frozen)
    grid: int = 24
    width: int = 128
    tol: float = 0.05
    graded: bool = True
    window: int = 1
    spacing: float = 0.5
    loss: str = "softmax"
    margin: float = 1.0
    lr: float = 2e-3
    env_batch: int = 8
    variants: int = 3

    def __post_init__(self):
        from mgmm_jax.errors import MgmmError

        if self.loss not in LOSSES:
            raise MgmmError(f"RankConfig: loss {self.loss!r}, expected one of {LOSSES}")
        if self.encoder.kind not in ("probes", "shared"):
            raise MgmmError(f"RankConfig: encoder kind {self.encoder.kind!r}, expected "
                            "'probes' or 'shared'")


HEAD_BYTES = 1 << 20  # float16 bytes `sized_config` allows the probe MLPs' first layers


def sized_config(n_pairs: int, cfg: RankConfig = RankConfig()) -> RankConfig:
    """`cfg` with its probe encoder sized for a memory of `n_pairs` pairs: hidden width 32,
    then 16, then half the probes (to 32), until the first layers (K x P L x H float16)
    fit `HEAD_BYTES` (4 points: 128 probes x 32; 9 points: 128 x 16; 16 points: 64 x 16)."""
    e = cfg.encoder
    if e.kind != "probes":
        return cfg
    probes, hidden = e.probes, 32
    while n_pairs * probes * len(e.levels) * hidden * 2 > HEAD_BYTES:
        if hidden > 16:
            hidden = 16
        elif probes > 32:
            probes //= 2
        else:
            break
    return dataclasses.replace(cfg, encoder=dataclasses.replace(e, probes=probes,
                                                                hidden=hidden))


def _levels(cfg: RankConfig) -> int:
    """The largest window radius the step needs (the check's and the probes')."""
    lv = max(cfg.encoder.levels) if cfg.encoder.kind == "probes" else 0
    return max(cfg.window, lv)


def init_rank_params(key, cfg: RankConfig, n_pairs: int, n_features: int, probe_xy=None):
    """{"query": the query encoder's, "keys": the key tower's} initial parameters."""
    k1, k2 = jax.random.split(key)
    e = cfg.encoder
    if e.kind == "probes":
        query = init_probe_params(k1, probe_xy, e.levels, e.hidden, e.latent)
    else:
        from mgmm_jax.memory.encoder import init_params

        query = init_params(k1, e, n_pairs, cfg.raster.image)
    return {"query": query, "keys": init_mlp(k2, n_features, cfg.width, e.latent)}


def path_keys(params, feats, shape):
    """f32[K,C,D] the keys of every stored path (feats f32[K*C,F])."""
    keys = mlp(params["keys"], feats)
    return keys.reshape(tuple(shape) + (keys.shape[-1],))


def queries(params, inputs, origin, size, cfg: RankConfig):
    """f32[K,M,D] each pair's query of M scenes: inputs are window grids bool[R+1,M,F,F]
    (probes) or images f32[M,R,R] (image encoder)."""
    e = cfg.encoder
    if e.kind == "probes":
        return probe_query(params["query"], inputs, origin, size, e.levels)
    from mgmm_jax.memory.encoder import encode

    return encode(params["query"], inputs, e)


def sq_distances(q, keys):
    """f32[K,M,C] squared distance of queries f32[K,M,D] to keys f32[K,C,D]."""
    return (jnp.sum(q ** 2, -1)[..., None] - 2 * jnp.einsum("kmd,kcd->kmc", q, keys)
            + jnp.sum(keys ** 2, -1)[:, None, :])


def _inputs_and_costs(key, geom, pts, owner, lengths, valid, detour, cfg: RankConfig):
    """The environments and their variants: (the query's inputs, cost f32[M,K,C] (inf: no
    path)), M = B * (variants + 1); image 0 of each environment is the environment itself."""
    b = geom.center.shape[0]
    v = cfg.variants
    f = cfg.raster.fine
    o = geom.center.shape[1]

    def one_env(k, g):
        rot, shift = jax.vmap(lambda kk: sample_moves(kk, g, jnp.zeros(o), cfg.augment))(
            jax.random.split(k, v))
        r0, s0 = identity_moves(g)
        return point_pixels(g, jnp.concatenate([r0[None], rot]),
                            jnp.concatenate([s0[None], shift]), f)

    pix = jax.vmap(one_env)(jax.random.split(key, b), geom)  # B,V+1,N
    occ = occupancy(pix.reshape(b * (v + 1), -1), f)
    win = windows(occ, _levels(cfg))  # R+1,M,F,F
    g0 = jax.tree_util.tree_map(lambda x: x[0], geom)  # one cell: one origin and size
    ij = path_pixels(pts, g0, f)  # N,2
    hit = win[cfg.window][:, ij[:, 1], ij[:, 0]].astype(jnp.float32)  # M,N
    n_pairs, n_c = lengths.shape
    per = jax.ops.segment_sum(hit.T, owner, num_segments=n_pairs * n_c + 1,
                              indices_are_sorted=True)[:-1]  # KC,M
    cost = lengths.reshape(-1, 1) + detour * cfg.spacing * per
    cost = jnp.where(valid.reshape(-1, 1), cost, jnp.inf).T.reshape(-1, n_pairs, n_c)
    inputs = win if cfg.encoder.kind == "probes" else pool_image(occ, cfg.raster.image)
    return inputs, cost, g0


def rank_loss(d2, cost, cfg: RankConfig):
    """The mean loss over (pair, image) rows with a path: d2 and cost f32[K,M,C]."""
    real = jnp.isfinite(cost)
    best = jnp.min(cost, axis=-1, keepdims=True)
    pos = real & (cost <= best * (1.0 + cfg.tol))
    has = jnp.any(pos, axis=-1)
    if cfg.loss == "softmax":
        if cfg.graded:
            w = jnp.where(real, jnp.exp(-(cost / jnp.maximum(best, 1e-6) - 1.0) / cfg.tol), 0.0)
        else:
            w = pos.astype(jnp.float32)
        target = w / jnp.maximum(jnp.sum(w, -1, keepdims=True), 1e-30)
        ce = optax.softmax_cross_entropy(jnp.where(real, -d2, -1e9), target)
        return jnp.sum(jnp.where(has, ce, 0.0)) / jnp.maximum(jnp.sum(has), 1)
    d = jnp.sqrt(jnp.maximum(d2, 1e-12))
    neg = real & ~pos
    trip = jnp.maximum(d[..., :, None] - d[..., None, :] + cfg.margin, 0.0)  # K,M,Cp,Cn
    m = pos[..., :, None] & neg[..., None, :]
    return jnp.sum(jnp.where(m, trip, 0.0)) / jnp.maximum(jnp.sum(m & (trip > 0)), 1)


def _loss(params, inputs, cost, feats, g0, cfg: RankConfig):
    n_pairs, n_c = cost.shape[1:]
    q = queries(params, inputs, g0.origin, g0.size, cfg)
    d2 = sq_distances(q, path_keys(params, feats, (n_pairs, n_c)))
    return rank_loss(d2, jnp.transpose(cost, (1, 0, 2)), cfg)


def _step(params, opt_state, key, geom, env_idx, pts, owner, lengths, valid, feats, detour,
          cfg: RankConfig):
    take = lambda t: jax.tree_util.tree_map(lambda x: x[env_idx], t)
    inputs, cost, g0 = _inputs_and_costs(key, take(geom), pts, owner, lengths, valid, detour,
                                         cfg)
    loss, grads = jax.value_and_grad(_loss)(params, inputs, cost, feats, g0, cfg)
    if cfg.encoder.kind == "probes":  # the probes are where the paths go, not weights
        grads["query"]["probe_xy"] = jnp.zeros_like(grads["query"]["probe_xy"])
    updates, opt_state = optax.adam(cfg.lr).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


rank_step = jax.jit(_step, static_argnames=("cfg",), donate_argnums=(0, 1))


@dataclasses.dataclass
class RankResult:
    params: dict
    losses: list
    seconds: float
    history: list


def train_ranking(geom, pts, owner, lengths, valid, feats, detour: float, cfg: RankConfig,
                  steps: int, seed: int = 0, probe_xy=None, evaluate=None,
                  eval_every: int = 0, log=print) -> RankResult:
    """Train the query encoder and the key tower for `steps` steps.

    Args:
        geom: the training environments' SceneGeom (leading axis E, `stack_geometries`).
        pts, owner: the stored paths' check points (`Memory._checks`' flat arrays).
        lengths: f32[K,C] stored lengths (0 for padding); valid: bool[K,C] real paths.
        feats: f32[K*C,F] `probes.path_features`; probe_xy: f32[K,P,2] (probes kind).
        evaluate: optional callable(params) -> float, logged every `eval_every` steps.
    """
    n_env = geom.center.shape[0]
    key = jax.random.PRNGKey(seed)
    params = init_rank_params(jax.random.fold_in(key, 1), cfg, lengths.shape[0],
                              feats.shape[1], probe_xy)
    opt_state = optax.adam(cfg.lr).init(params)
    rng = np.random.default_rng(seed)
    dev = jax.device_put((geom, pts, owner, lengths, valid, feats))
    losses, history = [], []
    t0 = time.perf_counter()
    for step in range(steps):
        env_idx = rng.choice(n_env, cfg.env_batch, replace=n_env < cfg.env_batch)
        params, opt_state, loss = rank_step(params, opt_state,
                                            jax.random.fold_in(key, 100 + step), dev[0],
                                            env_idx.astype(np.int32), *dev[1:],
                                            np.float32(detour), cfg)
        if step % 25 == 0 or step == steps - 1:
            losses.append((step, float(loss)))
        if evaluate is not None and eval_every and (step + 1) % eval_every == 0:
            score = evaluate(params)
            history.append((step + 1, losses[-1][1], score))
            log(f"step {step + 1}: loss {losses[-1][1]:.3f}, held-out score {score:.3f}")
    jax.block_until_ready(params)
    return RankResult(params=params, losses=losses, seconds=time.perf_counter() - t0,
                      history=history)


def recall_at(score: np.ndarray, cost: np.ndarray, k: int, tol: float) -> float:
    """Share of (environment, pair) rows whose k best by score (low first) hold a path whose
    cost is within tol of the row's cheapest; rows with no finite cost are left out.

    score, cost: f[E,K,C] (inf cost: no path)."""
    cost = np.asarray(cost, np.float64)
    score = np.where(np.isfinite(cost), np.asarray(score, np.float64), np.inf)
    order = np.argsort(score, axis=-1, kind="stable")[..., :k]
    got = np.take_along_axis(cost, order, axis=-1).min(axis=-1)
    best = cost.min(axis=-1)
    keep = np.isfinite(best)
    return float(np.mean(got[keep] <= best[keep] * (1 + tol)))


def retrain_memory(mem, scenes, cfg: RankConfig = RankConfig(), steps: int = 1500,
                   seed: int = 0, log=print, evaluate=None, eval_every: int = 0):
    """(a copy of `mem` whose encoder and centroids are trained for retrieval on `scenes`,
    the `RankResult`).

    The copy keeps the memory's paths, lengths and distances; its `encoder`/`params` are the
    query's, its centroids the key tower's keys of its stored paths (0 for padding), its
    `keys` the tower. `scenes` are training environments of the memory's points (never the
    ones it is evaluated on); they must share one square of bounds.

    Raises:
        MgmmError: no scenes, a scene of other points (`Memory.match`), or scenes of
            different bounds.
    """
    from mgmm_jax.errors import MgmmError
    from mgmm_jax.memory.raster import stack_geometries
    from mgmm_jax.memory.retrieval import KeyTower

    if not scenes:
        raise MgmmError(f"memory {mem.cell}: no training scenes for its retrieval")
    for sc in scenes:
        mem.match(sc)
    bounds = {tuple(np.round(np.asarray(sc.bounds, np.float64), 6)) for sc in scenes}
    if len(bounds) > 1:
        raise MgmmError(f"memory {mem.cell}: training scenes of {len(bounds)} different "
                        f"bounds ({sorted(bounds)[:2]}...); a memory's scenes share one")
    rcfg = dataclasses.replace(cfg.raster, spacing=mem.raster.spacing)
    cfg = dataclasses.replace(cfg, raster=rcfg)
    geom = stack_geometries(scenes, rcfg)
    pts, owner, _, _, _, lens, valid = (np.asarray(x) for x in mem._checks())
    n_pairs, n_c = lens.shape
    origin = tuple(float(v) for v in np.asarray(geom.origin[0]))
    size = float(geom.size[0])
    feats = path_features(pts, owner, lens, origin, size, cfg.grid, cfg.spacing)
    probe_xy = (probe_points(pts, owner, n_pairs, n_c, cfg.encoder.probes)
                if cfg.encoder.kind == "probes" else None)
    res = train_ranking(geom, pts, owner, lens, valid, feats, mem.detour, cfg, steps, seed,
                        probe_xy, evaluate=evaluate, eval_every=eval_every, log=log)
    keys = np.asarray(path_keys(res.params, feats, lens.shape))
    keys = np.where(valid[..., None], keys, 0.0).astype(np.float32)
    to_np = lambda t: jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), t)
    tower = KeyTower(params=to_np(res.params["keys"]), grid=cfg.grid, width=cfg.width,
                     origin=origin, size=size, spacing=cfg.spacing)
    info = {"loss": cfg.loss, "graded": cfg.graded, "tol": cfg.tol, "steps": steps,
            "env_batch": cfg.env_batch, "variants": cfg.variants, "lr": cfg.lr, "seed": seed,
            "environments": len(scenes), "seconds": round(res.seconds, 1)}
    out = dataclasses.replace(mem, encoder=cfg.encoder, raster=rcfg,
                              params=to_np(res.params["query"]), centroids=keys, keys=tower,
                              meta=dict(mem.meta, retrieval_training=info))
    return out, res
