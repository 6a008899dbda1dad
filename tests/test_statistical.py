"""Success rates per planner and robot over several seeds on easy example scenes.

A planner that returns unsolved fails here (the other planner tests check the shape of what
comes back). Each (planner, robot) is planned once first by conftest's `warm_plan`, so that
no counted run pays for compilation; the time limit is generous (20 s for runs that take
well under a second warm) so that a loaded machine does not make a seed fail. The default
run counts 2 seeds on one scene; `-m slow` counts 5 seeds on three scenes.
"""

from __future__ import annotations

from pathlib import Path

import pytest

import mgmm_jax as mg
from mgmm_jax.planning.solution import verify

EXAMPLES = Path(__file__).resolve().parents[1] / "mgmm_jax" / "data" / "examples"
COMBOS = [(p, r) for p in ("dromos", "sequential-rrt") for r in ("car", "snake")]
IDS = [f"{p}-{r}" for p, r in COMBOS]
TIME_LIMIT = 20.0


def _success_rate(warm_plan, planner, robot, scenes, seeds):
    warm = warm_plan(planner, robot)
    assert warm.solved, f"warm-up run failed: {warm.reason}"
    outcomes = {}
    for name in scenes:
        scene = mg.load_scene(EXAMPLES / f"{name}.json")
        for seed in seeds:
            sol = mg.plan(scene, robot=robot, planner=planner, seed=seed, time_limit=TIME_LIMIT)
            # Whatever plan reports as solved must pass the referee on its own.
            ok = sol.solved and verify(scene, sol).ok
            outcomes[name, seed] = ok or sol.reason
    return sum(v is True for v in outcomes.values()) / len(outcomes), outcomes


@pytest.mark.parametrize("planner,robot", COMBOS, ids=IDS)
def test_success_small(warm_plan, planner, robot):
    """2 seeds on random-4-000 (other seeds than the warm-up's): both solve."""
    rate, outcomes = _success_rate(warm_plan, planner, robot, ["random-4-000"], [1, 2])
    assert rate == 1.0, outcomes


@pytest.mark.slow
@pytest.mark.parametrize("planner,robot", COMBOS, ids=IDS)
def test_success_rate(warm_plan, planner, robot):
    """5 seeds on three easy scenes: at least 14 of the 15 runs solve."""
    rate, outcomes = _success_rate(warm_plan, planner, robot,
                                   ["random-4-000", "curve-9-001", "maze-9-001"], range(1, 6))
    assert rate >= 14 / 15, outcomes
