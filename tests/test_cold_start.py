"""`import mgmm_jax` stays cheap: the heavy dependencies load where they are used.

Each check runs in a fresh interpreter (this test process has long imported everything)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("jax", "jaxlib", "scipy", "matplotlib", "pymunk", "flax", "optax")


def _run(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def _loaded(expr: str = "") -> str:
    return ("import json, sys\nimport mgmm_jax as mg\n" + expr +
            f"\nprint(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & "
            f"set({list(HEAVY)!r}))))")


def test_import_loads_no_heavy_dependency():
    assert _run(_loaded()) == []


def test_reading_a_scene_needs_no_jax():
    scene = ROOT / "mgmm_jax" / "data" / "examples" / "maze-9-001.json"
    assert _run(_loaded(f"mg.load_scene({str(scene)!r})")) == []


def test_a_classical_plan_loads_no_flax_optax_or_matplotlib():
    """DROMOS plans and verifies without the memory's (flax, optax) or the pictures'
    (matplotlib) dependencies: they are a cold start's import time for nothing."""
    scene = ROOT / "mgmm_jax" / "data" / "examples" / "random-4-000.json"
    # A generous limit: this fresh process compiles inside it, on a machine that may be busy.
    got = _run(_loaded(f"sol = mg.plan(mg.load_scene({str(scene)!r}), time_limit=600)\n"
                       "assert sol.solved, sol.reason"))
    assert set(got) == {"jax", "jaxlib", "scipy"}


def test_public_names_resolve_lazily():
    got = _run("""
import json, mgmm_jax as mg
from mgmm_jax.planners import plan
from mgmm_jax.world.scene import load_scene
ok = {"plan": mg.plan is plan, "load_scene": mg.load_scene is load_scene,
      "dir": set(mg.__all__) <= set(dir(mg)),
      "all": all(hasattr(mg, n) for n in mg.__all__)}
try:
    mg.no_such_name
    ok["missing"] = False
except AttributeError:
    ok["missing"] = True
print(json.dumps(ok))
""")
    assert got == {"plan": True, "load_scene": True, "dir": True, "all": True, "missing": True}


def test_the_command_line_module_does_not_hide_plan():
    got = _run("""
import json, sys, mgmm_jax as mg
from mgmm_jax.plan import main
import mgmm_jax.plan
print(json.dumps([mg.plan.__module__, callable(main), "mgmm_jax.plan" in sys.modules]))
""")
    assert got == ["mgmm_jax.planners", True, True]


def test_star_import_and_the_memory_entry():
    """`load_memory` is listed once its module lands; until then `import *` still works."""
    got = _run("""
import json, importlib.util
from mgmm_jax import *
import mgmm_jax as mg
landed = importlib.util.find_spec("mgmm_jax.memory.bundle") is not None
try:
    mg.load_memory
    found = True
except AttributeError:
    found = False
print(json.dumps({"landed": landed, "found": found, "listed": "load_memory" in mg.__all__,
                  "plan": "plan" in dir()}))
""")
    assert got["found"] == got["landed"] == got["listed"]
    assert got["plan"]


@pytest.mark.slow
def test_planning_loads_neither_matplotlib_nor_a_picture_library():
    """A plan pulls jax and scipy, and pymunk only for exact checks; never matplotlib."""
    got = _run(_loaded("sol = mg.plan(mg.load_scene('mgmm_jax/data/examples/random-4-000.json'),"
                       " 'car', 'dromos', 0, 30.0)"))
    assert "jax" in got and "matplotlib" not in got


def test_host_values_reach_the_device_without_a_kernel():
    """`pytree.device` (the robot's, the SDF grid's, the search's device values) compiles
    nothing, where `jnp.asarray` of a host array compiles a conversion per shape and dtype in
    every fresh process (46-52 ms of a cold plan for the car's 11 leaves)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import mgmm_jax as mg
    from mgmm_jax import pytree
    from mgmm_jax.warmup import compile_log

    x = np.linspace(0.0, 1.0, 37)  # float64, a shape no other test uses
    with compile_log() as clog:
        got = pytree.device(x)
    assert not clog.compiles
    assert got.dtype == np.float32 and np.array_equal(np.asarray(got), x.astype(np.float32))
    with compile_log() as clog:
        jnp.asarray(np.linspace(0.0, 1.0, 41))
    assert clog.compiles  # what the helper avoids (it would pass for nothing otherwise)
    robot = mg.make_robot("snake")
    with compile_log() as clog:
        dev = robot.to_device()
    assert not clog.compiles
    for a, b in zip(jax.tree_util.tree_leaves(robot), jax.tree_util.tree_leaves(dev)):
        assert b.dtype == (np.float32 if a.dtype == np.float64 else a.dtype)
        assert np.array_equal(np.asarray(b), np.asarray(a, b.dtype))

