"""A classical distance baseline for the memory: the grid geodesic.

    python experiments/geodesic_baseline.py --shards runs/maze-4 --envs 0-99 \
        --clearance 0.45 0.55 0.6 0.65 [--bundle maze-4.npz] [--out geo.json]

For every environment of the shards, the scene's SDF nodes (every `--stride`-th, 0.1 m by
default) whose clearance is at least c form an 8-connected graph (edge = its length);
scipy's Dijkstra from each cell point gives every a -> b distance (a point off the free
nodes starts at the nearest free one; an unreachable pair costs 1000 m). Scored like
`memory_quality.py`: Spearman median over environments against our planned lengths. With
`--bundle`, the memory's own distances ("verified") on the same environments beside it, and
the two combined (their minimum, their mean). On the memory's training environments the
memory has seen the answers: score those with a library that lacks them (as
`retrieval.choose_detour` does), not with this flag.
Choose the clearance on training environments, report it on held-out ones. The SDF is
clamped at `sdf.BAND` (0.65 m), so larger clearances are not available.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def geodesic_distances(scene, points: np.ndarray, clearance: float, stride: int = 2) -> np.ndarray:
    """f64[P,P]: shortest 8-connected path lengths between `points` over the SDF nodes
    (every `stride`-th) with clearance >= `clearance`; 1000 where none."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    from mgmm_jax.world.sdf import scene_sdf

    sdf = scene_sdf(scene)
    v = np.asarray(sdf.values)[::stride, ::stride]
    h = float(sdf.cell) * stride
    origin = np.asarray(sdf.origin, np.float64)
    free = v >= clearance
    if not free.any():
        return np.full((len(points), len(points)), 1e3) * (1 - np.eye(len(points)))
    hgt, wid = free.shape
    node = np.arange(hgt * wid).reshape(hgt, wid)
    ys, xs = np.nonzero(free)
    rows, cols, w = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        y2, x2 = ys + dy, xs + dx
        ok = (y2 < hgt) & (x2 >= 0) & (x2 < wid)
        ok[ok] = free[y2[ok], x2[ok]]
        rows.append(node[ys[ok], xs[ok]])
        cols.append(node[y2[ok], x2[ok]])
        w.append(np.full(int(ok.sum()), h * np.hypot(dy, dx)))
    graph = sp.csr_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(hgt * wid, hgt * wid))
    grid = np.round((np.asarray(points, np.float64) - origin) / h)
    near = np.argmin((ys[None] - grid[:, 1:2]) ** 2 + (xs[None] - grid[:, :1]) ** 2, axis=1)
    src = node[ys[near], xs[near]]
    d = dijkstra(graph, directed=False, indices=src)[:, src]
    return np.where(np.isfinite(d), d, 1e3)


def main(argv=None) -> int:
    from mgmm_jax.errors import MgmmError
    from mgmm_jax.generate import parse_seeds
    from mgmm_jax.memory.dataset import EnvExperiences, shard_path
    from mgmm_jax.memory.metrics import spearman_median

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shards", required=True)
    p.add_argument("--envs", required=True, help="shard indices, e.g. 100-199")
    p.add_argument("--clearance", type=float, nargs="+", default=[0.45, 0.55, 0.6, 0.65])
    p.add_argument("--stride", type=int, default=2)
    p.add_argument("--bundle")
    p.add_argument("--out")
    args = p.parse_args(argv)
    try:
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
    truth = np.stack([np.where(x.ok, x.length, np.nan) for x in exps])
    res = {"shards": str(args.shards), "envs": args.envs, "n": len(exps), "geodesic": {}}
    memory = None
    if args.bundle:
        from mgmm_jax.memory.bundle import load_memory

        mem = load_memory(args.bundle)
        memory = np.stack([mem.predict(x.scene).distances[pr[:, 0], pr[:, 1]] for x in exps])
        res["memory"] = {"bundle": str(args.bundle), "spearman": spearman_median(memory, truth)}
        print(f"{exps[0].cell} {args.envs}: memory {args.bundle}: Spearman "
              f"{res['memory']['spearman']:.3f}")
    for c in args.clearance:
        t0 = time.perf_counter()
        pred = np.stack([geodesic_distances(x.scene, x.points, c, args.stride)[pr[:, 0], pr[:, 1]]
                         for x in exps])
        ms = (time.perf_counter() - t0) / len(exps) * 1e3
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
