"""Compile the planning kernels before a timed run, and count compilations.

A plan's kernels see a few fixed shapes only: the 50 x 50 m published world gives one SDF
grid shape, host batches go through `world/sdf.py`'s `ROW_BUCKETS`, the SDF pairs through
fixed chunks, the steering batch is fixed per planner config and goals are padded to 16 (or
31). `warm_kernels` compiles all of them (for one robot and the chosen planners), so that
the first timed `plan` in a process does not spend its time limit compiling; with JAX's
persistent cache warm (`mgmm_jax.cache`) this costs the tracing and a cache read per kernel.

`compile_log` counts the compilations inside a block (tests/test_compile.py uses it to show
that a warm process compiles nothing for a new published scene).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

log = logging.getLogger(__name__)

EXAMPLE = Path(__file__).resolve().parent / "data" / "examples" / "random-4-000.json"

_BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT = "/jax/compilation_cache/cache_hits"
_CACHE_MISS = "/jax/compilation_cache/cache_misses"


@dataclass
class CompileLog:
    """What JAX compiled inside a `compile_log` block.

    Attributes:
        compiles: (function name, seconds) per executable built (an XLA compilation or a
            persistent-cache read: either way a new executable in this process).
        lowerings: jax's "Compiling NAME with global shapes and types ..." lines, which name
            the shapes.
        cache_hits, cache_misses: persistent-cache lookups.
    """

    compiles: list = field(default_factory=list)
    lowerings: list = field(default_factory=list)
    cache_hits: int = 0
    cache_misses: int = 0

    @property
    def seconds(self) -> float:
        return sum(s for _, s in self.compiles)

    def describe(self) -> str:
        lines = [f"{len(self.compiles)} compilations ({self.seconds:.2f} s)"]
        lines += [f"  {m}" for m in self.lowerings] or [f"  {n}" for n, _ in self.compiles]
        return "\n".join(lines)


_ACTIVE: list[CompileLog] = []
_LISTENING = False


def _on_duration(event: str, seconds: float, **kw) -> None:
    if event == _BACKEND_COMPILE:
        for log in _ACTIVE:
            log.compiles.append((kw.get("fun_name", "?"), seconds))


def _on_event(event: str, **kw) -> None:
    for log in _ACTIVE:
        if event == _CACHE_HIT:
            log.cache_hits += 1
        elif event == _CACHE_MISS:
            log.cache_misses += 1


class _LoweringHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if msg.startswith("Compiling "):
            msg = msg.split(". Argument mapping")[0].replace("ShapedArray", "")
            for log in _ACTIVE:
                log.lowerings.append(msg[:600])


@contextlib.contextmanager
def compile_log():
    """Collect the compilations inside the block into a `CompileLog` (nestable)."""
    global _LISTENING
    import jax

    if not _LISTENING:  # jax.monitoring has no public unregister: one listener for good
        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        jax.monitoring.register_event_listener(_on_event)
        _LISTENING = True
    # jax logs each lowering at DEBUG (WARNING under jax_log_compiles); catch it at DEBUG
    # on its own logger only, without letting it through to the root handlers.
    logger = logging.getLogger("jax._src.interpreters.pxla")
    handler = _LoweringHandler(logging.DEBUG)
    old_level, old_prop = logger.level, logger.propagate
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    log = CompileLog()
    _ACTIVE.append(log)
    try:
        yield log
    finally:
        _ACTIVE.remove(log)
        logger.removeHandler(handler)
        logger.setLevel(old_level)
        logger.propagate = old_prop


@dataclass
class WarmupReport:
    """Outcome of `warm_kernels`: wall seconds, and the compilations it caused."""

    seconds: float
    log: CompileLog

    @property
    def compiles(self) -> int:
        return len(self.log.compiles)


def _edge_point_counts() -> list[int]:
    """The `n_points` of the roadmap's edge checks (one per edge length class)."""
    from mgmm_jax.planning.roadmap import RoadmapConfig

    cfg = RoadmapConfig()
    top = math.ceil(cfg.max_edge / cfg.edge_step) + 1
    return sorted({min(math.ceil(min(hi, cfg.max_edge) / cfg.edge_step) + 1, top)
                   for hi in (2.0, 4.0, math.inf)})


def _warm_steering(sdf, robot, scene, planner: str) -> None:
    """Call `steer_iteration` once at `planner`'s batch, steps and steering config."""
    import numpy as np

    from mgmm_jax import pytree
    from mgmm_jax.planners import planner_config
    from mgmm_jax.planning.extend import device_key
    from mgmm_jax.planning.steer import pad_goals, steer_iteration

    config = planner_config(planner)
    search = getattr(config, "search", None) or config.rrt
    b = search.batch
    states = np.repeat(robot.start_state(scene.start).astype(np.float32)[None], b, axis=0)
    steer_iteration(sdf, robot.to_device(), states, states[:, :2] + np.float32(1.0),
                    device_key(0), np.uint32(0), search.steer, search.max_steps,
                    pytree.device(pad_goals(scene.goals)), np.zeros(b, np.float32))


def _small_roadmap(planner: str):
    """`planner`'s default config with a 500-vertex roadmap for the warm-up plan: the same
    kernel shapes (sampling in fixed batches, every edge-check bucket is warmed above), a
    fraction of the roadmap's time."""
    from mgmm_jax.planners import planner_config

    config = planner_config(planner)
    return replace(config, roadmap=replace(config.roadmap, samples=500))


def warm_scene_for(memory):
    """A scene of `memory`'s cell that no benchmark plans (a generated environment of a far
    seed), for compiling the memory's retrieval at its shapes."""
    from mgmm_jax.memory.dataset import parse_cell
    from mgmm_jax.world.families import make_family

    family, grid = parse_cell(memory.cell)
    return make_family(family).sample(grid, 987_654)


def warm_kernels(robot="car", planners=("dromos", "sequential-rrt"), scene=None,
                 memory=None) -> WarmupReport:
    """Compile every kernel a `plan` of `robot` with `planners` uses, at its bucketed shapes.

    Builds the SDF of a small built-in scene (the packaged example random-4-000, in the
    published 50 x 50 m world), runs the validity and certification kernels at every row
    bucket and the roadmap's edge check at every bucket it can reach and every point count,
    then plans that scene once per planner (steering, search and verification kernels; the
    classical planners with its first goal only, on a 500-vertex roadmap: `_small_roadmap`).
    Scenes whose world is not 50 x 50 m have another grid shape and compile once more in
    their first run (pass such a scene as `scene` to warm those shapes instead).

    Cost (car, dromos; the 2-core VM shared by ~7 jobs, so noisy): 3.8-4.3 s wall, 1.3-1.4 s
    CPU with the persistent cache warm, most of it tracing `steer_iteration`; 20-35 s cold.

    Args:
        robot: "car", "snake" or a Robot.
        planners: names from PLANNER_NAMES.
        scene: the warm-up scene (a Scene or a path); default the packaged example.
        memory: for "mgmm": the Memory whose retrieval to compile (its plan runs on a
            generated scene of its cell, `warm_scene_for`); None: the shipped memory of the
            warm-up scene's cell, skipped (logged) when there is none.

    Returns:
        WarmupReport (seconds, and the compilations it caused).
    """
    import numpy as np

    from mgmm_jax.planners import plan
    from mgmm_jax.planning.roadmap import _edge_clear, half_width
    from mgmm_jax.robots.models import make_robot
    from mgmm_jax.world.scene import Scene, load_scene
    from mgmm_jax.world.sdf import (
        ROW_BUCKETS,
        certified_valid,
        certify,
        clearances,
        map_rows,
        scene_sdf,
    )

    t0 = time.perf_counter()
    with compile_log() as clog:
        robot = make_robot(robot) if isinstance(robot, str) else robot
        scene = scene if isinstance(scene, Scene) else load_scene(scene or EXAMPLE)
        sdf = scene_sdf(scene)
        start = robot.start_state(scene.start).astype(np.float32)
        for m in ROW_BUCKETS:
            states = np.repeat(start[None], m, axis=0)
            certified_valid(sdf, robot, states)
            certify(sdf, robot, states)
            clearances(sdf, robot, states)
            if m < 1024:
                continue  # build_roadmap pads its edge batches to >= 1024 rows (pad_pow2)
            xy = states[:, :2]
            for k in _edge_point_counts():
                # Called as build_roadmap calls it: keywords and a Python float give the
                # same jit cache key.
                map_rows(functools.partial(_edge_clear, sdf, radius=half_width(robot),
                                           n_points=k), xy, xy + 1.0)
        for name in planners:
            # The extension kernel at the planner's shape, called as `extend_tree` calls it:
            # a plan that never extends its tree (MGMM's rollouts can solve a scene alone)
            # would leave it to the first timed run that does.
            _warm_steering(sdf, robot, scene, name)
            if name != "mgmm":
                # One goal reaches every kernel shape of the classical planners (goals are
                # padded to a fixed count, the tour is host code) in a fraction of the time.
                plan(replace(scene, goals=scene.goals[:1]), robot, name, seed=0,
                     time_limit=30.0, config=_small_roadmap(name))
                continue
            from mgmm_jax.errors import MgmmError

            try:
                plan(warm_scene_for(memory) if memory is not None else scene, robot, name,
                     seed=0, time_limit=30.0, memory=memory)
            except MgmmError as exc:  # no memory to warm: the timed run will say so
                log.info("warm-up of mgmm skipped: %s", exc)
    report = WarmupReport(time.perf_counter() - t0, clog)
    log.info("warm-up of %s %s: %.2f s, %d executables (%.2f s compiling or reading the "
             "persistent cache: %d hits, %d misses)", robot.name, ",".join(planners),
             report.seconds, report.compiles, clog.seconds, clog.cache_hits, clog.cache_misses)
    return report
