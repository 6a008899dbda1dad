"""`python -m mgmm_jax.train`: make a cell's experiences, train its memory, write the bundle.

    python -m mgmm_jax.train --cell maze-9 --experiences 100 --steps 3000 --out maze-9.npz
    python -m mgmm_jax.train --family maze --grid 3 --scenes converted/ --work runs/maze-9
    python -m mgmm_jax.train --cell random-4 --tiny          # seconds: the tests and CI

Experiences are shards in `--work` (resumable: a killed run loses at most one shard).
Without `--scenes` the environments come from `make_family(family).sample(grid, seed)`.
A share of the environments (`--holdout`) is kept out of training; the loss and the
held-out Spearman median of the predicted distances are logged as training goes.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

from mgmm_jax.errors import MgmmError

TINY = {"experiences": 4, "steps": 6, "variants": 2, "batch": 4, "centroid_variants": 2,
        "eval_every": 3, "holdout": 0.25, "retrieval_steps": 3}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m mgmm_jax.train", description=__doc__.split("\n")[0])
    p.add_argument("--cell", help="the cell to train, family-points, e.g. maze-9 (or --family "
                   "and --grid)")
    p.add_argument("--family", choices=("random", "curve", "maze", "storage"),
                   help="the cell's family (with --grid, instead of --cell)")
    p.add_argument("--grid", type=int, choices=(2, 3, 4),
                   help="the cell's grid g: g*g points (with --family, instead of --cell)")
    p.add_argument("--scenes", help="folder of mgmm-scene/1 files (python -m mgmm_jax.convert)")
    p.add_argument("--experiences", type=int, default=100,
                   help="environments to make experiences in (default 100)")
    p.add_argument("--variants", type=int, default=3,
                   help="hallucinated variants per environment and step (default 3)")
    p.add_argument("--steps", type=int, default=2000, help="training steps (default 2000)")
    p.add_argument("--batch", type=int, default=16, help="environments per step (default 16)")
    p.add_argument("--retrieval-steps", type=int, default=2000,
                   help="steps of the retrieval encoder trained on the stored paths' check "
                        "cost (memory.ranking; default 2000); 0 keeps the seed's triplet "
                        "encoder and its centroids")
    p.add_argument("--latent", type=int, default=30, help="latent size (default 30)")
    p.add_argument("--encoder", choices=("shared", "stacked"), default="shared",
                   help="shared: one convolutional trunk and a small head per pair; stacked: "
                        "the seed's independent encoder per pair (default shared)")
    p.add_argument("--lr", type=float, default=2e-3, help="Adam learning rate (default 0.002)")
    p.add_argument("--margin", type=float, default=1.0,
                   help="the triplet loss's margin, the seed's delta (default 1.0)")
    p.add_argument("--centroid-variants", type=int, default=32,
                   help="variants per experience averaged into its centroid (default 32)")
    p.add_argument("--holdout", type=float, default=0.1,
                   help="share of environments kept out for the logged score (default 0.1)")
    p.add_argument("--eval-every", type=int, default=200,
                   help="log the held-out score every N training steps (default 200)")
    p.add_argument("--combine", default="auto",
                   help="how predict makes distances: verified (retrieved paths checked in "
                        "the scene), geodesic (the scene's grid geodesic; paths as verified), "
                        "top1 or mean<n> (the seed's), or auto (default: verified or "
                        "geodesic, whichever ranks the training environments better; "
                        "geodesic only for cells of up to 9 points)")
    p.add_argument("--merge", type=float, default=0.0,
                   help="m: experiences of a pair whose paths are closer than this on average "
                        "share one cluster of the bundle (0: one per experience, the seed's "
                        "c_i; training always merges near-identical paths as negatives)")
    p.add_argument("--seed", type=int, default=0,
                   help="seeds the generated environments, their planning and the training "
                        "(default 0)")
    p.add_argument("--executor", choices=("process", "ray"), default="process",
                   help="where the experiences are made: process (worker processes on this "
                        "machine) or ray (default process)")
    p.add_argument("--ray-address", help="--executor ray: an existing Ray cluster (e.g. auto); "
                   "default: a local Ray")
    p.add_argument("--workers", type=int,
                   help="processes (or Ray CPUs) making the experiences (default: the "
                        "available cores; 1 runs in this process)")
    p.add_argument("--taut", action=argparse.BooleanOptionalAction, default=None,
                   help="the experiences' taut round (default: ExperienceConfig's)")
    p.add_argument("--search-tries", type=int,
                   help="fallback searches per pair, the shortest kept (default: "
                        "ExperienceConfig's)")
    p.add_argument("--work", help="experience shard folder (default mgmm-work/<cell>-s<seed>); "
                                  "a run resumes from the shards already there (kept as they "
                                  "are)")
    p.add_argument("--out", help="the memory bundle file to write (default <cell>.npz)")
    p.add_argument("--tiny", action="store_true", help="a seconds-long setting (tests, CI)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def _cell(args) -> str:
    from mgmm_jax.memory.dataset import cell_name, parse_cell

    if args.cell:
        parse_cell(args.cell)
        if args.family or args.grid:
            fam, grid = parse_cell(args.cell)
            if (args.family and args.family != fam) or (args.grid and args.grid != grid):
                raise MgmmError(f"--cell {args.cell} contradicts --family/--grid")
        return args.cell
    if not (args.family and args.grid):
        raise MgmmError("give --cell (e.g. maze-9) or both --family and --grid")
    return cell_name(args.family, args.grid)


def holdout_scorer(train_exps, eval_exps, data, cfg, combine: str = "mean5"):
    """A cheap held-out score for logging: experiences' centroids from their own images
    only; the Spearman median of the nearest experiences' lengths (mean of n for
    "mean<n>", 1 for "top1", 5 otherwise) against the held-out planned lengths."""
    import jax
    import jax.numpy as jnp

    from mgmm_jax.memory.encoder import encode
    from mgmm_jax.memory.metrics import planned_lengths, spearman_median
    from mgmm_jax.memory.raster import rasterize, stack_geometries

    n = (int(combine[4:]) if combine.startswith("mean") and combine[4:].isdigit()
         else 1 if combine == "top1" else 5)
    img = jax.jit(jax.vmap(lambda g: rasterize(g, cfg.raster)))
    train_img = img(data.geom)
    eval_img = img(jax.device_put(stack_geometries([x.scene for x in eval_exps], cfg.raster)))
    lengths = np.stack([x.length for x in train_exps]).T  # K,E
    ok = np.asarray(data.ok).T
    truth = planned_lengths(eval_exps)
    kk = min(n, lengths.shape[1])

    @jax.jit
    def top(params):
        lt = encode(params, train_img, cfg.encoder)  # K,E,D
        le = encode(params, eval_img, cfg.encoder)  # K,H,D
        d = jnp.sum((le[:, :, None] - lt[:, None]) ** 2, axis=-1)
        d = jnp.where(ok[:, None, :], d, jnp.inf)
        return jax.lax.top_k(-d, kk)[1]  # K,H,kk

    def score(params):
        idx = np.asarray(top(params))
        lens = np.take_along_axis(np.where(ok, lengths, np.nan)[:, None, :], idx, axis=2)
        pred = np.nanmean(lens, axis=2).T if kk > 1 else lens[..., 0].T
        return spearman_median(pred, truth)

    return score


def run(args, log=print) -> Path:
    import jax

    from mgmm_jax.memory.augment import AugmentConfig
    from mgmm_jax.memory.bundle import save_memory
    from mgmm_jax.memory.encoder import EncoderConfig
    from mgmm_jax.memory.retrieval import build_memory, check_combine
    from mgmm_jax.memory.training import TrainConfig, centroids, prepare, train

    try:
        from mgmm_jax.memory.experiences import ExperienceConfig, make_experiences
    except ImportError as exc:  # pragma: no cover - the experience maker ships with the package
        raise MgmmError(f"mgmm_jax.memory.experiences is missing ({exc})") from None

    cell = _cell(args)
    if args.combine != "auto":
        check_combine(args.combine, "--combine")
    if args.tiny:
        for k, v in TINY.items():
            setattr(args, k, v)
    work = Path(args.work or f"mgmm-work/{cell}-s{args.seed}")
    out = Path(args.out or f"{cell}.npz")
    t0 = time.perf_counter()
    if args.search_tries is not None and args.search_tries < 1:
        raise MgmmError(f"--search-tries must be at least 1, not {args.search_tries}")
    if args.retrieval_steps < 0:
        raise MgmmError(f"--retrieval-steps must be >= 0, not {args.retrieval_steps}")
    changes = {k: v for k, v in (("taut", args.taut), ("search_tries", args.search_tries))
               if v is not None}
    ecfg = dataclasses.replace(ExperienceConfig(), **changes)
    if work.is_dir():
        shards = sorted(work.glob("env-*.npz"))
        log(f"--work {work}: exists with {len(shards)} experience shard"
            f"{'s' * (len(shards) != 1)}"
            + (f" ({shards[0].name} .. {shards[-1].name}); resuming from them: the shards of "
               f"this cell's first {args.experiences} environments that load are kept, the "
               "others made" if shards else "; making the experiences in it"))
    exps = make_experiences(cell, work, scenes=args.scenes, n_envs=args.experiences,
                            seed=args.seed, executor=args.executor, workers=args.workers,
                            ray_address=args.ray_address, progress=not args.quiet, cfg=ecfg)
    t_exp = time.perf_counter() - t0
    exps = [x for x in exps if x.ok.any()]
    if len(exps) < 2:
        raise MgmmError(f"cell {cell}: fewer than 2 environments with experiences in {work}")
    n_hold = round(args.holdout * len(exps)) if len(exps) >= 4 else 0
    n_hold = min(n_hold, len(exps) - 2)
    train_exps, eval_exps = exps[:len(exps) - n_hold], exps[len(exps) - n_hold:]
    cfg = TrainConfig(encoder=EncoderConfig(kind=args.encoder, latent=args.latent),
                      augment=AugmentConfig(), lr=args.lr, margin=args.margin,
                      env_batch=args.batch, variants=args.variants)
    data = prepare(train_exps, cfg)
    log(f"{cell}: {len(train_exps)} training and {len(eval_exps)} held-out environments, "
        f"{int(np.asarray(data.ok).sum())} experiences, "
        f"{int(np.asarray(data.labels).max()) + 1} groups of near-identical paths at most "
        f"per pair for the triplet negatives (experiences {t_exp:.1f} s)")
    scorer = holdout_scorer(train_exps, eval_exps, data, cfg, args.combine) if eval_exps else None
    res = train(data, cfg, args.steps, seed=args.seed, progress=not args.quiet,
                evaluate=scorer, eval_every=args.eval_every, log=log)
    cent = centroids(res.params, data, jax.random.PRNGKey(args.seed + 7), cfg,
                     n=args.centroid_variants)
    meta = {"experiences": len(train_exps), "held_out": len(eval_exps), "steps": args.steps,
            "merge": args.merge, "variants": args.variants, "batch": args.batch, "seed": args.seed,
            "experience_seconds": round(t_exp, 1), "train_seconds": round(res.seconds, 1),
            "images_per_second": round(res.images_per_second, 1),
            "held_out_spearman": res.history[-1][2] if res.history else None,
            # The folder's name only: a bundle holds nothing of the machine it was made on.
            "scenes": Path(args.scenes).resolve().name if args.scenes else "make_family",
            # What made the shards of this run (shards already in --work are kept as made).
            "experience_config": {"taut": ecfg.taut, "search_tries": ecfg.search_tries,
                                  "reverse_gain": ecfg.reverse_gain}}
    from mgmm_jax.memory.training import MERGE, cluster_labels

    labels = (np.asarray(data.labels) if args.merge == MERGE
              else cluster_labels(train_exps, merge=args.merge))
    mem = build_memory(train_exps, labels, cent, res.params, cfg, cell,
                       combine="verified" if args.combine == "auto" else args.combine,
                       meta=meta)
    from mgmm_jax.memory.retrieval import DETOUR_FOLDS, GEODESIC_AUTO_POINTS

    # The detour (and, with --combine auto, the distances) are chosen by cross-validation on
    # the training environments only (each fold against a library of the others; the
    # held-out ones stay unseen): that needs one cluster per experience and 2 per fold.
    if args.merge == 0 and len(train_exps) >= 2 * DETOUR_FOLDS:
        from mgmm_jax.memory.retrieval import choose_detour, choose_distances

        if args.combine == "auto":
            if len(mem.points) > GEODESIC_AUTO_POINTS:
                log(f"distances: verified (--combine auto considers the geodesic for cells of "
                    f"up to {GEODESIC_AUTO_POINTS} points; {cell} has {len(mem.points)})")
            mem.combine, mem.detour = choose_distances(mem, train_exps, log=log)
            mem.meta["combine_chosen_on"] = f"{len(train_exps)} training environments"
        else:
            mem.detour = choose_detour(mem, train_exps, log=log)
        mem.meta["detour_tuned_on"] = f"{len(train_exps)} training environments, 5 folds"
    elif args.combine == "auto":
        why = ("the choice needs one cluster per experience (--merge 0), not --merge "
               f"{args.merge:g}" if args.merge != 0 else
               f"{len(train_exps)} training environments, fewer than the {2 * DETOUR_FOLDS} "
               f"that its {DETOUR_FOLDS}-fold cross-validation needs")
        log(f"distances: verified at the default detour {mem.detour:g}, kept for --combine "
            f"auto: {why}")
    if args.retrieval_steps:
        from mgmm_jax.memory.ranking import PROBES, RankConfig, retrain_memory, sized_config

        rcfg = RankConfig(encoder=dataclasses.replace(PROBES, latent=args.latent))
        mem, rres = retrain_memory(mem, [x.scene for x in train_exps],
                                   sized_config(mem.n_pairs, rcfg), args.retrieval_steps,
                                   seed=args.seed, log=log)
        log(f"retrieval encoder: {args.retrieval_steps} steps on {len(train_exps)} training "
            f"environments, {rres.seconds:.1f} s")
    path = save_memory(mem, out)
    log(f"memory {cell}: {path} ({os.path.getsize(path) / 1e6:.2f} MB; training "
        f"{res.seconds:.1f} s, {res.images_per_second:.0f} images/s)")
    return path


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        run(args)
    except MgmmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
