"""Names a config or a command line can choose: the robots and eval.py's choices.

``config`` validates against these and the modules that implement them check against
them too; both import this leaf module (no JAX, no MuJoCo), so neither imports the
other and a command line can reject a bad name before JAX loads.
"""

from __future__ import annotations

# What eval.py plays: the greedy Q-table or the LQR baseline; and which table of a checkpoint.
CONTROLLERS: tuple[str, ...] = ("qlearning", "lqr")
TABLES: tuple[str, ...] = ("selected", "average", "last")
ROBOTS: tuple[str, ...] = ("model1", "model2")  # each has mjxpend/assets/ROBOT.xml
# Where eval.py plays it, and the native backend's solver settings (mjxpend.native).
BACKENDS: tuple[str, ...] = ("mjx", "native")
SOLVERS: tuple[str, ...] = ("converged", "mjx")


class UnknownRobotError(ValueError):
    """Raised for a robot name that has no MJCF in ``mjxpend/assets/``."""


def check_robot(robot: str) -> None:
    """Raise UnknownRobotError, listing the valid names, unless ``robot`` is one."""
    if robot not in ROBOTS:
        raise UnknownRobotError(f"unknown robot {robot!r}; valid robots: {', '.join(ROBOTS)}")
