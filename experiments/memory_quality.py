"""Held-out quality of a cell's motion memory, beside its simple baselines.

    python experiments/memory_quality.py --shards DIR --train 0-99 --eval 100-199 \
        --steps 1000 --out quality.json [--bundle memory.npz]

DIR holds one experience shard per environment (`env-00000.npz`, made by
`python -m mgmm_jax.train --work DIR` or `mgmm_jax.memory.experiences.make_experiences`);
shard i is environment i (for the published cells, published instance i). The memory is
trained on the --train shards only (no tuning on --eval) and measured on the --eval ones:

* spearman: per environment, Spearman over its ordered pairs between a predictor's
  distances and our planned lengths; the median over environments. Predictors: the
  memory's "verified", "mean5" (the seed's) and "top1" distances; "geodesic" (the scene's
  grid geodesic, `planning.geodesic`: no memory); "straight" (the straight
  line); "straight-checked" (the straight segment with the same obstacle check and detour
  penalty as "verified", but no memory); "library-checked" (every training path of the
  pair checked that way: the memory's paths without its encoder); "reverse-truth" (the
  planned b -> a length for a -> b: how far our own planned lengths agree with themselves,
  a ceiling for any predictor).
* regret: the exact open tour from the scene's start chosen on each predictor's distances,
  costed with the planned lengths, against the best tour on them (%); median and mean.
* clear: for the top-1 path, the share of its length at least 0.45 m from every obstacle
  (median), and the share of pairs where that is 100 %; the same for the best of the top 5;
  baselines the straight segment and a random training experience of the pair.
* predict_ms: warm `predict` per scene (median, max), on this process's cores, "verified"
  and "geodesic" (the scene's SDF built before, as a planner has it).
* combine: the memory's own distances (what `predict` gives by default).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    import jax

    from mgmm_jax.atomic import write_text_atomic
    from mgmm_jax.generate import parse_seeds
    from mgmm_jax.memory.bundle import load_memory, save_memory
    from mgmm_jax.memory.dataset import EnvExperiences, shard_path
    from mgmm_jax.memory.metrics import (
        clear_shares,
        spearman_median,
        straight_distances,
        tour_regret,
    )
    from mgmm_jax.memory.retrieval import CHECK_SPACING, build_memory
    from mgmm_jax.memory.training import (
        TrainConfig,
        centroids,
        cluster_labels,
        prepare,
        train,
    )
    from mgmm_jax.world.polyline import resample
    from mgmm_jax.world.sdf import scene_sdf

    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--table":
        print(table(argv[1:]))
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shards", required=True)
    p.add_argument("--train", default="0-99")
    p.add_argument("--eval", default="100-199")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--merge", type=float, default=None,
                   help="m: paths closer than this share one cluster in the bundle "
                        "(default: the training's)")
    p.add_argument("--candidates", default="all",
                   help="clusters 'verified' checks (all, or a number); a comma list adds a "
                        "'verified-c<N>' row per further value")
    p.add_argument("--detour", type=float, default=None,
                   help="m of detour per blocked m for 'verified' (default: the memory's)")
    p.add_argument("--window", type=int, default=1,
                   help="fine pixels around a check point that must be free (default 1)")
    p.add_argument("--bundle", help="write the trained memory here (and reuse it if present)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    detour = args.detour  # None: the memory's own (chosen on its training environments)
    window = args.window

    def load(ids):
        out = [EnvExperiences.load(shard_path(args.shards, i)) for i in ids]
        return [x for x in out if x.ok.any()]

    tr = load(parse_seeds(args.train, "--train"))
    ev = load(parse_seeds(args.eval, "--eval"))
    cell = tr[0].cell
    cfg = TrainConfig()
    t0 = time.perf_counter()
    if args.bundle and Path(args.bundle).exists():
        mem = load_memory(args.bundle)
        t_train = None
    else:
        data = prepare(tr, cfg)
        res = train(data, cfg, args.steps, seed=args.seed, progress=False, log=lambda *_: None)
        cent = centroids(res.params, data, jax.random.PRNGKey(args.seed + 7), cfg)
        labels = (np.asarray(data.labels) if args.merge is None
                  else cluster_labels(tr, merge=args.merge))
        mem = build_memory(tr, labels, cent, res.params, cfg, cell,
                           combine="verified",
                           meta={"experiences": len(tr), "steps": args.steps,
                                 "train_seconds": round(res.seconds, 1),
                                 "shards": Path(args.shards).name, "train": args.train})
        if args.merge == 0 and len(tr) >= 10:  # as `python -m mgmm_jax.train` does
            from mgmm_jax.memory.retrieval import choose_distances

            mem.combine, mem.detour = choose_distances(mem, tr)
        t_train = time.perf_counter() - t0
        if args.bundle:
            save_memory(mem, args.bundle)
    pr = mem.pairs
    k_pairs = len(pr)
    rev = np.array([int(np.flatnonzero((pr[:, 0] == b) & (pr[:, 1] == a))[0]) for a, b in pr])
    line = straight_distances(mem.points)

    # The library baseline: every training path of each pair, checked like "verified".
    from mgmm_jax.memory.raster import scene_geometry
    from mgmm_jax.memory.retrieval import _blocked, _scene_window

    lib = [[resample(x.paths[j], CHECK_SPACING) for x in tr if x.ok[j]] for j in range(k_pairs)]
    lib_len = [[float(x.length[j]) for x in tr if x.ok[j]] for j in range(k_pairs)]
    n_e = max(len(r) for r in lib)
    n_l = max(max((len(q) for q in r), default=1) for r in lib)
    lib_pts = np.zeros((k_pairs, n_e, n_l, 2), np.float32)
    lib_m = np.zeros((k_pairs, n_e, n_l), bool)
    lib_l = np.full((k_pairs, n_e), np.inf)
    for j in range(k_pairs):
        for i, q in enumerate(lib[j]):
            lib_pts[j, i, :len(q)], lib_m[j, i, :len(q)], lib_l[j, i] = q, True, lib_len[j][i]
    _, _, _, line_pts, line_m, _, _ = mem._checks()
    detour = mem.detour if detour is None else detour

    @jax.jit
    def lib_hits(geom):
        win = _scene_window(geom, mem.raster, window)
        return (_blocked(win, geom, lib_pts, lib_m, mem.raster),
                _blocked(win, geom, line_pts, line_m, mem.raster))

    cands = [None if c == "all" else int(c) for c in str(args.candidates).split(",")]
    extra = [f"verified-c{c}" for c in cands[1:]]
    names = ["verified", *extra, "geodesic", "mean5", "top1", "straight", "straight-checked",
             "library-checked", "reverse-truth"]
    pred = {n: [] for n in names}
    truth, regrets = [], {n: [] for n in names}
    clear = {n: [] for n in ("top1", "best5", "straight", "random")}
    secs, secs_geo = [], []
    rng = np.random.default_rng(args.seed)
    for x in ev:
        t = np.where(x.ok, x.length, np.nan)
        truth.append(t)
        for c in cands:  # warm: the first call per shape compiles
            mem.predict(x.scene, k=5, combine="verified", candidates=c, detour=detour,
                        window=window)
        pv = mem.predict(x.scene, k=5, combine="verified", candidates=cands[0], detour=detour,
                          window=window)
        pe = {n: mem.predict(x.scene, k=5, combine="verified", candidates=c, detour=detour,
                        window=window)
              for n, c in zip(extra, cands[1:])}
        secs.append(pv.seconds)
        pm = mem.predict(x.scene, k=5, combine="mean5")
        scene_sdf(x.scene)  # a planner has the scene's SDF grid before it predicts
        pg = mem.predict(x.scene, k=5, combine="geodesic", candidates=cands[0], detour=detour,
                         window=window)
        secs_geo.append(pg.seconds)
        lh, sh = (np.asarray(a, np.float64) for a in lib_hits(scene_geometry(x.scene, mem.raster)))
        row = {
            "verified": pv.distances[pr[:, 0], pr[:, 1]],
            **{n: q.distances[pr[:, 0], pr[:, 1]] for n, q in pe.items()},
            "geodesic": pg.distances[pr[:, 0], pr[:, 1]],
            "mean5": pm.distances[pr[:, 0], pr[:, 1]],
            "top1": mem.combined(pm.top, "top1"),
            "straight": line,
            "straight-checked": line + detour * CHECK_SPACING * sh,
            "library-checked": np.minimum((lib_l + detour * CHECK_SPACING * lh).min(1),
                                          line + detour * CHECK_SPACING * sh),
            "reverse-truth": t[rev],
        }
        for n in names:
            pred[n].append(row[n])
        if np.isfinite(t).all():
            start = int(mem.match(x.scene)[0])
            tm = np.zeros((len(mem.points),) * 2)
            tm[pr[:, 0], pr[:, 1]] = t
            for n in names:
                m = np.zeros_like(tm)
                m[pr[:, 0], pr[:, 1]] = row[n]
                regrets[n].append(tour_regret(m, tm, start))
        polys, tags = [], []
        for j, (a, b) in enumerate(pr):
            if not x.ok[j]:
                continue
            paths = pv.paths(a, b)
            if not paths:
                continue
            others = [i for i in range(len(tr)) if tr[i].ok[j]]
            rand = tr[others[rng.integers(len(others))]].paths[j]
            polys += paths + [mem.points[[a, b]], rand]
            tags += [("top1", j)] + [("alt", j)] * (len(paths) - 1) + [("straight", j),
                                                                        ("random", j)]
        shares = clear_shares(x.scene, polys)
        best = {}
        for (tag, j), v in zip(tags, shares):
            if tag in ("top1", "alt"):
                best[j] = max(best.get(j, -1.0), v)
            if tag != "alt":
                clear[tag].append(v)
        clear["best5"] += list(best.values())
    truth = np.stack(truth)
    out = {
        "cell": cell, "train": args.train, "eval": args.eval, "train_envs": len(tr),
        "eval_envs": len(ev), "steps": args.steps, "merge": args.merge,
        "candidates": args.candidates, "detour": detour, "window": window, "train_seconds": t_train,
        "clusters_per_pair": float(mem.cvalid.sum(1).mean()),
        "spearman": {n: spearman_median(np.stack(v), truth) for n, v in pred.items()},
        "regret_median": {n: float(np.median(v)) for n, v in regrets.items() if v},
        "regret_mean": {n: float(np.mean(v)) for n, v in regrets.items() if v},
        "clear_median": {n: float(np.median(v)) for n, v in clear.items()},
        "clear_full": {n: float(np.mean(np.asarray(v) >= 0.999)) for n, v in clear.items()},
        "predict_ms": {"median": 1e3 * float(np.median(secs)), "max": 1e3 * float(max(secs))},
        "predict_geodesic_ms": {"median": 1e3 * float(np.median(secs_geo)),
                                "max": 1e3 * float(max(secs_geo))},
        # What the memory predicts by default (a bundle's choice, `choose_distances`).
        "combine": mem.combine,
    }
    text = json.dumps(out, indent=1)
    write_text_atomic(args.out, text + "\n")
    print(text)
    return 0


def table(files) -> str:
    """A markdown table of result files (`python experiments/memory_quality.py --table F...`).

    "verified" is the run that checked every cluster (the default since it measured best).
    """
    head = ("| cell | train / eval envs | distances | Spearman default | verified | geodesic | "
            "straight | straight checked | "
            "seed mean5 | top1 | reverse truth | regret % median (mean) default | straight | "
            "clear top-1 median (all clear) | best of 5 | straight | random | predict ms default |")
    rows = [head, "|" + "---|" * (head.count("|") - 1)]
    for f in files:
        d = json.loads(Path(f).read_text())
        cands = [c for c in str(d.get("candidates", "all")).split(",")]
        full = "verified" if cands[0] in ("all", "None") else next(
            (f"verified-c{c}" for c in cands[1:] if c in ("all", "None") or int(c) >= 1000),
            "verified")
        sp, rm, rmean = d["spearman"], d["regret_median"], d["regret_mean"]
        how = d.get("combine", "verified")
        dflt = how if how in sp else full
        ms = d.get(f"predict_{how}_ms", d["predict_ms"])["median"] if how == "geodesic" \
            else d["predict_ms"]["median"]
        cm, cf = d["clear_median"], d["clear_full"]
        rows.append(
            f"| {d['cell']} | {d['train_envs']} / {d['eval_envs']} | {how} | {sp[dflt]:.3f} | "
            f"{sp[full]:.3f} | {sp.get('geodesic', float('nan')):.3f} | "
            f"{sp['straight']:.3f} | {sp['straight-checked']:.3f} | {sp['mean5']:.3f} | "
            f"{sp['top1']:.3f} | {sp['reverse-truth']:.3f} | {rm[dflt]:.2f} ({rmean[dflt]:.2f}) | "
            f"{rm['straight']:.2f} ({rmean['straight']:.2f}) | {cm['top1']:.3f} ({cf['top1']:.2f}) | "
            f"{cm['best5']:.3f} | {cm['straight']:.3f} | {cm['random']:.3f} | "
            f"{ms:.1f} |")
    return "\n".join(rows)


if __name__ == "__main__":
    sys.exit(main())
