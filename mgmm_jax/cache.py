"""JAX's persistent compilation cache, so a second CLI run skips compiling the kernels."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """`$MGMM_JAX_CACHE`, else `~/.cache/mgmm_jax/jax`."""
    return Path(os.environ.get("MGMM_JAX_CACHE") or Path.home() / ".cache" / "mgmm_jax" / "jax")


def enable_compilation_cache() -> Path | None:
    """Turn on the persistent cache for every compiled kernel (idempotent).

    Returns the cache folder, or None when it cannot be created (then jax compiles as usual).
    """
    import jax

    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    for name, value in (("jax_persistent_cache_min_compile_time_secs", 0.0),
                        ("jax_persistent_cache_min_entry_size_bytes", -1)):
        try:
            jax.config.update(name, value)
        except (AttributeError, KeyError, ValueError):
            pass
    return path
