"""The results file: the CSV of docs/formats.md, resumable row by row.

Rows are appended one at a time, flushed and fsynced, so a killed benchmark loses at most
the runs in flight; opening the file again reads the done runs (a truncated last line and
lines of the wrong width are dropped, old files gain the new columns) and rewrites it
atomically (mgmm_jax/atomic.py) when anything had to change. Runs that crashed (an
exception from the planner, a worker that died or hung) are rewritten out and run again.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

from mgmm_jax.atomic import atomic_open
from mgmm_jax.errors import MgmmError


class BenchError(MgmmError):
    """A bad argument or input file of the benchmark: reported as one line, exit code 2."""


KEY = ("scene", "robot", "planner", "seed")
CONTRACT_COLUMNS = ("scene", "family", "goals", "instance", "robot", "planner", "seed",
                    "solved", "runtime_s", "length", "reason")
# Stage times and counters copied from `Solution.stats` when the planner reports them.
STAT_COLUMNS = ("time_sdf", "time_roadmap", "time_guide", "time_tours", "time_search",
                "time_verify", "time_memory", "time_map", "compile_s", "iterations",
                "tree_size", "groups", "extensions", "rescues", "time_rescue", "fallback_at",
                "time_fallback")
COLUMNS = (
    *CONTRACT_COLUMNS,
    # free columns (docs/formats.md): readers look them up by name
    "warm", "time_limit", "time_load", *STAT_COLUMNS, "worker", "error",
    "instance_seed", "published_solved", "published_length", "published_time",
)
# `reason` of a row that is an error, not a timing: the scene did not load, the planner
# refused it (`PlanningError`: a start invalid for the robot, too many goals), or the run
# crashed (run again on resume: it may have been the machine). "invalid_start" is what
# older files wrote for a refusal.
SCENE_ERROR, REFUSED, CRASHED = "scene_error", "refused", "crashed"
ERROR_REASONS = (SCENE_ERROR, REFUSED, CRASHED, "invalid_start")
TIME_LIMIT = "time_limit"


def fmt(value) -> str:
    """One CSV field: floats to 6 significant digits, bools as 0/1, no newlines."""
    if value is None or value == "":
        return ""
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else ""
    try:
        import numpy as np

        if isinstance(value, np.floating):
            return fmt(float(value))
        if isinstance(value, np.integer):
            return str(int(value))
    except ImportError:
        pass
    return " ".join(str(value).split())  # one CSV line per row


def is_error(row: dict) -> bool:
    """Whether a row is an error (no timing): see ERROR_REASONS."""
    return bool(row.get("error")) or row.get("reason") in ERROR_REASONS


def read_csv(path) -> tuple[list[str] | None, list[dict], list[str]]:
    """(header, rows as dicts, problems) of a results file; a truncated last line is dropped."""
    path = Path(path)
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
        rows.append(dict(zip(header, fields, strict=True)))
    return header, rows, problems


def write_csv_atomic(path, rows) -> None:
    """A results file of `rows` (dicts; missing columns empty), replacing `path` atomically."""
    with atomic_open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(COLUMNS)
        for r in rows:
            w.writerow([fmt(r.get(c, "")) for c in COLUMNS])


class ResultsFile:
    """The output CSV: existing runs are read (and the file repaired), new rows appended.

    Attributes:
        path: the file.
        done: the KEY tuples (strings) of the runs already in it.
        retried: how many crashed runs were dropped to run again.
    """

    def __init__(self, path, time_limit: float, log=print):
        import fcntl

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # A lock file beside it, taken before reading: the repair replaces the file itself.
        self._lock = open(self.path.parent / f".{self.path.name}.lock", "a")  # noqa: SIM115
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lock.close()
            raise BenchError(f"--out: {self.path} is being written by another bench") from None
        try:
            self._open(time_limit, log)
        except BaseException:
            self._lock.close()
            raise

    def _open(self, time_limit: float, log) -> None:
        header, rows, problems = read_csv(self.path)
        if header is not None and not set(KEY) <= set(header):
            raise BenchError(f"--out: {self.path} is not a bench results file (header "
                             f"{','.join(header[:6])}...)")
        limits = {r.get("time_limit") for r in rows} - {"", None}
        if limits and limits != {fmt(float(time_limit))}:
            raise BenchError(f"--out: {self.path} holds runs with time limit "
                             f"{','.join(sorted(limits))} s, not {time_limit:g}; use the same "
                             "--time-limit or another --out")
        kept = [r for r in rows if r.get("reason") != CRASHED]
        self.retried = len(rows) - len(kept)
        if self.retried:
            problems.append(f"{self.retried} crashed run{'s' * (self.retried > 1)} will run "
                            "again")
        for p in problems:
            log(f"{self.path}: {p}")
        if header is None or problems or tuple(header) != COLUMNS:
            write_csv_atomic(self.path, kept)  # a fresh file, a repair or a column update
        self.done = {tuple(r[k] for k in KEY) for r in kept}
        self._fh = open(self.path, "a", newline="")  # noqa: SIM115 - held until close()
        self._writer = csv.writer(self._fh, lineterminator="\n")

    def append(self, row: dict) -> None:
        """Write one row and make it durable before the next run's result arrives."""
        self._writer.writerow([fmt(row.get(c, "")) for c in COLUMNS])
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()
        self._lock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
