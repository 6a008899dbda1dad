"""Cells, ordered pairs and the experience records every other memory module reads.

A *cell* is a family and a grid: `maze-9` is the maze family with its 3 x 3 = 9 fixed points
(`make_family("maze").goal_points(3)`, the published `goalPosition/MazePoints_3.txt`). P
points give K = P(P-1) ordered pairs, in the fixed order of `cell_pairs` (row-major over
(a, b), a != b).

One environment's experiences (`EnvExperiences`) are stored as one shard file
`env-<index:05d>.npz` (no pickle: the scene is its `mgmm-scene/1` JSON text, paths are one
concatenated array with offsets), written atomically.
"""

from __future__ import annotations

import dataclasses
import io
import json
import re
import zipfile
from pathlib import Path

import numpy as np

from mgmm_jax.atomic import write_bytes_atomic
from mgmm_jax.errors import MgmmError
from mgmm_jax.world.scene import Scene, scene_from_json

SHARD_FORMAT = "mgmm-experiences/1"
POINT_TOL = 0.05  # m: a scene's start or goal centre matches a memory point within this
GRID_OF_POINTS = {4: 2, 9: 3, 16: 4}
_CELL = re.compile(r"^(random|curve|maze|storage)-(4|9|16)$")


def cell_name(family: str, grid: int) -> str:
    """`maze`, 3 -> `maze-9` (the cell is named by its number of points)."""
    return f"{family}-{grid * grid}"


def parse_cell(cell: str) -> tuple[str, int]:
    """`maze-9` -> ("maze", 3); MgmmError naming the known forms otherwise."""
    m = _CELL.match(str(cell))
    if not m:
        raise MgmmError(f"unknown cell {cell!r}: expected <family>-<points> with family in "
                        "random, curve, maze, storage and points in 4, 9, 16 (e.g. maze-9)")
    return m.group(1), GRID_OF_POINTS[int(m.group(2))]


def cell_points(cell: str) -> np.ndarray:
    """f64[P,2] the cell's fixed points in goalPosition order (from the package data)."""
    from mgmm_jax.world.families import make_family

    family, grid = parse_cell(cell)
    return make_family(family).goal_points(grid)


def cell_pairs(n_points: int) -> np.ndarray:
    """i64[K,2] every ordered pair (a, b), a != b, row-major: K = P(P-1)."""
    a, b = np.meshgrid(np.arange(n_points), np.arange(n_points), indexing="ij")
    keep = a != b
    return np.stack([a[keep], b[keep]], axis=1).astype(np.int64)


def resample(xy: np.ndarray, spacing: float) -> np.ndarray:
    """f64[n,2] points every <= spacing metres along a polyline (ends kept)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if len(xy) < 2:
        return xy.copy()
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    if s[-1] <= 0:
        return xy[:1].copy()
    t = np.linspace(0.0, s[-1], max(int(np.ceil(s[-1] / spacing)) + 1, 2))
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1)


@dataclasses.dataclass(frozen=True)
class EnvExperiences:
    """Every ordered pair's planned path in one environment of a cell.

    Attributes:
        cell: e.g. "maze-9".
        index: the environment's number within the cell's experience set (shard name).
        scene: the environment (its start and goals are irrelevant here: pairs are between
            `points`).
        points: f64[P,2] the cell's points.
        ok: bool[K] a collision-free, dynamically feasible a -> b trajectory was found.
        length: f64[K] its length in metres (nan where not ok).
        paths: tuple of K arrays f64[n_k,2], the xy polyline of the trajectory from point a
            to point b (shape (0, 2) where not ok); pair k is `cell_pairs(P)[k]`.
        reference: f64[K] the roadmap's shortest a -> b distance in this environment (the
            yardstick for "no long detours"; inf where the roadmap has no path).
        seconds: wall time spent making this environment's experiences.
        method: how each path was made, per pair (u8[K]; meaning defined by the maker).
    """

    cell: str
    index: int
    scene: Scene
    points: np.ndarray
    ok: np.ndarray
    length: np.ndarray
    paths: tuple
    reference: np.ndarray
    seconds: float = 0.0
    method: np.ndarray | None = None

    @property
    def pairs(self) -> np.ndarray:
        return cell_pairs(len(self.points))

    def __post_init__(self):
        k = len(self.points) * (len(self.points) - 1)
        for name in ("ok", "length", "reference"):
            if len(getattr(self, name)) != k:
                raise MgmmError(f"EnvExperiences {self.cell}/{self.index}: {name} has "
                                f"{len(getattr(self, name))} entries, the cell has {k} pairs")
        if len(self.paths) != k:
            raise MgmmError(f"EnvExperiences {self.cell}/{self.index}: {len(self.paths)} paths "
                            f"for {k} pairs")

    def save(self, folder) -> Path:
        """Write this environment's shard `folder/env-<index>.npz` atomically."""
        lens = np.array([len(p) for p in self.paths], dtype=np.int64)
        flat = (np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in self.paths])
                if lens.sum() else np.zeros((0, 2)))
        method = self.method if self.method is not None else np.zeros(len(lens), np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(
            buf, format=np.array(SHARD_FORMAT), cell=np.array(self.cell),
            index=np.array(self.index), scene=np.array(json.dumps(self.scene.to_json())),
            points=self.points, ok=self.ok, length=self.length,
            path_offsets=np.concatenate([[0], np.cumsum(lens)]), path_xy=flat,
            reference=self.reference, seconds=np.array(self.seconds), method=method)
        return write_bytes_atomic(shard_path(folder, self.index), buf.getvalue())

    @classmethod
    def load(cls, path) -> EnvExperiences:
        """Read a shard; MgmmError naming the file and the problem when it is not one."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["format"]) != SHARD_FORMAT:
                    raise MgmmError(f"{path}: format {str(z['format'])!r}, expected {SHARD_FORMAT}")
                off, flat = z["path_offsets"], z["path_xy"]
                paths = tuple(flat[off[i]:off[i + 1]] for i in range(len(off) - 1))
                return cls(cell=str(z["cell"]), index=int(z["index"]),
                           scene=scene_from_json(json.loads(str(z["scene"])), str(path)),
                           points=z["points"], ok=z["ok"].astype(bool), length=z["length"],
                           paths=paths, reference=z["reference"], seconds=float(z["seconds"]),
                           method=z["method"])
        except MgmmError:
            raise
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise MgmmError(f"{path}: not a readable experience shard ({exc})") from None


def shard_path(folder, index: int) -> Path:
    return Path(folder) / f"env-{index:05d}.npz"


def load_experiences(folder) -> list[EnvExperiences]:
    """Every shard of a folder, by index."""
    files = sorted(Path(folder).glob("env-*.npz"))
    if not files:
        raise MgmmError(f"{folder}: no experience shards (env-*.npz)")
    return [EnvExperiences.load(f) for f in files]
