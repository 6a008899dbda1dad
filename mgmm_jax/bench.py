"""Benchmark runner: every (scene, planner, robot, seed) through `plan`, one CSV row per run.

    python -m mgmm_jax.bench --scenes DIR... --planners dromos sequential-rrt \\
        --robots car snake --seeds 0 --out results.csv
    python -m mgmm_jax.bench --published ../shared/data/paper-instances \\
        --families random maze --grids 2 3 --instances 100-199 --out results.csv
    python -m mgmm_jax.bench --summary-only results.csv

Scenes come from `mgmm-scene/1` files (`--scenes`, folders searched recursively) or straight
from the published folder (`--published` without `--scenes`). The CSV is the results format
of docs/formats.md (`scene, family, goals, instance, robot, planner, seed, solved, runtime_s,
length, reason`) plus free columns: `warm` (0 for a worker's first run of a (planner, robot),
which compiles the kernels), the time limit, per-stage times, search counters, the core the run
was pinned to and, for car runs on published instances, the published C++ result of that
instance. Rows are appended one at a time and flushed, so a killed run loses at most the run
in flight; running the same command again resumes it (done runs are skipped, a truncated last
line is dropped).

Runs go to `--workers` processes (default: one per available core), each started pinned to
its own core: XLA's intra-op threads slow small calls down 4-5x on 2 cores
(docs/performance.md), and two pinned processes give ~2x. Workers use the 'spawn' start
method, so no jax state is inherited, and the persistent compilation cache, so only the first
worker ever compiles a kernel. `--workers 1` runs in this process.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import re
import statistics
import sys
import tempfile
import time
import traceback
from collections import defaultdict, deque
from pathlib import Path

from mgmm_jax.cache import enable_compilation_cache  # every worker turns the cache on

PLANNERS = ("dromos", "sequential-rrt")  # mgmm_jax.planners.PLANNER_NAMES, without importing jax
ROBOTS = ("car", "snake")
FAMILY_ORDER = ("random", "curve", "maze", "storage", "any")
GRIDS = (2, 3, 4)
DEFAULT_PUBLISHED = Path(__file__).resolve().parents[1].parent / "shared/data/paper-instances"

KEY = ("scene", "robot", "planner", "seed")
COLUMNS = (
    "scene", "family", "goals", "instance", "robot", "planner", "seed", "solved", "runtime_s",
    "length", "reason",
    # free columns
    "warm", "time_limit", "time_load", "time_sdf", "time_roadmap", "time_tours", "time_search",
    "time_verify", "iterations", "tree_size", "groups", "extensions", "rescues", "time_rescue",
    "worker",
    "published_solved", "published_length", "published_time",
)
STAT_COLUMNS = ("time_sdf", "time_roadmap", "time_tours", "time_search", "time_verify",
                "iterations", "tree_size", "groups", "extensions", "rescues", "time_rescue")
_PUBLISHED_NAME = re.compile(r"(random|curve|maze|storage)-(4|9|16)-(\d+)")


class BenchError(Exception):
    """A bad argument or input file: reported as one line, exit code 2."""


# --------------------------------------------------------------------------- tasks


@dataclasses.dataclass(frozen=True)
class Task:
    """One run. `source` is a scene file, or None for `published` = (root, family, grid, index).

    `static` holds the row fields known before the run (scene, family, goals, instance,
    published_*), so a worker gets only what it needs and the parent fills the row.
    """

    scene: str
    robot: str
    planner: str
    seed: int
    source: str | None
    published: tuple | None
    static: tuple  # ((column, value), ...)

    @property
    def key(self) -> tuple:
        return (self.scene, self.robot, self.planner, str(self.seed))


def parse_int_ranges(values, what: str) -> list[int]:
    """`["100-199", "7"]` -> [100, ..., 199, 7] (in order, duplicates dropped)."""
    out: list[int] = []
    for value in values:
        for part in str(value).replace(",", " ").split():
            m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
            if not m:
                raise BenchError(f"{what}: {part!r} is not an integer or a range like 100-199")
            lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
            if hi < lo:
                raise BenchError(f"{what}: empty range {part!r}")
            out.extend(range(lo, hi + 1))
    return list(dict.fromkeys(out))


def _scene_files(paths) -> list[tuple[Path, dict | None]]:
    """(path, parsed JSON or None when unreadable) of every scene under `paths`, sorted.

    Files named directly are always kept (a bad one becomes a `scene_error` row); JSON found in
    a folder that is not `mgmm-scene/1` (solutions, configs) is skipped.
    """
    found: dict[Path, dict | None] = {}
    for arg in paths:
        p = Path(arg)
        if p.is_dir():
            files, named = sorted(p.rglob("*.json")), False
        elif p.is_file():
            files, named = [p], True
        else:
            raise BenchError(f"--scenes: {arg}: no such file or folder")
        for f in files:
            try:
                data = json.loads(f.read_text())
            except (OSError, ValueError):
                data = None
            is_scene = isinstance(data, dict) and data.get("format") == "mgmm-scene/1"
            if named or is_scene or data is None:
                found.setdefault(f.resolve(), data if is_scene else None)
    if not found:
        raise BenchError(f"--scenes: no mgmm-scene/1 files under {' '.join(map(str, paths))}")
    return sorted(found.items())


class PublishedResults:
    """Published C++ results per instance, read once per (planner, family, grid)."""

    def __init__(self, root: Path | None):
        self.root = root if root and (Path(root) / "Results").is_dir() else None
        self._cache: dict = {}

    def fields(self, planner: str, robot: str, family: str, grid: int, index: int) -> dict:
        """published_* of one instance; {} where nothing is published (snake, MGMM, ...).

        An instance without a line counts as a published failure: the result files leave
        out some failed runs (their README).
        """
        from mgmm_jax.world.published import RESULT_PLANNERS, published_by_instance

        if self.root is None or robot != "car" or planner not in RESULT_PLANNERS:
            return {}
        k = (planner, family, grid)
        if k not in self._cache:
            try:
                self._cache[k] = published_by_instance(self.root, planner, family, grid)
            except OSError:
                self._cache[k] = None
        rows = self._cache[k]
        if rows is None:
            return {}
        r = rows.get(index)
        if r is None:
            return {"published_solved": 0}
        solved = int(r["status"] == 1)
        return {"published_solved": solved,
                "published_length": _fmt(r["distance"]) if solved else "",
                "published_time": _fmt(r["solve_time"])}


def _match_published(root: Path | None, name: str, family, data: dict) -> tuple | None:
    """(family, grid, index) when a scene file is a converted published instance of `root`.

    The name says which one (`maze-9-017`); the start and goal centres must agree.
    """
    from mgmm_jax.world.published import published_paths, read_published_instance

    m = _PUBLISHED_NAME.fullmatch(name)
    if root is None or not m or (family and family != m.group(1)):
        return None
    fam, grid, index = m.group(1), math.isqrt(int(m.group(2))), int(m.group(3))
    inst = published_paths(root, fam, grid, index)[1]
    if not inst.is_file():
        return None
    try:
        start, goals = read_published_instance(inst)
        s = [float(v) for v in data["start"]["state"][:2]]
        g = sorted((round(float(x["center"][0]), 3), round(float(x["center"][1]), 3))
                   for x in data["goals"])
    except Exception:  # noqa: BLE001 - any malformed field: simply not a match
        return None
    pub_g = sorted((round(float(x), 3), round(float(y), 3)) for x, y in goals[:, :2])
    if [round(v, 3) for v in s] != [round(float(v), 3) for v in start] or g != pub_g:
        return None
    return fam, grid, index


def build_tasks(args, results_root: Path | None) -> list[Task]:
    """Every (scene, robot, planner, seed) of the command line, in run order."""
    pub = PublishedResults(results_root)
    seeds = parse_int_ranges(args.seeds, "--seeds")
    combos = [(p, r) for p in args.planners for r in args.robots]
    scenes = []  # (name, source, published, static)
    if args.scenes:
        names: dict[str, Path] = {}
        for path, data in _scene_files(args.scenes):
            data = data or {}
            name = str(data.get("name") or path.stem)
            if name in names:
                raise BenchError(f"--scenes: scene name {name!r} is in both {names[name]} and "
                                 f"{path}; names key the results, so they must be unique")
            names[name] = path
            family = data.get("family") or ""
            goals = data.get("goals")
            match = _match_published(results_root, name, family, data)
            static = {"scene": name, "family": family,
                      "goals": len(goals) if isinstance(goals, list) else "",
                      "instance": match[2] if match else ""}
            scenes.append((name, str(path), None, static, match))
    else:
        from mgmm_jax.world.published import published_paths

        root = Path(args.published)
        for family in args.families:
            for grid in args.grids:
                for index in args.instances:
                    for p in published_paths(root, family, grid, index):
                        if not p.is_file():
                            raise BenchError(f"--published: {p}: no such file (family {family},"
                                             f" grid {grid}, instance {index})")
        sel = [(i, f, g) for i in args.instances for f in args.families for g in args.grids]
        for index, family, grid in sel:
            name = f"{family}-{grid * grid}-{index:03d}"
            static = {"scene": name, "family": family, "goals": grid * grid - 1,
                      "instance": index}
            scenes.append((name, None, (str(root), family, grid, index), static,
                           (family, grid, index)))
    tasks = []
    for seed in seeds:
        for name, source, published, static, match in scenes:
            for planner, robot in combos:
                fields = dict(static)
                if match:
                    fields.update(pub.fields(planner, robot, *match))
                tasks.append(Task(name, robot, planner, seed, source, published,
                                  tuple(fields.items())))
    return tasks


# --------------------------------------------------------------------------- one run


def _fmt(value) -> str:
    if value is None or value == "":
        return ""
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else ""
    try:
        import numpy as np

        if isinstance(value, np.floating):
            return _fmt(float(value))
        if isinstance(value, np.integer):
            return str(int(value))
    except ImportError:
        pass
    return " ".join(str(value).split())  # one CSV line per row: no newlines in a field


class Runner:
    """Runs tasks in the current process, remembering which (planner, robot) are compiled."""

    def __init__(self, time_limit: float, core: int | None):
        self.time_limit = time_limit
        self.core = core
        self._seen: set = set()

    def run(self, task: Task) -> dict:
        """The measured fields of one run (the parent adds `task.static`).

        Raises whatever `plan` raises other than SceneError and PlanningError, which are
        rows (`scene_error`, `invalid_start`).
        """
        import mgmm_jax as mg
        from mgmm_jax.world.published import load_published_instance

        combo = (task.planner, task.robot)
        row = {"warm": int(combo in self._seen), "time_limit": _fmt(float(self.time_limit)),
               "worker": "" if self.core is None else self.core}
        self._seen.add(combo)
        t0 = time.perf_counter()
        t_load = 0.0
        try:
            if task.published is not None:
                # The load is part of the run, as a file read is when `plan` gets a path.
                scene = load_published_instance(*task.published)
                t_load = time.perf_counter() - t0
                row["time_load"] = _fmt(t_load)
                sol = mg.plan(scene, task.robot, task.planner, task.seed,
                              max(self.time_limit - t_load, 0.0))
            else:
                sol = mg.plan(task.source, task.robot, task.planner, task.seed,
                              self.time_limit)
        except mg.PlanningError:
            row.update(solved=0, reason="invalid_start",
                       runtime_s=_fmt(time.perf_counter() - t0))
            return row
        except mg.SceneError as exc:
            row.update(solved=0, reason="scene_error", runtime_s=_fmt(time.perf_counter() - t0),
                       message=str(exc))
            return row
        row.update(solved=int(sol.solved), runtime_s=_fmt(sol.runtime_s + t_load),
                   length=_fmt(float(sol.length)) if sol.solved else "",
                   reason="" if sol.solved else (sol.reason or "unsolved"))
        for c in STAT_COLUMNS:
            if c in sol.stats:
                row[c] = _fmt(sol.stats[c])
        return row


def _run_safely(runner: Runner, task: Task):
    """("row", fields) or ("error", traceback text): a bug in one run must not end the bench."""
    try:
        return "row", runner.run(task)
    except Exception:  # noqa: BLE001
        return "error", traceback.format_exc()


def _worker_main(conn, core: int, time_limit: float) -> None:
    """A worker process: pinned (again) to `core`, then runs what the parent sends."""
    # The parent started this process with its affinity set to `core` alone, so it was
    # pinned before any import; jax's CPU backend (and its thread pool) starts lazily, here.
    os.sched_setaffinity(0, {core})
    enable_compilation_cache()
    runner = Runner(time_limit, core)
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                break
            tid, task = msg
            conn.send((tid, *_run_safely(runner, task)))
    except (KeyboardInterrupt, EOFError, BrokenPipeError):
        pass


# --------------------------------------------------------------------------- results file


def _read_csv(path: Path):
    """(header, rows as dicts, problems) of a results file; a truncated last line is dropped."""
    text = ""
    if path.exists():
        with open(path, newline="") as fh:
            text = fh.read()
    lines = text.split("\n")
    problems = []
    if lines[-1] != "":
        problems.append(f"dropped a truncated last line ({len(lines[-1])} characters)")
    lines = [ln for ln in lines[:-1] if ln.strip()]
    if not lines:
        return None, [], problems
    parsed = list(csv.reader([ln + "\n" for ln in lines]))
    header, rows = parsed[0], []
    for n, fields in enumerate(parsed[1:], start=2):
        if len(fields) != len(header):
            problems.append(f"dropped line {n}: {len(fields)} fields, header has {len(header)}")
            continue
        rows.append(dict(zip(header, fields)))
    return header, rows, problems


def _write_csv_atomic(path: Path, rows) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(COLUMNS)
            for r in rows:
                w.writerow([r.get(c, "") for c in COLUMNS])
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class ResultsFile:
    """The output CSV: existing runs are read (and the file repaired), new rows appended."""

    def __init__(self, path, time_limit: float, log=print):
        import fcntl

        self.path = Path(path)
        header, rows, problems = _read_csv(self.path)
        if header is not None and not set(KEY) <= set(header):
            raise BenchError(f"--out: {self.path} is not a bench results file (header "
                             f"{','.join(header[:6])}...)")
        limits = {r.get("time_limit") for r in rows} - {"", None}
        if limits and limits != {_fmt(float(time_limit))}:
            raise BenchError(f"--out: {self.path} holds runs with time limit "
                             f"{','.join(sorted(limits))} s, not {time_limit:g}; use the same "
                             "--time-limit or another --out")
        for p in problems:
            log(f"{self.path}: {p}")
        if header is None or problems or tuple(header) != COLUMNS:
            _write_csv_atomic(self.path, rows)  # a fresh file, a repair or a column update
        self.done = {tuple(r[k] for k in KEY) for r in rows}
        self._fh = open(self.path, "a", newline="")  # noqa: SIM115 - held until close()
        try:
            fcntl.flock(self._fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._fh.close()
            raise BenchError(f"--out: {self.path} is being written by another bench") from None
        self._writer = csv.writer(self._fh, lineterminator="\n")

    def append(self, row: dict) -> None:
        self._writer.writerow([_fmt(row.get(c, "")) for c in COLUMNS])
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


# --------------------------------------------------------------------------- progress


class Progress:
    """done/total, elapsed, ETA and solved so far on stderr: a `\\r` line on a terminal, else
    a line every `every` runs."""

    def __init__(self, total: int, skipped: int, every: int = 20, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.total, self.skipped, self.every = total, skipped, max(1, every)
        self.done = self.solved = self.errors = 0
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, solved: bool | None) -> None:
        """One finished run (solved None: an error, no row)."""
        self.done += 1
        self.solved += bool(solved)
        self.errors += solved is None
        if self.tty:
            self.draw()
        elif self.done % self.every == 0 or self.done == self.total:
            print(self.line(), file=self.stream, flush=True)

    def line(self) -> str:
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else float("nan")
        pct = 100.0 * self.solved / self.done if self.done else 0.0
        s = (f"[{self.done}/{self.total}] {_hms(el)} elapsed, ETA {_hms(eta)}, "
             f"solved {self.solved}/{self.done} ({pct:.0f}%)")
        if self.errors:
            s += f", {self.errors} errors"
        if self.skipped:
            s += f", {self.skipped} done before"
        return s

    def draw(self, force: bool = False) -> None:
        now = time.perf_counter()
        if self.tty and (force or now - self._last > 0.2):
            self._last = now
            self.stream.write("\r" + self.line().ljust(79) + " ")
            self.stream.flush()

    def message(self, text: str) -> None:
        """A line that must not be overwritten by the bar."""
        if self.tty:
            self.stream.write("\r" + " " * 81 + "\r")
        print(text, file=self.stream, flush=True)
        self.draw(force=True)

    def close(self) -> None:
        if self.tty:
            self.draw(force=True)
            self.stream.write("\n")
            self.stream.flush()


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    s = round(seconds)
    if s >= 3600:
        return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
    return f"{s // 60}:{s % 60:02d}"


# --------------------------------------------------------------------------- running


def _cores(n_workers: int) -> list[int]:
    avail = sorted(os.sched_getaffinity(0))
    return [avail[i % len(avail)] for i in range(n_workers)]


def run_in_process(tasks, time_limit, on_result, pin: bool = True) -> None:
    """All tasks here, in order, pinned to the first available core while running."""
    old = os.sched_getaffinity(0)
    core = _cores(1)[0] if pin else None
    if pin:
        os.sched_setaffinity(0, {core})
    try:
        enable_compilation_cache()
        runner = Runner(time_limit, core)
        for task in tasks:
            on_result(task, *_run_safely(runner, task))
    finally:
        if pin:
            os.sched_setaffinity(0, old)


def run_in_workers(tasks, time_limit, n_workers, on_result, tick=lambda: None) -> None:
    """Tasks spread over `n_workers` spawned processes, worker i pinned to core i.

    A worker that dies or hangs (no answer within time limit + 300 s) is replaced and its
    task reported as an error (no row, so a rerun retries it).
    """
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    pending = deque(enumerate(tasks))
    workers: dict[int, dict] = {}
    hang_s = time_limit + 300.0
    failures = 0

    def start(wid: int, core: int) -> None:
        parent, child = ctx.Pipe()
        old = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {core})  # the child inherits it from its first instruction
        try:
            proc = ctx.Process(target=_worker_main, args=(child, core, time_limit),
                               name=f"bench-worker-{wid}", daemon=True)
            proc.start()
        finally:
            os.sched_setaffinity(0, old)
        child.close()
        workers[wid] = {"proc": proc, "conn": parent, "core": core, "task": None, "t": 0.0}

    def feed(w: dict) -> None:
        if pending:
            tid, task = pending.popleft()
            w["task"], w["t"] = (tid, task), time.perf_counter()
            w["conn"].send((tid, task))
        else:
            w["task"] = None

    for wid, core in enumerate(_cores(n_workers)):
        start(wid, core)
    try:
        for w in workers.values():
            feed(w)
        while any(w["task"] is not None for w in workers.values()):
            by_handle = {}
            for wid, w in workers.items():
                if w["task"] is not None:
                    by_handle[w["conn"]] = wid
                    by_handle[w["proc"].sentinel] = wid
            ready = wait(list(by_handle), timeout=0.5)
            tick()
            for handle in ready:
                wid = by_handle[handle]
                w = workers[wid]
                if w["task"] is None:
                    continue
                if handle is w["conn"]:
                    try:
                        _tid, kind, payload = w["conn"].recv()
                    except (EOFError, OSError):
                        continue  # the sentinel reports the death
                    on_result(w["task"][1], kind, payload)
                    failures = 0
                    feed(w)
                elif not w["proc"].is_alive():
                    task = w["task"][1]
                    on_result(task, "error",
                              f"worker on core {w['core']} died (exit code "
                              f"{w['proc'].exitcode}) while running {task.key}")
                    failures += 1
                    if failures >= 3:
                        raise RuntimeError("3 workers in a row died; giving up")
                    w["conn"].close()
                    start(wid, w["core"])
                    feed(workers[wid])
            now = time.perf_counter()
            for wid, w in list(workers.items()):
                if w["task"] is not None and now - w["t"] > hang_s:
                    task = w["task"][1]
                    w["proc"].kill()
                    w["proc"].join()
                    on_result(task, "error", f"no answer after {hang_s:.0f} s; worker on core "
                              f"{w['core']} killed while running {task.key}")
                    w["conn"].close()
                    start(wid, w["core"])
                    feed(workers[wid])
    finally:
        for w in workers.values():
            try:
                w["conn"].send(None)
            except OSError:
                pass
        for w in workers.values():
            w["proc"].join(timeout=5)
            if w["proc"].is_alive():
                w["proc"].kill()
                w["proc"].join()
            w["conn"].close()


# --------------------------------------------------------------------------- summary


def _num(value) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _median(values) -> float | None:
    vals = [v for v in (_num(x) for x in values) if v is not None]
    return statistics.median(vals) if vals else None


def _cell(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def summarize(path) -> str:
    """A markdown table per (family, goals, robot, planner) of a results CSV."""
    path = Path(path)
    if not path.is_file():
        raise BenchError(f"{path}: no such results file")
    header, rows, _ = _read_csv(path)
    if header is None or not set(KEY) <= set(header):
        raise BenchError(f"{path}: not a bench results file")
    groups = defaultdict(list)
    for r in rows:
        groups[(r.get("family", ""), r.get("goals", ""), r["robot"], r["planner"])].append(r)

    def order(k):
        fam, goals, robot, planner = k
        fi = FAMILY_ORDER.index(fam) if fam in FAMILY_ORDER else len(FAMILY_ORDER)
        return fi, fam, _num(goals) or 0, robot, planner

    cols = ["family", "goals", "robot", "planner", "runs", "solved %", "pub solved %", "length",
            "pub length", "ratio", "time warm", "time cold", "pub time", "sdf", "roadmap",
            "tours", "search", "verify"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for k in sorted(groups, key=order):
        g = groups[k]
        solved = [r for r in g if r.get("solved") == "1"]
        pub = [r for r in g if r.get("published_solved") in ("0", "1")]
        both = [r for r in solved if r.get("published_solved") == "1"
                and _num(r.get("length")) and _num(r.get("published_length"))]
        warm = [r for r in g if r.get("warm") == "1"]
        cold = [r for r in g if r.get("warm") == "0"]
        pub_pct = 100.0 * sum(r["published_solved"] == "1" for r in pub) / len(pub) if pub else None
        cells = [k[0] or "-", k[1] or "-", k[2], k[3], str(len(g)),
                 f"{100.0 * len(solved) / len(g):.1f}", _cell(pub_pct, ".1f"),
                 _cell(_median(r.get("length") for r in solved), ".1f"),
                 _cell(_median(r["published_length"] for r in both), ".1f"),
                 _cell(_median(float(r["length"]) / float(r["published_length"])
                               for r in both), ".3f"),
                 _cell(_median(r.get("runtime_s") for r in warm), ".3f"),
                 _cell(_median(r.get("runtime_s") for r in cold), ".3f"),
                 _cell(_median(r.get("published_time") for r in pub), ".3f")]
        for stage in ("time_sdf", "time_roadmap", "time_tours", "time_search", "time_verify"):
            cells.append(_cell(_median(r.get(stage) for r in warm), ".3f"))
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", (f"{len(rows)} runs in {path}. length: median over solved runs; pub length: "
                   "published median over the runs both solved; ratio: median of length / "
                   "published length over those runs; times (s): medians, warm = not a "
                   "worker's first run of its (planner, robot), stages over warm runs; pub: the "
                   "published C++ results (car, Ryzen 9 5900X) on the same instances.")]
    return "\n".join(lines)


# --------------------------------------------------------------------------- command line


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit code 2 from `main`, not the whole usage
        raise BenchError(f"{message} (see --help)")


def _parser() -> argparse.ArgumentParser:
    from mgmm_jax.world.published import PUBLISHED_NAMES

    ap = _Parser(prog="python -m mgmm_jax.bench", description=__doc__.splitlines()[0])
    src = ap.add_argument_group("scenes")
    src.add_argument("--scenes", nargs="+", metavar="PATH",
                     help="mgmm-scene/1 files or folders (searched recursively)")
    src.add_argument("--published", metavar="ROOT",
                     help="the published paper-instances folder: runs its instances when "
                          "--scenes is not given; always the source of the published results "
                          f"(default for those: {DEFAULT_PUBLISHED} when it exists)")
    src.add_argument("--families", nargs="+", choices=sorted(PUBLISHED_NAMES),
                     help="published families (default: all)")
    src.add_argument("--grids", nargs="+", type=int, choices=GRIDS,
                     help="published grid sizes g: g*g points, g*g-1 goals (default: 2 3 4)")
    src.add_argument("--instances", nargs="+", metavar="I",
                     help="published instance indices and ranges, e.g. 100-199 (default: all)")
    ap.add_argument("--planners", nargs="+", choices=PLANNERS, default=["dromos"])
    ap.add_argument("--robots", nargs="+", choices=ROBOTS, default=["car"])
    ap.add_argument("--seeds", nargs="+", default=["0"], metavar="S",
                    help="the seeds to run, values and ranges: `--seeds 0-4` is five seeds "
                         "(default: 0)")
    ap.add_argument("--time-limit", type=float, default=10.0, metavar="S",
                    help="seconds per run, scene reading included (default: 10)")
    ap.add_argument("--out", metavar="CSV", help="results file; an existing one is resumed")
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)),
                    help="worker processes, one pinned per core (default: the available "
                         "cores); 1 runs in this process")
    ap.add_argument("--no-pin", action="store_true",
                    help="do not pin to cores (only with --workers 1)")
    ap.add_argument("--progress-every", type=int, default=20, metavar="N",
                    help="without a terminal, a progress line every N runs (default: 20)")
    ap.add_argument("--summary", action="store_true",
                    help="with --out and no scenes: print the summary of --out and exit")
    ap.add_argument("--no-summary", action="store_true", help="no summary after the run")
    ap.add_argument("--summary-only", metavar="CSV", help="print the summary of CSV and exit")
    return ap


def _check_args(ap, args) -> None:
    if args.time_limit <= 0 or not math.isfinite(args.time_limit):
        ap.error(f"--time-limit: must be a positive number of seconds, not {args.time_limit:g}")
    if args.workers < 1:
        ap.error(f"--workers: must be at least 1, not {args.workers}")
    if args.no_pin and args.workers != 1:
        ap.error("--no-pin: only with --workers 1 (workers are always pinned)")
    if args.scenes and (args.families or args.grids or args.instances):
        ap.error("--families/--grids/--instances select published instances; they do not "
                 "combine with --scenes")
    if not args.scenes and not args.published:
        ap.error("give --scenes or --published (or --summary-only CSV)")
    if not args.out:
        ap.error("--out: the results file is required")
    if args.published and not (Path(args.published) / "Obstacles").is_dir():
        ap.error(f"--published: {args.published}: no Obstacles/ folder; not a published "
                 "instance folder")


def _default_selection(args) -> None:
    """Fill --families/--grids/--instances from what the published folder holds."""
    from mgmm_jax.world.published import PUBLISHED_NAMES

    args.families = list(dict.fromkeys(args.families or PUBLISHED_NAMES))
    args.grids = list(dict.fromkeys(args.grids or GRIDS))
    if args.instances:
        args.instances = parse_int_ranges(args.instances, "--instances")
    else:
        folder = Path(args.published) / "Instances"
        found = set()
        for f in args.families:
            for g in args.grids:
                d = folder / f"{PUBLISHED_NAMES[f]}CarNrGrids{g}"
                found |= {int(p.stem) for p in d.glob("*.txt") if p.stem.isdigit()}
        args.instances = sorted(found)
        if not args.instances:
            raise BenchError(f"--published: no instances of {args.families} grids "
                             f"{args.grids} under {args.published}")


def bench(args, log=None) -> int:
    """Run the benchmark of parsed `args`; 0 when every run gave a row, 1 otherwise."""
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    if args.published:
        results_root = Path(args.published)
    else:
        results_root = DEFAULT_PUBLISHED if (DEFAULT_PUBLISHED / "Results").is_dir() else None
    if not args.scenes:
        _default_selection(args)
    tasks = build_tasks(args, results_root)
    tasks = list({t.key: t for t in tasks}.values())
    out = ResultsFile(args.out, args.time_limit, log=log)
    todo = [t for t in tasks if t.key not in out.done]
    skipped = len(tasks) - len(todo)
    n_workers = max(1, min(args.workers, len(todo)))
    log(f"{len(tasks)} runs ({len(tasks) - len(todo)} already in {args.out}), "
        f"{len(todo)} to do on {n_workers} worker{'s' * (n_workers > 1)}, "
        f"time limit {args.time_limit:g} s")
    progress = Progress(len(todo), skipped, args.progress_every)
    errors = []

    def on_result(task: Task, kind: str, payload) -> None:
        if kind == "row":
            msg = payload.pop("message", None)
            row = {**dict(task.static), "robot": task.robot, "planner": task.planner,
                   "seed": task.seed, **payload}
            out.append(row)
            if msg:
                progress.message(f"{task.key}: {row['reason']}: {msg}")
            progress.update(row["solved"] == 1)
        else:
            errors.append((task.key, payload))
            progress.message(f"error in {task.key} (no row written; a rerun retries it):\n"
                             f"{payload.rstrip()}")
            progress.update(None)

    t0 = time.perf_counter()
    try:
        if not todo:
            pass
        elif n_workers == 1:
            run_in_process(todo, args.time_limit, on_result, pin=not args.no_pin)
        else:
            run_in_workers(todo, args.time_limit, n_workers, on_result, tick=progress.draw)
    finally:
        progress.close()
        out.close()
    log(f"{progress.done} runs in {time.perf_counter() - t0:.1f} s, {progress.solved} solved, "
        f"{len(errors)} errors; results in {args.out}")
    if not args.no_summary:
        print(summarize(args.out), flush=True)
    return 1 if errors else 0


def main(argv=None) -> int:
    ap = _parser()
    try:
        args = ap.parse_args(argv)
        if args.summary_only:
            print(summarize(args.summary_only))
            return 0
        if args.summary and not (args.scenes or args.published):
            if not args.out:
                ap.error("--summary: give --out CSV (or use --summary-only CSV)")
            print(summarize(args.out))
            return 0
        _check_args(ap, args)
        return bench(args)
    except BenchError as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{ap.prog}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `... --summary-only r.csv | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
