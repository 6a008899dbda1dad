"""`python -m mgmm_jax.generate`: files, names, determinism, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mgmm_jax import generate as gen
from mgmm_jax.errors import MgmmError
from mgmm_jax.world.families import make_family
from mgmm_jax.world.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]


def test_parse_seeds():
    assert gen.parse_seeds("0-3") == [0, 1, 2, 3]
    assert gen.parse_seeds("7") == [7]
    assert gen.parse_seeds("0-2,5,1, 9-10") == [0, 1, 2, 5, 9, 10]
    for bad in ("-1", "3-1", "a", "1-", "", "1.5", f"0-{gen.MAX_SEED + 1}"):
        with pytest.raises(MgmmError, match="--seeds"):
            gen.parse_seeds(bad)


def test_generate_writes_named_scenes(tmp_path):
    paths = gen.generate("random", 2, [0, 3], tmp_path / "out")
    assert [p.name for p in paths] == ["random-4-gen-00000.json", "random-4-gen-00003.json"]
    for seed, p in zip([0, 3], paths):
        scene = load_scene(p)
        # 4 points: the start and 3 goals; the file name is the scene's name.
        assert scene.n_goals == 3 and scene.family == "random"
        assert scene.name == p.stem
        same = make_family("random").sample(2, seed)
        np.testing.assert_array_equal(scene.goals, same.goals)
        np.testing.assert_array_equal(scene.start, same.start)
    assert json.loads(paths[0].read_text())["format"] == "mgmm-scene/1"
    assert list((tmp_path / "out").glob(".*")) == []  # no temporary files left
    again = gen.generate("random", 2, [0], tmp_path / "again")
    assert again[0].read_bytes() == paths[0].read_bytes()


@pytest.mark.parametrize("family, grid, match", [
    ("forest", 3, "unknown family 'forest'"),
    ("maze", 5, "--grid"),
    ("maze", 1, "--grid"),
])
def test_generate_refuses_bad_input(tmp_path, family, grid, match):
    with pytest.raises(MgmmError, match=match):
        gen.generate(family, grid, [0], tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_cli_bad_input_is_one_line_exit_2(tmp_path, capsys):
    for argv in (["--family", "forest", "--grid", "3"], ["--family", "maze", "--grid", "x"],
                 ["--family", "maze", "--grid", "3", "--seeds", "9-2"],
                 ["--family", "maze", "--grid", "3", "--seeds", "-4"]):
        assert gen.main([*argv, "--out", str(tmp_path / "o"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert gen.main(["--family", "maze", "--grid", "2", "--out", str(blocker), "--quiet"]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_module_runs_without_runtime_warning(tmp_path):
    """`python -m` of a module that `import mgmm_jax` already loaded warns; this one must not."""
    out = tmp_path / "storage-9"
    run = subprocess.run(
        [sys.executable, "-W", "error::RuntimeWarning", "-m", "mgmm_jax.generate",
         "--family", "storage", "--grid", "3", "--seeds", "0-1", "--out", str(out)],
        capture_output=True, text=True, cwd=ROOT, timeout=300, check=False)
    assert run.returncode == 0, run.stderr
    assert "RuntimeWarning" not in run.stderr
    assert sorted(p.name for p in out.iterdir()) == ["storage-9-gen-00000.json",
                                                     "storage-9-gen-00001.json"]
    assert "2/2" in run.stderr  # the tqdm progress bar
    assert "wrote 2 scenes" in run.stdout
