"""The benchmark runner: rows, resume and repair, summary, arguments, workers."""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import pytest

from mgmm_jax import bench

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "mgmm_jax" / "data" / "examples"
TEST_DATA = ROOT / "tests" / "data" / "paper-instances"

TIME_LIMIT = "5"


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """A solvable scene, one whose start is invalid for every robot, and a broken file.

    Named so that the cheap ones sort last: the resume test truncates the last row.
    """
    d = tmp_path_factory.mktemp("scenes")
    shutil.copy(EXAMPLES / "random-4-000.json", d / "a-random.json")
    data = json.loads((EXAMPLES / "random-4-000.json").read_text())
    data["name"] = "invalid-start"
    data["start"]["state"] = [0.2, 42.5, 0.0, 0.0, 0.0]  # the rear bumper leaves the bounds
    (d / "b-invalid.json").write_text(json.dumps(data))
    (d / "c-broken.json").write_text('{"format": "mgmm-scene/1", "name": ')
    return d


def _argv(scenes, out, *extra):
    return ["--scenes", str(scenes), str(scenes / "c-broken.json"), "--planners", "dromos",
            "--robots", "car", "--seeds", "0", "--time-limit", TIME_LIMIT, "--workers", "1",
            "--no-pin", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def results(scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("results") / "results.csv"
    assert bench.main(_argv(scenes, out, "--no-summary")) == 0
    return out


def test_one_row_per_run_with_the_formats_columns(results):
    with open(results, newline="") as fh:
        header = next(csv.reader(fh))
    assert header[:11] == ["scene", "family", "goals", "instance", "robot", "planner", "seed",
                           "solved", "runtime_s", "length", "reason"]
    assert tuple(header) == bench.COLUMNS
    rows = {r["scene"]: r for r in _rows(results)}
    assert set(rows) == {"random-4-000", "invalid-start", "c-broken"}
    ok = rows["random-4-000"]
    assert (ok["family"], ok["goals"], ok["robot"], ok["planner"], ok["seed"]) == (
        "random", "3", "car", "dromos", "0")
    assert ok["warm"] == "0" and ok["time_limit"] == TIME_LIMIT
    assert 0 < float(ok["runtime_s"]) < 3 * float(TIME_LIMIT)
    if ok["solved"] == "1":
        assert float(ok["length"]) > 0 and ok["reason"] == ""
        assert float(ok["time_sdf"]) > 0 and int(ok["iterations"]) > 0
    else:
        assert ok["length"] == "" and ok["reason"]
    bad = rows["invalid-start"]
    assert (bad["solved"], bad["reason"], bad["length"]) == ("0", "invalid_start", "")
    assert bad["goals"] == "3"
    broken = rows["c-broken"]
    assert (broken["solved"], broken["reason"]) == ("0", "scene_error")


def test_resume_skips_done_runs_and_repairs_a_truncated_line(scenes, results, capsys):
    before = _rows(results)
    assert bench.main(_argv(scenes, results, "--no-summary")) == 0
    assert "3 already in" in capsys.readouterr().err
    assert _rows(results) == before

    text = results.read_text()
    results.write_text(text[:-15])  # a crash in the middle of writing the last row
    assert bench.main(_argv(scenes, results, "--no-summary")) == 0
    err = capsys.readouterr().err
    assert "truncated" in err and "2 already in" in err
    after = _rows(results)
    assert len(after) == len(before)
    assert results.read_text().endswith("\n")
    assert {r["scene"] for r in after} == {r["scene"] for r in before}
    assert all(len(r) == len(bench.COLUMNS) and None not in r.values() for r in after)


def test_results_file_drops_bad_lines_and_updates_columns(tmp_path):
    path = tmp_path / "old.csv"
    path.write_text("scene,robot,planner,seed,solved\n"
                    "s1,car,dromos,0,1\n"
                    "s2,car,dromos\n"
                    "s3,car,dromos,0,0\n"
                    "s4,car,dr")
    logged = []
    out = bench.ResultsFile(path, 10.0, log=logged.append)
    out.close()
    assert out.done == {("s1", "car", "dromos", "0"), ("s3", "car", "dromos", "0")}
    assert len(logged) == 2
    rows = _rows(path)
    assert [r["scene"] for r in rows] == ["s1", "s3"]
    assert tuple(rows[0]) == bench.COLUMNS


def test_results_file_refuses_another_time_limit_and_foreign_csv(results, tmp_path):
    with pytest.raises(bench.BenchError, match="time limit"):
        bench.ResultsFile(results, 7.0)
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    with pytest.raises(bench.BenchError, match="not a bench results file"):
        bench.ResultsFile(other, 10.0)


def test_summary_table(results, capsys):
    text = bench.summarize(results)
    lines = text.splitlines()
    assert lines[0].startswith("| family | goals | robot | planner | runs | solved % |")
    assert "| time warm |" in lines[0] and "| pub length | ratio |" in lines[0]
    assert any(ln.startswith("| random | 3 | car | dromos | 2 |") for ln in lines)
    assert bench.main(["--summary-only", str(results)]) == 0
    assert capsys.readouterr().out.startswith("| family | goals |")


def test_summary_medians_and_published_ratio(tmp_path):
    path = tmp_path / "r.csv"
    base = {"family": "maze", "goals": "8", "robot": "car", "planner": "dromos",
            "time_limit": "10"}
    rows = [
        {**base, "scene": "m1", "seed": "0", "solved": "1", "length": "110", "runtime_s": "9",
         "warm": "0", "published_solved": "1", "published_length": "100",
         "published_time": "0.4"},
        {**base, "scene": "m2", "seed": "0", "solved": "1", "length": "90", "runtime_s": "0.5",
         "warm": "1", "published_solved": "1", "published_length": "100",
         "published_time": "0.6"},
        {**base, "scene": "m3", "seed": "0", "solved": "0", "reason": "time_limit",
         "runtime_s": "10", "warm": "1", "published_solved": "0"},
    ]
    bench._write_csv_atomic(path, rows)
    line = next(ln for ln in bench.summarize(path).splitlines() if ln.startswith("| maze"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    # runs, solved %, pub solved %, length, pub length, ratio, warm, cold, pub time
    assert cells[4:13] == ["3", "66.7", "66.7", "100.0", "100.0", "1.000", "5.250", "9.000",
                           "0.500"]


@pytest.mark.parametrize("argv", [
    ["--planners", "nope", "--scenes", "x", "--out", "o.csv"],
    ["--scenes", "/does/not/exist", "--out", "o.csv"],
    ["--scenes", str(EXAMPLES)],
    ["--out", "o.csv"],
    ["--scenes", str(EXAMPLES), "--grids", "2", "--out", "o.csv"],
    ["--published", "/does/not/exist", "--out", "o.csv"],
    ["--published", str(TEST_DATA), "--instances", "9-x", "--out", "o.csv"],
    ["--published", str(TEST_DATA), "--families", "maze", "--grids", "2", "--out", "o.csv"],
    ["--scenes", str(EXAMPLES), "--time-limit", "0", "--out", "o.csv"],
    ["--scenes", str(EXAMPLES), "--workers", "0", "--out", "o.csv"],
    ["--summary-only", "/does/not/exist.csv"],
])
def test_bad_arguments_exit_2_with_one_line(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert bench.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m mgmm_jax.bench: error: ") and "\n" not in err
    assert not (tmp_path / "o.csv").exists()


def test_parse_int_ranges():
    assert bench.parse_int_ranges(["100-102", "7", "101"], "x") == [100, 101, 102, 7]
    with pytest.raises(bench.BenchError):
        bench.parse_int_ranges(["5-3"], "x")


def test_published_folder_runs_without_conversion(tmp_path, scenes):
    out = tmp_path / "pub.csv"
    before = os.sched_getaffinity(0)
    assert bench.main(["--published", str(TEST_DATA), "--families", "random", "--grids", "2",
                       "--instances", "0", "--time-limit", TIME_LIMIT, "--workers", "1",
                       "--out", str(out), "--no-summary"]) == 0
    assert os.sched_getaffinity(0) == before  # pinned while running, restored after
    (row,) = _rows(out)
    assert (row["scene"], row["family"], row["goals"], row["instance"]) == (
        "random-4-000", "random", "3", "0")
    assert float(row["time_load"]) > 0
    assert float(row["runtime_s"]) >= float(row["time_load"])


def test_published_results_attached(shared_root):
    pub = bench.PublishedResults(shared_root)
    f = pub.fields("dromos", "car", "random", 2, 100)
    assert f["published_solved"] == 1 and float(f["published_length"]) > 0
    assert float(f["published_time"]) > 0
    assert pub.fields("dromos", "snake", "random", 2, 100) == {}
    data = json.loads((EXAMPLES / "random-4-000.json").read_text())
    assert bench._match_published(shared_root, "random-4-000", "random", data) == (
        "random", 2, 0)
    assert bench._match_published(shared_root, "random-4-001", "random", data) is None


def test_spawned_workers_are_pinned_and_count_cold_runs(scenes, tmp_path):
    """Two spawned workers (cheap runs: the start is invalid, so nothing compiles)."""
    out = tmp_path / "w.csv"
    assert bench.main(["--scenes", str(scenes / "b-invalid.json"), "--robots", "car", "snake",
                       "--seeds", "0-2", "--workers", "2", "--out", str(out),
                       "--no-summary"]) == 0
    rows = _rows(out)
    assert len(rows) == 6 and {r["reason"] for r in rows} == {"invalid_start"}
    workers = {r["worker"] for r in rows}
    assert workers <= {str(c) for c in bench._cores(2)}
    if len(set(bench._cores(2))) < 2:
        return  # one core: both workers share it, so the worker column cannot tell them apart
    # every worker's first run of each (planner, robot) is cold, and only that one
    cold = {(r["worker"], r["robot"]) for r in rows if r["warm"] == "0"}
    assert len(cold) == sum(r["warm"] == "0" for r in rows)
    assert cold == {(r["worker"], r["robot"]) for r in rows}
