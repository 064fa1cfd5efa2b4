"""The peers a user would write instead of MJX: native MuJoCo stepped from Python.

``NativeTrainer`` is a numpy tabular Q-learner over ``num_envs`` native MuJoCo
environments with the semantics of ``mjxpend.trainer`` in its default configuration
(the rival of ``train.py``'s defaults, nothing else): the same body-shift controller
(leg IK, joint speed cap, target interpolation across substeps), observation,
termination/truncation, fresh auto-reset, discretiser, epsilon-greedy, the exponential
schedules, the n-step TD target, ``--tables`` row offsets, per-cell step sizes and the
batched TD update (``qlearning.td_update``). Everything per step is numpy, vectorised
across the envs; calling ``jax.numpy`` per step would make the peer slow for reasons a
user would not accept. The physics runs on one of two backends:

* ``DataPhysics``: one ``MjData`` per env, ``mj_step`` from Python, the envs split over
  a thread pool (MuJoCo releases the GIL inside ``mj_step``);
* ``RolloutPhysics``: one ``mujoco.rollout`` call per control step, which steps every
  env in C on its own persistent thread pool.

``NativePeer`` is the same trainer on one env (``DataPhysics`` in the calling thread,
one table, one-step TD): the peer of ``ratio_train_vs_native_peer``. The batched one
at the trainer's batch size is ``native_batched_peer``. ``tests/test_benchmark_smoke.py``
checks these ports against the JAX originals.

python benchmarks/native_peer.py --robot model2 --seed 0 --physics rollout --json out.json

Its command line takes the robot, the seed, the batch and the budget; any other
``train.py`` flag is refused with one line (the peer trains the defaults only).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import itertools
import json
import math
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Protocol

import mujoco
import mujoco.rollout
import numpy as np

from mjxpend.choices import ROBOTS
from mjxpend.cli import Parser, fail
from mjxpend.config import (
    PAPER_EPISODE_STEPS,
    SOLVED_RETURN,
    SOLVED_WINDOW,
    ConfigError,
    TrainConfig,
    validate,
)
from mjxpend.controller import nominal_feet, stand_targets
from mjxpend.env import EnvConfig, settle
from mjxpend.loop import run_chunks
from mjxpend.robot import leg_ik, load_model, read_geometry

PHYSICS: tuple[str, ...] = ("rollout", "data")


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
        settled = settle(mj_model, geom)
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


# --- Ports of the JAX functions; every one takes any leading batch shape (...). ---


def body_targets_np(b: np.ndarray | float, k: PeerConsts) -> np.ndarray:
    """Numpy port of ``controller.body_targets``: joint targets (..., 12) for shifts (...)."""
    b = np.asarray(b, dtype=np.float64)
    feet = k.foot_rel - _FORWARD * b[..., None, None]  # (..., 4, 3)
    return leg_ik(feet, k.upper_len, k.lower_len, xp=np).reshape(*b.shape, 12)


def command_np(
    q_cmd: np.ndarray, b_cmd: np.ndarray | float, action: np.ndarray | int, k: PeerConsts
) -> tuple[np.ndarray, np.ndarray]:
    """Numpy port of ``controller.command``: new (joint targets (..., 12), body commands (...))."""
    b_cmd = np.asarray(b_cmd, dtype=np.float64)
    b_target = b_cmd + (2.0 * np.asarray(action) - 1.0) * k.delta  # (...) [m]
    dq = body_targets_np(b_target, k) - q_cmd  # (..., 12) [rad]
    max_dq = k.max_joint_speed * k.control_dt  # [rad] per control step
    scale = np.minimum(1.0, max_dq / np.maximum(np.abs(dq).max(axis=-1), 1e-12))  # (...)
    return q_cmd + scale[..., None] * dq, b_cmd + scale * (b_target - b_cmd)


def torso_pitch_np(quat: np.ndarray) -> np.ndarray:
    """Pitch about world y (...) of unit quaternions (..., 4) (w, x, y, z), as ``env``."""
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return np.arctan2(2 * (x * z + w * y), 1 - 2 * (x * x + y * y))


def observe_np(qpos: np.ndarray, qvel: np.ndarray, k: PeerConsts) -> np.ndarray:
    """Numpy port of ``env.observe``: (..., 4) (x, v, c, w) from (..., nq), (..., nv)."""
    c = torso_pitch_np(qpos[..., k.root_qpos + 3 : k.root_qpos + 7]) + qpos[..., k.pole_qpos]
    w = qvel[..., k.root_dof + 4] + qvel[..., k.pole_dof]
    x = qpos[..., k.root_qpos] - k.x0
    return np.stack([x, qvel[..., k.root_dof], c, w], axis=-1)


@functools.cache
def _grid(bins: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(bins (D,), row-major strides (D,)) of a state grid, built once per ``bins``."""
    n = np.asarray(bins)  # (D,)
    return n, np.cumprod((*bins[1:], 1)[::-1])[::-1]


def discretize_np(obs: np.ndarray, bins: tuple[int, ...], ranges: np.ndarray) -> np.ndarray:
    """Numpy port of ``qlearning.discretize``: flat state indices (...) of obs (..., D)."""
    n, strides = _grid(tuple(bins))
    frac = (obs + ranges) / (2 * ranges)  # (..., D)
    frac = np.where(np.isfinite(frac), frac, 0.0)
    cell = np.minimum(np.maximum(np.floor(frac * n), 0), n - 1).astype(np.int64)  # (..., D)
    # The cells are already clipped, so the dot with the strides is ravel_multi_index.
    return cell @ strides


def unit_schedule(steps: int) -> Callable[[int], float]:
    """Numpy port of ``trainer._decay``: 1 -> 0 exponentially over ``steps`` transitions."""
    steps = max(int(steps), 1)
    return lambda t: 0.01 ** (t / steps) if t < steps else 0.0


def td_targets_np(
    q: np.ndarray, reward: np.ndarray, next_state: np.ndarray, terminated: np.ndarray, gamma: float
) -> np.ndarray:
    """Numpy port of ``qlearning.td_targets``: one-step TD targets (B,)."""
    bootstrap = q[next_state].max(axis=-1)  # (B,)
    return reward + gamma * np.where(terminated, 0.0, bootstrap)  # (B,)


def in_episode_np(done: np.ndarray) -> np.ndarray:
    """Numpy port of ``qlearning.in_episode``: (n, B) steps in their oldest step's episode."""
    return np.cumsum(done, axis=0) - done == 0


def nstep_targets_np(
    q: np.ndarray,
    reward: np.ndarray,
    terminated: np.ndarray,
    done: np.ndarray,
    next_state: np.ndarray,
    gamma: float,
) -> np.ndarray:
    """Numpy port of ``qlearning.nstep_targets``: targets (B,) of the oldest of (n, B)."""
    n, b = reward.shape
    alive = in_episode_np(done)  # (n, B)
    powers = gamma ** np.arange(n, dtype=q.dtype)[:, None]  # (n, 1)
    partial = np.sum(np.where(alive, powers * reward, 0.0), axis=0)  # (B,)
    first_end = done & alive  # (n, B), at most one True per column
    last = np.where(np.any(first_end, axis=0), np.argmax(first_end, axis=0), n - 1)  # (B,)
    cols = np.arange(b)
    bootstrap = np.max(q[next_state[last, cols]], axis=-1) * gamma ** (last + 1)  # (B,)
    no_bootstrap = terminated[last, cols] & first_end[last, cols]  # (B,)
    return partial + np.where(no_bootstrap, 0.0, bootstrap)


def td_update_np(
    q: np.ndarray,
    state: np.ndarray,
    action: np.ndarray,
    target: np.ndarray,
    alpha: float,
    mask: np.ndarray | None = None,
    visits: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Numpy port of ``qlearning.td_update``, in place on ``q``; (flat cells, counts) (U,).

    Only the U cells the batch hits are touched (the JAX version builds whole (S, A)
    tables, which in numpy would cost a table's worth of work per step): each moves by
    ``rate * mean(delta)`` with the same ``rate`` as ``td_update``; ``visits`` (S, A)
    is read for the sample-average floor, never written.
    """
    mask = np.ones(target.shape, dtype=bool) if mask is None else mask
    delta = np.where(mask, target - q[state, action], 0.0)  # (B,)
    flat = state * q.shape[1] + action  # (B,) flat cell ids
    # Scatter-add over the distinct cells: duplicates sum, independent of their order.
    if flat.size == 1:  # one env: np.unique's overhead would dominate the 1-env peer
        cells, inverse = flat, np.zeros(1, np.intp)  # (1,), (1,)
    else:
        cells, inverse = np.unique(flat, return_inverse=True)  # (U,), (B,)
    delta_sum = np.bincount(inverse, weights=delta, minlength=cells.size)  # (U,)
    count = np.bincount(inverse, weights=mask.astype(np.float64), minlength=cells.size)  # (U,)
    rate = 1.0 - (1.0 - alpha) ** count  # (U,), 0 where count == 0
    if visits is not None:
        rate = np.maximum(rate, count / (visits.flat[cells] + 1.0 + count))  # (U,)
    q.flat[cells] += rate * delta_sum / np.maximum(count, 1.0)
    return cells, count.astype(np.int64)


def criterion_return_np(length: np.ndarray, terminated: np.ndarray, cap: int) -> np.ndarray:
    """Numpy port of ``trainer.criterion_return``: rewards (B,) within the first ``cap`` steps."""
    return np.minimum(length - terminated.astype(np.int64), cap).astype(np.float64)


# --- Physics backends: ctrl (B, substeps, nu) in, qpos (B, nq) and qvel (B, nv) out. ---


class Physics(Protocol):
    """What the envs need from a physics backend."""

    qpos: np.ndarray  # (B, nq) after the last step or start
    qvel: np.ndarray  # (B, nv)

    def step(self, ctrl: np.ndarray) -> None:
        """Advance every env by ``ctrl.shape[1]`` physics steps, ctrl (B, substeps, nu)."""

    def start(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put envs ``rows`` (R,) into fresh data with qpos (R, nq), qvel (R, nv)."""


class DataPhysics:
    """One ``MjData`` per env, ``mj_step`` from Python; envs split over ``threads`` threads."""

    def __init__(self, model: mujoco.MjModel, num_envs: int, threads: int = 1) -> None:
        self.model = model
        self.datas = [mujoco.MjData(model) for _ in range(num_envs)]
        self.qpos = np.zeros((num_envs, model.nq))  # (B, nq)
        self.qvel = np.zeros((num_envs, model.nv))  # (B, nv)
        threads = max(1, min(threads, num_envs))
        bounds = np.linspace(0, num_envs, threads + 1).astype(int)
        self.slices = [(int(lo), int(hi)) for lo, hi in itertools.pairwise(bounds)]
        # One thread: step in the caller, as a plain loop would (no pool hand-off).
        self.pool = ThreadPoolExecutor(threads) if threads > 1 else None

    def _step_slice(self, ctrl: np.ndarray, lo: int, hi: int) -> None:
        model, datas, qpos, qvel = self.model, self.datas, self.qpos, self.qvel
        for i in range(lo, hi):
            d = datas[i]
            for c in ctrl[i]:  # (nu,) per substep
                d.ctrl[:] = c
                mujoco.mj_step(model, d)  # releases the GIL: the other threads run
            qpos[i] = d.qpos
            qvel[i] = d.qvel

    def step(self, ctrl: np.ndarray) -> None:
        """Advance every env by ``ctrl.shape[1]`` physics steps, ctrl (B, substeps, nu)."""
        if self.pool is None:
            self._step_slice(ctrl, 0, len(self.datas))
            return
        futures = [self.pool.submit(self._step_slice, ctrl, lo, hi) for lo, hi in self.slices]
        for f in futures:
            f.result()

    def start(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put envs ``rows`` (R,) into fresh data with qpos (R, nq), qvel (R, nv)."""
        for r, p, v in zip(rows, qpos, qvel, strict=True):
            d = self.datas[r]
            mujoco.mj_resetData(self.model, d)
            d.qpos[:] = p
            d.qvel[:] = v
            self.qpos[r] = p
            self.qvel[r] = v


class RolloutPhysics:
    """Every env stepped by one ``mujoco.rollout`` call per control step (C threads)."""

    SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS

    def __init__(self, model: mujoco.MjModel, num_envs: int, substeps: int, threads: int) -> None:
        if model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
            raise ValueError("RolloutPhysics recovers the warm start from Euler's update")
        self.model = model
        nstate = mujoco.mj_stateSize(model, self.SPEC)
        self.nq, self.nv = model.nq, model.nv
        self.state = np.zeros((num_envs, nstate))  # (B, nstate) time, qpos, qvel, act, ...
        self.warmstart = np.zeros((num_envs, model.nv))  # (B, nv) qacc_warmstart
        # Outputs allocated once: the calls then only step physics.
        self.out = np.zeros((num_envs, substeps, nstate))  # (B, substeps, nstate)
        self.sensor = np.zeros((num_envs, substeps, model.nsensordata))
        self.datas = [mujoco.MjData(model) for _ in range(max(1, threads))]
        self.scratch = mujoco.MjData(model)

    @property
    def qpos(self) -> np.ndarray:
        """(B, nq) positions, a view into the state."""
        return self.state[:, 1 : 1 + self.nq]

    @property
    def qvel(self) -> np.ndarray:
        """(B, nv) velocities, a view into the state."""
        return self.state[:, 1 + self.nq : 1 + self.nq + self.nv]

    def step(self, ctrl: np.ndarray) -> None:
        """Advance every env by ``ctrl.shape[1]`` physics steps, ctrl (B, substeps, nu)."""
        mujoco.rollout.rollout(
            self.model,
            self.datas,
            self.state,
            ctrl,
            nstep=ctrl.shape[1],
            initial_warmstart=self.warmstart,
            state=self.out,
            sensordata=self.sensor,
            persistent_pool=True,
        )
        # rollout's state has no qacc_warmstart, and without it the 1-iteration Newton
        # solver drifts far from continuous stepping (cm within 100 steps). mj_step
        # leaves qacc_warmstart = qacc, and Euler gives qvel' = qvel + h qacc, so the
        # last substep's velocity change recovers it (matches mj_step to ~1e-13).
        before = self.out[:, -2] if ctrl.shape[1] > 1 else self.state  # (B, nstate)
        after = self.out[:, -1]  # (B, nstate)
        v = slice(1 + self.nq, 1 + self.nq + self.nv)
        self.warmstart[:] = (after[:, v] - before[:, v]) / self.model.opt.timestep  # (B, nv)
        self.state[:] = after

    def start(self, rows: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put envs ``rows`` (R,) into fresh data with qpos (R, nq), qvel (R, nv)."""
        d = self.scratch
        for r, p, v in zip(rows, qpos, qvel, strict=True):
            mujoco.mj_resetData(self.model, d)
            d.qpos[:] = p
            d.qvel[:] = v
            mujoco.mj_getState(self.model, d, self.state[r], self.SPEC)
            self.warmstart[r] = 0.0  # a fresh MjData's qacc_warmstart


def make_physics(
    kind: str, model: mujoco.MjModel, num_envs: int, substeps: int, threads: int
) -> Physics:
    """The physics backend ``kind`` (``rollout`` or ``data``) for ``num_envs`` envs."""
    if kind == "rollout":
        return RolloutPhysics(model, num_envs, substeps, threads)
    if kind == "data":
        return DataPhysics(model, num_envs, threads)
    raise ValueError(f"unknown physics {kind!r}; valid: {', '.join(PHYSICS)}")


@dataclasses.dataclass
class Transition:
    """What one batched control step returns (per env, before learning)."""

    final_obs: np.ndarray  # (B, 4) observation before auto-reset
    reward: np.ndarray  # (B,)
    terminated: np.ndarray  # (B,) bool
    truncated: np.ndarray  # (B,) bool
    fault: np.ndarray  # (B,) bool non-finite physics
    episode_length: np.ndarray  # (B,) int steps of the episode that ended, else 0


class NativeEnvs:
    """``num_envs`` native environments with the semantics of ``vmap(env.step)``."""

    def __init__(
        self,
        model: mujoco.MjModel,
        k: PeerConsts,
        num_envs: int,
        rng: np.random.Generator,
        physics: str = "rollout",
        threads: int = 1,
    ) -> None:
        self.model, self.k, self.rng = model, k, rng
        self.num_envs = num_envs
        self.physics = make_physics(physics, model, num_envs, k.substeps, threads)
        self.q_cmd = np.tile(k.q_stand, (num_envs, 1))  # (B, 12) joint targets last sent
        self.b_cmd = np.zeros(num_envs)  # (B,) body command [m]
        self.t = np.zeros(num_envs, np.int64)  # (B,) steps in the current episode
        self.obs = np.zeros((num_envs, 4))  # (B, 4) observation after auto-reset
        # ctrl (B, substeps, nu): actuators other than the legs stay 0, as in env.reset.
        self.ctrl = np.zeros((num_envs, k.substeps, model.nu))
        self.fracs = np.arange(1, k.substeps + 1) / k.substeps  # (substeps,)
        # A slice when the legs are every actuator: fancy indexing costs per step.
        every = np.array_equal(k.leg_ctrl, np.arange(model.nu))
        self.leg: slice | np.ndarray = slice(None) if every else k.leg_ctrl
        self.pitch0 = float(torso_pitch_np(k.init_qpos[k.root_qpos + 3 : k.root_qpos + 7]))
        self.reset(np.arange(num_envs))

    def start_pose(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(qpos (n, nq), qvel (n, nv)) of fresh starts: pole at a random tilt and rate."""
        k = self.k
        angle = self.rng.uniform(-k.init_angle, k.init_angle, n)  # (n,) absolute tilt [rad]
        rate = self.rng.uniform(-k.init_rate, k.init_rate, n)  # (n,) [rad/s]
        qpos = np.tile(k.init_qpos, (n, 1))  # (n, nq)
        qvel = np.tile(k.init_qvel, (n, 1))  # (n, nv)
        qpos[:, k.pole_qpos] = angle - self.pitch0  # absolute tilt = torso pitch + hinge
        qvel[:, k.pole_dof] = rate
        return qpos, qvel

    def reset(self, rows: np.ndarray, pose: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Fresh episodes in envs ``rows`` (R,), from ``pose`` or freshly drawn starts."""
        qpos, qvel = self.start_pose(len(rows)) if pose is None else pose
        self.physics.start(rows, qpos, qvel)
        self.q_cmd[rows] = self.k.q_stand
        self.b_cmd[rows] = 0.0
        self.t[rows] = 0
        self.obs[rows] = observe_np(qpos, qvel, self.k)

    def step(self, actions: np.ndarray) -> Transition:
        """One control step of every env (actions (B,)), auto-resetting the ended ones."""
        k = self.k
        q_new, b_new = command_np(self.q_cmd, self.b_cmd, actions, k)  # (B, 12), (B,)
        # Interpolate the targets across the control step, as env.physics_step does.
        step_q = q_new - self.q_cmd  # (B, 12)
        self.ctrl[:, :, self.leg] = (
            self.q_cmd[:, None] + self.fracs[None, :, None] * step_q[:, None]
        )  # (B, substeps, 12)
        self.physics.step(self.ctrl)
        self.q_cmd, self.b_cmd = q_new, b_new
        self.t += 1
        qpos, qvel = self.physics.qpos, self.physics.qvel
        fault = ~(np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1))  # (B,)
        obs = observe_np(qpos, qvel, k)  # (B, 4); NaN propagates without warnings
        obs[fault] = 0.0
        out = (np.abs(obs[:, 2]) >= k.angle_limit) | (np.abs(obs[:, 0]) >= k.x_limit)  # (B,)
        terminated = out | fault
        truncated = (self.t >= k.max_steps) & ~terminated
        done = terminated | truncated
        tr = Transition(
            final_obs=obs,
            reward=np.where(terminated, 0.0, 1.0),
            terminated=terminated,
            truncated=truncated,
            fault=fault,
            episode_length=np.where(done, self.t, 0),
        )
        self.obs = obs.copy()
        rows = done.nonzero()[0]
        if rows.size:
            self.reset(rows)
        return tr


class NativeTrainer:
    """``mjxpend.trainer`` in numpy over native envs: act, step, one batched TD update."""

    def __init__(
        self,
        config: TrainConfig,
        physics: str = "rollout",
        threads: int = 2,
        seed: int | None = None,
    ) -> None:
        self.config = validate(config)
        self.model = load_model(config.robot)
        self.k = PeerConsts.from_model(self.model, config.env)
        self.rng = np.random.default_rng(config.seed if seed is None else seed)
        b = config.num_envs
        self.envs = NativeEnvs(self.model, self.k, b, self.rng, physics, threads)
        self.bins = tuple(config.bins)
        self.ranges = np.asarray(config.obs_range, dtype=np.float64)  # (4,)
        # Env e learns into table e // (B / tables): its cells start at that table's row.
        self.table_offset = (np.arange(b) // (b // config.tables)) * config.n_states  # (B,)
        self.q = np.full((config.table_rows, 2), config.q_start)  # (K * S, 2)
        self.visits = np.zeros((config.table_rows, 2), np.int64)  # (K * S, 2)
        self.eps_shape = unit_schedule(config.eps_decay_steps)
        self.alpha_shape = unit_schedule(config.alpha_decay_steps)
        n = config.n_step
        # The last n transitions per env, oldest first (trainer.History); n = 1: none.
        self.history: dict[str, np.ndarray] | None = None
        if n > 1:
            ints, flags = np.zeros((n, b), np.int64), np.zeros((n, b), bool)
            self.history = {
                "state": ints.copy(),
                "action": ints.copy(),
                "reward": np.zeros((n, b)),
                "terminated": flags.copy(),
                "done": flags.copy(),
                "next_state": ints.copy(),
                "fault": flags.copy(),
            }
        self.iteration = 0
        self.env_steps = 0
        self.episodes = 0
        self.physics_faults = 0
        self.recent: collections.deque[float] = collections.deque(maxlen=SOLVED_WINDOW)
        self.solved_at_episode = -1
        self.solved_at_step = -1

    def epsilon(self) -> float:
        """Exploration rate at the current transition count."""
        cfg = self.config
        return cfg.eps_final + (1.0 - cfg.eps_final) * self.eps_shape(self.env_steps)

    def alpha(self) -> float:
        """Learning rate at the current transition count."""
        cfg = self.config
        return cfg.alpha_final + (1.0 - cfg.alpha_final) * self.alpha_shape(self.env_steps)

    def cells(self, obs: np.ndarray) -> np.ndarray:
        """Row of each env's own table (B,) for observations (B, 4)."""
        return self.table_offset + discretize_np(obs, self.bins, self.ranges)

    def targets(
        self, s: np.ndarray, actions: np.ndarray, tr: Transition, s_next: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """(states, actions, TD targets, keep) (B,) each this step learns, as ``batch_targets``."""
        h = self.history
        if h is None:
            target = td_targets_np(self.q, tr.reward, s_next, tr.terminated, self.config.gamma)
            return s, actions, target, ~tr.fault
        done = tr.terminated | tr.truncated
        new = (s, actions, tr.reward, tr.terminated, done, s_next, tr.fault)
        for name, x in zip(h, new, strict=True):
            h[name][:-1] = h[name][1:]  # drop the oldest, append the newest
            h[name][-1] = x
        return self._window(h)

    def _window(self, h: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
        cfg = self.config
        target = nstep_targets_np(
            self.q, h["reward"], h["terminated"], h["done"], h["next_state"], cfg.gamma
        )
        # The oldest transition learns once the window is full, unless a physics fault
        # lies inside its episode's part of the window.
        faulty = np.any(h["fault"] & in_episode_np(h["done"]), axis=0)  # (B,)
        keep = ~faulty & (self.iteration >= cfg.n_step - 1)
        return h["state"][0].copy(), h["action"][0].copy(), target, keep

    def step(self) -> int:
        """One batched iteration: act, step every env, TD-update; episodes that ended."""
        cfg = self.config
        b = cfg.num_envs
        eps, alpha = self.epsilon(), self.alpha()
        s = self.cells(self.envs.obs)  # (B,)
        explore = self.rng.random(b) < eps  # (B,)
        random_action = self.rng.integers(0, 2, b)  # (B,)
        actions = np.where(explore, random_action, np.argmax(self.q[s], axis=1))  # (B,)
        tr = self.envs.step(actions)
        s_next = self.cells(tr.final_obs)  # (B,) pre-reset next state
        state, action, target, keep = self.targets(s, actions, tr, s_next)
        cells, count = td_update_np(
            self.q,
            state,
            action,
            target,
            alpha,
            mask=keep,
            visits=self.visits if cfg.count_alpha else None,
        )
        self.visits.flat[cells] += count
        self.iteration += 1
        self.env_steps += b
        self.physics_faults += int(tr.fault.sum())  # a count: faults are rare
        done = (tr.terminated | tr.truncated).nonzero()[0]  # env order, as update_recent
        if done.size:
            returns = criterion_return_np(
                tr.episode_length[done], tr.terminated[done], PAPER_EPISODE_STEPS
            )
            for ret in returns:
                self._finish_episode(float(ret))
        return int(done.size)

    def _finish_episode(self, ret: float) -> None:
        self.episodes += 1
        self.recent.append(ret)
        if (
            self.solved_at_episode < 0
            and len(self.recent) == SOLVED_WINDOW
            and sum(self.recent) >= SOLVED_RETURN * SOLVED_WINDOW
        ):
            self.solved_at_episode = self.episodes
            # The trainer stamps the env steps after the batched step that solved it.
            self.solved_at_step = self.env_steps

    @property
    def solved(self) -> bool:
        """Whether the criterion has held."""
        return self.solved_at_episode >= 0

    def run(self, n_iterations: int, stop_when_solved: bool = False) -> int:
        """Take ``n_iterations`` batched steps (or stop once solved); episodes that ended."""
        ended = 0
        for _ in range(n_iterations):
            ended += self.step()
            if stop_when_solved and self.solved:
                break
        return ended


class NativePeer(NativeTrainer):
    """One native env, ``mj_step`` in the calling thread, one table, one-step TD."""

    def __init__(self, config: TrainConfig, seed: int = 0) -> None:
        one = dataclasses.replace(config, num_envs=1, tables=1, n_step=1)
        super().__init__(one, physics="data", threads=1, seed=seed)


# The flags of the peer: what a benchmark varies; everything else is train.py's default.
PEER_FLAGS: tuple[str, ...] = ("--robot", "--seed", "--num-envs", "--total-steps")


class PeerParser(Parser):
    """The peer's flags; any other (a ``train.py`` flag included) is one line, exit 2."""

    def parse_args(self, args: Any = None, namespace: Any = None) -> argparse.Namespace:
        """Parse, refusing every flag the peer does not take."""
        ns, extra = self.parse_known_args(args, namespace)
        if extra:
            self.error(
                f"the native peer trains train.py's default configuration only; it does not "
                f"take {' '.join(extra)} (its flags: {', '.join(PEER_FLAGS)}, --physics, "
                "--threads, --json)"
            )
        return ns


def build_parser() -> PeerParser:
    """The peer's command line: the robot, the seed, the batch, the budget, its physics."""
    default = TrainConfig()
    p = PeerParser(prog="native_peer.py", description="Train the batched native peer until solved.")
    p.add_argument("--robot", choices=ROBOTS, default=default.robot)
    p.add_argument("--seed", type=int, default=default.seed)
    p.add_argument("--num-envs", type=int, default=default.num_envs)
    p.add_argument("--total-steps", type=int, default=default.total_steps)
    p.add_argument("--physics", choices=PHYSICS, default="rollout")
    p.add_argument("--threads", type=int, default=2, help="physics threads (default 2)")
    p.add_argument("--json", default=None, help="write the result JSON here")
    return p


def main(argv: list[str] | None = None) -> int:
    """Train ``NativeTrainer`` on the default config, stop when solved; print the result."""
    args = build_parser().parse_args(argv)
    extra = {k: vars(args).pop(k) for k in ("physics", "threads", "json")}
    try:
        env = EnvConfig(robot=args.robot)
        config = validate(
            TrainConfig(
                env=env, seed=args.seed, num_envs=args.num_envs, total_steps=args.total_steps
            )
        )
    except ConfigError as err:
        fail(str(err))
    trainer = NativeTrainer(config, physics=extra["physics"], threads=extra["threads"])
    iterations = config.num_chunks * config.chunk_iters
    t0 = time.perf_counter()

    def chunk(t: NativeTrainer, _: Any) -> tuple[NativeTrainer, int]:
        return t, t.run(config.chunk_iters, stop_when_solved=True)

    run_chunks(chunk, trainer, None, range(config.num_chunks), is_final=lambda t: t.solved)
    wall = time.perf_counter() - t0
    result: dict[str, Any] = {
        "robot": config.robot,
        "seed": config.seed,
        "num_envs": config.num_envs,
        "physics": extra["physics"],
        "threads": extra["threads"],
        "solved": trainer.solved,
        "solved_at_episode": trainer.solved_at_episode,
        "solved_at_env_step": trainer.solved_at_step,
        "episodes": trainer.episodes,
        "env_steps": trainer.env_steps,
        "budget_env_steps": iterations * config.num_envs,
        "physics_faults": trainer.physics_faults,
        "wall_s": wall,
        "sps": trainer.env_steps / wall,
    }
    print(json.dumps(result))
    if extra["json"]:
        Path(extra["json"]).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
