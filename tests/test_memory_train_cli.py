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


def test_train_cli_chooses_the_distances_on_the_training_environments(tmp_path, monkeypatch,
                                                                       capsys):
    """--combine auto (the default) stores what `choose_distances` picks on the training
    environments (never the held-out ones); a named combination is kept, its detour still
    chosen by `choose_detour`."""
    from memory_fixture import fixture_experiences

    from mgmm_jax.memory import experiences, retrieval
    from mgmm_jax.memory.bundle import load_memory
    from mgmm_jax.train import main

    exps = list(fixture_experiences("random-4", n=12))
    monkeypatch.setattr(experiences, "make_experiences", lambda *a, **kw: exps)
    seen = []

    def distances(mem, train_exps, log=None):
        seen.append(("auto", [x.index for x in train_exps]))
        return "geodesic", 0.5

    def detour(mem, train_exps, log=None):
        seen.append(("detour", [x.index for x in train_exps]))
        return 4.0

    monkeypatch.setattr(retrieval, "choose_distances", distances)
    monkeypatch.setattr(retrieval, "choose_detour", detour)
    args = ["--cell", "random-4", "--quiet", "--steps", "2", "--variants", "2", "--batch", "4",
            "--latent", "8", "--centroid-variants", "2", "--holdout", "0.1", "--eval-every",
            "100"]
    assert main(args + ["--out", str(tmp_path / "auto.npz")]) == 0
    mem = load_memory(tmp_path / "auto.npz")
    assert (mem.combine, mem.detour) == ("geodesic", 0.5)
    assert mem.meta["combine_chosen_on"] == "11 training environments"
    assert seen[-1] == ("auto", list(range(11)))  # the 12th is held out
    assert main(args + ["--combine", "verified", "--out", str(tmp_path / "v.npz")]) == 0
    mem = load_memory(tmp_path / "v.npz")
    assert (mem.combine, mem.detour) == ("verified", 4.0) and seen[-1][0] == "detour"
    capsys.readouterr()
    assert main(args + ["--combine", "mean", "--out", str(tmp_path / "m.npz")]) == 0
    assert load_memory(tmp_path / "m.npz").combine == "mean"
