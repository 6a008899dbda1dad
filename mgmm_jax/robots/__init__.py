"""Robot models: parameters, pure dynamics and footprints (no host code)."""

from mgmm_jax.robots.models import (
    PARAM_FIELDS,
    ROBOT_NAMES,
    Robot,
    body_corners,
    body_frames,
    circle_centers,
    derivative,
    make_robot,
    rk4,
    robot_from_params,
    robot_params,
    same_model,
    simulate,
    with_params,
)

__all__ = [
    "PARAM_FIELDS",
    "ROBOT_NAMES",
    "Robot",
    "body_corners",
    "body_frames",
    "circle_centers",
    "derivative",
    "make_robot",
    "rk4",
    "robot_from_params",
    "robot_params",
    "same_model",
    "simulate",
    "with_params",
]
