"""`python -m mgmm_jax.train` end to end at the tiny setting (experiences, training,
centroids, bundle), then the bundle loads and predicts."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from mgmm_jax.errors import MgmmError

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("mgmm_jax.memory.experiences") is None,
    reason="mgmm_jax.memory.experiences (the experience maker) is not in this checkout")


@pytest.mark.slow
def test_train_cli_tiny_end_to_end(tmp_path, capsys):
    from mgmm_jax.memory.bundle import load_memory
    from mgmm_jax.train import main
    from mgmm_jax.world.families import make_family

    out = tmp_path / "random-4.npz"
    rc = main(["--cell", "random-4", "--tiny", "--quiet", "--work", str(tmp_path / "work"),
               "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert f"memory random-4: {out}" in text and "MB" in text
    assert "held-out score" in text  # the tiny run keeps one environment out
    assert len(list((tmp_path / "work").glob("env-*.npz"))) == 4
    mem = load_memory(out)
    assert mem.cell == "random-4" and mem.meta["steps"] == 6
    assert mem.meta["experience_config"]["taut"] is False
    pred = mem.predict(make_family("random").sample(2, 12345))
    assert pred.distances.shape == (4, 4)
    assert np.all(pred.distances[~np.eye(4, dtype=bool)] > 0)


def test_train_cli_refuses_a_bad_cell(capsys):
    from mgmm_jax.train import main

    assert main(["--cell", "maze-7"]) == 2
    assert "unknown cell" in capsys.readouterr().err
    assert main(["--family", "maze"]) == 2
    with pytest.raises(MgmmError):
        from mgmm_jax.train import _cell, _parser

        _cell(_parser().parse_args(["--cell", "maze-9", "--grid", "2"]))


def test_train_cli_passes_the_experience_flags(tmp_path, monkeypatch, capsys):
    """--taut / --search-tries reach make_experiences' config; the rest stay its defaults;
    a try count below 1 is refused before any experience is made."""
    from mgmm_jax.memory import experiences
    from mgmm_jax.train import main

    seen = []

    def fake(cell, work, cfg=None, **kw):
        seen.append(cfg)
        raise MgmmError("stop here")

    monkeypatch.setattr(experiences, "make_experiences", fake)
    args = ["--cell", "random-4", "--quiet", "--work", str(tmp_path / "w")]
    assert main(args + ["--taut", "--search-tries", "3"]) == 2
    assert main(args) == 2
    assert main(args + ["--no-taut"]) == 2
    default = experiences.ExperienceConfig()
    assert (seen[0].taut, seen[0].search_tries) == (True, 3)
    assert seen[0].taut_margin == default.taut_margin
    assert seen[1] == default
    assert seen[2].taut is False and seen[2].search_tries == default.search_tries
    capsys.readouterr()
    assert main(args + ["--search-tries", "0"]) == 2
    assert "--search-tries must be at least 1" in capsys.readouterr().err
    assert len(seen) == 3
