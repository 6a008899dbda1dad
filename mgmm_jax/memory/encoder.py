"""Encoders (Flax linen): one latent space per ordered pair, every pair in one call.

Two layouts, both giving latents f32[K,B,D] for K pairs and B images:

* ``shared``: one convolutional trunk (3 x conv 3x3 + ReLU + 2x2 max pool, 8/16/32
  channels), one shared dense projection, then a small per-pair head (dense-ReLU-dense)
  whose parameters are stacked over pairs and applied with `jax.vmap`. One image's trunk
  serves all K pairs.
* ``stacked``: the seed's layout, K independent encoders (trunk + dense) whose parameter
  pytrees are stacked and applied with `jax.vmap` over the parameters; every pair runs
  its own CNN on every image (K times the convolution work).

`EncoderConfig` lives in `encoder_config` (no Flax: planning with a memory reads it) and is
imported here too.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from mgmm_jax.memory.encoder_config import KINDS, EncoderConfig  # noqa: F401 (their home)


class Trunk(nn.Module):
    channels: tuple = (8, 16, 32)

    @nn.compact
    def __call__(self, x):  # f32[B,R,R] -> f32[B,F]
        x = x[..., None]
        for c in self.channels:
            x = nn.relu(nn.Conv(c, (3, 3))(x))
            x = nn.max_pool(x, (2, 2), (2, 2))
        return x.reshape(x.shape[0], -1)


class Head(nn.Module):
    hidden: int
    latent: int

    @nn.compact
    def __call__(self, f):  # f32[B,F] -> f32[B,D]
        return nn.Dense(self.latent)(nn.relu(nn.Dense(self.hidden)(f)))


class Projection(nn.Module):
    width: int

    @nn.compact
    def __call__(self, f):
        return nn.relu(nn.Dense(self.width)(f))


class PairEncoder(nn.Module):
    """One pair's whole encoder (the stacked layout)."""

    channels: tuple
    latent: int

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.latent)(Trunk(self.channels)(x))


def init_params(key, cfg: EncoderConfig, n_pairs: int, image: int):
    """The parameter pytree of all K pairs' encoders."""
    x = jnp.zeros((1, image, image), jnp.float32)
    keys = jax.random.split(key, n_pairs + 2)
    if cfg.kind == "stacked":
        enc = PairEncoder(cfg.channels, cfg.latent)
        return {"pairs": jax.vmap(lambda k: enc.init(k, x)["params"])(keys[:n_pairs])}
    trunk = Trunk(cfg.channels)
    tp = trunk.init(keys[-1], x)["params"]
    f = trunk.apply({"params": tp}, x)
    proj = Projection(cfg.proj)
    pp = proj.init(keys[-2], f)["params"]
    g = proj.apply({"params": pp}, f)
    head = Head(cfg.hidden, cfg.latent)
    hp = jax.vmap(lambda k: head.init(k, g)["params"])(keys[:n_pairs])
    return {"trunk": tp, "proj": pp, "heads": hp}


def encode(params, images, cfg: EncoderConfig):
    """f32[K,B,D] every pair's latent of every image f32[B,R,R]."""
    if cfg.kind == "stacked":
        enc = PairEncoder(cfg.channels, cfg.latent)
        return jax.vmap(lambda p: enc.apply({"params": p}, images))(params["pairs"])
    f = Trunk(cfg.channels).apply({"params": params["trunk"]}, images)
    g = Projection(cfg.proj).apply({"params": params["proj"]}, f)
    head = Head(cfg.hidden, cfg.latent)
    return jax.vmap(lambda p: head.apply({"params": p}, g))(params["heads"])


def pair_params(params, k: int, cfg: EncoderConfig):
    """Pair k's own parameters (trunk and projection shared in the shared layout)."""
    take = lambda t: jax.tree_util.tree_map(lambda x: x[k], t)
    if cfg.kind == "stacked":
        return {"pair": take(params["pairs"])}
    return {"trunk": params["trunk"], "proj": params["proj"], "head": take(params["heads"])}


def encode_pair(pp, images, cfg: EncoderConfig):
    """f32[B,D] one pair's latents from `pair_params` (the per-pair reference)."""
    if cfg.kind == "stacked":
        return PairEncoder(cfg.channels, cfg.latent).apply({"params": pp["pair"]}, images)
    f = Trunk(cfg.channels).apply({"params": pp["trunk"]}, images)
    g = Projection(cfg.proj).apply({"params": pp["proj"]}, f)
    return Head(cfg.hidden, cfg.latent).apply({"params": pp["head"]}, g)


def n_params(params) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))
