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
        # By identity: two logs that saw the same compilations are equal dataclasses.
        _ACTIVE[:] = [x for x in _ACTIVE if x is not log]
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


def _edge_point_counts(configs=()) -> list[int]:
    """The `n_points` of the edge checks of a roadmap config's length classes and of the
    motion map's one (its `max_edge` / `edge_step`), for the default roadmap and `configs`."""
    from mgmm_jax.planning.roadmap import RoadmapConfig

    out = set()
    for cfg in (RoadmapConfig(), *configs):
        top = math.ceil(cfg.max_edge / cfg.edge_step) + 1
        out |= {min(math.ceil(min(hi, cfg.max_edge) / cfg.edge_step) + 1, top)
                for hi in (2.0, 4.0, math.inf)}
    return sorted(out)


def _warm_steering(sdf, robot, scene, config) -> None:
    """Call `steer_iteration` once at the batch, steps and steering config of `config`."""
    import numpy as np

    from mgmm_jax import pytree
    from mgmm_jax.planning.extend import device_key
    from mgmm_jax.planning.steer import pad_goals, steer_iteration

    search = getattr(config, "search", None) or config.rrt
    b = search.batch
    states = np.repeat(robot.start_state(scene.start).astype(np.float32)[None], b, axis=0)
    steer_iteration(sdf, robot.to_device(), states, states[:, :2] + np.float32(1.0),
                    device_key(0), np.uint32(0), search.steer, search.max_steps,
                    pytree.device(pad_goals(scene.goals)), np.zeros(b, np.float32))


def _small_roadmap(config):
    """`config` with a 500-vertex roadmap for the warm-up plan: the same kernel shapes
    (sampling in fixed batches, every edge-check bucket is warmed above), a fraction of the
    roadmap's time."""
    return replace(config, roadmap=replace(config.roadmap, samples=500))


def _warm_goals(scene):
    """The goals of the classical planners' warm-up plan: the one nearest the start (one goal
    reaches every kernel shape: goals are padded to a fixed count and the tour is host code),
    or the 17 nearest when the scene has more than 16 (the larger padding)."""
    import numpy as np

    d = np.linalg.norm(scene.goals[:, :2] - np.asarray(scene.start)[None, :2], axis=1)
    keep = 1 if scene.n_goals <= 16 else 17
    return scene.goals[np.sort(np.argsort(d, kind="stable")[:keep])]


def _warm_bucketed(scene, sdf, robot, edge_configs=()) -> None:
    """The validity and certification kernels at every row bucket, and the roadmap's edge
    check at every bucket it can reach and every point count."""
    import numpy as np

    from mgmm_jax.planning.roadmap import _edge_clear, half_width
    from mgmm_jax.world.sdf import ROW_BUCKETS, certified_valid, certify, clearances, map_rows

    start = robot.start_state(scene.start).astype(np.float32)
    for m in ROW_BUCKETS:
        states = np.repeat(start[None], m, axis=0)
        certified_valid(sdf, robot, states)
        certify(sdf, robot, states)
        clearances(sdf, robot, states)
        if m < 1024:
            continue  # build_roadmap pads its edge batches to >= 1024 rows (pad_pow2)
        xy = states[:, :2]
        for k in _edge_point_counts(edge_configs):
            # Called as build_roadmap calls it: keywords and a Python float give the
            # same jit cache key.
            map_rows(functools.partial(_edge_clear, sdf, radius=half_width(robot),
                                       n_points=k), xy, xy + 1.0)


# A warm-up plan's limit: long enough to reach every kernel of a plan (they all run in its
# first iterations), short enough that a hard first goal does not hold the caller for long.
WARM_PLAN_LIMIT_S = 30.0


def _warm_one(scene, robot, planner: str, config) -> None:
    """Run what a plan of `scene` with `planner` and `config` runs, on a copy of the scene
    with one goal (nothing scene-bound is kept for the timed run: its SDF and exact world
    are made again). MGMM's search runs on a small roadmap here, with its rollouts: the
    memory's own kernels are `_warm_memory`'s."""
    from mgmm_jax.planners import DromosConfig, MgmmConfig, plan
    from mgmm_jax.planning.roadmap import RoadmapConfig
    from mgmm_jax.world.reach import check_goals, check_start
    from mgmm_jax.world.sdf import scene_sdf

    copy = replace(scene)  # scenes cache their SDF by identity: the timed run builds its own
    sdf = scene_sdf(copy)
    # `plan`'s refusals first (PlanningError), before seconds of compiling for nothing.
    check_start(copy, robot, robot.start_state(copy.start), sdf)
    check_goals(copy, sdf, robot)
    edge_configs = [c for c in vars(config).values()
                    if hasattr(c, "max_edge") and hasattr(c, "edge_step")]
    _warm_bucketed(copy, sdf, robot, edge_configs)
    # The extension kernel at the planner's shape, called as `extend_tree` calls it: a plan
    # that never extends its tree (MGMM's rollouts can solve a scene alone) would leave it
    # to the first timed run that does.
    _warm_steering(sdf, robot, copy, config)
    if isinstance(config, MgmmConfig):
        planner, config = "dromos", DromosConfig(roadmap=config.fallback or RoadmapConfig(),
                                                 search=config.search,
                                                 lookahead=config.lookahead)
    plan(replace(scene, goals=_warm_goals(scene)), robot, planner, seed=0,
         time_limit=WARM_PLAN_LIMIT_S, config=_small_roadmap(config), prepare=False)


def _warm_memory(scene, config) -> None:
    """The memory's retrieval as the plan calls it (`guide.map_prediction`: the config's
    retrieval mode, k and candidates) at this scene's padded shapes (on a copy of the
    scene)."""
    from mgmm_jax.memory.guide import map_prediction

    map_prediction(replace(scene), config.memory, config.k, config.retrieval,
                   config.candidates)


def warm_kernels(robot="car", planners=("dromos", "sequential-rrt"), scene=None,
                 memory=None) -> WarmupReport:
    """Compile every kernel a `plan` of `robot` with `planners` uses on `scene`'s shapes.

    `plan` does this itself before its clock starts (`prepare_plan`), once per process and
    shape; this call does it ahead, for a process that will plan scenes of that size (the
    packaged example random-4-000, in the published 50 x 50 m world, by default).

    Args:
        robot: "car", "snake" or a Robot.
        planners: names from PLANNER_NAMES, each at its default config.
        scene: the warm-up scene (a Scene or a path); default the packaged example.
        memory: for "mgmm": the Memory (or bundle path, or cell name) whose retrieval to
            compile; the warm-up then plans a generated scene of its cell. None: the shipped
            memory of the warm-up scene's cell, skipped (logged) when there is none.

    Returns:
        WarmupReport (seconds, and the compilations it caused).
    """
    from mgmm_jax.errors import MgmmError
    from mgmm_jax.planners import planner_config
    from mgmm_jax.robots.models import make_robot
    from mgmm_jax.world.scene import Scene, load_scene

    t0 = time.perf_counter()
    robot = make_robot(robot) if isinstance(robot, str) else robot.to_numpy()
    base = scene if isinstance(scene, Scene) else load_scene(scene or EXAMPLE)
    with compile_log() as clog:
        for name in planners:
            config, warm = planner_config(name), base
            if name == "mgmm":
                from mgmm_jax.memory.guide import given_memory, resolve_memory

                try:
                    mem = resolve_memory(base) if memory is None else given_memory(memory)
                except MgmmError as exc:  # no memory to warm: the timed run will say so
                    log.info("warm-up of mgmm skipped: %s", exc)
                    continue
                if memory is not None:
                    warm = warm_scene_for(mem)
                config = replace(config, memory=mem)
            prepare_plan(warm, robot, name, config)
    report = WarmupReport(time.perf_counter() - t0, clog)
    log.info("warm-up of %s %s: %.2f s, %d executables (%.2f s compiling or reading the "
             "persistent cache: %d hits, %d misses)", robot.name, ",".join(planners),
             report.seconds, report.compiles, clog.seconds, clog.cache_hits, clog.cache_misses)
    return report


def warm_scene_for(memory):
    """A scene of `memory`'s cell that no benchmark plans (a generated environment of a far
    seed), for compiling the memory's retrieval at its shapes."""
    from mgmm_jax.memory.dataset import parse_cell
    from mgmm_jax.world.families import make_family

    family, grid = parse_cell(memory.cell)
    return make_family(family).sample(grid, 987_654)


# --------------------------------------------------------------------------- before the clock

_PREPARED: set = set()
# Bumped by `clear_compiled`: the keys kept on Memory objects hold it, so older ones miss.
_GENERATION = [0]
# A first compile longer than this is announced (once per shape): a user should know why
# the first plan of a new scene size waits, and that later ones will not.
SLOW_COMPILE_S = 3.0


def _robot_key(robot) -> tuple:
    import jax
    import numpy as np

    leaves = jax.tree_util.tree_leaves(robot)
    return (str(jax.tree_util.tree_structure(robot)),
            tuple((np.shape(x), np.asarray(x).dtype.str) for x in leaves))


def shape_key(scene, robot, planner: str, config) -> tuple:
    """What decides the kernels a plan compiles: the scene's SDF grid shape and goal
    padding, the robot's structure and leaf shapes, the planner and its config (the memory
    apart: its part of the key is kept on the memory itself, `prepare_plan`)."""
    from mgmm_jax.planning.steer import pad_goals
    from mgmm_jax.world.sdf import DEFAULT_CELL, grid_geometry

    _, grid = grid_geometry(scene.bounds, DEFAULT_CELL)
    if hasattr(config, "memory"):
        config = replace(config, memory=None)
    try:
        hash(config)
    except TypeError:  # a setting given as a list, say: its text is as good a key
        config = repr(config)
    return (grid, len(pad_goals(scene.goals)), _robot_key(robot), planner, config)


def prepare_plan(scene, robot, planner: str, config) -> float:
    """Compile, before a plan's clock starts, the kernels `plan(scene, robot, planner,
    config=config)` will call (`_warm_one`), unless this process already did for the same
    `shape_key`, and for MGMM the memory's retrieval (`_warm_memory`), unless it did for the
    same Memory object, k, retrieval mode, candidates and obstacle padding. Turns JAX's
    persistent compilation cache on first (`mgmm_jax.cache`), so that another process reads
    the kernels instead of compiling them. Returns the seconds spent (0.0 when nothing was to
    do); a first compile longer than SLOW_COMPILE_S is announced by a log warning.

    `config` must hold the resolved Memory for "mgmm" (`plan` resolves it first).
    """
    from mgmm_jax.cache import enable_compilation_cache

    key = shape_key(scene, robot, planner, config)
    memory = getattr(config, "memory", None)
    if not hasattr(memory, "predict"):  # no Memory: the timed run says why
        memory = None
    # (where the key is kept, the key, the warm-up and its arguments) still to do
    todo = [] if key in _PREPARED else [(_PREPARED, key, _warm_one,
                                         (scene, robot, planner, config))]
    if memory is not None:
        from mgmm_jax.memory.raster import geometry_sizes, scene_geometry

        # The retrieval's shapes follow the memory and the scene's padded obstacles, and its
        # device arrays are made once per Memory object: the keys are kept on the memory.
        done = vars(memory).setdefault("_prepared_keys", set())
        mkey = (_GENERATION[0], key[:3], config.k, config.retrieval, config.candidates,
                geometry_sizes([scene_geometry(scene, memory.raster)]))
        if mkey not in done:
            todo.append((done, mkey, _warm_memory, (scene, config)))
    if not todo:
        return 0.0
    t = time.perf_counter()
    enable_compilation_cache()
    with compile_log() as clog:
        for done, k, warm, args in todo:
            warm(*args)
            done.add(k)
    seconds = time.perf_counter() - t
    msg = ("compiled the %s kernels for %s (%s, grid %dx%d) in %.1f s before the clock "
           "started: %d executables (persistent cache: %d hits, %d misses); later plans of "
           "this size in this process skip it")
    args = (planner, scene.name, getattr(robot, "name", "robot"), *key[0], seconds,
            len(clog.compiles), clog.cache_hits, clog.cache_misses)
    (log.warning if seconds > SLOW_COMPILE_S else log.info)(msg, *args)
    return seconds


def clear_compiled() -> None:
    """Drop every compiled kernel of this process (`jax.clear_caches`) and what
    `prepare_plan` remembers, and hand the freed memory back to the system: for a long
    process that has planned many kernel shapes (each executable stays in memory). The next
    plan of each shape prepares again (from JAX's persistent cache, where it is on)."""
    import ctypes
    import gc

    import jax

    jax.clear_caches()
    _PREPARED.clear()
    _GENERATION[0] += 1
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: the memory is reused, not returned
        pass
