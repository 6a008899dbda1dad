"""Executor overhead: `mgmm_jax.executor.map_tasks` against the standard library's
`concurrent.futures.ProcessPoolExecutor` (both: 2 spawned workers, start-up included).

    python experiments/bench_executor.py [--tasks 1000] [--work-ms 5] [--mode busy|sleep|none]

Quoted in mgmm_jax/executor.py's docstring. The machine's load decides the busy numbers:
run it on an idle machine, several times.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing as mp
import time

from mgmm_jax.executor import map_tasks


def work(arg):
    """`seconds` of busy wall time, of sleep, or nothing."""
    mode, seconds = arg
    t = time.perf_counter()
    if mode == "sleep":
        time.sleep(seconds)
    elif mode == "busy":
        while time.perf_counter() - t < seconds:
            pass
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=1000)
    ap.add_argument("--work-ms", type=float, default=5.0)
    ap.add_argument("--mode", choices=("busy", "sleep", "none"), default="busy")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    tasks = [(args.mode, args.work_ms / 1e3)] * args.tasks
    for _ in range(args.repeat):
        t = time.perf_counter()
        ours = sum(o.value for o in map_tasks(work, tasks, workers=2, compilation_cache=False))
        t_ours = time.perf_counter() - t
        t = time.perf_counter()
        with cf.ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as ex:
            std = sum(ex.map(work, tasks, chunksize=1))
        t_std = time.perf_counter() - t
        print(f"{args.tasks} tasks ({args.mode}, {args.work_ms:g} ms): map_tasks {t_ours:.2f} s "
              f"(task time {ours:.2f} s), ProcessPoolExecutor {t_std:.2f} s "
              f"(task time {std:.2f} s)", flush=True)


if __name__ == "__main__":
    main()
