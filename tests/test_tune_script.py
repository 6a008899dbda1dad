"""experiments/tune_mgmm.py: its variant parsing, the refusal of the held-out split, and a
tiny end-to-end run on the published random-4 instance in tests/data."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEST_DATA = ROOT / "tests" / "data" / "paper-instances"


@pytest.fixture(scope="module")
def tune():
    spec = importlib.util.spec_from_file_location("tune_mgmm", ROOT / "experiments" / "tune_mgmm.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_variants_reach_the_search_its_steering_and_the_mgmm_config(tune):
    name, fields = tune.parse_variant("v=track_turns:(0.0,1.0);steer.jitter:0.1;lookahead:8.0")
    assert name == "v"
    cfg = tune.make_config(fields)
    assert cfg.search.track_turns == (0.0, 1.0)
    assert cfg.search.steer.jitter == 0.1
    assert cfg.lookahead == 8.0


@pytest.mark.parametrize("spec", ["nofields", "v=track:", "v=track", "v=nosuch:1"])
def test_bad_variants_are_refused(tune, spec):
    with pytest.raises(ValueError):
        tune.make_config(tune.parse_variant(spec)[1])


def test_the_held_out_split_is_refused(tune, capsys):
    assert tune.main(["--published", str(TEST_DATA), "--cells", "random-4",
                      "--instances", "90-120"]) == 2
    assert "held-out" in capsys.readouterr().err


def test_a_tiny_comparison_end_to_end(tune, capsys, monkeypatch):
    import mgmm_jax as mg

    planned = []
    real = mg.plan

    def plan(scene, *args, **kw):
        planned.append(scene)
        return real(scene, *args, **kw)

    monkeypatch.setattr(mg, "plan", plan)
    assert tune.main(["--published", str(TEST_DATA), "--cells", "random-4", "--instances",
                      "0", "--variant", "one=track_turns:(0.0,)"]) == 0
    # Every run has its own Scene object, so each builds its own SDF grid (memoized per
    # scene): with one shared scene the first variant alone paid for it.
    assert len(planned) == 4 and len({id(s) for s in planned}) == 4
    out = capsys.readouterr().out
    assert "random-4 base: median" in out and "random-4 one: median" in out
    assert "solved 1/1" in out
    assert "one: geometric mean of the per-cell median ratios" in out
