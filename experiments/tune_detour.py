"""Choose a memory bundle's "verified" detour (and, with --distances, its distances:
"verified" or "geodesic") on its own training environments and rewrite the bundle (for
bundles made before `python -m mgmm_jax.train` chose them itself).

    python experiments/tune_detour.py BUNDLE --shards DIR --train 0-99 [--distances [--keep-detour]]

DIR holds the experience shards the memory was trained on (shard i = environment i); the
detour is chosen by cross-validation over --train: 5 folds, each scored against a library
of the others (`choose_detour`); --distances then compares the geodesic's Spearman on the
same environments with that (`choose_distances`, what `train --combine auto` does).
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    from mgmm_jax.errors import MgmmError
    from mgmm_jax.generate import parse_seeds
    from mgmm_jax.memory.bundle import load_memory, save_memory
    from mgmm_jax.memory.dataset import EnvExperiences, shard_path
    from mgmm_jax.memory.retrieval import DETOURS, choose_detour, choose_distances

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("bundle")
    p.add_argument("--shards", required=True)
    p.add_argument("--train", default="0-99")
    p.add_argument("--distances", action="store_true",
                   help="also choose the distances (verified or geodesic)")
    p.add_argument("--keep-detour", action="store_true",
                   help="keep the bundle's detour (with --distances: compare the geodesic with "
                        "verified at that detour); the detour orders the paths MGMM's map is "
                        "grown from, so changing it needs the MGMM A/B")
    args = p.parse_args(argv)
    try:
        exps = [EnvExperiences.load(shard_path(args.shards, i))
                for i in parse_seeds(args.train, "--train")]
        mem = load_memory(args.bundle)
    except MgmmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    exps = [x for x in exps if x.ok.any()]
    if args.keep_detour and not args.distances:
        print("error: --keep-detour leaves nothing to choose without --distances",
              file=sys.stderr)
        return 2
    detours = (mem.detour,) if args.keep_detour else DETOURS
    if args.distances:
        mem.combine, mem.detour = choose_distances(mem, exps, detours=detours, log=print)
        mem.meta["combine_chosen_on"] = f"training environments {args.train}"
    else:
        mem.detour = choose_detour(mem, exps, log=print)
    if not args.keep_detour:
        mem.meta["detour_tuned_on"] = f"training environments {args.train}, 5 folds"
    save_memory(mem, args.bundle)
    print(f"{args.bundle}: distances {mem.combine}, detour {mem.detour:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
