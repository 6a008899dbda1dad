"""An approximate index of a memory's keys for large libraries (an inverted file).

Each pair's keys (the memory's centroids) are split into `lists` groups by k-means
(`build_index`, Lloyd's iterations vmapped over the pairs in one jitted call). "learned"
then compares each pair's latent with the groups' centres, takes the `nprobe` nearest
groups and ranks only their members exactly (`retrieval.learned_kernel` with `index`): at
10,000 paths per pair, 100 groups and 4 probed, about 500 keys per pair are read instead of
10,000. Its recall against the exact search is measured in experiments/retrieval_scale.py.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mgmm_jax import pytree
from mgmm_jax.errors import MgmmError


@pytree.dataclass
class KeyIndex:
    """Attributes:
        coarse: f32[K,L,D] each pair's group centres.
        members: i32[K,L,M] each group's clusters (-1: padding; M the largest group).
        nprobe: groups searched per pair (static).
    """

    coarse: jax.Array
    members: jax.Array
    nprobe: int = pytree.static(default=4)


@functools.partial(jax.jit, static_argnames=("lists", "iters"))
def _kmeans(keys, valid, key, lists: int, iters: int):
    """(f32[K,L,D] centres, i32[K,C] group of each key (-1: padding)) per pair."""

    def one(x, ok, k):
        p = ok / jnp.maximum(jnp.sum(ok), 1)
        start = jax.random.choice(k, x.shape[0], (lists,), replace=False, p=p)
        centres = x[start]

        def assign(c):
            d = (jnp.sum(x * x, -1)[:, None] - 2 * x @ c.T + jnp.sum(c * c, -1)[None])
            return jnp.argmin(jnp.where(ok[:, None], d, jnp.inf), axis=1)

        def step(c, _):
            a = jnp.where(ok, assign(c), lists)
            tot = jax.ops.segment_sum(x, a, num_segments=lists + 1)[:-1]
            n = jax.ops.segment_sum(ok.astype(jnp.float32), a, num_segments=lists + 1)[:-1]
            return jnp.where(n[:, None] > 0, tot / jnp.maximum(n, 1)[:, None], c), None

        centres, _ = jax.lax.scan(step, centres, None, length=iters)
        return centres, jnp.where(ok, assign(centres), -1)

    return jax.vmap(one)(keys, valid.astype(jnp.float32), jax.random.split(key, keys.shape[0]))


def build_index(centroids, cvalid, lists: int = 100, nprobe: int = 4, iters: int = 10,
                seed: int = 0) -> KeyIndex:
    """A `KeyIndex` of every pair's keys (centroids f32[K,C,D], cvalid bool[K,C]).

    Raises:
        MgmmError: lists < 1, nprobe not in 1..lists, or a pair with fewer real keys than
            lists.
    """
    cvalid = np.asarray(cvalid, bool)
    if lists < 1 or not 1 <= nprobe <= lists:
        raise MgmmError(f"key index: need 1 <= nprobe <= lists, got lists {lists}, "
                        f"nprobe {nprobe}")
    fewest = int(cvalid.sum(axis=1).min()) if cvalid.size else 0
    if fewest < lists:
        raise MgmmError(f"key index: a pair has {fewest} paths, fewer than {lists} lists")
    centres, group = _kmeans(jnp.asarray(centroids, jnp.float32), jnp.asarray(cvalid),
                             jax.random.PRNGKey(seed), lists, iters)
    group = np.asarray(group)
    k = group.shape[0]
    counts = np.stack([np.bincount(g[g >= 0], minlength=lists) for g in group])
    m = max(8, -(-int(counts.max()) // 8) * 8)
    members = np.full((k, lists, m), -1, np.int32)
    for i in range(k):
        order = np.argsort(np.where(group[i] >= 0, group[i], lists), kind="stable")
        order = order[: int(counts[i].sum())]
        slot = np.concatenate([np.arange(c) for c in counts[i]])
        members[i, group[i][order], slot] = order
    return KeyIndex(coarse=np.asarray(centres, np.float32), members=members, nprobe=nprobe)
