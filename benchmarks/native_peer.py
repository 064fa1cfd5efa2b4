"""The peer a user would write instead of MJX: native MuJoCo stepped from Python.

One environment, ``mujoco.mj_step`` in a Python loop, and a numpy tabular Q-learner
with the semantics of ``mjxpend``: the same body-shift controller (leg IK, joint speed
cap, target interpolation across substeps), discretiser, epsilon-greedy, schedules,
termination/truncation, auto-reset and TD update. Everything per step is numpy or
plain Python; calling ``jax.numpy`` per step would make the peer slow for reasons a
user would not accept. ``tests/test_benchmark_smoke.py`` checks these ports against
the JAX originals.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Callable

import mujoco
import numpy as np

from mjxpend.config import TrainConfig
from mjxpend.controller import nominal_feet, stand_targets
from mjxpend.env import EnvConfig, settle
from mjxpend.robot import leg_ik, load_model, read_geometry


@dataclasses.dataclass(frozen=True)
class PeerConsts:
    """The numbers ``mjxpend.env.EnvParams`` holds, as numpy/Python values."""

    init_qpos: np.ndarray  # (nq,)
    init_qvel: np.ndarray  # (nv,)
    q_stand: np.ndarray  # (12,)
    foot_rel: np.ndarray  # (4, 3)
    x0: float
    delta: float
    max_joint_speed: float
    control_dt: float
    angle_limit: float
    x_limit: float
    init_angle: float
    init_rate: float
    upper_len: float
    lower_len: float
    substeps: int
    max_steps: int
    leg_ctrl: np.ndarray  # (12,) actuator ids
    root_qpos: int
    root_dof: int
    pole_qpos: int
    pole_dof: int

    @classmethod
    def from_model(cls, mj_model: mujoco.MjModel, config: EnvConfig) -> PeerConsts:
        """Settle the robot natively and collect the constants, as ``make_params`` does."""
        geom = read_geometry(mj_model)
        settled = settle(mj_model, geom, config.settle_s)
        return cls(
            init_qpos=settled.qpos.copy(),
            init_qvel=settled.qvel.copy(),
            q_stand=np.asarray(stand_targets(geom), dtype=np.float64),
            foot_rel=np.asarray(nominal_feet(geom), dtype=np.float64),
            x0=float(settled.qpos[geom.root_qpos_adr]),
            delta=config.delta_mm * 1e-3,
            max_joint_speed=geom.max_joint_speed,
            control_dt=float(mj_model.opt.timestep) * config.substeps,
            angle_limit=math.radians(config.angle_limit_deg),
            x_limit=config.x_limit_cm * 1e-2,
            init_angle=math.radians(config.init_angle_deg),
            init_rate=math.radians(config.init_rate_deg),
            upper_len=geom.upper_len,
            lower_len=geom.lower_len,
            substeps=config.substeps,
            max_steps=config.max_steps,
            leg_ctrl=np.asarray(geom.actuator_ids),
            root_qpos=geom.root_qpos_adr,
            root_dof=geom.root_dof_adr,
            pole_qpos=geom.pole_qpos_adr,
            pole_dof=geom.pole_dof_adr,
        )


_FORWARD = np.array([1.0, 0.0, 0.0])


def body_targets_np(b: float, k: PeerConsts) -> np.ndarray:
    """Numpy port of ``controller.body_targets``: joint targets (12,) for body shift ``b``."""
    return leg_ik(k.foot_rel - _FORWARD * b, k.upper_len, k.lower_len, xp=np).reshape(-1)


def command_np(
    q_cmd: np.ndarray, b_cmd: float, action: int, k: PeerConsts
) -> tuple[np.ndarray, float]:
    """Numpy port of ``controller.command``: new (joint targets (12,), body command)."""
    b_target = b_cmd + (2.0 * action - 1.0) * k.delta
    dq = body_targets_np(b_target, k) - q_cmd
    max_dq = k.max_joint_speed * k.control_dt
    scale = min(1.0, max_dq / max(float(np.max(np.abs(dq))), 1e-12))
    return q_cmd + scale * dq, b_cmd + scale * (b_target - b_cmd)


def torso_pitch_np(quat: np.ndarray) -> float:
    """Pitch about world y of a unit quaternion (w, x, y, z), as in ``env._torso_pitch``."""
    w, x, y, z = quat
    return math.atan2(2 * (x * z + w * y), 1 - 2 * (x * x + y * y))


def observe_np(qpos: np.ndarray, qvel: np.ndarray, k: PeerConsts) -> np.ndarray:
    """Numpy port of ``env.observe``: (x, v, c, w)."""
    c = torso_pitch_np(qpos[k.root_qpos + 3 : k.root_qpos + 7]) + qpos[k.pole_qpos]
    w = qvel[k.root_dof + 4] + qvel[k.pole_dof]
    return np.array([qpos[k.root_qpos] - k.x0, qvel[k.root_dof], c, w])


def discretize_np(obs: np.ndarray, bins: tuple[int, ...], ranges: np.ndarray) -> int:
    """Numpy port of ``qlearning.discretize``: flat state index, edges absorb overflow."""
    n = np.asarray(bins)
    with np.errstate(invalid="ignore"):
        frac = (obs + ranges) / (2 * ranges)
    frac = np.where(np.isfinite(frac), frac, 0.0)
    cell = np.clip(np.floor(frac * n), 0, n - 1).astype(np.int64)
    return int(np.ravel_multi_index(tuple(cell), bins, mode="clip"))


def unit_schedule(shape: str, steps: int) -> Callable[[int], float]:
    """Numpy port of ``trainer._shape``: a 1 -> 0 schedule over ``steps`` transitions."""
    steps = max(int(steps), 1)
    if shape == "linear":
        return lambda t: 1.0 - min(max(t / steps, 0.0), 1.0)
    if shape == "cosine":
        return lambda t: 0.5 * (1.0 + math.cos(math.pi * min(t, steps) / steps))
    return lambda t: 0.01 ** (t / steps) if t < steps else 0.0


class NativePeer:
    """One native MuJoCo environment plus a numpy Q-table, trained transition by transition."""

    def __init__(self, config: TrainConfig, seed: int = 0) -> None:
        self.config = config
        self.model = load_model(config.robot)
        self.k = PeerConsts.from_model(self.model, config.env)
        self.data = mujoco.MjData(self.model)
        self.rng = np.random.default_rng(seed)
        self.bins = tuple(config.bins)
        self.ranges = np.asarray(config.obs_range, dtype=np.float64)
        self.q = np.full((config.n_states, 2), config.q_start)
        self.visits = np.zeros((config.n_states, 2), np.int64)
        self.eps_shape = unit_schedule(config.schedule, config.eps_decay_steps)
        self.alpha_shape = unit_schedule(config.schedule, config.alpha_decay_steps)
        self.env_steps = 0
        self.episodes = 0
        self.physics_faults = 0
        self.recent: collections.deque[float] = collections.deque(maxlen=config.solved_window)
        self.solved_at_episode = -1
        self.reset()

    def reset(self) -> None:
        """Fresh episode: settled robot, pole at a random absolute tilt and rate."""
        k, d = self.k, self.data
        angle = self.rng.uniform(-k.init_angle, k.init_angle)
        rate = self.rng.uniform(-k.init_rate, k.init_rate)
        mujoco.mj_resetData(self.model, d)
        d.qpos[:] = k.init_qpos
        d.qvel[:] = k.init_qvel
        pitch = torso_pitch_np(k.init_qpos[k.root_qpos + 3 : k.root_qpos + 7])
        d.qpos[k.pole_qpos] = angle - pitch
        d.qvel[k.pole_dof] = rate
        d.ctrl[:] = 0.0
        d.ctrl[k.leg_ctrl] = k.q_stand
        self.q_cmd = k.q_stand.copy()
        self.b_cmd = 0.0
        self.t = 0
        self.obs = observe_np(d.qpos, d.qvel, k)

    def step(self) -> bool:
        """One transition: act, step the physics, TD-update; True when an episode ended."""
        k, d, cfg = self.k, self.data, self.config
        s = discretize_np(self.obs, self.bins, self.ranges)
        eps = cfg.eps_final + (1.0 - cfg.eps_final) * self.eps_shape(self.env_steps)
        alpha = cfg.alpha_final + (1.0 - cfg.alpha_final) * self.alpha_shape(self.env_steps)
        explore = self.rng.random() < eps
        action = int(self.rng.integers(2)) if explore else int(np.argmax(self.q[s]))

        q_new, b_new = command_np(self.q_cmd, self.b_cmd, action, k)
        for i in range(1, k.substeps + 1):
            # Interpolate the targets across the control step, as env.physics_step does.
            d.ctrl[k.leg_ctrl] = self.q_cmd + (i / k.substeps) * (q_new - self.q_cmd)
            mujoco.mj_step(self.model, d)
        self.q_cmd, self.b_cmd = q_new, b_new
        self.t += 1

        fault = not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel)))
        obs = np.zeros(4) if fault else observe_np(d.qpos, d.qvel, k)
        terminated = fault or abs(obs[2]) >= k.angle_limit or abs(obs[0]) >= k.x_limit
        truncated = self.t >= k.max_steps and not terminated
        reward = 0.0 if terminated else 1.0

        s_next = discretize_np(obs, self.bins, self.ranges)
        target = reward + (0.0 if terminated else cfg.gamma * float(np.max(self.q[s_next])))
        if fault:
            self.physics_faults += 1
        else:
            self.q[s, action] += alpha * (target - self.q[s, action])
            self.visits[s, action] += 1
        self.env_steps += 1
        self.obs = obs

        if not (terminated or truncated):
            return False
        self._finish_episode(float(self.t - int(terminated)))
        self.reset()
        return True

    def _finish_episode(self, ret: float) -> None:
        self.episodes += 1
        self.recent.append(ret)
        window = self.config.solved_window
        if (
            self.solved_at_episode < 0
            and len(self.recent) == window
            and sum(self.recent) >= self.config.solved_return * window
        ):
            self.solved_at_episode = self.episodes

    def run(self, n_steps: int) -> int:
        """Take ``n_steps`` transitions; return the number of episodes that ended."""
        ended = 0
        for _ in range(n_steps):
            ended += self.step()
        return ended
