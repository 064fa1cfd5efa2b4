"""mjxpend: tabular Q-learning (or PPO) balances a pole on a quadruped, vectorised with MJX.

Importing the package sets the XLA flags (``_xla``) and nothing else: the exports
below load on first use, so an entry point can still choose mujoco's GL backend
(``_gl``) before mujoco is imported.
"""

from __future__ import annotations

import importlib
from typing import Any

from mjxpend import _xla  # noqa: F401  (sets XLA flags before JAX starts)

_EXPORTS: dict[str, str] = {
    "ROBOTS": "mjxpend.choices",
    "EnvConfig": "mjxpend.task",
    "EnvParams": "mjxpend.env",
    "PPOConfig": "mjxpend.ppoconfig",
    "Policy": "mjxpend.policy",
    "RunArrays": "mjxpend.policy",
    "State": "mjxpend.env",
    "TrainConfig": "mjxpend.config",
    "TrainState": "mjxpend.trainer",
    "UnknownRobotError": "mjxpend.choices",
    "hyper_from_config": "mjxpend.trainer",
    "load_model": "mjxpend.robot",
    "make_params": "mjxpend.env",
    "make_train": "mjxpend.trainer",
    "read_geometry": "mjxpend.robot",
    "reset": "mjxpend.env",
    "rollout": "mjxpend.evaluate",
    "run_chunks": "mjxpend.loop",
    "run_policy": "mjxpend.policy",
    "step": "mjxpend.env",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Load an export's module on first access (PEP 562)."""
    if name not in _EXPORTS:
        raise AttributeError(f"module 'mjxpend' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
