"""`python -m mgmm_jax.generate`: write new scenes of a family, one `mgmm-scene/1` file each.

    python -m mgmm_jax.generate --family storage --grid 3 --seeds 0-99 --out scenes/storage-9

draws `make_family("storage").sample(3, seed)` for seeds 0..99 and writes
`scenes/storage-9/storage-9-gen-00000.json` ... `storage-9-gen-00099.json` (atomically,
with `save_scene`). The name says the cell as the published instances do: `storage-9` is a
3 x 3 grid of 9 points, the start and 8 goals (docs/formats.md, "Cell names"); `gen` and
the 5-digit seed keep generated scenes apart from the published `storage-9-042`.

The same family, grid and seed always give the same file. A bad family, grid or seed range
is one line on stderr and exit code 2. This module is not imported by `mgmm_jax` itself, so
`python -m` runs it without Python's "found in sys.modules" warning.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from mgmm_jax.errors import MgmmError

_RANGE = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")
MAX_SEED = 99_999  # the file names hold 5 digits


def parse_seeds(text: str, option: str = "--seeds") -> list[int]:
    """Seeds (or any indices) from "A-B" (inclusive), "A" or a comma list of those, e.g.
    "0-9,20,30-31"; `option` names the flag in the error.

    Raises:
        MgmmError: a part that is not a non-negative integer or range, or B < A.
    """
    seeds: list[int] = []
    for part in str(text).split(","):
        m = _RANGE.match(part)
        if not m:
            raise MgmmError(f"{option}: {part.strip()!r} is not an index or a range A-B of "
                            "integers >= 0 (e.g. 0-99)")
        lo = int(m[1])
        hi = int(m[2]) if m[2] is not None else lo
        if hi < lo:
            raise MgmmError(f"{option}: range {part.strip()!r} ends before it starts")
        if hi > MAX_SEED:
            raise MgmmError(f"{option}: {hi} is above the largest index {MAX_SEED}")
        seeds.extend(range(lo, hi + 1))
    return list(dict.fromkeys(seeds))  # in order, without repeats


def scene_file_name(family: str, grid: int, seed: int) -> str:
    """`<family>-<points>-gen-<seed:05d>.json`, the name `Family.sample` gives the scene."""
    return f"{family}-{grid * grid}-gen-{seed:05d}.json"


def generate(family: str, grid: int, seeds, out, progress: bool = False) -> list[Path]:
    """Write one scene per seed into folder `out`; returns the paths written.

    Args:
        family: random | curve | maze | storage.
        grid: 2, 3 or 4 (a grid x grid set of points: the start and grid*grid - 1 goals).
        seeds: iterable of integers >= 0.
        out: output folder (created if missing).
        progress: show a tqdm progress bar on stderr.

    Raises:
        MgmmError: unknown family, bad grid or seed, or no valid draw for a seed.
    """
    from mgmm_jax.world.families import FAMILY_NAMES, GRIDS, make_family
    from mgmm_jax.world.scene import save_scene

    if family not in FAMILY_NAMES:
        raise MgmmError(f"--family: unknown family {family!r}; known: {', '.join(FAMILY_NAMES)}")
    if grid not in GRIDS:
        raise MgmmError(f"--grid: must be one of {', '.join(map(str, GRIDS))} "
                        f"(a grid x grid set of points), got {grid!r}")
    seeds = list(seeds)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise MgmmError(f"--out: {out} exists and is not a folder")
    fam = make_family(family)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(seeds), desc=f"{family}-{grid * grid}", unit="scene",
                   file=sys.stderr)
    written = []
    try:
        for seed in seeds:
            scene = fam.sample(grid, seed)
            path = out / scene_file_name(family, grid, seed)
            save_scene(scene, path)
            written.append(path)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return written


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m mgmm_jax.generate", description=__doc__.split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--family", required=True,
                    help="scene family: random, curve, maze or storage")
    ap.add_argument("--grid", required=True, type=str,
                    help="points per side: 2, 3 or 4 (4, 9 or 16 points: the start and 3, 8 "
                    "or 15 goals)")
    ap.add_argument("--seeds", default="0",
                    help="seeds: A-B (inclusive), A, or a comma list such as 0-9,20")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        try:
            grid = int(args.grid)
        except ValueError:
            raise MgmmError(f"--grid: must be one of 2, 3, 4, got {args.grid!r}") from None
        seeds = parse_seeds(args.seeds)
        paths = generate(args.family, grid, seeds, args.out, progress=not args.quiet)
    except MgmmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(paths)} scenes to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
