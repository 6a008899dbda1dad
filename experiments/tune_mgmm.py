"""Compare MGMM settings on the tuning split: every scene is planned with each variant in
turn, in one process (so the variants share the machine's ups and downs), and the per-cell
median wall time, success, median length and search iterations are printed with the
geometric mean of the per-cell median ratios against the first variant (the defaults).

    python experiments/tune_mgmm.py --published ../shared/data/paper-instances \\
        --cells curve-9 maze-9 --instances 0-39 \\
        --variant turns=track_turns:(0.0,1.0,-1.0,0.0) --variant la8=lookahead:8.0

A variant is NAME=FIELD:VALUE[;FIELD:VALUE...]: FIELD is a `SearchConfig` field (MGMM's
search, `planners.MGMM_SEARCH`), `steer.FIELD` a `SteerConfig` field of that search, or a
`MgmmConfig` field (lookahead, k); VALUE is a Python literal. Instances 100-199 are the
benchmark's held-out split and are refused: tune on 0-99 (or generated scenes) only. Pin the
process to one core (`taskset -c 0`) for stable timings.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import math
import sys
import time


def parse_variant(spec: str) -> tuple[str, dict]:
    """NAME=FIELD:VALUE;... -> (NAME, {FIELD: value})."""
    name, sep, body = spec.partition("=")
    if not sep or not name or not body:
        raise ValueError(f"--variant {spec!r}: expected NAME=FIELD:VALUE[;FIELD:VALUE...]")
    fields = {}
    for item in body.split(";"):
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"--variant {spec!r}: {item!r} is not FIELD:VALUE")
        try:
            fields[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError) as exc:
            raise ValueError(f"--variant {spec!r}: {value!r} is not a Python literal") from exc
    return name, fields


def make_config(fields: dict):
    """A `MgmmConfig` with `fields` applied (see the module doc)."""
    from mgmm_jax.memory.guide import MapConfig
    from mgmm_jax.planners import MGMM_SEARCH, MgmmConfig

    steer = {k.split(".", 1)[1]: v for k, v in fields.items() if k.startswith("steer.")}
    map_ = {k.split(".", 1)[1]: v for k, v in fields.items() if k.startswith("map.")}
    search = {k: v for k, v in fields.items()
              if "." not in k and hasattr(MGMM_SEARCH, k)}
    top = {k: v for k, v in fields.items() if "." not in k and k not in search}
    for k in top:
        if k not in {f.name for f in dataclasses.fields(MgmmConfig)}:
            raise ValueError(f"unknown field {k!r}: not a SearchConfig, SteerConfig, "
                             f"MapConfig or MgmmConfig field")
    for k in map_:
        if k not in {f.name for f in dataclasses.fields(MapConfig)}:
            raise ValueError(f"unknown field map.{k!r}: not a MapConfig field")
    if steer:
        search["steer"] = dataclasses.replace(MGMM_SEARCH.steer, **steer)
    if map_:
        top["map"] = dataclasses.replace(MapConfig(), **map_)
    return MgmmConfig(search=dataclasses.replace(MGMM_SEARCH, **search), **top)


def parse_range(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    lo, hi = int(lo), int(hi or lo)
    if hi >= 100:
        raise ValueError(f"--instances {text}: 100-199 is the held-out benchmark split; tune "
                         f"on 0-99")
    return list(range(lo, hi + 1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--published", required=True, help="the published instances' folder")
    ap.add_argument("--cells", nargs="+", required=True, help="e.g. curve-9 maze-16")
    ap.add_argument("--instances", default="0-39", help="a range within 0-99 (default 0-39)")
    ap.add_argument("--variant", action="append", default=[], help="NAME=FIELD:VALUE;...")
    ap.add_argument("--robot", default="car")
    args = ap.parse_args(argv)
    try:
        indices = parse_range(args.instances)
        variants = dict([("base", {}), *(parse_variant(v) for v in args.variant)])
        configs = {name: make_config(fields) for name, fields in variants.items()}
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    import numpy as np

    import mgmm_jax as mg
    from mgmm_jax.memory.dataset import parse_cell
    from mgmm_jax.world.published import load_published_instance

    ratios = {name: [] for name in configs}
    for cell in args.cells:
        family, grid = parse_cell(cell)
        for config in configs.values():  # compile (and read the memory) before timing
            mg.plan(load_published_instance(args.published, family, grid, indices[0]),
                    args.robot, "mgmm", config=config)
        rows = {name: [] for name in configs}
        for i in indices:
            for name, config in configs.items():
                # Each run reads its own copy of the scene: the SDF grid is memoized per
                # Scene object, and a shared one would be built by the first variant only.
                scene = load_published_instance(args.published, family, grid, i)
                t = time.perf_counter()
                sol = mg.plan(scene, args.robot, "mgmm", config=config)
                rows[name].append((time.perf_counter() - t, sol.solved,
                                   sol.length if sol.solved else math.nan,
                                   sol.stats.get("iterations", 0)))
        base = np.median([r[0] for r in rows["base"]])
        for name, got in rows.items():
            a = np.array(got, dtype=float)
            ratios[name].append(np.median(a[:, 0]) / base)
            print(f"{cell} {name}: median {np.median(a[:, 0]) * 1e3:.1f} ms, mean "
                  f"{a[:, 0].mean() * 1e3:.1f} ms, solved {int(a[:, 1].sum())}/{len(a)}, "
                  f"length {np.nanmedian(a[:, 2]):.1f} m, iterations {np.median(a[:, 3]):.1f}",
                  flush=True)
    for name, r in ratios.items():
        print(f"{name}: geometric mean of the per-cell median ratios "
              f"{math.exp(np.mean(np.log(r))):.3f} (range {min(r):.2f}-{max(r):.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
