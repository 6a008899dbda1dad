"""Steering-kernel throughput: JAX (jit + vmap + scan) against the NumPy implementation of
the same kernel, in one run, on one scene.

    python experiments/bench_steer.py [--robot car] [--pin] [--K 40] [--repeats 7]

Prints one row per batch size B: compile time (first call, apart), warm median time per
call, extensions/s and integration steps/s (extensions x steps actually taken), for both
implementations, and the JAX/NumPy ratio. `--pin` pins the process to one core before jax
is imported (docs/performance.md: XLA's intra-op threads slow small calls on 2 cores).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="car", choices=["car", "snake"])
    ap.add_argument("--K", type=int, default=40)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32, 128, 256, 512, 1024, 4096])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--numpy-max-batch", type=int, default=4096)
    ap.add_argument("--pin", action="store_true", help="pin to one core before importing jax")
    ap.add_argument("--scene", default=None, help="mgmm-scene/1 file (default: packaged maze)")
    args = ap.parse_args(argv)
    if args.pin:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    import jax
    import numpy as np

    import mgmm_jax as mg
    from mgmm_jax.planning.steer import SteerConfig, steer_batch
    from mgmm_jax.planning.steer_numpy import steer_numpy
    from mgmm_jax.world.sdf import scene_sdf

    here = os.path.dirname(os.path.abspath(mg.__file__))
    scene = mg.load_scene(args.scene or os.path.join(here, "data", "examples", "maze-9-001.json"))
    robot = mg.make_robot(args.robot)
    robot_dev = robot.to_device()
    sdf = scene_sdf(scene)
    cfg = SteerConfig()
    rng = np.random.default_rng(0)
    pool = np.zeros((40000, robot.dx))
    pool[:, :2] = rng.uniform(2, 48, (len(pool), 2))
    pool[:, 2] = rng.uniform(-np.pi, np.pi, len(pool))
    pool[:, 5:] = pool[:, 2:3]
    pool = pool[mg.is_valid(scene, robot, pool)]
    print(f"# scene {scene.name}, robot {robot.name}, K = {args.K}, cpus "
          f"{sorted(os.sched_getaffinity(0))}, jax {jax.__version__}, {jax.devices()[0].platform}")
    print("| B | compile s | JAX ms/call | JAX ext/s | JAX steps/s | NumPy ms/call | "
          "NumPy steps/s | JAX / NumPy |")
    print("|---|---|---|---|---|---|---|---|")
    for B in args.batches:
        idx = rng.choice(len(pool), B)
        s = pool[idx].astype(np.float32)
        t = (s[:, :2] + rng.normal(0, 6, (B, 2))).astype(np.float32)
        keys = jax.random.split(jax.random.PRNGKey(B), B)
        sj, tj = jax.numpy.asarray(s), jax.numpy.asarray(t)
        t0 = time.perf_counter()
        out = steer_batch(sdf, robot_dev, sj, tj, keys, cfg, args.K)
        jax.block_until_ready(out)
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            out = steer_batch(sdf, robot_dev, sj, tj, keys, cfg, args.K)
            jax.block_until_ready(out)
            times.append(time.perf_counter() - t0)
        tj_med = float(np.median(times))
        taken = int(np.asarray(out[3]).sum())
        row = f"| {B} | {compile_s:.2f} | {tj_med * 1e3:.2f} | {B / tj_med:,.0f} | {taken / tj_med:,.0f} |"
        if B <= args.numpy_max_batch:
            bias = rng.uniform(-cfg.jitter, cfg.jitter, B)
            vcap = 1.0 - 2 * cfg.jitter * rng.uniform(0, 1, B)
            ntimes = []
            for _ in range(max(2, args.repeats // 2)):
                t0 = time.perf_counter()
                res = steer_numpy(sdf, robot, cfg, args.K, s, t, bias, vcap)
                ntimes.append(time.perf_counter() - t0)
            tn = float(np.median(ntimes))
            ntaken = int(res[3].sum())
            ratio = (taken / tj_med) / max(ntaken / tn, 1e-9)
            row += f" {tn * 1e3:.1f} | {ntaken / tn:,.0f} | {ratio:.1f}x |"
        else:
            row += " - | - | - |"
        print(row, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
