"""Does the learned retrieval earn its place? Recall of each pair's best stored path, per cell.

    python experiments/retrieval_recall.py --out runs/recall [--cells random-4,storage-4] \
        [--train 0-99] [--eval 100-199] [--steps 1500] [--root ../shared/data/paper-instances]
    python experiments/retrieval_recall.py --table runs/recall
    python experiments/retrieval_recall.py --out runs/recall --rescore --before DIR

The bundles retrained are the shipped ones, or those in --before (DIR/<cell>.npz: the seed's
encoders, e.g. `git show 9050cff:mgmm_jax/data/memory/<cell>.npz`, once the retrained ones
ship). --rescore evaluates the bundles in --out again without training.

For each cell, the shipped memory's library (its stored paths, made on published instances
0-99) is kept, and its encoder and centroids are trained again for retrieval on the --train
instances (`memory.ranking.retrain_memory`: the image encoder as the query, a key tower of
each path's footprint, the softmax loss on the check cost in the instances and in
hallucinated variants of them). Settings were chosen on instances 80-99 of random-4 and
storage-4 (inside the training range), never on --eval.

On the --eval instances, per (instance, pair), check-all's cost of every stored path (length
+ detour x blocked length on the scene's occupancy grid, `Memory.predict(retrieval=
"check-all", k=None)`) gives the best; recall@k (tol) is the share of pairs whose k best by
a ranking hold a path within tol of it. Rankings:

* learned: the retrained memory's latent distances (`retrieval="paper"`, k=None);
* shipped: the shipped memory's own encoder and centroids (the seed's training);
* noise: the retrained memory with every encoder weight replaced by Gaussian noise of that
  weight array's own mean and standard deviation (the keys and probe positions kept);
* random: k random stored paths; shortest: the k shortest (both see no environment).

Each cell writes `<out>/<cell>.json` (figures, settings, seconds) and the retrained bundle
`<out>/<cell>.npz`, atomically; a cell with a JSON already there is skipped (resumable).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

KS = (4, 8, 16)
TOLS = (0.05, 0.01)
CELLS = [f"{f}-{n}" for f in ("random", "curve", "maze", "storage") for n in (4, 9, 16)]


def pair_table(mem, pred) -> np.ndarray:
    """f64[K,C] the prediction's score of every stored path by pair (inf: none)."""
    out = np.full(mem.cvalid.shape, np.inf)
    pr = mem.pairs
    ids = pred.ids[pr[:, 0], pr[:, 1]]
    sc = pred.scores[pr[:, 0], pr[:, 1]]
    rows = np.broadcast_to(np.arange(len(pr))[:, None], ids.shape)
    ok = ids >= 0
    out[rows[ok], ids[ok]] = sc[ok]
    return out


def noisy(mem, seed: int = 0):
    """`mem` with every encoder weight replaced by noise of its own mean and scale (the
    probe encoder's probe positions, which are where the paths go, kept)."""
    import dataclasses

    import jax

    rng = np.random.default_rng(seed)

    def noise(path, x):
        if any(getattr(p, "key", None) == "probe_xy" for p in path):
            return x
        return (np.mean(x) + np.std(x) * rng.standard_normal(x.shape)).astype(np.float32)

    return dataclasses.replace(mem, params=jax.tree_util.tree_map_with_path(noise,
                                                                           mem.params))


def rank_config(args, n_pairs: int):
    """The `RankConfig` for a cell of `n_pairs` pairs: the command line's --probes,
    --hidden, --levels and --width where given, else `ranking.sized_config`'s (the probe
    MLPs' first layers within about 1 MB of float16)."""
    import dataclasses

    from mgmm_jax.memory.ranking import sized_config

    cfg = sized_config(n_pairs)
    enc = dataclasses.replace(cfg.encoder, probes=args.probes or cfg.encoder.probes,
                              hidden=args.hidden or cfg.encoder.hidden,
                              levels=tuple(args.levels) if args.levels else cfg.encoder.levels)
    return dataclasses.replace(cfg, encoder=enc, width=args.width or cfg.width)


def evaluate(mem, before, evals, seed: int = 0) -> dict:
    """{"recall": {ranking: {"k@tol": share}}, "within": ...} of the retrained `mem` and its
    baselines on the scenes `evals` (`before`: the memory it was retrained from)."""
    from mgmm_jax.memory.ranking import recall_at

    cost = np.stack([pair_table(before, before.predict(s, k=None, retrieval="check-all"))
                     for s in evals])
    rank = {"learned": mem, "shipped": before, "noise": noisy(mem, seed)}
    scores = {name: np.stack([pair_table(m, m.predict(s, k=None, retrieval="paper"))
                              for s in evals]) for name, m in rank.items()}
    rng = np.random.default_rng(seed)
    scores["random"] = rng.random(cost.shape)
    scores["shortest"] = np.broadcast_to(np.where(before.cvalid, before.lengths, np.inf),
                                         cost.shape)
    recall = {name: {f"{k}@{tol:g}": recall_at(s, cost, k, tol) for k in KS for tol in TOLS}
              for name, s in scores.items()}
    best = cost.min(axis=-1, keepdims=True)
    return {"recall": recall,
            "within": {f"{tol:g}": float(np.mean((cost <= best * (1 + tol)).sum(-1)))
                       for tol in TOLS}}


def _before(cell: str, args):
    from mgmm_jax.memory.bundle import load_memory

    return load_memory(Path(args.before) / f"{cell}.npz" if args.before else cell)


def _scenes(cell: str, args, which):
    from mgmm_jax.memory.dataset import parse_cell
    from mgmm_jax.world.published import load_published_instance

    fam, grid = parse_cell(cell)
    return [load_published_instance(args.root, fam, grid, i) for i in which]


def run_cell(cell: str, args, log) -> dict:
    from mgmm_jax.memory.bundle import save_memory
    from mgmm_jax.memory.ranking import retrain_memory

    shipped = _before(cell, args)
    cfg = rank_config(args, shipped.n_pairs)
    t0 = time.perf_counter()
    mem, _ = retrain_memory(shipped, _scenes(cell, args, args.train), cfg, args.steps,
                            seed=args.seed, log=log)
    train_s = time.perf_counter() - t0
    log(f"{cell}: trained in {train_s:.0f} s")
    mem.meta["made_by"] = (f"experiments/retrieval_recall.py --train {args.train[0]}-"
                           f"{args.train[-1]} --steps {args.steps} (the library of the bundle "
                           f"before: {shipped.meta.get('made_by', '?')})")
    save_memory(mem, Path(args.out) / f"{cell}.npz")
    return {"cell": cell, **evaluate(mem, shipped, _scenes(cell, args, args.eval), args.seed),
            "paths_per_pair": float(shipped.cvalid.sum(1).mean()),
            "train": f"{args.train[0]}-{args.train[-1]}",
            "eval": f"{args.eval[0]}-{args.eval[-1]}", "steps": args.steps,
            "train_seconds": round(train_s, 1), "config": repr(cfg)}


def rescore(args) -> None:
    """Evaluate the bundles already in --out again (no training), updating their JSON."""
    from mgmm_jax.atomic import write_text_atomic
    from mgmm_jax.memory.bundle import load_memory

    for cell in args.cells.split(","):
        dest = Path(args.out) / f"{cell}.json"
        if not dest.is_file():
            continue
        r = json.loads(dest.read_text())
        mem = load_memory(Path(args.out) / f"{cell}.npz")
        r.update(evaluate(mem, _before(cell, args), _scenes(cell, args, args.eval), args.seed),
                 eval=f"{args.eval[0]}-{args.eval[-1]}")
        write_text_atomic(dest, json.dumps(r, indent=1))
        print(f"{cell}: rescored", flush=True)


def table(folder) -> str:
    """A markdown table of recall@k (5 %, and 1 % beside it) per cell and ranking."""
    rows = [("| cell | paths/pair | within 5 % | k | learned | shipped | noise | random "
             "| shortest |"), "|---|---|---|---|---|---|---|---|---|"]
    for cell in CELLS:
        p = Path(folder) / f"{cell}.json"
        if not p.is_file():
            continue
        r = json.loads(p.read_text())
        for k in KS:
            cells = [f"{r['recall'][n][f'{k}@0.05']:.3f} ({r['recall'][n][f'{k}@0.01']:.2f})"
                     for n in ("learned", "shipped", "noise", "random", "shortest")]
            rows.append(f"| {cell} | {r['paths_per_pair']:.0f} | {r['within']['0.05']:.1f} "
                        f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv=None) -> int:
    from mgmm_jax.atomic import write_text_atomic
    from mgmm_jax.bench.tasks import DEFAULT_PUBLISHED
    from mgmm_jax.generate import parse_seeds
    from mgmm_jax.world.published import find_published_root

    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--table":
        print(table(argv[1]))
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--cells", default=",".join(CELLS))
    p.add_argument("--train", default="0-99")
    p.add_argument("--eval", default="100-199")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--root", default=str(DEFAULT_PUBLISHED))
    p.add_argument("--before", default=None,
                   help="folder of the bundles to retrain (<cell>.npz; default: the shipped)")
    p.add_argument("--rescore", action="store_true",
                   help="evaluate the bundles in --out again, no training")
    p.add_argument("--probes", type=int, default=0, help="probe points per pair")
    p.add_argument("--hidden", type=int, default=0, help="the probe MLP's hidden width")
    p.add_argument("--width", type=int, default=0, help="the key tower's hidden width")
    p.add_argument("--levels", type=lambda t: [int(v) for v in t.split(",")], default=None,
                   help="window radii read at each probe, e.g. 1,3")
    args = p.parse_args(argv)
    args.train = parse_seeds(args.train, "--train")
    args.eval = parse_seeds(args.eval, "--eval")
    if set(args.train) & set(args.eval):
        p.error("--train and --eval share instances")
    args.root = find_published_root(args.root)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.rescore:
        rescore(args)
        print(table(out))
        return 0
    for cell in args.cells.split(","):
        dest = out / f"{cell}.json"
        if dest.is_file():
            print(f"{cell}: done before ({dest})")
            continue
        r = run_cell(cell, args, log=print)
        write_text_atomic(dest, json.dumps(r, indent=1))
        print(f"{cell}: recall@8 learned {r['recall']['learned']['8@0.05']:.3f}, random "
              f"{r['recall']['random']['8@0.05']:.3f}, shortest "
              f"{r['recall']['shortest']['8@0.05']:.3f}", flush=True)
    print(table(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
