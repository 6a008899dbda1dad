"""JAX's persistent compilation cache, so a second CLI run skips compiling the kernels, and
beside it the exported kernels (`mgmm_jax.aot`), so that it skips tracing them too."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """`$MGMM_JAX_CACHE`, else `~/.cache/mgmm_jax/jax`."""
    return Path(os.environ.get("MGMM_JAX_CACHE") or Path.home() / ".cache" / "mgmm_jax" / "jax")


def aot_dir() -> Path:
    """Where `mgmm_jax.aot` keeps the exported kernels: `<cache_dir()>-aot`."""
    path = cache_dir()
    return path.with_name(path.name + "-aot")


def enable_compilation_cache() -> Path | None:
    """Turn on the persistent cache for every compiled kernel, and the exported kernels
    (`mgmm_jax.aot`, unless `MGMM_JAX_AOT=0`) in `aot_dir()` (idempotent).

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
    from mgmm_jax import aot

    aot.enable(aot_dir())
    return path
