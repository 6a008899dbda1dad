"""One executor layer for batch work (the benchmark, experience generation): `map_tasks`.

    from mgmm_jax.executor import map_tasks
    for out in map_tasks(run_one, tasks, workers=2, timeout_s=60, progress="bench"):
        if out.ok:
            use(out.index, out.value)
        else:
            print(out.index, out.error)

`fn` must be importable by reference (a module-level function, or a `functools.partial` of
one) and the tasks and results picklable: they travel between our own processes by pickle
(never loaded from a file). Outcomes come back as runs finish, in any order; `index` is the
task's position in the input.

Executors:

- ``"process"`` (default): `workers` spawned processes (default: one per available core),
  worker i pinned to core i. XLA's intra-op threads slow small calls down 4-5x on 2 cores
  and no XLA flag turns them off (docs/performance.md), so each worker is pinned before it
  imports jax: the parent sets its own (calling thread's) affinity to the core around the
  `start()` call, so the child runs on that core from its first instruction, and the child
  pins itself again. Workers use the 'spawn' start method (no jax state is inherited) and
  the persistent compilation cache, so only the first worker ever compiles a kernel. A task
  that runs past `timeout_s` is killed with its worker, and a worker that dies (a crash,
  `os._exit`, the OOM killer) is reported as an error Outcome; both workers are replaced and
  the remaining tasks go on. `workers=1` runs everything in this process (pinned to the
  first available core while it runs, `timeout_s` not enforced: nothing can kill a call in
  its own process).
- ``"ray"``: the optional extra (``pip install -e ".[ray]"``). `ray.init(address=...)`:
  a local Ray started in-process by default (`workers` CPUs), an existing cluster with
  `ray_address`. One worker actor per cluster CPU (`num_cpus=1`, at most `workers`), each
  running one task at a time, so that `timeout_s` counts from the task's start (not from
  its submission, nor the seconds a fresh worker spends importing jax); a task past it, or
  a worker that dies, is reported like the process executor's and its actor replaced (no
  retries: a crash is reported once). Each actor pins itself to a core no other worker on
  its machine holds (a lock file per core), or runs unpinned when every core is taken.

Why our own pool rather than `concurrent.futures.ProcessPoolExecutor` (issue 11 asked to
measure; issue 8 to keep it): the standard pool cannot kill one hung task (`Future.cancel`
does nothing once a task runs; the only way out is to terminate the whole pool and lose
every task in flight), it turns one dead worker into `BrokenProcessPool` for every pending
task, and it cannot pin a worker before the worker's first import (its `initializer` runs
after the worker has imported the call's module, i.e. `mgmm_jax` and possibly jax). Speed
(experiments/bench_executor.py: 2 spawned workers each, start-up included), measured on
the shared 2-core development machine at load 8-10 from other jobs, so noisy: 2000 empty
tasks 0.7-0.9 s here against 1.8 s; 1000 tasks sleeping 5 ms 3.3-3.5 s against 3.3-3.7 s;
1000 tasks busy for 5 ms of wall time 9.6-10.8 s against 6.0-8.6 s (a worker pinned to a
core cannot move to whichever core the other jobs leave free). For the bench's runs
(0.05-10 s of jax each) the pinning is worth ~2x (docs/performance.md) and the protocol's
cost is nothing; each worker gets its next task ahead in its pipe, so it never waits for
the parent.
"""

from __future__ import annotations

import dataclasses
import os
import time
import traceback
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence

from mgmm_jax.errors import MgmmError

EXECUTORS = ("process", "ray")
RAY_EXTRA = 'pip install -e ".[ray]"'
# Consecutive worker start failures before the executor gives up (a worker that cannot even
# import `fn` would otherwise fail every task slowly).
_MAX_START_FAILURES = 3


class ExecutorError(MgmmError):
    """A bad executor argument, or workers that cannot start."""


@dataclasses.dataclass(frozen=True)
class Outcome:
    """The result of one task.

    Attributes:
        index: the task's position in the input sequence.
        ok: True when `fn(task)` returned.
        value: `fn(task)` when ok, else None.
        error: one line when not ok: the exception as "Type: message", "timeout after X s"
            or "worker died (exit code N)"; "" when ok.
        seconds: wall time of the task (as the worker measured it; for a timeout or a
            death, as the parent did).
        worker: the core the worker was pinned to (Ray: the core, or the worker's process
            id when unpinned); -1 when run in this process.
        traceback: the full traceback of a task that raised ("" otherwise).
    """

    index: int
    ok: bool
    value: object
    error: str
    seconds: float
    worker: int
    traceback: str = ""


def error_line(exc: BaseException) -> str:
    """An exception as one line, "Type: message" (the form of `Outcome.error`)."""
    msg = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def _call(fn: Callable, task) -> tuple[bool, object, str, float, str]:
    """(ok, value, error, seconds, traceback) of `fn(task)`; never raises an Exception."""
    t0 = time.perf_counter()
    try:
        value = fn(task)
    except Exception as exc:  # noqa: BLE001 - one task's bug must not end the batch
        return False, None, error_line(exc), time.perf_counter() - t0, traceback.format_exc()
    return True, value, "", time.perf_counter() - t0, ""


def available_cores() -> list[int]:
    """The cores this process may run on, sorted."""
    return sorted(os.sched_getaffinity(0))


def worker_cores(n_workers: int) -> list[int]:
    """The core of each of `n_workers` workers: the available cores, round robin."""
    avail = available_cores()
    return [avail[i % len(avail)] for i in range(n_workers)]


# --------------------------------------------------------------------------- progress


class _Progress:
    """A tqdm bar over the outcomes (errors in the postfix), or nothing."""

    def __init__(self, progress, desc: str, total: int):
        self.bar = None
        if progress:
            from tqdm.auto import tqdm

            label = progress if isinstance(progress, str) else desc
            self.bar = tqdm(total=total, desc=label or None, unit="task", dynamic_ncols=True)
        self.errors = 0

    def update(self, out: Outcome) -> None:
        if self.bar is None:
            return
        if not out.ok:
            self.errors += 1
            self.bar.set_postfix(errors=self.errors, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------- entry point


def map_tasks(fn: Callable, tasks: Iterable, *, executor: str = "process",
              workers: int | None = None, timeout_s: float | None = None,
              ray_address: str | None = None, progress=None, desc: str = "",
              pin: bool = True, compilation_cache: bool = True) -> Iterator[Outcome]:
    """Run `fn(task)` for every task; yield Outcomes as they complete (any order).

    Args:
        fn: a module-level function (or a partial of one) of one task.
        tasks: picklable task values; consumed at once.
        executor: "process" (pinned worker processes) or "ray".
        workers: processes (process executor; default: the available cores; 1 runs in this
            process) or the CPUs of a local Ray (default: the available cores).
        timeout_s: seconds after which a running task is killed with its worker and
            reported as "timeout after X s" (None: no limit; not enforced with workers=1).
        ray_address: an existing Ray cluster ("auto", "ray://host:10001"); None starts a
            local Ray in this process.
        progress: True or a label: a tqdm bar on stderr (the label defaults to `desc`).
        desc: what the tasks are, for the bar.
        pin: pin each worker (and this process when workers=1) to one core.
        compilation_cache: turn on jax's persistent compilation cache in every worker.

    Yields:
        One `Outcome` per task. Closing the generator early stops the workers.

    Raises:
        ExecutorError: a bad argument, Ray missing, or workers that keep dying at start.
    """
    tasks = list(tasks)
    if executor not in EXECUTORS:
        raise ExecutorError(f"executor: {executor!r} is not one of {', '.join(EXECUTORS)}")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ExecutorError(f"workers: must be an integer >= 1, not {workers!r}")
    if timeout_s is not None and not (timeout_s > 0):
        raise ExecutorError(f"timeout_s: must be a positive number of seconds, not {timeout_s!r}")
    if executor == "ray":
        gen = _map_ray(fn, tasks, workers, timeout_s, ray_address, compilation_cache)
    else:
        n = workers or len(available_cores())
        n = max(1, min(n, len(tasks)))
        if n == 1:
            gen = _map_in_process(fn, tasks, pin, compilation_cache)
        else:
            gen = _map_processes(fn, tasks, n, timeout_s, pin, compilation_cache)
    bar = _Progress(progress, desc, len(tasks))
    try:
        for out in gen:
            bar.update(out)
            yield out
    finally:
        gen.close()
        bar.close()


# --------------------------------------------------------------------------- in process


def _map_in_process(fn, tasks: Sequence, pin: bool, compilation_cache: bool):
    old = os.sched_getaffinity(0)
    if pin and tasks:
        os.sched_setaffinity(0, {available_cores()[0]})
    try:
        if compilation_cache and tasks:
            from mgmm_jax.cache import enable_compilation_cache

            enable_compilation_cache()
        for i, task in enumerate(tasks):
            ok, value, error, seconds, tb = _call(fn, task)
            yield Outcome(i, ok, value, error, seconds, -1, tb)
    finally:
        if pin:
            os.sched_setaffinity(0, old)


# --------------------------------------------------------------------------- process pool


def _worker_main(conn, fn, core: int | None, compilation_cache: bool) -> None:
    """A worker process: pinned (again) to `core`, then runs what the parent sends.

    Messages to the parent: ("ready",) once, ("start-failed", text) instead when the set-up
    raises, then (index, ok, value, error, seconds, traceback) per task.
    """
    try:
        if core is not None:
            os.sched_setaffinity(0, {core})
        if compilation_cache:
            from mgmm_jax.cache import enable_compilation_cache

            enable_compilation_cache()
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("start-failed", error_line(exc)))
        return
    conn.send(("ready",))
    try:
        while True:
            msg = conn.recv()
            if msg is None:
                break
            index, task = msg
            ok, value, error, seconds, tb = _call(fn, task)
            try:
                conn.send((index, ok, value, error, seconds, tb))
            except Exception as exc:  # noqa: BLE001 - e.g. a value that does not pickle
                conn.send((index, False, None, f"result not sent: {error_line(exc)}", seconds,
                           traceback.format_exc()))
    except (KeyboardInterrupt, EOFError, BrokenPipeError):
        pass


class _Worker:
    __slots__ = ("conn", "core", "proc", "queue", "ready", "t0")

    def __init__(self, proc, conn, core):
        self.proc, self.conn, self.core = proc, conn, core
        self.ready = False
        self.queue: deque[int] = deque()  # the tasks sent to it; the first one runs
        self.t0 = 0.0  # when the first one started

    def stop(self, kill: bool) -> None:
        if kill:
            self.proc.kill()
        self.proc.join(timeout=None if kill else 5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self.conn.close()


# Tasks sent ahead to each worker: the next one waits in its pipe while one runs, so a
# worker never idles for the round trip through the parent (5 ms tasks: ~2x throughput).
_PREFETCH = 2


def _map_processes(fn, tasks: Sequence, n_workers: int, timeout_s, pin: bool,
                   compilation_cache: bool):
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    pending = deque(range(len(tasks)))
    workers: dict[int, _Worker] = {}
    start_failures = 0
    remaining = len(tasks)

    def start(wid: int, core: int) -> None:
        parent, child = ctx.Pipe()
        old = os.sched_getaffinity(0)
        if pin:
            os.sched_setaffinity(0, {core})  # the child inherits it from its first instruction
        try:
            proc = ctx.Process(target=_worker_main,
                               args=(child, fn, core if pin else None, compilation_cache),
                               name=f"mgmm-worker-{wid}", daemon=True)
            proc.start()
        finally:
            if pin:
                os.sched_setaffinity(0, old)
        child.close()
        workers[wid] = _Worker(proc, parent, core)

    def feed(w: _Worker) -> None:
        while pending and len(w.queue) < _PREFETCH:
            i = pending.popleft()
            if not w.queue:
                w.t0 = time.perf_counter()
            w.queue.append(i)
            try:
                w.conn.send((i, tasks[i]))
            except OSError:
                return  # it died: its sentinel reports the task

    def retire(wid: int) -> int:
        """Kill worker `wid` and start its replacement; its queued tasks go back to the
        front of `pending`; returns the task that was running."""
        w = workers[wid]
        running = w.queue.popleft()
        pending.extendleft(reversed(w.queue))
        w.queue.clear()
        w.stop(kill=True)
        start(wid, w.core)
        return running

    try:
        for wid, core in enumerate(worker_cores(n_workers)):
            start(wid, core)
        while remaining:
            by_handle = {}
            for wid, w in workers.items():
                if not w.ready or w.queue:
                    by_handle[w.conn] = wid
                    by_handle[w.proc.sentinel] = wid
            if not by_handle:  # every worker idle, yet tasks remain: cannot happen
                raise ExecutorError("executor: no worker is running and tasks remain")
            wait_s = 0.5
            if timeout_s is not None:
                now = time.perf_counter()
                ends = [w.t0 + timeout_s - now for w in workers.values() if w.queue]
                if ends:
                    wait_s = min(wait_s, max(0.0, min(ends)) + 0.01)
            for handle in wait(list(by_handle), timeout=wait_s):
                wid = by_handle[handle]
                w = workers[wid]
                if handle is not w.conn and handle != w.proc.sentinel:
                    continue  # the worker was replaced in this round
                msg = None
                if handle is w.conn or w.conn.poll():
                    try:
                        msg = w.conn.recv()
                    except (EOFError, OSError):
                        msg = None
                if msg is None:
                    if w.proc.is_alive():
                        continue  # the sentinel fires with the pipe; recv next round
                    w.proc.join()
                    code = w.proc.exitcode
                    if not w.queue:  # died while starting
                        start_failures += 1
                        if start_failures >= _MAX_START_FAILURES:
                            raise ExecutorError(f"executor: {start_failures} workers in a row "
                                                f"died while starting (exit code {code})")
                        w.stop(kill=True)
                        start(wid, w.core)
                    else:
                        seconds = time.perf_counter() - w.t0
                        index = retire(wid)
                        remaining -= 1
                        yield Outcome(index, False, None, f"worker died (exit code {code})",
                                      seconds, w.core)
                elif msg[0] == "ready":
                    w.ready = True
                    start_failures = 0
                    feed(w)
                elif msg[0] == "start-failed":
                    raise ExecutorError(f"executor: a worker could not start: {msg[1]}")
                else:
                    index, ok, value, error, seconds, tb = msg
                    w.queue.popleft()  # == index: a worker answers in order
                    w.t0 = time.perf_counter()  # the next one in its pipe starts now
                    remaining -= 1
                    feed(w)
                    yield Outcome(index, ok, value, error, seconds, w.core, tb)
            if timeout_s is not None:
                now = time.perf_counter()
                for wid, w in list(workers.items()):
                    if w.queue and now - w.t0 > timeout_s:
                        seconds = now - w.t0
                        index = retire(wid)
                        remaining -= 1
                        yield Outcome(index, False, None, f"timeout after {timeout_s:g} s",
                                      seconds, w.core)
    finally:
        for w in workers.values():
            if w.queue or not w.ready:
                w.stop(kill=True)  # a run in flight (closed early or interrupted)
                continue
            try:
                w.conn.send(None)
            except OSError:
                pass
        for w in workers.values():
            if not w.conn.closed:
                w.stop(kill=False)


# --------------------------------------------------------------------------- ray


_RAY_CORE_LOCK = None  # the lock file of the core this Ray worker holds (kept open)
_RAY_WORKER_ID: int | None = None


def _ray_claim_core(compilation_cache: bool) -> int:
    """Pin this Ray worker to a core no other worker on this machine holds; its id."""
    global _RAY_CORE_LOCK, _RAY_WORKER_ID
    if _RAY_WORKER_ID is not None:
        return _RAY_WORKER_ID
    import fcntl
    import tempfile

    _RAY_WORKER_ID = os.getpid()
    for core in available_cores():
        path = os.path.join(tempfile.gettempdir(), f"mgmm_jax-core-{core}.lock")
        fh = open(path, "a")  # noqa: SIM115 - held for the life of the worker
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _RAY_CORE_LOCK = fh
        os.sched_setaffinity(0, {core})
        _RAY_WORKER_ID = core
        break
    if compilation_cache:
        from mgmm_jax.cache import enable_compilation_cache

        enable_compilation_cache()
    return _RAY_WORKER_ID


class _RayWorker:
    """A Ray actor that runs tasks one at a time, pinned to its own core where one is free."""

    def __init__(self, fn, compilation_cache: bool):
        self.fn = fn
        self.worker = _ray_claim_core(compilation_cache)

    def ready(self) -> int:
        return self.worker

    def run(self, task):
        return (*_call(self.fn, task), self.worker)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ExecutorError(f"executor 'ray': Ray is not installed; install the extra with "
                            f"{RAY_EXTRA}") from None
    return ray


def _map_ray(fn, tasks: Sequence, workers, timeout_s, ray_address, compilation_cache: bool):
    # Actors rather than one remote call per task: a task's clock starts when an idle,
    # started worker gets it (a remote call's start is unknown to the driver, and a fresh
    # worker spends seconds importing jax), and a hung task is ended by killing its actor.
    ray = _import_ray()
    if not tasks:
        return
    started_here = False
    if not ray.is_initialized():
        kwargs = {"include_dashboard": False}
        if ray_address is None:
            kwargs["num_cpus"] = workers or len(available_cores())
        with warnings.catch_warnings():
            # Ray starts its processes with subprocess (fork + exec at once), which jax's
            # fork warning cannot tell from a bare fork.
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called",
                                    category=RuntimeWarning)
            try:
                ray.init(address=ray_address, **kwargs)
            except Exception as exc:  # noqa: BLE001 - ConnectionError, ValueError, ...
                where = f"the Ray cluster at {ray_address!r}" if ray_address else "a local Ray"
                raise ExecutorError(f"executor 'ray': cannot start or reach {where}: "
                                    f"{error_line(exc)}") from None
        started_here = True
    actor_cls = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(_RayWorker)
    slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
    if workers is not None:
        slots = min(slots, workers)
    slots = min(slots, len(tasks))
    pending = deque(range(len(tasks)))
    fn_ref = ray.put(fn)
    refs: dict = {}  # ref -> (slot, index or None while starting, t0)
    actors: dict[int, object] = {}
    start_failures = 0

    def start(slot: int) -> None:
        actors[slot] = actor = actor_cls.remote(fn_ref, compilation_cache)
        refs[actor.ready.remote()] = (slot, None, time.perf_counter())

    def feed(slot: int) -> None:
        if pending:
            i = pending.popleft()
            refs[actors[slot].run.remote(tasks[i])] = (slot, i, time.perf_counter())

    def replace(slot: int) -> None:
        ray.kill(actors[slot], no_restart=True)
        start(slot)

    try:
        for slot in range(slots):
            start(slot)
        remaining = len(tasks)
        while remaining:
            wait_s = 0.5
            if timeout_s is not None:
                now = time.perf_counter()
                ends = [t + timeout_s - now for _, i, t in refs.values() if i is not None]
                if ends:
                    wait_s = min(wait_s, max(0.0, min(ends)) + 0.01)
            done, _ = ray.wait(list(refs), num_returns=1, timeout=wait_s)
            for ref in done:
                slot, i, t = refs.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - a crashed worker, a lost node
                    if i is None:
                        start_failures += 1
                        if start_failures >= _MAX_START_FAILURES:
                            raise ExecutorError(f"executor 'ray': {start_failures} workers in a "
                                                f"row failed to start: {error_line(exc)}") from None
                    else:
                        remaining -= 1
                        yield Outcome(i, False, None, _ray_failure(ray, exc),
                                      time.perf_counter() - t, -1)
                    replace(slot)
                    continue
                if i is None:
                    start_failures = 0
                    feed(slot)
                    continue
                ok, value, error, seconds, tb, worker = result
                remaining -= 1
                feed(slot)
                yield Outcome(i, ok, value, error, seconds, worker, tb)
            if timeout_s is not None:
                now = time.perf_counter()
                for ref, (slot, i, t) in list(refs.items()):
                    if i is not None and now - t > timeout_s:
                        del refs[ref]
                        replace(slot)
                        remaining -= 1
                        yield Outcome(i, False, None, f"timeout after {timeout_s:g} s", now - t,
                                      -1)
    finally:
        for actor in actors.values():
            ray.kill(actor, no_restart=True)
        if started_here:
            ray.shutdown()


def _ray_failure(ray, exc: BaseException) -> str:
    """One line for a Ray task that did not return."""
    crashed = tuple(getattr(ray.exceptions, n) for n in ("RayActorError", "WorkerCrashedError",
                                                          "NodeDiedError", "LocalRayletDiedError")
                    if hasattr(ray.exceptions, n))
    if isinstance(exc, crashed):
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        return f"worker died ({type(exc).__name__}{': ' + first if first else ''})"
    return error_line(exc)
