"""mjxpend's environment for the RL ecosystem: gymnax and Gymnasium (the ``gym`` extra).

Importing this package registers, for both robots:

* gymnax: ``gymnax.make("mjxpend/model1")``, ``gymnax.make("mjxpend/model2")`` (keyword
  options: ``EnvConfig`` fields, e.g. ``randomize=True``) -> ``(MjxpendGymnax, params)``;
* Gymnasium: ``gymnasium.make("mjxpend/Model2-v0")`` (``MjxpendEnv``) and
  ``gymnasium.make_vec("mjxpend/Model2-v0", num_envs=N)`` (``MjxpendVectorEnv``, one MJX
  program); ``gymnasium.make("mjxpend.envs:mjxpend/Model2-v0")`` imports it for you.

Every one of them steps ``mjxpend.env.step``, the function ``train.py`` trains on.
"""

from __future__ import annotations

from mjxpend import _gl  # noqa: F401  (the offscreen GL default, before mujoco loads)

try:
    import gymnasium
    import gymnax
except ImportError as err:  # the core install has neither
    raise ImportError(
        f"mjxpend.envs needs the gym extra: pip install 'mjxpend[gym]' ({err})"
    ) from err

from mjxpend.envs.gymnasium_env import GYM_IDS, MjxpendEnv, MjxpendVectorEnv
from mjxpend.envs.gymnax_env import (
    ENV_IDS,
    GymnaxParams,
    GymnaxState,
    MjxpendGymnax,
    legacy_step_api,
    make,
)

__all__ = [
    "ENV_IDS",
    "GYM_IDS",
    "GymnaxParams",
    "GymnaxState",
    "MjxpendEnv",
    "MjxpendGymnax",
    "MjxpendVectorEnv",
    "legacy_step_api",
    "make",
]


def _register() -> None:
    """Register every robot's gymnax and Gymnasium ids (a second import changes nothing)."""
    for robot, env_id in ENV_IDS.items():
        if env_id not in gymnax.registered_envs:
            gymnax.register(env_id, lambda robot=robot, **options: MjxpendGymnax(robot, **options))
    for robot, env_id in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                env_id,
                entry_point="mjxpend.envs.gymnasium_env:MjxpendEnv",
                vector_entry_point="mjxpend.envs.gymnasium_env:MjxpendVectorEnv",
                kwargs={"robot": robot},
            )


_register()
