"""Importer of the seed paper's published instance files (`../shared/data/paper-instances`).

Layout: `Obstacles/<Scene>_<g>/<i>.txt`, `Instances/<Scene>CarNrGrids<g>/<i>.txt`,
`goalPosition/<Scene>Points_<g>.txt` (see that folder's README). The world is 50 x 50 m.

Also a command that converts a whole published folder to `mgmm-scene/1` files:

    python -m mgmm_jax.convert ../shared/data/paper-instances OUT_DIR [--families maze]
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from mgmm_jax.errors import SceneError
from mgmm_jax.world.scene import (
    Polygon,
    Scene,
    dedupe_vertices,
    polygons_self_intersect,
    save_scene,
    validate_placement,
)

WORLD_BOUNDS = np.array([0.0, 0.0, 50.0, 50.0])
# Folder names of the published data, by family name of this package.
PUBLISHED_NAMES = {"random": "Random", "curve": "Curves", "maze": "Maze", "storage": "Storage"}
GRIDS = (2, 3, 4)


def _numbers(path: Path, text: str) -> np.ndarray:
    try:
        return np.array(text.split(), dtype=np.float64)
    except ValueError as exc:
        raise SceneError(f"{path}: not a list of numbers: {exc}") from None


def read_published_obstacles(path) -> list[np.ndarray]:
    """Polygons of a published obstacle file: count, then per polygon n and n (x, y) pairs."""
    path = Path(path)
    try:
        vals = _numbers(path, path.read_text())
    except OSError as exc:
        raise SceneError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not len(vals):
        raise SceneError(f"{path}: empty obstacle file")
    count, pos, polys = int(vals[0]), 1, []
    for k in range(count):
        if pos >= len(vals):
            raise SceneError(f"{path}: polygon {k}: file ends after {k} of {count} polygons")
        n = int(vals[pos])
        coords = vals[pos + 1 : pos + 1 + 2 * n]
        if n < 3 or len(coords) != 2 * n:
            raise SceneError(f"{path}: polygon {k}: bad vertex count {n}")
        poly = dedupe_vertices(coords.reshape(n, 2))
        if len(poly) < 3:
            raise SceneError(f"{path}: polygon {k}: degenerate or self-intersecting")
        polys.append(poly)
        pos += 1 + 2 * n
    if pos != len(vals):
        raise SceneError(f"{path}: {len(vals) - pos} numbers after the last polygon")
    crossed = polygons_self_intersect(polys)
    if crossed.any():
        raise SceneError(f"{path}: polygon {int(np.argmax(crossed))}: degenerate or "
                         "self-intersecting")
    return polys


_STATE = re.compile(r"CurrentState\s*\[([^\]]*)\]")
_GOAL = re.compile(r"Goal(\d+)\s*\{\s*Polygon2D\s*\[([^\]]*)\]")
_NGOALS = re.compile(r"NrGoals\s+(\d+)")


def read_published_instance(path) -> tuple[np.ndarray, np.ndarray]:
    """Start position f64[2] and goal squares f64[G,4] (cx, cy, hx, hy) of an instance file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SceneError(f"{path}: cannot read: {exc.strerror or exc}") from None
    m = _STATE.search(text)
    if not m:
        raise SceneError(f"{path}: CurrentState: missing field")
    start = np.asarray(_numbers(path, m.group(1)))
    if start.shape != (2,):
        raise SceneError(f"{path}: CurrentState: expected 2 numbers, got {start.tolist()}")
    goals = []
    for gm in _GOAL.finditer(text):
        pts = np.asarray(_numbers(path, gm.group(2))).reshape(-1, 2)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        goals.append(np.concatenate([(lo + hi) / 2, (hi - lo) / 2]))
    n = _NGOALS.search(text)
    if not n or int(n.group(1)) != len(goals):
        raise SceneError(
            f"{path}: NrGoals: says {n.group(1) if n else 'nothing'}, file has {len(goals)} goals"
        )
    return start, np.asarray(goals)


def load_published(obstacles_txt, instance_txt, name: str | None = None,
                   family: str | None = None) -> Scene:
    """One published problem as a Scene (start heading, steering and speed 0).

    Args:
        obstacles_txt: `Obstacles/<Scene>_<g>/<i>.txt`.
        instance_txt: `Instances/<Scene>CarNrGrids<g>/<i>.txt`.
        name, family: default from the folder names, e.g. "maze-9-017" and "maze".
    """
    obstacles_txt, instance_txt = Path(obstacles_txt), Path(instance_txt)
    polys = read_published_obstacles(obstacles_txt)
    start_xy, goals = read_published_instance(instance_txt)
    fam, grid = _family_grid(obstacles_txt.parent.name)
    family = family or fam
    if name is None:
        stem = instance_txt.stem
        idx = f"{int(stem):03d}" if stem.isdigit() else stem
        name = f"{family}-{grid * grid}-{idx}" if family and grid else stem
    scene = Scene(
        name=name,
        bounds=WORLD_BOUNDS.copy(),
        obstacles=tuple(Polygon(p) for p in polys),
        goals=goals,
        start=np.array([start_xy[0], start_xy[1], 0.0, 0.0, 0.0]),
        family=family,
    )
    validate_placement(scene, str(instance_txt))
    return scene


def _family_grid(folder: str) -> tuple[str | None, int | None]:
    m = re.fullmatch(r"([A-Za-z]+)_(\d)", folder)
    if not m:
        return None, None
    by_published = {v: k for k, v in PUBLISHED_NAMES.items()}
    return by_published.get(m.group(1)), int(m.group(2))


def published_paths(root, family: str, grid: int, index: int) -> tuple[Path, Path]:
    """(obstacles_txt, instance_txt) of instance `index` of a family and grid."""
    root = Path(root)
    pub = PUBLISHED_NAMES[family]
    return (
        root / "Obstacles" / f"{pub}_{grid}" / f"{index}.txt",
        root / "Instances" / f"{pub}CarNrGrids{grid}" / f"{index}.txt",
    )


def load_published_instance(root, family: str, grid: int, index: int) -> Scene:
    """Instance `index` of a family and grid from the published folder `root`."""
    return load_published(*published_paths(root, family, grid, index))


def goal_points(root, family: str, grid: int) -> np.ndarray:
    """The fixed grid points f64[g*g, 2] of a family (`goalPosition/<Scene>Points_<g>.txt`)."""
    path = Path(root) / "goalPosition" / f"{PUBLISHED_NAMES[family]}Points_{grid}.txt"
    rows = [line.split(",") for line in path.read_text().split() if line.strip()]
    return np.asarray(rows, dtype=np.float64)


def convert_folder(root, out_dir, families=None, grids=GRIDS, progress=None) -> list[Path]:
    """Convert every published instance under `root` to `<out>/<family>-<G>/<name>.json`.

    Returns the written paths. An instance whose files are missing or invalid is reported
    through `progress` (if given) and skipped; nothing half-written is left behind.
    """
    root, out_dir = Path(root), Path(out_dir)
    written = []
    for family in families or PUBLISHED_NAMES:
        for grid in grids:
            folder = root / "Obstacles" / f"{PUBLISHED_NAMES[family]}_{grid}"
            if not folder.is_dir():
                continue
            indices = sorted(int(p.stem) for p in folder.glob("*.txt") if p.stem.isdigit())
            for i in indices:
                try:
                    scene = load_published_instance(root, family, grid, i)
                except SceneError as exc:
                    if progress:
                        progress(f"skipped: {exc}")
                    continue
                path = out_dir / f"{family}-{grid * grid}" / f"{scene.name}.json"
                save_scene(scene, path)
                written.append(path)
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m mgmm_jax.convert",
        description="Convert the published paper instances to mgmm-scene/1 files.",
    )
    ap.add_argument("root", help="the paper-instances folder (Obstacles/, Instances/, ...)")
    ap.add_argument("out", help="output folder; files go to OUT/<family>-<G>/<name>.json")
    ap.add_argument("--families", nargs="+", choices=sorted(PUBLISHED_NAMES))
    ap.add_argument("--grids", nargs="+", type=int, choices=GRIDS, default=list(GRIDS))
    args = ap.parse_args(argv)
    if not (Path(args.root) / "Obstacles").is_dir():
        print(f"error: {args.root}: no Obstacles/ folder; not a published instance folder",
              file=sys.stderr)
        return 2
    written = convert_folder(args.root, args.out, args.families, args.grids,
                             progress=lambda m: print(m, file=sys.stderr))
    print(f"wrote {len(written)} scenes under {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())


# --------------------------------------------------------------------------- published results

RESULT_PLANNERS = {"dromos": "Juve", "sequential-rrt": "RRT", "mgmm": "Mgmm"}


def read_published_results(root, planner: str, family: str, grid: int) -> list[dict]:
    """Lines of `Results/<Planner><Scene>ForCar_<g>.txt` as dicts.

    Keys: status (1 solved, 0 time limit, -1 unsolvable), solve_time (wall time of the whole
    run, roadmap included), roadmap_time, distance, end_time, start (x, y), goals f[G,2].
    """
    path = (Path(root) / "Results" /
            f"{RESULT_PLANNERS[planner]}{PUBLISHED_NAMES[family]}ForCar_{grid}.txt")
    rows = []
    for line in path.read_text().splitlines():
        t = line.split()
        if len(t) < 9:
            continue
        nums = [float(x) for x in t[2:]]
        rows.append({
            "status": int(t[0]),
            "roadmap_time": nums[1],
            "solve_time": nums[2],
            "distance": nums[3],
            "end_time": nums[4],
            "start": tuple(nums[5:7]),
            "goals": np.asarray(nums[7:], dtype=np.float64).reshape(-1, 2),
        })
    return rows


def read_published_mgmm(root, family: str, grid: int) -> dict[int, dict]:
    """The published MGMM C++ results, `Results-MGMM/Mgmm<Scene>ForCar_<g>.csv`, by instance.

    Keys: status (1 solved, else 0), solve_time (`total_s`: the run without the CNN, which
    the C++ ran offline), search_time (`solve_s`), map_time (`map_s`), distance (`length`).
    """
    import csv

    path = Path(root) / "Results-MGMM" / f"Mgmm{PUBLISHED_NAMES[family]}ForCar_{grid}.csv"
    out = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            out[int(r["instance"])] = {
                "status": int(float(r["solved"])), "solve_time": float(r["total_s"]),
                "search_time": float(r["solve_s"]), "map_time": float(r["map_s"]),
                "distance": float(r["length"]) if r["length"] not in ("", "nan") else np.nan}
    return out


def published_by_instance(root, planner: str, family: str, grid: int) -> dict[int, dict]:
    """Published result lines keyed by instance index.

    Lines are in instance order and failed runs may be missing, so a line is assigned to the
    next instance (in order) whose start point it names. MGMM's results name their instance.
    """
    if planner == "mgmm":
        return read_published_mgmm(root, family, grid)
    rows = read_published_results(root, planner, family, grid)
    starts = {}
    folder = Path(root) / "Instances" / f"{PUBLISHED_NAMES[family]}CarNrGrids{grid}"
    for p in folder.glob("*.txt"):
        if p.stem.isdigit():
            starts[int(p.stem)] = tuple(np.round(read_published_instance(p)[0], 3))
    order = sorted(starts)
    out, pos = {}, 0
    for r in rows:
        s = tuple(np.round(r["start"], 3))
        while pos < len(order) and starts[order[pos]] != s:
            pos += 1
        if pos == len(order):
            break
        out[order[pos]] = r
        pos += 1
    return out
