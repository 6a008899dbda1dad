"""The learned retrieval at scale: libraries of 100, 1,000 and 10,000 paths per pair.

    taskset -c 0 python experiments/retrieval_scale.py --bundle runs/recall/random-16.npz \
        --sizes 100,1000,10000 --out runs/scale [--eval 100-109] [--train 0-99] \
        [--lists 100 --nprobe 4] [--root ../shared/data/paper-instances]
    python experiments/retrieval_scale.py --table runs/scale

A retrieval-trained bundle (`experiments/retrieval_recall.py`; it has a key tower) of a
published cell is padded to n paths per pair with perturbed, re-checked copies of its stored
paths (`pad_library`): a copy is a stored path at 64 even fractions of its length moved
sideways by a smooth random offset (three sine terms, 0 at both ends, a scale of 0.3-1.5
m), kept only if it is clear under the check's window in a random training instance (--train)
where its parent is clear (8 rounds, then the pair keeps fewer); its key comes from the memory's key tower,
so nothing is trained again. Nothing is shipped: the libraries live in this process.

Per size, on the --eval instances (never trained on), warm on the cores the process has
(`taskset -c 0`: one core):

* predict_ms: `predict(k=5, retrieval=..., combine="verified")` for all 240 pairs: "learned" exact (every key
  compared), "learned" with the approximate index (`memory.index`: --lists groups per
  pair, --nprobe searched), and "check-all" (every path checked);
* recall8: the share of pairs whose 8 checked candidates hold a path within 5 % (1 %) of
  check-all's cheapest, exact and indexed; index_overlap: the share of the exact search's
  8 candidates that the index finds;
* regret: the exact open tour chosen on "learned"'s distances ("verified": the cheapest
  checked candidate or the straight segment), costed on check-all's, against the best tour
  on check-all's (%).

Each size writes `<out>/n<N>.json` atomically and a finished size is skipped (resumable);
`--table` prints the markdown table and draws `<out>/scale.png`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

SHAPE = 64  # points per copy


def _normals(xy: np.ndarray) -> np.ndarray:
    """f64[...,n,2] unit left normals of polylines f64[...,n,2] (central differences)."""
    t = np.gradient(xy, axis=-2)
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-9)
    return np.stack([-t[..., 1], t[..., 0]], axis=-1)


def _clear(wins, env, xy, origin, size) -> np.ndarray:
    """bool[M]: copies xy f[M,L,2] hold no blocked point in their instance's window grid."""
    fine = wins.shape[-1]
    ij = np.clip(np.floor((xy - origin) * (fine / size)).astype(np.int64), 0, fine - 1)
    return ~wins[env[:, None], ij[..., 1], ij[..., 0]].any(axis=1)


def pad_library(mem, n: int, wins, origin, size, rng, rounds: int = 8):
    """(a copy of `mem` with n paths per pair: its own first, then re-checked perturbed
    copies with the key tower's keys; f64 share of the new slots filled)."""
    from mgmm_jax.memory.probes import tower_keys
    from mgmm_jax.world.polyline import at_fractions

    k, c = mem.cvalid.shape
    n = max(n, c)
    t = np.linspace(0.0, 1.0, SHAPE)
    paths, lens, valid, keys = [], np.zeros((k, n), np.float32), np.zeros((k, n), bool), \
        np.zeros((k, n, mem.centroids.shape[-1]), np.float32)
    filled = want = 0
    for i in range(k):
        own = [j for j in range(c) if mem.cvalid[i, j]]
        row = [mem.path(i, j) for j in range(c)]
        lens[i, :c], valid[i, :c], keys[i, :c] = mem.lengths[i], mem.cvalid[i], mem.centroids[i]
        need, new = n - c, []
        want += need
        base = np.stack([at_fractions(mem.path(i, j), SHAPE) for j in own]) if own else None
        if own:  # the instances where each stored path is clear: its copies are checked there
            e = np.arange(len(wins))
            home = np.stack([_clear(wins, e, np.broadcast_to(b, (len(e), *b.shape)), origin,
                                    size) for b in base])  # C_own,E
            home[~home.any(axis=1)] = True
        for _ in range(rounds if own else 0):
            if need <= 0:
                break
            m = 2 * need
            par = rng.integers(len(own), size=m)
            amp = rng.uniform(0.3, 1.5, size=(m, 1)) * rng.standard_normal((m, 3)) / [1, 2, 3]
            off = (amp[:, None, :] * np.sin(np.pi * np.arange(1, 4) * t[:, None])).sum(-1)
            xy = base[par] + off[..., None] * _normals(base[par])
            # a random instance where the parent is clear
            r = rng.random((m, len(wins))) * home[par]
            ok = _clear(wins, r.argmax(axis=1), xy, origin, size)
            take = xy[ok][:need]
            new += list(take)
            need -= len(take)
        if new:
            new = np.asarray(new)
            ln = np.linalg.norm(np.diff(new, axis=1), axis=-1).sum(-1)
            s = slice(c, c + len(new))
            lens[i, s], valid[i, s] = ln, True
            keys[i, s] = tower_keys(mem.keys, list(new), ln)
            filled += len(new)
        paths += row + list(new) + [np.zeros((0, 2))] * (n - c - len(new))
    off = np.concatenate([[0], np.cumsum([len(p) for p in paths])]).astype(np.int64)
    xy = np.concatenate([np.asarray(p, np.float32).reshape(-1, 2) for p in paths])
    out = dataclasses.replace(mem, centroids=keys, cvalid=valid, lengths=lens,
                              path_offsets=off, path_xy=xy, index=None,
                              meta=dict(mem.meta, padded_to=n))
    return out, filled / max(want, 1)


def _timed(fn, reps: int = 5) -> float:
    fn()  # warm (compiles)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def run_size(mem, n: int, args, wins, origin, size, evals, log) -> dict:
    from mgmm_jax.memory.index import build_index
    from mgmm_jax.memory.metrics import tour_regret

    t0 = time.perf_counter()
    big, fill = pad_library(mem, n, wins, origin, size, np.random.default_rng(args.seed))
    build_s = time.perf_counter() - t0
    lists = min(args.lists, max(1, int(big.cvalid.sum(1).min()) // 8))
    t0 = time.perf_counter()
    ix = dataclasses.replace(big, index=build_index(big.centroids, big.cvalid, lists,
                                                    min(args.nprobe, lists), seed=args.seed))
    index_s = time.perf_counter() - t0
    log(f"n={n}: library {build_s:.0f} s (filled {fill:.3f}), index {index_s:.0f} s, "
        f"{lists} lists")
    pr = mem.pairs
    rows = {"exact": [], "index": []}
    ms = {"learned": [], "learned-index": [], "check-all": []}
    overlap, regret = [], []
    for sc in evals:
        full = big.predict(sc, k=None, retrieval="check-all", combine="verified")
        best = full.scores[pr[:, 0], pr[:, 1], 0]
        ex = big.predict(sc, k=8, retrieval="learned", combine="verified")
        ap = ix.predict(sc, k=8, retrieval="learned", combine="verified")
        for name, pred in (("exact", ex), ("index", ap)):
            got = pred.scores[pr[:, 0], pr[:, 1]].min(axis=1)
            rows[name].append(np.stack([got <= best * 1.05, got <= best * 1.01]))
        a, b = ex.ids[pr[:, 0], pr[:, 1]], ap.ids[pr[:, 0], pr[:, 1]]
        overlap.append(np.mean([len(set(x[x >= 0]) & set(y[y >= 0])) / max((x >= 0).sum(), 1)
                                for x, y in zip(a, b)]))
        regret.append(tour_regret(ex.distances, full.distances, 0))
        ms["learned"].append(_timed(lambda s=sc: big.predict(s, k=5, retrieval="learned",
                                                          combine="verified")))
        ms["learned-index"].append(_timed(lambda s=sc: ix.predict(s, k=5, retrieval="learned",
                                                               combine="verified")))
        ms["check-all"].append(_timed(lambda s=sc: big.predict(s, k=5, retrieval="check-all",
                                                            combine="verified"),
                                      reps=2 if n >= 10000 else 5))
        log(f"  {sc.name}: learned {ms['learned'][-1]:.1f} ms, indexed "
            f"{ms['learned-index'][-1]:.1f} ms, check-all {ms['check-all'][-1]:.1f} ms")
    rec = {name: np.concatenate(r, axis=1).mean(axis=1).tolist() for name, r in rows.items()}
    return {"paths_per_pair": n, "filled": fill, "lists": lists, "nprobe": ix.index.nprobe,
            "predict_ms": {kk: float(np.median(v)) for kk, v in ms.items()},
            "recall8": {kk: {"0.05": v[0], "0.01": v[1]} for kk, v in rec.items()},
            "index_overlap": float(np.mean(overlap)),
            "regret_pct": {"median": float(np.median(regret)), "mean": float(np.mean(regret))},
            "library_seconds": round(build_s, 1), "index_seconds": round(index_s, 1),
            "eval": [s.name for s in evals], "pairs": int(mem.n_pairs)}


def table(folder) -> str:
    rows = [("| paths/pair | learned ms | indexed ms | check-all ms | recall@8 5 % (1 %) "
             "exact | indexed | index overlap | tour regret % (median, mean) |"),
            "|---|---|---|---|---|---|---|---|"]
    res = sorted((json.loads(p.read_text()) for p in Path(folder).glob("n*.json")),
                 key=lambda r: r["paths_per_pair"])
    for r in res:
        ms, rc = r["predict_ms"], r["recall8"]
        rows.append(f"| {r['paths_per_pair']:,} | {ms['learned']:.1f} | "
                    f"{ms['learned-index']:.1f} | {ms['check-all']:.1f} | "
                    f"{rc['exact']['0.05']:.3f} ({rc['exact']['0.01']:.2f}) | "
                    f"{rc['index']['0.05']:.3f} ({rc['index']['0.01']:.2f}) | "
                    f"{r['index_overlap']:.2f} | {r['regret_pct']['median']:.2f}, "
                    f"{r['regret_pct']['mean']:.2f} |")
    if res:
        _figure(res, Path(folder) / "scale.png")
    return "\n".join(rows)


def _figure(res, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["paths_per_pair"] for r in res]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    for key, label in (("learned", "learned, exact"), ("learned-index", "learned, index"),
                       ("check-all", "check-all")):
        a.plot(n, [r["predict_ms"][key] for r in res], "o-", label=label)
    a.axhline(20, color="grey", ls=":", lw=1)
    a.set(xscale="log", yscale="log", xlabel="paths per pair", ylabel="predict, ms (240 pairs)")
    a.legend(fontsize=8)
    for key, label in (("exact", "learned, exact"), ("index", "learned, index")):
        b.plot(n, [r["recall8"][key]["0.05"] for r in res], "o-", label=label)
    b.set(xscale="log", ylim=(0, 1.02), xlabel="paths per pair", ylabel="recall@8 (5 %)")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    import jax

    from mgmm_jax.atomic import write_text_atomic
    from mgmm_jax.bench.tasks import DEFAULT_PUBLISHED
    from mgmm_jax.generate import parse_seeds
    from mgmm_jax.memory.augment import windows
    from mgmm_jax.memory.bundle import load_memory
    from mgmm_jax.memory.dataset import parse_cell
    from mgmm_jax.memory.raster import fine_occupancy, identity_moves, scene_geometry
    from mgmm_jax.memory.retrieval import CHECK_WINDOW
    from mgmm_jax.world.published import find_published_root, load_published_instance

    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--table":
        print(table(argv[1]))
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bundle", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--sizes", default="100,1000,10000")
    p.add_argument("--train", default="0-99")
    p.add_argument("--eval", default="100-109")
    p.add_argument("--lists", type=int, default=100)
    p.add_argument("--nprobe", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--root", default=str(DEFAULT_PUBLISHED))
    args = p.parse_args(argv)
    mem = load_memory(args.bundle)
    if mem.keys is None:
        p.error(f"{args.bundle}: no key tower (make it with experiments/retrieval_recall.py)")
    root = find_published_root(args.root)
    fam, grid = parse_cell(mem.cell)
    load = lambda i: load_published_instance(root, fam, grid, i)
    wins = []
    for i in parse_seeds(args.train, "--train"):
        g = scene_geometry(load(i), mem.raster)
        r, s = identity_moves(g)
        wins.append(np.asarray(windows(fine_occupancy(g, r, s, mem.raster.fine)[None],
                                       CHECK_WINDOW)[CHECK_WINDOW, 0]))
    wins = np.stack(wins)
    origin, size = np.asarray(g.origin, np.float64), float(g.size)
    evals = [load(i) for i in parse_seeds(args.eval, "--eval")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = lambda m: print(m, flush=True)
    log(f"{mem}; {jax.local_device_count()} device(s)")
    for n in (int(v) for v in args.sizes.split(",")):
        dest = out / f"n{n}.json"
        if dest.is_file():
            log(f"n={n}: done before ({dest})")
            continue
        write_text_atomic(dest, json.dumps(run_size(mem, n, args, wins, origin, size, evals,
                                                    log), indent=1))
    print(table(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
