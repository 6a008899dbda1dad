"""Planner settings by name (`--set`, `--list-settings`, `mgmm_jax.settings`)."""

import subprocess
import sys

import pytest
from conftest import EXAMPLES

import mgmm_jax as mg
from mgmm_jax.errors import MgmmError
from mgmm_jax.settings import apply_settings, list_settings


def test_apply_nested_settings_keeps_the_rest():
    base = mg.DromosConfig()
    cfg = apply_settings(base, ["search.batch=128", "roadmap.samples=2000",
                                "search.steer.reverse=0.25", "search.rescue_reach=1,2.5"])
    assert cfg.search.batch == 128 and cfg.roadmap.samples == 2000
    assert cfg.search.steer.reverse == 0.25 and cfg.search.rescue_reach == (1.0, 2.5)
    assert cfg.search.max_steps == base.search.max_steps  # untouched fields stay
    assert base.search.batch == 64  # the original is frozen and unchanged


def test_list_settings_names_every_leaf():
    names = dict(list_settings(mg.DromosConfig()))
    assert names["search.batch"] == 64 and names["lookahead"] == 5.0
    assert "search.steer.kp" in names and "roadmap.neighbors" in names
    assert not any(isinstance(v, mg.SearchConfig) for v in names.values())


@pytest.mark.parametrize("item, words", [
    ("search.bach=1", ["unknown", "search.batch"]),
    ("search.batch=x", ["search.batch", "'x'"]),
    ("search.batch", ["NAME=VALUE"]),
    ("search.explore=nan", ["not finite"]),
    ("search.rescue_reach=1", ["2 comma-separated"]),
])
def test_bad_settings_name_the_problem(item, words):
    with pytest.raises(MgmmError) as err:
        apply_settings(mg.DromosConfig(), [item])
    for w in words:
        assert w in str(err.value)


def test_a_setting_changes_the_run(warm_plan):
    warm_plan("dromos", "car")
    cfg = apply_settings(mg.DromosConfig(), ["search.batch=32"])
    sol = mg.plan(EXAMPLES / "random-4-000.json", "car", "dromos", seed=0, time_limit=30.0,
                  config=cfg)
    assert sol.solved
    assert sol.stats["extensions"] == 32 * sol.stats["iterations"]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "mgmm_jax.plan", *args], capture_output=True,
                          text=True, timeout=300, check=False)


def test_cli_list_settings_and_bad_set():
    out = _cli("--planner", "sequential-rrt", "--list-settings")
    assert out.returncode == 0 and "rrt." in out.stdout and "roadmap.samples = 3000" in out.stdout
    bad = _cli("--set", "search.bach=3")
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "unknown" in bad.stderr


def test_verbose_logs_progress(warm_plan, caplog):
    """`-v` (logging at INFO) shows the search's progress: goals reached and its end."""
    import logging

    warm_plan("dromos", "car")
    with caplog.at_level(logging.INFO, logger="mgmm_jax"):
        sol = mg.plan(EXAMPLES / "random-4-000.json", "car", "dromos", seed=0, time_limit=30.0)
    assert sol.solved
    text = caplog.text
    assert "of 3 goals" in text and "search solved after" in text


def test_quiet_by_default(warm_plan, caplog):
    import logging

    warm_plan("dromos", "car")
    with caplog.at_level(logging.WARNING, logger="mgmm_jax"):
        mg.plan(EXAMPLES / "random-4-000.json", "car", "dromos", seed=0, time_limit=30.0)
    assert caplog.text == ""
