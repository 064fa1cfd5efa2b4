"""``eval.py --backend native``: a policy played in MuJoCo C, on the MJX evaluation's starts.

The env and controller are ``mjxpend.native``'s (the native benchmark peer's too); the
policy is the numpy form of the exported policy (``export.Exported.act``), what the
README's snippet plays outside mjxpend. Episode ``i`` starts from the state the MJX
evaluation starts it from, ``env.reset(split(key, E)[i], params)``: JAX computes those
resets (no physics step) and their qpos/qvel go into fresh ``MjData``. The result is an
``evaluate.Rollout`` with ``evaluate.episode``'s semantics (no exploration, no
auto-reset, a finished episode frozen, success = ``evaluate.survived``), so
``evaluate.summarize``, eval.json and the figures are the MJX evaluation's.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from mjxpend import env as envlib
from mjxpend import export
from mjxpend.config import TrainConfig
from mjxpend.cores import usable_cores
from mjxpend.evaluate import Rollout
from mjxpend.native import NativeConsts, NativeEnvs, native_model, solver_settings
from mjxpend.numpypolicy import NumpyPolicy, PastSteps
from mjxpend.policy import Policy
from mjxpend.robot import load_model
from mjxpend.task import EnvConfig

# mujoco.rollout: one call per control step steps every episode in C on a thread pool.
PHYSICS = "rollout"


def mjx_starts(
    params: envlib.EnvParams, key: jax.Array, episodes: int
) -> tuple[np.ndarray, np.ndarray]:
    """(qpos (E, nq), qvel (E, nv)) of the MJX evaluation's starts (``evaluate.rollout``)."""

    def start(k: jax.Array) -> tuple[jax.Array, jax.Array]:
        data = envlib.reset(k, params).data
        return data.qpos, data.qvel

    qpos, qvel = jax.jit(jax.vmap(start))(jax.random.split(key, episodes))
    return np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)


@dataclasses.dataclass(frozen=True)
class NativeRun:
    """A native evaluation: its rollout, episode 0's poses (if kept) and its settings."""

    rollout: Rollout
    poses: np.ndarray | None  # (L + 1, nq) episode 0 from its start to its end
    settings: dict[str, Any]


def make_envs(
    env: EnvConfig, solver: str, episodes: int, steps: int, threads: int | None = None
) -> NativeEnvs:
    """``episodes`` native envs of ``env``'s task under ``solver`` (``native.SOLVERS``)."""
    # The constants (settled pose, x = 0) are the MJCF's own, as make_params takes them.
    k = NativeConsts.from_model(load_model(env.robot), dataclasses.replace(env, max_steps=steps))
    threads = min(usable_cores(), episodes) if threads is None else threads
    model = native_model(env.robot, solver)
    return NativeEnvs(model, k, episodes, np.random.default_rng(0), PHYSICS, threads)


def play(
    act: NumpyPolicy,
    envs: NativeEnvs,
    steps: int,
    trajectory: bool = False,
    keep_poses: bool = False,
    history: int = 0,
) -> tuple[Rollout, np.ndarray | None]:
    """(rollout, episode 0's poses) of ``act`` from the envs' current starts.

    ``evaluate.episode`` step for step: an episode's statistics and recorded
    observations stop at its end (the trajectory repeats its last observation). A
    policy that reads its last ``history`` steps gets them as on MJX (``PastSteps``).
    """
    e = envs.num_envs
    obs = envs.obs.copy()  # (E, 4) the starts' observations
    past = PastSteps(e, history)
    alive = np.ones(e, bool)
    length = np.zeros(e, np.int32)
    terminated, fault = np.zeros(e, bool), np.zeros(e, bool)
    max_c, sum_c, max_x = np.zeros(e), np.zeros(e), np.zeros(e)  # [rad], [rad], [m]
    traj = np.empty((e, steps + 1, 4), np.float32) if trajectory else None  # (E, T + 1, 4)
    poses = [envs.physics.qpos[0].copy()] if keep_poses else None
    if traj is not None:
        traj[:, 0] = obs
    for t in range(steps):
        if not alive.any():  # every episode ended: the rest of the trajectory is frozen
            if traj is not None:
                traj[:, t + 1 :] = obs[:, None]
            break
        action = np.asarray(act(past.inputs(obs)))  # (E,)
        past.push(obs, action)
        tr = envs.advance(action)
        new = tr.final_obs  # (E, 4)
        max_c = np.maximum(max_c, np.where(alive, np.abs(new[:, 2]), 0.0))
        sum_c += np.where(alive, np.abs(new[:, 2]), 0.0)
        max_x = np.maximum(max_x, np.where(alive, np.abs(new[:, 0]), 0.0))
        length += alive
        terminated |= alive & tr.terminated
        fault |= alive & tr.fault
        if poses is not None and alive[0]:
            poses.append(envs.physics.qpos[0].copy())
        obs = np.where(alive[:, None], new, obs)
        alive &= ~tr.terminated
        if traj is not None:
            traj[:, t + 1] = obs
    res = Rollout(
        length=length,
        terminated=terminated,
        max_abs_angle=max_c,
        mean_abs_angle=sum_c / np.maximum(length, 1),
        max_abs_x=max_x,
        physics_fault=fault,
        trajectory=traj,
        steps=steps,
    )
    return res, None if poses is None else np.stack(poses)


def evaluate_native(
    policy: Policy,
    config: TrainConfig,
    params: envlib.EnvParams,
    key: jax.Array,
    episodes: int,
    solver: str,
    keep_poses: bool = False,
    stage: Callable[[str], None] | None = None,
) -> NativeRun:
    """``episodes`` native episodes of ``policy``'s export over the horizon ``max_steps``.

    They start where ``rollout(policy, params, key, episodes)`` starts them on MJX.
    """
    env, steps = config.env, config.env.max_steps
    stage = stage or (lambda message: None)
    exported = export.pack(policy, config, float(params.control_dt))
    act = exported.act()  # numpy, as exported
    stage(f"computing the {episodes} MJX starts (reset only)")
    qpos, qvel = mjx_starts(params, key, episodes)
    envs = make_envs(env, solver, episodes, steps)
    envs.reset(np.arange(episodes), (qpos, qvel))
    threads = len(envs.physics.datas)
    stage(f"running {episodes} episodes natively ({solver} solver, {threads} threads)")
    t0 = time.perf_counter()
    res, poses = play(act, envs, steps, True, keep_poses, exported.history)
    wall = time.perf_counter() - t0
    stepped = int(np.sum(res.length))  # control steps of live episodes
    settings = {
        "solver": solver,
        "options": solver_settings(envs.model),
        "physics": PHYSICS,
        "threads": threads,
        "wall_s": wall,
        "episode_steps_per_s": stepped / wall,
    }
    return NativeRun(rollout=res, poses=poses, settings=settings)
