#!/usr/bin/env bash
# The paper benchmark: every planner (DROMOS, SequentialRRT, MGMM) x robot (car, snake) on
# the 12 published cells (random, curve, maze, storage x 4/9/16 grid points, i.e. 3/8/15
# goals), 10 s per run, seed 0. Two scales:
#
#   SCALE=published (default)  the published instances 100-199 of every cell: 7,200 runs.
#       The shipped memories were trained on published 0-99, so MGMM never saw these.
#   SCALE=seed                 the seed paper's 400 instances per cell: published 0-199 and,
#       to make up 400, generated scenes (python -m mgmm_jax.generate, seeds 0-199 per
#       cell, written once under results/generated/<cell>/, their seed in the CSV's
#       instance_seed column): 28,800 runs. MGMM's rows on published 0-99 are instances
#       its shipped memory was trained on; filter them out (the CSV's `instance` column)
#       for held-out figures.
#
# Results go to results/paper_benchmark.csv (SCALE=seed: results/paper_benchmark_seed.csv;
# results/ is git-ignored). Car rows carry the published C++ result of the same instance
# (published_solved/length/time; for MGMM from Results-MGMM).
#
#   experiments/run_paper_benchmark.sh [extra bench options, e.g. --workers 1]
#   experiments/run_paper_benchmark.sh --executor ray [--ray-address auto]   # on Ray
#   SCALE=seed experiments/run_paper_benchmark.sh
#
# Runs one worker pinned per core (python -m mgmm_jax.bench, docs/performance.md), or Ray
# workers with --executor ray. Options given here come after the defaults below and win
# (e.g. --instances 100-109 for a short run). Interrupt it any time: running it again resumes
# (done runs are skipped, crashed runs run again). The summary table is printed at the end;
# `python -m mgmm_jax.bench --summary-only results/paper_benchmark.csv` prints it again.
# Environment: PAPER_INSTANCES (default ../shared/data/paper-instances), OUT, SCALE,
# PLANNERS (default "mgmm dromos sequential-rrt"), ROBOTS (default "car snake"),
# SEEDS (default 0; e.g. "0-4"), TIME_LIMIT (default 10), MGMM_JAX_CACHE (compilation cache).
set -euo pipefail
cd "$(dirname "$0")/.."

ROOT="${PAPER_INSTANCES:-../shared/data/paper-instances}"
SCALE="${SCALE:-published}"
SEEDS="${SEEDS:-0}"
TIME_LIMIT="${TIME_LIMIT:-10}"
PLANNERS="${PLANNERS:-mgmm dromos sequential-rrt}"
ROBOTS="${ROBOTS:-car snake}"
case "$SCALE" in
  published) OUT="${OUT:-results/paper_benchmark.csv}"; INSTANCES=100-199 ;;
  seed) OUT="${OUT:-results/paper_benchmark_seed.csv}"; INSTANCES=0-199 ;;
  *) echo "error: SCALE must be published or seed, got '$SCALE'" >&2; exit 2 ;;
esac
if [ ! -d "$ROOT/Instances" ]; then
  echo "error: no published instances at $ROOT (set PAPER_INSTANCES)" >&2; exit 2
fi
# shellcheck disable=SC2206  # SEEDS, PLANNERS and ROBOTS may hold several values
RUN=(--seeds $SEEDS --time-limit "$TIME_LIMIT" --out "$OUT" --robots $ROBOTS --no-summary)

# MGMM and DROMOS first and in one call, so their rows of a cell come from the same
# stretch of machine time (the MGMM/DROMOS ratios of the README).
for planners in "$(echo "$PLANNERS" | tr ' ' '\n' | grep -E '^(mgmm|dromos)$' | tr '\n' ' ')" \
                "$(echo "$PLANNERS" | tr ' ' '\n' | grep -vE '^(mgmm|dromos)$' | tr '\n' ' ')"; do
  [ -n "${planners// /}" ] || continue
  # shellcheck disable=SC2086
  python -m mgmm_jax.bench --published "$ROOT" --families random curve maze storage \
    --grids 2 3 4 --instances "$INSTANCES" --planners $planners "${RUN[@]}" "$@"
done

if [ "$SCALE" = seed ]; then
  GEN=results/generated
  for family in random curve maze storage; do
    for grid in 2 3 4; do
      cell="$family-$((grid * grid))"
      n=$(find "$GEN/$cell" -name "$cell-gen-*.json" 2>/dev/null | wc -l)
      if [ "$n" -lt 200 ]; then
        python -m mgmm_jax.generate --family "$family" --grid "$grid" --seeds 0-199 \
          --out "$GEN/$cell" --quiet
      fi
    done
  done
  # shellcheck disable=SC2086
  python -m mgmm_jax.bench --scenes "$GEN" --published "$ROOT" --planners $PLANNERS \
    "${RUN[@]}" "$@"
fi
python -m mgmm_jax.bench --summary-only "$OUT"
