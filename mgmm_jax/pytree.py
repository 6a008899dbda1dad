"""Frozen dataclasses that are JAX pytrees, without flax.

`flax.struct.dataclass` does the same, but importing flax pulls in all of flax (linen, its
serialization, yaml): about 0.2 s of a cold start that the planners never need. The motion
memory, which does need flax, uses these too, so there is one kind of pytree dataclass.

    @pytree.dataclass
    class Grid:
        values: jax.Array
        name: str = pytree.static()  # part of the tree's structure (hashable), not a leaf

    grid.replace(values=...)         # dataclasses.replace

`device(tree)` puts host values on the device without running a kernel.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np


def static(**kwargs):
    """A dataclass field that is static: not a leaf, part of the pytree's structure (so a
    jit retraces when it changes). It must be hashable."""
    metadata = {**kwargs.pop("metadata", {}), "static": True}
    return dataclasses.field(metadata=metadata, **kwargs)


def dataclass(cls):
    """Make `cls` a frozen dataclass registered as a pytree: fields marked `static()` are
    its metadata, the others its children, in field order. Adds `replace(**changes)`."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    jax.tree_util.register_dataclass(
        cls,
        data_fields=[f.name for f in fields if not f.metadata.get("static")],
        meta_fields=[f.name for f in fields if f.metadata.get("static")],
    )

    def replace(self, **changes):
        """A copy with `changes` applied (`dataclasses.replace`)."""
        return dataclasses.replace(self, **changes)

    cls.replace = replace
    return cls


def device(tree, dtype=None):
    """Every leaf of `tree` as a device array (of `dtype`, or its own dtype as jax keeps
    it: float64 -> float32 with x64 off), copied with `jax.device_put`.

    `jnp.asarray` of a host array binds a primitive that is compiled once per shape and
    dtype in each process: 2-5 ms each, 46-52 ms for the car's 11 leaves in a fresh
    process against 2 ms here (warm, both about 0.6-0.9 ms for the 11)."""
    canon = jax.dtypes.canonicalize_dtype

    def put(x):
        if isinstance(x, jax.Array) and (dtype is None or x.dtype == dtype):
            return x  # on the device already
        x = np.asarray(x, dtype)
        return jax.device_put(x.astype(canon(x.dtype), copy=False))

    return jax.tree_util.tree_map(put, tree)
