"""How good and how dear are the experiences? Per cell: seconds per environment, the share
of pairs made by the rollout, by a rollout continuing a solved pair's trajectory, by the
fallback search and failed, and length / reference (the roadmap's shortest a -> b path)
per pair: median, p90, max, overall and per method.

    taskset -c 1 python experiments/experience_quality.py --cells random-4 maze-9 storage-16 \\
        --envs 3 [--scenes DIR] [--seed 0] [--out results.json]

`--scenes DIR`: a folder of converted published scenes (`python -m mgmm_jax.convert
../shared/data/paper-instances DIR`); without it the environments are `make_family`
samples. The grouped search's kernels are compiled first (`warm s`, once per process); the
first environment of each cell then pays the rollout's compilation (`first s`); `s/env` is
the median of the others (of all if only one).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from mgmm_jax.atomic import write_text_atomic
from mgmm_jax.memory.experiences import (METHOD_NAMES, ExperienceConfig, _warm_search,
                                         env_experiences, folder_scenes, generated_scenes)
from mgmm_jax.robots.models import make_robot


def _q(x) -> str:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not len(x):
        return "-"
    return f"{np.median(x):.3f} / {np.percentile(x, 90):.3f} / {x.max():.3f}"


def measure(cell: str, n_envs: int, scenes=None, seed: int = 0, cfg=ExperienceConfig()) -> dict:
    envs = (folder_scenes(scenes, cell, n_envs) if scenes else
            generated_scenes(cell, n_envs, seed))
    secs, methods, ratios = [], [], []
    for i, scene in enumerate(envs):
        t = time.perf_counter()
        ex = env_experiences(cell, i, scene, seed, cfg=cfg)
        secs.append(time.perf_counter() - t)
        methods.append(ex.method)
        ratios.append(ex.length / ex.reference)
        print(f"  {cell} env {i} {scene.name}: {secs[-1]:.2f} s, "
              + ", ".join(f"{METHOD_NAMES[m]} {int((ex.method == m).sum())}"
                          for m in sorted(METHOD_NAMES)), file=sys.stderr, flush=True)
    method = np.concatenate(methods)
    ratio = np.concatenate(ratios)
    row = {
        "cell": cell, "envs": len(envs), "pairs": int(len(method)),
        "first_s": secs[0], "s_per_env": float(np.median(secs[1:] if len(secs) > 1 else secs)),
        "share": {METHOD_NAMES[m]: float((method == m).mean()) for m in sorted(METHOD_NAMES)},
        "ratio": _q(ratio),
        "ratio_by_method": {METHOD_NAMES[m]: _q(ratio[method == m])
                            for m in sorted(METHOD_NAMES) if m and (method == m).any()},
        "seconds": secs,
    }
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", nargs="+", default=["random-4", "maze-9", "storage-16"])
    ap.add_argument("--envs", type=int, default=3, help="environments per cell")
    ap.add_argument("--scenes", help="folder of converted published scenes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    t = time.perf_counter()
    _warm_search(make_robot("car"))
    print(f"warm s {time.perf_counter() - t:.1f} (the search kernels, once per process)")
    rows = [measure(c, args.envs, args.scenes, args.seed) for c in args.cells]
    print("| cell | envs | first s | s/env | rollout | prefix+rollout | search | failed | "
          "length/reference med / p90 / max |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        sh = r["share"]
        print(f"| {r['cell']} | {r['envs']} | {r['first_s']:.1f} | {r['s_per_env']:.1f} | "
              f"{sh['rollout']:.1%} | {sh['prefix+rollout']:.1%} | {sh['search']:.1%} | "
              f"{sh['failed']:.1%} | {r['ratio']} |")
    for r in rows:
        print(f"{r['cell']} by method: " + "; ".join(f"{k} {v}" for k, v in r["ratio_by_method"].items()))
    if args.out:
        write_text_atomic(args.out, json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
