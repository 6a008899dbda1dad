"""mgmm_jax: a JAX-vectorized batch planner for multi-goal kinodynamic motion planning.

The public surface takes and returns numpy arrays::

    import mgmm_jax as mg
    scene = mg.load_scene("scene.json")
    robot = mg.make_robot("car")
    ok = mg.is_valid(scene, robot, states)
"""

from mgmm_jax.errors import (
    MgmmError,
    PlanningError,
    RobotError,
    SceneError,
    SolutionError,
)
from mgmm_jax.planners import PLANNER_NAMES, make_planner, plan
from mgmm_jax.planning.solution import Solution, VerifyResult, load_solution, verify
from mgmm_jax.planning.steer import SteerConfig, steer
from mgmm_jax.robots import ROBOT_NAMES, Robot, make_robot, simulate
from mgmm_jax.world.exact import is_valid_exact
from mgmm_jax.world.families import make_family
from mgmm_jax.world.published import convert_folder, load_published
from mgmm_jax.world.scene import Box, Circle, Polygon, Scene, load_scene, save_scene
from mgmm_jax.world.sdf import SdfGrid, build_sdf, is_valid

__version__ = "0.1.0"

__all__ = [
    "PLANNER_NAMES",
    "ROBOT_NAMES",
    "Box",
    "Circle",
    "MgmmError",
    "PlanningError",
    "Polygon",
    "Robot",
    "RobotError",
    "Scene",
    "SceneError",
    "SdfGrid",
    "Solution",
    "SolutionError",
    "SteerConfig",
    "VerifyResult",
    "build_sdf",
    "convert_folder",
    "is_valid",
    "is_valid_exact",
    "load_published",
    "load_scene",
    "load_solution",
    "make_family",
    "make_planner",
    "make_robot",
    "plan",
    "save_scene",
    "simulate",
    "steer",
    "verify",
]
