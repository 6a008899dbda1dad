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


@pytest.mark.slow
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


def test_train_cli_help_explains_every_option():
    from mgmm_jax.train import _parser

    ap = _parser()
    bare = [a.option_strings[-1] for a in ap._actions
            if a.option_strings and a.dest != "help" and not (a.help or "").strip()]
    assert bare == []
    text = ap.format_help()
    for a in ap._actions:
        for opt in a.option_strings:
            assert opt in text


def _train_args(tmp_path, *extra):
    return ["--cell", "random-4", "--quiet", "--steps", "2", "--retrieval-steps", "2",
            "--variants", "2", "--batch", "4",
            "--latent", "8", "--centroid-variants", "2", "--holdout", "0.1", "--eval-every",
            "100", "--out", str(tmp_path / "m.npz"), *extra]


def test_train_cli_says_when_it_resumes_from_a_work_folder(tmp_path, monkeypatch, capsys):
    from memory_fixture import fixture_experiences

    from mgmm_jax.memory import experiences
    from mgmm_jax.train import main

    exps = list(fixture_experiences("random-4", n=6))
    monkeypatch.setattr(experiences, "make_experiences", lambda *a, **kw: exps)
    work = tmp_path / "work"
    assert main(_train_args(tmp_path, "--work", str(work))) == 0
    assert "--work" not in capsys.readouterr().out  # a new folder: nothing to resume
    work.mkdir()
    assert main(_train_args(tmp_path, "--work", str(work))) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("--work"))
    assert "0 experience shards" in line and "making the experiences in it" in line
    for i in (0, 1, 2):
        (work / f"env-{i:05d}.npz").write_bytes(b"")
    assert main(_train_args(tmp_path, "--work", str(work))) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("--work"))
    assert "3 experience shards (env-00000.npz .. env-00002.npz); resuming from them" in line


@pytest.mark.slow
def test_train_cli_says_why_auto_keeps_verified_distances(tmp_path, monkeypatch, capsys):
    """--combine auto chooses by 5-fold cross-validation on the training environments: with
    fewer than 10 of them (or clusters merged) it keeps "verified", and says why."""
    from memory_fixture import fixture_experiences

    from mgmm_jax.memory import experiences, retrieval
    from mgmm_jax.memory.bundle import load_memory
    from mgmm_jax.train import main

    exps = list(fixture_experiences("random-4", n=12))
    monkeypatch.setattr(experiences, "make_experiences", lambda *a, **kw: exps[:6])
    monkeypatch.setattr(retrieval, "choose_distances", lambda *a, **kw: ("geodesic", 0.5))
    assert main(_train_args(tmp_path, "--work", str(tmp_path / "w"))) == 0
    out = capsys.readouterr().out
    assert ("distances: verified at the default detour 2, kept for --combine auto: 5 training "
            "environments, fewer than the 10 that its 5-fold cross-validation needs") in out
    assert load_memory(tmp_path / "m.npz").combine == "verified"
    monkeypatch.setattr(experiences, "make_experiences", lambda *a, **kw: exps)
    assert main(_train_args(tmp_path, "--work", str(tmp_path / "w"), "--merge", "0.5")) == 0
    assert "needs one cluster per experience (--merge 0), not --merge 0.5" in \
        capsys.readouterr().out
    assert main(_train_args(tmp_path, "--work", str(tmp_path / "w"))) == 0
    out = capsys.readouterr().out
    assert "kept for --combine auto" not in out  # 11 training environments: chosen
    assert load_memory(tmp_path / "m.npz").combine == "geodesic"


def test_train_cli_records_the_scenes_folder_by_its_name(tmp_path, monkeypatch):
    from memory_fixture import fixture_experiences

    from mgmm_jax.memory import experiences
    from mgmm_jax.memory.bundle import load_memory
    from mgmm_jax.train import main

    exps = list(fixture_experiences("random-4", n=6))
    monkeypatch.setattr(experiences, "make_experiences", lambda *a, **kw: exps)
    scenes = tmp_path / "converted" / "random-4"
    assert main(_train_args(tmp_path, "--work", str(tmp_path / "w"), "--scenes",
                            str(scenes))) == 0
    assert load_memory(tmp_path / "m.npz").meta["scenes"] == "random-4"


def test_train_cli_trains_the_retrieval_encoder(tmp_path, monkeypatch, capsys):
    """The bundle's encoder is the retrieval-trained probe encoder (its centroids the key
    tower's keys); --retrieval-steps 0 keeps the seed's; a negative count is refused."""
    from memory_fixture import fixture_experiences

    from mgmm_jax.memory import experiences
    from mgmm_jax.memory.bundle import load_memory
    from mgmm_jax.train import main

    exps = list(fixture_experiences("random-4", n=6))
    monkeypatch.setattr(experiences, "make_experiences", lambda *a, **kw: exps)
    assert main(_train_args(tmp_path, "--work", str(tmp_path / "w"))) == 0
    assert "retrieval encoder: 2 steps" in capsys.readouterr().out
    mem = load_memory(tmp_path / "m.npz")
    assert mem.encoder.kind == "probes" and mem.keys is not None and mem.latent == 8
    assert main(_train_args(tmp_path, "--work", str(tmp_path / "w"),
                            "--retrieval-steps", "0")) == 0
    assert load_memory(tmp_path / "m.npz").encoder.kind == "shared"
    capsys.readouterr()
    assert main(_train_args(tmp_path, "--retrieval-steps", "-1")) == 2
    assert "--retrieval-steps must be >= 0" in capsys.readouterr().err
