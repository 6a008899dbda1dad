#!/usr/bin/env bash
# The paper benchmark: instances 100-199 of all 12 published cells (random, curve, maze,
# storage x 4/9/16 grid points, i.e. 3/8/15 goals), 10 s per run, seed 0:
#   DROMOS         car and snake
#   SequentialRRT  car
# 3600 runs in results/paper_benchmark.csv (results/ is git-ignored). Car rows carry the
# published C++ result of the same instance (published_solved/length/time).
#
#   experiments/run_paper_benchmark.sh [extra bench options, e.g. --workers 1]
#   experiments/run_paper_benchmark.sh --executor ray [--ray-address auto]   # on Ray
#
# Runs one worker pinned per core (python -m mgmm_jax.bench, docs/performance.md), or Ray
# workers with --executor ray. Options given here come after the defaults below and win
# (e.g. --instances 100-109 for a short run). Interrupt it any time: running it again resumes
# (done runs are skipped, crashed runs run again). The summary table is printed at the end; `python -m mgmm_jax.bench --summary-only results/paper_benchmark.csv` prints it
# again. Environment: PAPER_INSTANCES (default ../shared/data/paper-instances), OUT,
# SEEDS (default 0; e.g. "0-4"), TIME_LIMIT (default 10), MGMM_JAX_CACHE (compilation cache).
set -euo pipefail
cd "$(dirname "$0")/.."

ROOT="${PAPER_INSTANCES:-../shared/data/paper-instances}"
OUT="${OUT:-results/paper_benchmark.csv}"
SEEDS="${SEEDS:-0}"
TIME_LIMIT="${TIME_LIMIT:-10}"
# shellcheck disable=SC2206  # SEEDS may hold several values
COMMON=(--published "$ROOT" --families random curve maze storage --grids 2 3 4
        --instances 100-199 --seeds $SEEDS --time-limit "$TIME_LIMIT" --out "$OUT")

python -m mgmm_jax.bench "${COMMON[@]}" --planners dromos --robots car snake --no-summary "$@"
python -m mgmm_jax.bench "${COMMON[@]}" --planners sequential-rrt --robots car --no-summary "$@"
python -m mgmm_jax.bench --summary-only "$OUT"
