"""Memory bundles: one `.npz` file (no pickle) per memory.

Contents: `format` ("mgmm-memory"), `version` (int), `meta` (JSON text: cell, robot, latent
size, encoder and raster settings, package versions, training facts), `points` (the cell's
fingerprint), the parameters as float16 arrays named `param/<path>` (and, from version 2,
the optional key tower's as `keyparam/<path>`, its settings in meta "keys"), centroids (float16),
cluster validity, lengths, and the paths (xy quantized to uint16, with offsets), plus `checksum`: the
sha256 of every other entry (name, dtype, shape, bytes, in name order). Loading refuses, with
an MgmmError naming the file and the reason: a missing, empty, truncated or corrupted file
(the zip CRC or the checksum), another format, a newer version, or missing entries.
Writing is atomic (`mgmm_jax.atomic`). Reading imports no Flax (planning with a memory
does not need it); writing does (the versions it records).
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np

from mgmm_jax.atomic import write_bytes_atomic
from mgmm_jax.errors import MgmmError
from mgmm_jax.memory.dataset import parse_cell
from mgmm_jax.memory.encoder_config import EncoderConfig
from mgmm_jax.memory.raster import RasterConfig
from mgmm_jax.memory.retrieval import DETOUR, KeyTower, Memory
from mgmm_jax.planning.geodesic import GeodesicConfig

FORMAT = "mgmm-memory"
VERSION = 2  # 2: the optional key tower (`keyparam/...`, meta "keys"); 1 still loads
DATA_DIR = Path(__file__).resolve().parent.parent / "data" / "memory"
_REQUIRED = ("format", "version", "meta", "points", "centroids", "cvalid", "lengths",
             "path_offsets", "path_xy", "checksum")


def _digest(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        if name == "checksum":
            continue
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(a.dtype.str.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# Paths are stored as uint16 over [-5, 55] m (0.9 mm steps): half of float32, and better
# than float16's 3 cm steps at the far side of the 50 m world.
_Q_LO, _Q_SPAN = -5.0, 60.0


def _quantize(xy) -> np.ndarray:
    q = np.round((np.asarray(xy, np.float64) - _Q_LO) / _Q_SPAN * 65535.0)
    return np.clip(q, 0, 65535).astype(np.uint16)


def _dequantize(q) -> np.ndarray:
    if q.dtype != np.uint16:
        raise ValueError(f"path_xy has dtype {q.dtype}, expected uint16")
    return (q.astype(np.float64) / 65535.0 * _Q_SPAN + _Q_LO).astype(np.float32)


def _versions() -> dict:
    import flax
    import jax
    import optax

    try:
        from importlib.metadata import version

        pkg = version("mgmm-jax")
    except Exception:  # an uninstalled checkout
        pkg = "unknown"
    return {"mgmm_jax": pkg, "jax": jax.__version__, "flax": flax.__version__,
            "optax": optax.__version__, "numpy": np.__version__}


def _unflatten(flat: dict) -> dict:
    """{"a/b/c": x} -> {"a": {"b": {"c": x}}} (flax's `traverse_util.unflatten_dict(...,
    sep="/")`, without importing Flax)."""
    out: dict = {}
    for name, leaf in flat.items():
        *head, last = name.split("/")
        node = out
        for part in head:
            node = node.setdefault(part, {})
        node[last] = leaf
    return out


def memory_arrays(mem: Memory) -> dict:
    """The bundle's entries (name -> numpy array), checksum included."""
    from flax import traverse_util

    meta = {"cell": mem.cell, "robot": mem.robot, "latent": mem.latent,
            "encoder": {"kind": mem.encoder.kind, "latent": mem.encoder.latent,
                        "channels": list(mem.encoder.channels), "proj": mem.encoder.proj,
                        "hidden": mem.encoder.hidden, "probes": mem.encoder.probes,
                        "levels": list(mem.encoder.levels)},
            "raster": {"fine": mem.raster.fine, "image": mem.raster.image,
                       "spacing": mem.raster.spacing},
            "combine": mem.combine, "detour": mem.detour, "geodesic": mem.geodesic.as_dict(),
            "versions": _versions(),
            "info": mem.meta}
    if mem.keys is not None:
        meta["keys"] = mem.keys.as_dict()
    out = {"format": np.array(FORMAT), "version": np.array(VERSION, np.int64),
           "meta": np.array(json.dumps(meta, sort_keys=True)),
           "points": np.asarray(mem.points, np.float64),
           "centroids": np.asarray(mem.centroids, np.float16),
           "cvalid": np.asarray(mem.cvalid, bool),
           "lengths": np.asarray(mem.lengths, np.float32),
           "path_offsets": np.asarray(mem.path_offsets, np.int64),
           "path_xy": _quantize(mem.path_xy)}
    for name, leaf in traverse_util.flatten_dict(mem.params, sep="/").items():
        out[f"param/{name}"] = np.asarray(leaf, np.float16)
    if mem.keys is not None:
        for name, leaf in traverse_util.flatten_dict(mem.keys.params, sep="/").items():
            out[f"keyparam/{name}"] = np.asarray(leaf, np.float16)
    out["checksum"] = np.array(_digest(out))
    return out


def save_memory(mem: Memory, path) -> Path:
    """Write a memory bundle atomically; returns its path."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **memory_arrays(mem))
    return write_bytes_atomic(path, buf.getvalue())


def resolve(source) -> Path:
    """A bundle path from a path or a cell name (a shipped `data/memory/<cell>.npz`)."""
    p = Path(source)
    if p.exists() or p.suffix or "/" in str(source):
        return p
    try:
        parse_cell(str(source))
    except MgmmError:
        return p
    return DATA_DIR / f"{source}.npz"


def load_memory(source) -> Memory:
    """A memory from a bundle file or a cell name (e.g. "maze-9": the shipped bundle).

    Raises:
        MgmmError: naming the file and the reason it was refused.
    """
    path = resolve(source)
    if not path.is_file():
        hint = (f"; train one with python -m mgmm_jax.train --cell {source} --out {path}"
                if path.parent == DATA_DIR else "")
        raise MgmmError(f"memory bundle {path}: no such file{hint}")
    if path.stat().st_size == 0:
        raise MgmmError(f"memory bundle {path}: empty file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError, zipfile.LargeZipFile,
            NotImplementedError, RuntimeError) as exc:
        raise MgmmError(f"memory bundle {path}: unreadable, truncated or corrupted "
                        f"({type(exc).__name__}: {exc})") from None
    if "format" not in arrays or str(arrays["format"]) != FORMAT:
        got = str(arrays["format"]) if "format" in arrays else "none"
        raise MgmmError(f"memory bundle {path}: format {got!r}, expected {FORMAT!r}")
    version = int(arrays["version"]) if "version" in arrays else -1
    if version > VERSION:
        raise MgmmError(f"memory bundle {path}: format version {version} is newer than this "
                        f"package reads ({VERSION}); update mgmm_jax")
    if version not in (1, VERSION):
        raise MgmmError(f"memory bundle {path}: format version {version} unknown "
                        f"(this package reads {VERSION})")
    missing = [n for n in _REQUIRED if n not in arrays]
    if missing:
        raise MgmmError(f"memory bundle {path}: missing entries {missing}")
    if str(arrays["checksum"]) != _digest(arrays):
        raise MgmmError(f"memory bundle {path}: checksum mismatch (the file is corrupted)")
    try:
        meta = json.loads(str(arrays["meta"]))
        e, r = meta["encoder"], meta["raster"]
        enc = EncoderConfig(kind=e["kind"], latent=int(e["latent"]),
                            channels=tuple(int(c) for c in e["channels"]), proj=int(e["proj"]),
                            hidden=int(e["hidden"]), probes=int(e.get("probes", 128)),
                            levels=tuple(int(v) for v in e.get("levels", (1, 3))))
        rcfg = RasterConfig(fine=int(r["fine"]), image=int(r["image"]),
                            spacing=float(r["spacing"]))
        params = _unflatten({n[len("param/"):]: arrays[n].astype(np.float32)
                             for n in arrays if n.startswith("param/")})
        keys = None
        if "keys" in meta:
            kd = meta["keys"]
            kp = _unflatten({n[len("keyparam/"):]: arrays[n].astype(np.float32)
                             for n in arrays if n.startswith("keyparam/")})
            if not kp:
                raise KeyError("keyparam/ (meta names a key tower, the file has none)")
            keys = KeyTower(params=kp, grid=int(kd["grid"]), width=int(kd["width"]),
                            origin=tuple(float(v) for v in kd["origin"]),
                            size=float(kd["size"]), spacing=float(kd["spacing"]))
        mem = Memory(cell=str(meta["cell"]), points=arrays["points"].astype(np.float64),
                     robot=str(meta["robot"]), encoder=enc, raster=rcfg, params=params,
                     centroids=arrays["centroids"].astype(np.float32),
                     cvalid=arrays["cvalid"].astype(bool),
                     lengths=arrays["lengths"].astype(np.float32),
                     path_offsets=arrays["path_offsets"].astype(np.int64),
                     path_xy=_dequantize(arrays["path_xy"]),
                     combine=str(meta.get("combine", "mean5")),
                     detour=float(meta.get("detour", DETOUR)),
                     geodesic=GeodesicConfig(**meta.get("geodesic", {})),
                     meta=dict(meta.get("info", {}), versions=meta.get("versions", {})),
                     keys=keys)
    except (KeyError, ValueError, TypeError) as exc:
        raise MgmmError(f"memory bundle {path}: bad metadata ({type(exc).__name__}: {exc})") \
            from None
    k, c = mem.cvalid.shape
    p = len(mem.points)
    if k != p * (p - 1) or mem.centroids.shape[:2] != (k, c) or \
            len(mem.path_offsets) != k * c + 1:
        raise MgmmError(f"memory bundle {path}: inconsistent shapes (points {p}, centroids "
                        f"{mem.centroids.shape}, offsets {len(mem.path_offsets)})")
    return mem
