"""The env for Gymnasium: ``MjxpendEnv`` (one robot) and ``MjxpendVectorEnv`` (N, one MJX program).

Both step the gymnax environment (``gymnax_env.MjxpendGymnax``), so ``env.step`` of
``train.py`` under one more layer: numpy in and out, jit-compiled underneath.

* Seeding: ``reset(seed=s)`` seeds ``np_random`` (``super().reset``) and draws the
  episode's JAX key from it, so one seed is one episode. Each episode's end carries
  the env's own next start (``env.step``'s auto-reset, from the key the state
  carries), and a ``reset()`` without a seed right after it returns that start; any
  other ``reset()`` draws a fresh key from ``np_random``.
* The vector env declares ``AutoresetMode.SAME_STEP``: the observation after an
  episode's last step is already the next start, the last one is in
  ``info["final_obs"]`` (mask ``"_final_obs"``), as ``gymnasium.vector.SyncVectorEnv``
  of ``MjxpendEnv`` gives them, step for step; the env's ``final_obs`` is exactly this.
  Env ``i`` of ``reset(seed=s)`` is seeded with ``s + i``, as ``SyncVectorEnv`` seeds.
* ``render_mode="rgb_array"`` draws the current pose with the offscreen renderer of
  ``mjxpend.video`` (``MUJOCO_GL=osmesa`` unless set): (H, W, 3) uint8. After the step
  that ends an episode the pose is the next start's (the auto-reset has happened).
* Bad input raises Gymnasium's errors: ``InvalidAction`` for an action outside the
  action space (value, shape or dtype), ``ResetNeeded`` for ``step`` before ``reset``
  (or, for ``MjxpendEnv``, after the episode ended), ``UnknownRobotError`` for a robot
  that does not exist (``gymnasium.make`` of an unknown id: its ``NameNotFound``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from gymnasium.error import DependencyNotInstalled, InvalidAction, ResetNeeded
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from mjxpend import video
from mjxpend.choices import ROBOTS
from mjxpend.env import STEP_INPUTS, mjx  # mjx as env.py imports it (its Warp probe quiet)
from mjxpend.envs.gymnax_env import NUM_ACTIONS, GymnaxState, MjxpendGymnax, observation_bounds
from mjxpend.robot import load_model
from mjxpend.task import EnvConfig

GYM_IDS: dict[str, str] = {robot: f"mjxpend/{robot.capitalize()}-v0" for robot in ROBOTS}
RENDER_MODES = ["rgb_array"]
SEED_BOUND = 2**32  # episode keys are jax.random.key(u) for u uint32 drawn from np_random
NOT_RESET = "Cannot call env.step() before calling env.reset()"
NO_GL = (
    "render: no OpenGL backend (install Debian libosmesa6; MUJOCO_GL=osmesa, the default of "
    "`import mjxpend.envs`, only takes effect before anything imports mujoco)"
)


def draw_seed(rng: np.random.Generator) -> np.uint32:
    """The JAX seed of an episode, drawn from a Gymnasium ``np_random``."""
    return rng.integers(SEED_BOUND, dtype=np.uint64).astype(np.uint32)


def spaces_of(env: MjxpendGymnax) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Discrete]:
    """(observation, action) spaces of one env, the gymnax ones in Gymnasium's types."""
    low, high = (np.asarray(b) for b in observation_bounds(env.default_params.physics))
    return gymnasium.spaces.Box(low, high, (4,), np.float32), gymnasium.spaces.Discrete(NUM_ACTIONS)


def render_fps(env: MjxpendGymnax) -> float:
    """Frames per second of one frame per control step."""
    return 1.0 / float(env.default_params.physics.control_dt)


def _strip(state: GymnaxState) -> GymnaxState:
    """``state`` carrying only the physics' step inputs (``env.STEP_INPUTS``) between calls."""
    data = state.env.data
    return state.replace(env=state.env.replace(data={f: getattr(data, f) for f in STEP_INPUTS}))


def _dress(state: GymnaxState, blank: mjx.Data) -> GymnaxState:
    """``state`` with a whole ``mjx.Data`` again: the inputs over a blank one's derived fields.

    ``mjx.step`` recomputes every other field from the inputs before reading it (what
    ``env.step``'s auto-reset relies on), so the step is the one from the full state.
    """
    lead = state.env.t.shape  # () for one env, (N,) for a batch
    full = jax.tree.map(lambda x: jnp.broadcast_to(x, lead + x.shape), blank)
    return state.replace(env=state.env.replace(data=full.replace(**state.env.data)))


@dataclasses.dataclass(frozen=True)
class Programs:
    """The jitted reset and step of one env config, unbatched and batched.

    The params are trace-time constants, as in ``train.py``'s programs, and between calls
    the state carries only the step inputs (``_strip``): a call passes 26 arrays instead
    of 95 and 137 more of params, which at 256 envs was most of the interface's cost.
    """

    reset_one: Callable[[jax.Array], tuple[jax.Array, GymnaxState]]
    step_one: Callable[[GymnaxState, jax.Array], tuple[GymnaxState, tuple[jax.Array, ...]]]
    reset_batch: Callable[[jax.Array], tuple[jax.Array, GymnaxState]]
    step_batch: Callable[[GymnaxState, jax.Array], tuple[GymnaxState, tuple[jax.Array, ...]]]


@functools.cache
def programs(env: MjxpendGymnax) -> Programs:
    """The programs of ``env`` (equal configs share them, so a second env compiles nothing)."""
    params = env.default_params
    blank = mjx.make_data(params.physics.model)

    def reset(seed: jax.Array) -> tuple[jax.Array, GymnaxState]:
        """(obs (4,), state) of the episode of ``seed`` (uint32)."""
        obs, state = env.reset_env(jax.random.key(seed), params)
        return obs, _strip(state)

    def step(state: GymnaxState, action: jax.Array) -> tuple[GymnaxState, tuple[jax.Array, ...]]:
        """(state, (next start obs (4,), final obs (4,), reward, terminated, truncated))."""
        obs, nxt, reward, terminated, truncated, info = env.step(
            None, _dress(state, blank), action, params
        )
        return _strip(nxt), (obs, info["final_observation"], reward, terminated, truncated)

    batched = jax.vmap(step)
    return Programs(
        reset_one=jax.jit(reset),
        # The old state is never read again: its buffers are reused.
        step_one=jax.jit(step, donate_argnums=0),
        reset_batch=jax.jit(jax.vmap(reset)),
        step_batch=jax.jit(batched, donate_argnums=0),
    )


class _Frames:
    """The offscreen renderer of one robot's native model, opened on the first frame."""

    def __init__(self, robot: str, width: int, height: int) -> None:
        self.model = load_model(robot)
        # The models' single light leaves the side view dim (as video.record sets it).
        self.model.vis.headlight.ambient[:] = 0.35
        self.model.vis.headlight.diffuse[:] = 0.6
        self.size = (width, height)
        self.renderer: mujoco.Renderer | None = None

    def draw(self, qpos: np.ndarray) -> list[np.ndarray]:
        """RGB frames (H, W, 3) uint8 of the poses ``qpos`` (T, nq)."""
        if self.renderer is None:
            self.renderer = video.open_renderer(self.model, *self.size)
            if self.renderer is None:
                raise DependencyNotInstalled(NO_GL)
        return video.render_frames(self.renderer, self.model, qpos)

    def close(self) -> None:
        """Free the GL context (again is fine)."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


def _check_render_mode(render_mode: str | None) -> None:
    """Raise unless ``render_mode`` is None or one this env draws."""
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}")


class MjxpendEnv(gymnasium.Env[np.ndarray, np.int64]):
    """One robot balancing the pole, as a ``gymnasium.Env`` (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": RENDER_MODES, "render_fps": 200}  # noqa: RUF012

    def __init__(
        self,
        robot: str | None = None,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
        config: EnvConfig | None = None,
        **options: Any,
    ) -> None:
        _check_render_mode(render_mode)
        self.gymnax = MjxpendGymnax(robot, config, **options)
        self._programs = programs(self.gymnax)
        self.observation_space, self.action_space = spaces_of(self.gymnax)
        self.metadata = {**self.metadata, "render_fps": render_fps(self.gymnax)}
        self.render_mode = render_mode
        self._frames = _Frames(self.gymnax.config.robot, width, height) if render_mode else None
        self._state: GymnaxState | None = None
        self._ended = False  # the last step ended an episode: the state is the next start
        self._start_obs: jax.Array | None = None  # (4,) that start's observation

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: the seed's, the one the last episode's end drew, or a fresh one."""
        super().reset(seed=seed)
        if seed is None and self._ended:
            obs = self._start_obs
        else:
            obs, self._state = self._programs.reset_one(draw_seed(self.np_random))
        self._ended = False
        return np.array(obs), {}  # a writable copy, as numpy envs return

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One control step: (obs (4,) float32, reward, terminated, truncated, {})."""
        if self._state is None:
            raise ResetNeeded(NOT_RESET)
        if self._ended:
            raise ResetNeeded("The episode has ended: call env.reset() before env.step()")
        if not self.action_space.contains(action):
            raise InvalidAction(
                f"action {action!r} ({type(action).__name__}) is not in {self.action_space}: "
                "an int, 0 (body back) or 1 (forward)"
            )
        self._state, out = self._programs.step_one(self._state, np.int32(action))
        self._start_obs = out[0]
        final, reward, terminated, truncated = jax.device_get(out[1:])
        final = np.array(final)  # writable (device_get's arrays are read-only views)
        self._ended = bool(terminated or truncated)
        return final, float(reward), bool(terminated), bool(truncated), {}

    def render(self) -> np.ndarray | None:
        """The current pose as an RGB frame (H, W, 3) uint8 (None without a render mode)."""
        if self._frames is None:
            gymnasium.logger.warn("render() without a render_mode: pass render_mode='rgb_array'")
            return None
        if self._state is None:
            raise ResetNeeded("Cannot call env.render() before calling env.reset()")
        return self._frames.draw(np.asarray(self._state.env.data["qpos"])[None])[0]

    def close(self) -> None:
        """Free the renderer, if one was opened."""
        if self._frames is not None:
            self._frames.close()


class MjxpendVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` robots stepped as one jit-compiled MJX program (see the module docstring)."""

    metadata: dict[str, Any] = {  # noqa: RUF012
        "render_modes": RENDER_MODES,
        "render_fps": 200,
        "autoreset_mode": AutoresetMode.SAME_STEP,
    }

    def __init__(
        self,
        num_envs: int,
        robot: str | None = None,
        render_mode: str | None = None,
        width: int = 640,
        height: int = 480,
        config: EnvConfig | None = None,
        **options: Any,
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        _check_render_mode(render_mode)
        self.gymnax = MjxpendGymnax(robot, config, **options)
        self._programs = programs(self.gymnax)
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = spaces_of(self.gymnax)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = {**self.metadata, "render_fps": render_fps(self.gymnax)}
        self.render_mode = render_mode
        self._frames = _Frames(self.gymnax.config.robot, width, height) if render_mode else None
        self._state: GymnaxState | None = None

    def _seeds(self, seed: int | list[int | None] | None) -> np.ndarray:
        """Episode seeds (N,) uint32: env i's as ``MjxpendEnv.reset(seed=seed + i)`` draws it."""
        if seed is None:
            per_env: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            per_env = [seed + i for i in range(self.num_envs)]
        else:
            per_env = list(seed)
            if len(per_env) != self.num_envs:
                raise ValueError(f"seed needs {self.num_envs} values, got {len(per_env)}")
        rngs = [self.np_random if s is None else seeding.np_random(s)[0] for s in per_env]
        return np.array([draw_seed(rng) for rng in rngs], dtype=np.uint32)

    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start every env's episode: obs (N, 4) float32 and {}."""
        super().reset(seed=seed if isinstance(seed, int) else None)
        obs, self._state = self._programs.reset_batch(self._seeds(seed))
        return np.array(obs), {}  # a writable copy, as numpy envs return

    def _check_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as int32 (N,); raise ``InvalidAction`` naming what is wrong."""
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            raise InvalidAction(f"actions must have shape ({self.num_envs},), got {a.shape}")
        if not np.issubdtype(a.dtype, np.integer):
            raise InvalidAction(
                f"actions must be integers of Discrete({NUM_ACTIONS}), got {a.dtype}"
            )
        bad = (a < 0) | (a >= NUM_ACTIONS)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InvalidAction(f"actions must be 0 or 1, got {a[i]} for env {i}")
        return a.astype(np.int32, copy=False)

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One step of every env: obs (N, 4), rewards, terminated, truncated (N,), info."""
        if self._state is None:
            raise ResetNeeded(NOT_RESET)
        a = self._check_actions(actions)
        self._state, out = self._programs.step_batch(self._state, a)
        # Writable copies (device_get's arrays are read-only views).
        obs, final, reward, terminated, truncated = (np.array(x) for x in jax.device_get(out))
        done = terminated | truncated  # (N,)
        info: dict[str, Any] = {}
        if done.any():
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final_obs[i] = final[i]
            info = {"final_obs": final_obs, "_final_obs": done, "final_info": {}}
            info["_final_info"] = done.copy()
        # float64 rewards, as SyncVectorEnv gathers them.
        return obs, reward.astype(np.float64), terminated, truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """Every env's current pose as RGB frames (H, W, 3) uint8 (None without a render mode)."""
        if self._frames is None:
            gymnasium.logger.warn("render() without a render_mode: pass render_mode='rgb_array'")
            return None
        if self._state is None:
            raise ResetNeeded("Cannot call env.render() before calling env.reset()")
        return tuple(self._frames.draw(np.asarray(self._state.env.data["qpos"])))

    def close_extras(self, **kwargs: Any) -> None:
        """Free the renderer, if one was opened."""
        if self._frames is not None:
            self._frames.close()
