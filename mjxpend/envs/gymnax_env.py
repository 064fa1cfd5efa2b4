"""The env as a gymnax 1.x ``Environment``: the ``env.step`` that ``train.py`` steps.

``MjxpendGymnax(robot, **options)`` (or ``gymnax.make("mjxpend/model2", **options)`` after
``import mjxpend.envs``), where ``options`` are ``EnvConfig`` fields (``randomize=True``,
``max_steps=500``, ``init_angle_deg=...``), checked as ``train.py`` checks them.

* ``reset(key, params) -> (obs, state)`` is ``env.reset(key)``; ``step(key, state,
  action, params) -> (obs, state, reward, terminated, truncated, info)`` is ``env.step``
  with its own auto-reset, so ``info["final_observation"]`` is the env's ``final_obs``
  (what the policy saw before the reset) and the two flags are never both set.
* The step ``key`` is not used: the auto-reset starts, the randomized draws and the
  sensor noise come from the key the state carries (seeded by ``reset``'s key), as in
  ``train.py``, so a rollout is decided by the reset key and the actions.
* Under ``randomize=True`` the observation is the sensed one (``env.policy_obs``), as
  the Q-learner sees it.
* Actions: ``Discrete(2)`` (0 back, 1 forward). A wrong shape or dtype raises when
  traced; a wrong value raises outside ``jit``. Inside ``jit`` nothing can raise at run
  time, so such a step returns NaN for the observation, the final observation and the
  reward, with ``info["invalid_action"]`` set, and steps the physics with the action
  clipped: never a silent wrong step.
* ``legacy_step_api(env)`` gives gymnax's five-value ``step`` for learners written for
  gymnax 0.x (rejax 0.1.3): gymnax's own ``LegacyStepAPIWrapper``, made deep-copyable.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces
from gymnax.wrappers import LegacyStepAPIWrapper

from mjxpend import env as envlib
from mjxpend.choices import ROBOTS
from mjxpend.config import ConfigError, validate_env
from mjxpend.task import EnvConfig

# gymnax.make ids, registered by ``import mjxpend.envs``.
ENV_IDS: dict[str, str] = {robot: f"mjxpend/{robot}" for robot in ROBOTS}
NUM_ACTIONS = 2  # 0: body backward by delta, 1: forward
# Observation bounds, CartPole's convention: positions to twice the termination limit
# (the terminating step lies past a limit by one control step's motion: 4.2 cm of body
# or 4.1 deg of pole more in 5 ms would take 8 m/s or 14 rad/s), velocities to
# float32's range (nothing in the task bounds them).
LIMIT_MARGIN = 2.0
FLOAT32_MAX = float(np.finfo(np.float32).max)


@struct.dataclass
class GymnaxParams(environment.EnvParams):
    """gymnax params: the env's ``EnvParams`` and its episode limit in control steps."""

    # Static, as ``EnvParams.max_steps`` is: a different limit is a different program.
    max_steps_in_episode: int = struct.field(pytree_node=False, default=12_000)
    physics: envlib.EnvParams | None = None


@struct.dataclass
class GymnaxState(environment.EnvState):
    """gymnax state: ``time`` (steps into the episode, ``env.t``) and the env's ``State``."""

    env: envlib.State | None = None


def env_config(robot: str | None, config: EnvConfig | None, options: dict[str, Any]) -> EnvConfig:
    """The checked ``EnvConfig`` of ``robot`` or ``config`` with ``options`` (its fields)."""
    base = EnvConfig() if config is None else config
    fields = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(options) - fields)
    if unknown:
        raise TypeError(f"unknown option(s) {', '.join(unknown)}; options are EnvConfig fields")
    if robot is not None:
        options = {**options, "robot": robot}
    config = validate_env(dataclasses.replace(base, **options))
    if config.obs_history:
        raise ConfigError(
            f"obs_history {config.obs_history}: the gym interfaces observe (x, v, c, w) "
            "alone; stack past steps with a wrapper"
        )
    return config


def physics_params(params: GymnaxParams) -> envlib.EnvParams:
    """The env's params with gymnax's episode limit (a ``replace`` of it is honoured)."""
    if params.physics.max_steps == params.max_steps_in_episode:
        return params.physics
    return params.physics.replace(max_steps=params.max_steps_in_episode)


def observation_bounds(physics: envlib.EnvParams) -> tuple[jax.Array, jax.Array]:
    """(low, high) (4,) of (x [m], v [m/s], c [rad], w [rad/s]): see ``LIMIT_MARGIN``."""
    big = jnp.float32(FLOAT32_MAX)
    high = jnp.stack(
        [LIMIT_MARGIN * physics.x_limit, big, LIMIT_MARGIN * physics.angle_limit, big]
    ).astype(jnp.float32)  # (4,)
    return -high, high


def is_concrete(x: Any) -> bool:
    """Whether ``x`` has a value now (not a tracer inside ``jit``/``vmap``)."""
    return not isinstance(x, jax.core.Tracer)


def check_action(action: Any) -> jax.Array:
    """``action`` as an integer array (); a wrong shape, dtype or (when known) value raises."""
    a = jnp.asarray(action)
    if a.shape != ():
        raise ValueError(f"action must be a scalar of Discrete({NUM_ACTIONS}), got shape {a.shape}")
    if not jnp.issubdtype(a.dtype, jnp.integer):
        raise TypeError(f"action must be an integer of Discrete({NUM_ACTIONS}), got {a.dtype}")
    if is_concrete(a) and not 0 <= int(a) < NUM_ACTIONS:
        raise ValueError(f"action must be in Discrete({NUM_ACTIONS}) (0 or 1), got {int(a)}")
    return a


def clip_action(action: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(the action clipped into range, whether it was out of range) of a checked action."""
    # Only a value under jit can still be out of range here: it cannot raise, so the step
    # runs on the clipped action and ``poison`` marks its outputs.
    invalid = (action < 0) | (action >= NUM_ACTIONS)
    return jnp.clip(action, 0, NUM_ACTIONS - 1), invalid


def poison(invalid: jax.Array, *outputs: jax.Array) -> tuple[jax.Array, ...]:
    """``outputs`` as NaN where ``invalid``: a step of a wrong action never passes as real."""
    return tuple(jnp.where(invalid, jnp.float32(jnp.nan), x) for x in outputs)


class MjxpendGymnax(environment.Environment[GymnaxState, GymnaxParams]):
    """The balancing task of one robot as a gymnax environment (see the module docstring)."""

    def __init__(
        self, robot: str | None = None, config: EnvConfig | None = None, **options: Any
    ) -> None:
        self.config = env_config(robot, config, options)
        physics = envlib.make_params(self.config)  # settles the robot natively (≈ 1 s)
        self._default = GymnaxParams(max_steps_in_episode=physics.max_steps, physics=physics)

    # Equal configs are one environment: jit caches (``self`` is a static argument)
    # are shared by copies, e.g. the deep copy a learner's config makes.
    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and other.config == self.config

    def __hash__(self) -> int:
        return hash((type(self), self.config))

    def __deepcopy__(self, memo: dict[int, Any]) -> MjxpendGymnax:
        # Params are immutable arrays: a copy may share them (no second native settle).
        clone = copy.copy(self)
        memo[id(self)] = clone
        return clone

    @property
    def default_params(self) -> GymnaxParams:
        """The params of ``config`` (built once, in ``__init__``)."""
        return self._default

    @property
    def name(self) -> str:
        """The gymnax id of this robot."""
        return ENV_IDS[self.config.robot]

    @property
    def num_actions(self) -> int:
        """Two actions: body backward or forward."""
        return NUM_ACTIONS

    def action_space(self, params: GymnaxParams | None = None) -> spaces.Discrete:
        """``Discrete(2)``."""
        return spaces.Discrete(NUM_ACTIONS)

    def observation_space(self, params: GymnaxParams | None = None) -> spaces.Box:
        """``Box`` (4,) float32 of (x, v, c, w), bounds from ``observation_bounds``."""
        params = self.default_params if params is None else params
        low, high = observation_bounds(params.physics)
        return spaces.Box(low, high, (4,), jnp.float32)

    def reset_env(self, key: jax.Array, params: GymnaxParams) -> tuple[jax.Array, GymnaxState]:
        """``env.reset(key)``: (observation (4,), state)."""
        s = envlib.reset(key, physics_params(params))
        return envlib.policy_obs(s), GymnaxState(time=s.t, env=s)

    def step_env(
        self, key: jax.Array, state: GymnaxState, action: Any, params: GymnaxParams
    ) -> tuple[jax.Array, GymnaxState, jax.Array, jax.Array, dict[str, Any]]:
        """One step without reset (``env.physics_step``); ``step`` does not use it."""
        action, invalid = clip_action(check_action(action))
        s = envlib.physics_step(state.env, action, physics_params(params))
        obs, reward = poison(invalid, envlib.policy_obs(s), s.reward)
        return obs, GymnaxState(time=s.t, env=s), reward, s.terminated, {"invalid_action": invalid}

    def step(
        self,
        key: jax.Array,
        state: GymnaxState,
        action: Any,
        params: GymnaxParams | None = None,
    ) -> tuple[jax.Array, GymnaxState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        """``env.step`` with its auto-reset: (obs, state, reward, terminated, truncated, info).

        ``info``: ``terminated``, ``truncated``, ``final_observation`` (before the reset;
        ``obs`` where none happened) and ``invalid_action``. ``key`` is not used.
        """
        action = check_action(action)  # shape/dtype at trace time, the value when known
        return self._step(state, action, self.default_params if params is None else params)

    @functools.partial(jax.jit, static_argnames=("self",))
    def _step(
        self, state: GymnaxState, action: jax.Array, params: GymnaxParams
    ) -> tuple[jax.Array, GymnaxState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        """``step`` after the host-side checks of the action."""
        action, invalid = clip_action(action)
        s = envlib.step(state.env, action, physics_params(params))
        obs, final, reward = poison(
            invalid, envlib.policy_obs(s), envlib.policy_final_obs(s), s.reward
        )
        info = {
            "terminated": s.terminated,
            "truncated": s.truncated,
            "final_observation": final,
            "invalid_action": invalid,
        }
        return obs, GymnaxState(time=s.t, env=s), reward, s.terminated, s.truncated, info

    def observe(self, key: jax.Array, state: GymnaxState, action: Any, params: GymnaxParams) -> Any:
        """What the policy sees of ``state`` (4,)."""
        return envlib.policy_obs(state.env)

    def get_obs(self, state: GymnaxState, params: Any = None, key: Any = None) -> jax.Array:
        """What the policy sees of ``state`` (4,) (gymnax's older hook)."""
        return envlib.policy_obs(state.env)

    def is_terminated(self, state: GymnaxState, params: GymnaxParams) -> jax.Array:
        """Whether the step into ``state`` ended the episode (pole or body past a limit)."""
        return state.env.terminated

    def is_truncated(self, state: GymnaxState, params: GymnaxParams) -> jax.Array:
        """Whether the step into ``state`` reached the episode limit without terminating."""
        return state.env.truncated


def make(robot: str = "model2", **options: Any) -> tuple[MjxpendGymnax, GymnaxParams]:
    """(env, default params) of ``robot``, as ``gymnax.make`` returns them."""
    env = MjxpendGymnax(robot, **options)
    return env, env.default_params


class LegacyStepAPI(LegacyStepAPIWrapper):
    """gymnax's five-value ``step`` adapter, deep-copyable (rejax deep-copies its config)."""

    def __deepcopy__(self, memo: dict[int, Any]) -> LegacyStepAPI:
        # The parent forwards attribute lookups to ``_env``, which recurses in a copy.
        return type(self)(copy.deepcopy(self._env, memo))


def legacy_step_api(env: environment.Environment) -> LegacyStepAPI:
    """``env`` with gymnax 0.x's ``step -> (obs, state, reward, done, info)``."""
    return LegacyStepAPI(env)
