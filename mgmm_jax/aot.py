"""Kernels that a fresh process loads from disk instead of tracing them (`jax.export`).

JAX's persistent compilation cache (`mgmm_jax.cache`) skips XLA's compilation, but not the
tracing and lowering to StableHLO that compute its key: in a cold `python -m mgmm_jax.plan`
those cost ~0.7-1.3 s of the warm-up's ~1.1 s (`steer_iteration` alone 0.5-0.9 s). A
`Kernel` is `jax.jit` with one addition: once `enable` has named a folder, the first call of
each (static arguments, argument shapes and dtypes) in a process reads that kernel's
serialized `jax.export.Exported` from the folder, or exports and writes it when it is not
there, and runs the exported module; its compiled executable then comes from the persistent
cache as before. Measured on `steer_iteration`: 0.19 s to the first result against
0.53-0.89 s traced (a fresh process, the persistent cache warm, the 2-core VM).

The exported module is the same StableHLO that `jax.jit` would compile, so the results are
the same bit for bit (`tests/test_aot.py`). A file is keyed by the kernel's name, its static
arguments, the argument tree and avals, the jax and jaxlib versions, the backend, the
x64 flag and a hash of the package's source, so an edited package or another jax exports
afresh instead of running stale code; files are written atomically, and one that does not
read back is exported again. Where export is not possible (no `flatbuffers`, a static
argument whose repr is not stable, an output jax cannot serialize) the kernel runs through
plain `jax.jit`, as it does when AOT is off.

Off by default: the CLIs (`plan`, `bench`, `train`) turn it on with the persistent cache
(`enable_compilation_cache`); `MGMM_JAX_AOT=0` keeps it off, and the test suite sets that so
that its kernels trace as the library's users' do.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import logging
import os
import weakref
from pathlib import Path

import jax
import numpy as np

from mgmm_jax.atomic import write_bytes_atomic

log = logging.getLogger(__name__)

_DIR: Path | None = None
_KERNELS: weakref.WeakSet = weakref.WeakSet()  # every Kernel, to forget what it loaded
_ARRAY = None  # jaxlib's ArrayImpl, read in `enable` (making an array starts the backend)
_MISSING = object()
SUFFIX = ".jaxexport"


def available() -> bool:
    """Whether this environment can serialize exported kernels (`flatbuffers`)."""
    try:
        import flatbuffers  # noqa: F401
    except ImportError:
        return False
    return True


def enable(path) -> Path | None:
    """Load and store exported kernels under `path` from now on; returns the folder, or None
    (AOT stays off) when `MGMM_JAX_AOT=0`, serialization is unavailable or the folder cannot
    be made."""
    global _DIR, _ARRAY
    if os.environ.get("MGMM_JAX_AOT", "1") == "0" or not available():
        return None
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if path != _DIR:
        _forget()
    _ARRAY = type(jax.numpy.zeros(0))
    _DIR = path
    return path


def disable() -> None:
    """Back to plain `jax.jit` for every kernel."""
    global _DIR
    _DIR = None
    _forget()


def _forget() -> None:
    """Drop every kernel's loaded modules (a new folder is read afresh)."""
    for kernel in list(_KERNELS):
        kernel._table.clear()


def enabled() -> Path | None:
    return _DIR


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """sha256 of the package's Python sources (names and contents, in sorted order)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


def _environment() -> tuple:
    import jaxlib

    return (jax.__version__, jaxlib.__version__, jax.default_backend(),
            bool(jax.config.jax_enable_x64), source_hash())


def _leaf_aval(x):
    """(shape, dtype, weak_type) of an argument leaf; None for a tracer."""
    t = type(x)
    if t is _ARRAY:
        return x.shape, x.dtype, x.weak_type
    if t is np.ndarray or isinstance(x, np.generic):
        return x.shape, x.dtype, False
    if isinstance(x, jax.core.Tracer):
        return None
    a = jax.typeof(x)
    return a.shape, a.dtype, bool(getattr(a, "weak_type", False))


def _struct(aval) -> jax.ShapeDtypeStruct:
    shape, dtype, weak = aval
    return jax.ShapeDtypeStruct(shape, dtype, weak_type=weak)


class Kernel:
    """`jax.jit(fun, ...)` that, with AOT enabled, runs an exported module loaded from disk
    (see the module docstring). `jitted` is the plain `jax.jit`; calls inside another trace
    always go through it.

    A call costs ~5-10 us of Python more than `jax.jit`'s dispatch: each argument's
    signature is read (an array's shape and dtype; a pytree argument is flattened, unless
    it is the very object of the last call, as the SDF grid and the robot are from one
    kernel call to the next: frozen pytree dataclasses of device arrays cannot change)."""

    def __init__(self, fun, *, static_argnames=(), static_argnums=(), donate_argnums=()):
        if isinstance(static_argnames, str):
            static_argnames = (static_argnames,)
        if isinstance(static_argnums, int):
            static_argnums = (static_argnums,)
        if isinstance(donate_argnums, int):
            donate_argnums = (donate_argnums,)
        params = list(inspect.signature(fun).parameters.values())
        if any(p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) for p in params):
            raise TypeError(f"aot.Kernel needs named parameters only: {fun.__qualname__}")
        self.fun = fun
        # Only the options given: jax.jit infers static_argnums from static_argnames (and
        # back) only where the other is left out.
        opts = {k: v for k, v in (("static_argnames", static_argnames),
                                  ("static_argnums", static_argnums),
                                  ("donate_argnums", donate_argnums)) if v}
        self.jitted = jax.jit(fun, **opts)
        functools.update_wrapper(self, fun)
        self._names = [p.name for p in params]
        self._index = {n: i for i, n in enumerate(self._names)}
        self._defaults = [p.default for p in params]
        static = set(static_argnums) | {self._index[n] for n in static_argnames}
        self._static = tuple(sorted(static))
        self._dynamic = tuple(i for i in range(len(params)) if i not in static)
        self._donate = tuple(sorted(donate_argnums))
        self._table: dict = {}
        self._memo: dict = {}  # argument position -> (object, leaves, signature)
        _KERNELS.add(self)

    def _cache_size(self) -> int:
        return self.jitted._cache_size()

    def _arg(self, i, v):
        """(leaves, signature) of dynamic argument i; None when it holds a tracer."""
        t = type(v)
        if t is _ARRAY or t is np.ndarray:
            return [v], _leaf_aval(v)
        memo = self._memo.get(i)
        if memo is not None and memo[0] is v:
            return memo[1], memo[2]
        leaves, tree = jax.tree_util.tree_flatten(v)
        avals = tuple([_leaf_aval(x) for x in leaves])
        if None in avals:
            return None
        if dataclasses.is_dataclass(v) and v.__dataclass_params__.frozen:  # (class doc)
            # A strong reference: it keeps the last SDF grid alive until the next scene's
            # call. Measured with a weak one instead (car and snake plans in turn, one
            # core): the next grid's build took 30-35 ms against 21-28 ms.
            self._memo[i] = (v, leaves, (tree, avals))
        return leaves, (tree, avals)

    def __call__(self, *args, **kwargs):
        if _DIR is None or len(args) > len(self._names):
            return self.jitted(*args, **kwargs)
        vals = list(args) + [_MISSING] * (len(self._names) - len(args))
        try:
            for k, v in kwargs.items():
                vals[self._index[k]] = v
        except KeyError:
            return self.jitted(*args, **kwargs)  # jax.jit names the unknown argument
        for i, v in enumerate(vals):
            if v is _MISSING:
                vals[i] = self._defaults[i]
                if vals[i] is inspect.Parameter.empty:
                    return self.jitted(*args, **kwargs)  # jax.jit names the missing one
        leaves, sig = [], []
        for i in self._dynamic:
            got = self._arg(i, vals[i])
            if got is None or got[1] is None:  # inside another trace
                return self.jitted(*args, **kwargs)
            leaves += got[0]
            sig.append(got[1])
        key = (tuple([vals[i] for i in self._static]), tuple(sig))
        fn = self._table.get(key)
        if fn is None:
            fn = self._table[key] = self._load(vals, leaves)
        return fn(*leaves)

    # ------------------------------------------------------------------ the slow path

    def _load(self, vals, leaves):
        """The callable for these arguments' signature: the exported module (read from the
        folder, or exported and written there), or plain `jax.jit` where export fails."""
        statics = tuple(vals[i] for i in self._static)
        dyn = [vals[i] for i in self._dynamic]
        tree = jax.tree_util.tree_structure(dyn)
        counts = [jax.tree_util.tree_structure(v).num_leaves for v in dyn]
        starts = np.concatenate([[0], np.cumsum(counts)]).astype(int)
        donate = tuple(j for pos, i in enumerate(self._dynamic) if i in self._donate
                       for j in range(starts[pos], starts[pos + 1]))

        def flat(*flat_leaves):
            full = [None] * len(self._names)
            for i, v in zip(self._dynamic, jax.tree_util.tree_unflatten(tree, flat_leaves)):
                full[i] = v
            for i, v in zip(self._static, statics):
                full[i] = v
            return self.fun(*full)

        plain = jax.jit(flat, donate_argnums=donate)
        avals = [_leaf_aval(x) for x in leaves]
        text = repr((self.__module__, self.__qualname__, statics, str(tree),
                     [(a[0], str(a[1]), a[2]) for a in avals], donate, _environment()))
        if " at 0x" in text:  # a repr with an address differs in every process
            log.info("aot: %s runs traced (a static argument's repr names an address)",
                     self.__qualname__)
            return plain
        digest = hashlib.sha256(text.encode()).hexdigest()[:32]
        path = _DIR / f"{self.__module__}.{self.__qualname__}-{digest}{SUFFIX}"
        from jax import export

        structs = [_struct(a) for a in avals]
        exported = None
        try:
            exported = export.deserialize(bytearray(path.read_bytes()))
            # jax canonicalizes a float64 / int64 numpy argument to 32 bits (x64 off):
            # compare the dtypes the module was exported with, or every such kernel
            # would be exported again in every process.
            canon = jax.dtypes.canonicalize_dtype
            if [(a.shape, a.dtype) for a in exported.in_avals] != [
                    (a.shape, canon(a.dtype)) for a in structs]:
                raise ValueError("its argument shapes are not this call's")
        except FileNotFoundError:
            pass
        except Exception as exc:  # noqa: BLE001 - a damaged file is exported again
            log.warning("aot: %s does not read back (%s: %s); exporting it again", path,
                        type(exc).__name__, exc)
            exported = None
        if exported is None:
            try:
                exported = export.export(plain)(*structs)
                data = exported.serialize()
            except Exception as exc:  # noqa: BLE001 - the kernel still runs, traced
                log.info("aot: %s runs traced (export failed: %s: %s)", self.__qualname__,
                         type(exc).__name__, exc)
                return plain
            try:
                write_bytes_atomic(path, data)
            except OSError as exc:  # a read-only cache: this process still uses it
                log.info("aot: cannot write %s: %s", path, exc)
            log.debug("aot: exported %s to %s", self.__qualname__, path)
        return jax.jit(exported.call, donate_argnums=donate)


def jit(fun=None, *, static_argnames=(), static_argnums=(), donate_argnums=()):
    """`Kernel` as a decorator: `@aot.jit` or `@aot.jit(static_argnames=(...))`."""
    if fun is None:
        return functools.partial(jit, static_argnames=static_argnames,
                                 static_argnums=static_argnums, donate_argnums=donate_argnums)
    return Kernel(fun, static_argnames=static_argnames, static_argnums=static_argnums,
                  donate_argnums=donate_argnums)
