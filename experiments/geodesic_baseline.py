"""A classical distance baseline for the memory: the grid geodesic.

    python experiments/geodesic_baseline.py --shards runs/maze-4 --envs 0-99 \
        --clearance 0.45 0.55 0.65 [--stride 7] [--comfort 1] [--penalty 1] \
        [--bundle maze-4.npz] [--out geo.json]

For every environment of the shards, `mgmm_jax.planning.geodesic.geodesic_distances` (the
scene's SDF nodes, every `--stride`-th, with clearance >= c, 16-connected, edges penalized
below `--comfort` m of clearance; scipy's Dijkstra) for each clearance c; an unreachable
pair costs 1000 m here. A memory bundle whose distances are "geodesic" predicts these
(the package defaults). Scored like
`memory_quality.py`: Spearman median over environments against our planned lengths. With
`--bundle`, the memory's learned distances ("verified") on the same environments beside it, and
the two combined (their minimum, their mean). On the memory's training environments the
memory has seen the answers: score those with a library that lacks them (as
`retrieval.choose_detour` does), not with this flag.
Choose the settings on training environments, report them on held-out ones.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def main(argv=None) -> int:
    from mgmm_jax.errors import MgmmError
    from mgmm_jax.generate import parse_seeds
    from mgmm_jax.memory.dataset import EnvExperiences, shard_path
    from mgmm_jax.memory.metrics import planned_lengths, spearman_median
    from mgmm_jax.planning.geodesic import GeodesicConfig, geodesic_distances
    from mgmm_jax.world.sdf import scene_sdf

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shards", required=True)
    p.add_argument("--envs", required=True, help="shard indices, e.g. 100-199")
    base = GeodesicConfig()
    p.add_argument("--clearance", type=float, nargs="+", default=[base.clearance])
    p.add_argument("--stride", type=int, default=base.stride)
    p.add_argument("--comfort", type=float, default=base.comfort)
    p.add_argument("--penalty", type=float, default=base.penalty)
    p.add_argument("--no-knight", action="store_true", help="8-connected (default 16)")
    p.add_argument("--bundle")
    p.add_argument("--out")
    args = p.parse_args(argv)
    try:
        cfgs = [GeodesicConfig(stride=args.stride, clearance=c, comfort=args.comfort,
                               penalty=args.penalty, knight=not args.no_knight)
                for c in args.clearance]
        envs = parse_seeds(args.envs, "--envs")
        exps = [EnvExperiences.load(shard_path(args.shards, i)) for i in envs]
    except MgmmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    exps = [x for x in exps if x.ok.any()]
    if not exps:
        print(f"error: no experiences in {args.shards} for {args.envs}", file=sys.stderr)
        return 2
    pr = exps[0].pairs
    truth = planned_lengths(exps)
    res = {"shards": str(args.shards), "envs": args.envs, "n": len(exps),
           "settings": {k: v for k, v in cfgs[0].as_dict().items() if k != "clearance"},
           "geodesic": {}}
    memory = None
    if args.bundle:
        from mgmm_jax.memory.bundle import load_memory

        mem = load_memory(args.bundle)
        memory = np.stack([mem.predict(x.scene, combine="verified").distances[pr[:, 0], pr[:, 1]]
                           for x in exps])
        res["memory"] = {"bundle": str(args.bundle), "spearman": spearman_median(memory, truth)}
        print(f"{exps[0].cell} {args.envs}: memory {args.bundle}: Spearman "
              f"{res['memory']['spearman']:.3f}")
    sdfs = [scene_sdf(x.scene) for x in exps]  # built once per scene, not timed
    for c, cfg in zip(args.clearance, cfgs):
        t0 = time.perf_counter()
        pred = np.stack([geodesic_distances(sd, x.points, cfg)[pr[:, 0], pr[:, 1]]
                         for sd, x in zip(sdfs, exps)])
        ms = (time.perf_counter() - t0) / len(exps) * 1e3
        pred = np.where(np.isfinite(pred), pred, 1e3)
        row = {"spearman": spearman_median(pred, truth), "ms": ms}
        if memory is not None:  # the two combined: the smaller, and the mean
            row["min_with_memory"] = spearman_median(np.minimum(pred, memory), truth)
            row["mean_with_memory"] = spearman_median(0.5 * (pred + memory), truth)
        res["geodesic"][f"{c:g}"] = row
        more = "".join(f", {k.replace('_', ' ')} {row[k]:.3f}" for k in row
                       if k.endswith("_with_memory"))
        print(f"{exps[0].cell} {args.envs}: geodesic clearance {c:g}: Spearman "
              f"{row['spearman']:.3f}{more} ({ms:.0f} ms per environment)")
    if args.out:
        from mgmm_jax.atomic import write_text_atomic

        write_text_atomic(args.out, json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
