"""How conservative is the fast SDF check? For random states in published and generated
scenes of every family, count states the fast check calls valid but exact geometry calls
colliding (must be 0) and truly free states it refuses (the issue allows 5 %).

    python experiments/validity_rates.py [--states 4000] [--scenes 3] [--published ROOT]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import mgmm_jax as mg
from mgmm_jax.robots.models import random_states
from mgmm_jax.world.published import load_published_instance


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=4000)
    ap.add_argument("--scenes", type=int, default=3, help="per family and source")
    ap.add_argument("--published", default=str(Path(__file__).resolve().parents[1].parent
                                               / "shared" / "data" / "paper-instances"))
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print("| source | family | robot | states | truly free | unsafe | free refused |")
    print("|---|---|---|---|---|---|---|")
    worst = 0.0
    for family in ("random", "curve", "maze", "storage"):
        sources = {"generated": [mg.make_family(family).sample(g, k)
                                 for k in range(args.scenes) for g in (2, 4)]}
        if (Path(args.published) / "Obstacles").is_dir():
            sources["published"] = [load_published_instance(args.published, family, g, 100 + k)
                                    for k in range(args.scenes) for g in (2, 4)]
        for src, scenes in sources.items():
            for name in mg.ROBOT_NAMES:
                robot = mg.make_robot(name)
                n = free = unsafe = refused = 0
                for scene in scenes:
                    s = random_states(robot, scene.bounds, args.states, rng)
                    fast = mg.is_valid(scene, robot, s)
                    exact = mg.is_valid_exact(scene, robot, s)
                    n += len(s)
                    free += int(exact.sum())
                    unsafe += int((fast & ~exact).sum())
                    refused += int((~fast & exact).sum())
                rate = refused / max(free, 1)
                worst = max(worst, rate)
                print(f"| {src} | {family} | {name} | {n} | {free} | {unsafe} | {100 * rate:.2f} % |")
    print(f"\nworst refusal rate of truly free states: {100 * worst:.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
