"""mjxpend: tabular Q-learning balances a pole on a quadruped, vectorised with MJX."""

from mjxpend import _xla  # noqa: F401  (sets XLA flags before JAX starts)
from mjxpend.env import EnvConfig, EnvParams, State, make_params, reset, step
from mjxpend.robot import ROBOTS, UnknownRobotError, load_model, read_geometry

__all__ = [
    "ROBOTS",
    "EnvConfig",
    "EnvParams",
    "State",
    "UnknownRobotError",
    "load_model",
    "make_params",
    "read_geometry",
    "reset",
    "step",
]
