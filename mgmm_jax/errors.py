"""Error hierarchy. Every error the package raises on bad input derives from `MgmmError`."""

from __future__ import annotations


class MgmmError(ValueError):
    """Base class of all mgmm_jax input errors (also a `ValueError`)."""


class SceneError(MgmmError):
    """A scene file or scene object is malformed. The message names file, field and value."""


class SolutionError(MgmmError):
    """A solution file is malformed."""


class RobotError(MgmmError):
    """An unknown robot name or a state of the wrong shape for the robot."""


class PlanningError(MgmmError):
    """A problem the planner refuses (for example a start state invalid for the robot)."""


class TourError(MgmmError):
    """Malformed input to a tour solver (cost matrix, start costs, goal set or mask)."""
