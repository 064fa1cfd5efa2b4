"""The env and its controller in native MuJoCo (the ``mujoco`` package), numpy only.

One implementation of ``mjxpend.env``'s semantics outside MJX, shared by the native
evaluation backend (``eval.py --backend native``, ``mjxpend.nativeeval``), the native
benchmark peer (``benchmarks/native_peer.py``) and the experiments: the body-shift
controller (leg IK, joint speed cap, target interpolation across substeps), the
observation, termination/truncation and fresh auto-resets, vectorised across envs.
No JAX: every port takes any leading batch shape (``tests/test_benchmark_smoke.py``
checks them against the JAX originals). The physics runs on one of two backends:

* ``DataPhysics``: one ``MjData`` per env, ``mj_step`` from Python, the envs split over
  a thread pool (MuJoCo releases the GIL inside ``mj_step``);
* ``RolloutPhysics``: one ``mujoco.rollout`` call per control step, which steps every
  env in C on its own persistent thread pool.

Solver settings (``native_model``): ``mjx`` is the MJCF as MJX runs it (Newton, 1
iteration, 1 line search); ``converged`` is the same Newton solver with MuJoCo's
default iteration counts (100, line search 50) and a tolerance 100x tighter than its
default (1e-10 instead of 1e-8).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Protocol

import mujoco
import mujoco.rollout
import numpy as np

from mjxpend.choices import SOLVERS
from mjxpend.controller import nominal_feet, stand_targets
from mjxpend.env import settle
from mjxpend.robot import leg_ik, load_model, read_geometry
from mjxpend.task import EnvConfig

PHYSICS: tuple[str, ...] = ("rollout", "data")
# MuJoCo's default iteration counts; the tolerance tighter than its default 1e-8. The
# robustness study's native friction check used the same (experiments/friction.py).
CONVERGED: dict[str, Any] = {"iterations": 100, "ls_iterations": 50, "tolerance": 1e-10}


def native_model(robot: str, solver: str) -> mujoco.MjModel:
    """The robot's MJCF compiled with the solver settings ``solver`` (``SOLVERS``)."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; valid: {', '.join(SOLVERS)}")
    model = load_model(robot)
    if solver == "converged":
        for name, value in CONVERGED.items():
            setattr(model.opt, name, value)
    return model


def solver_settings(model: mujoco.MjModel) -> dict[str, Any]:
    """The physics options a native evaluation ran with, for eval.json."""
    opt = model.opt
    return {
        "solver": mujoco.mjtSolver(opt.solver).name.removeprefix("mjSOL_").lower(),
        "iterations": int(opt.iterations),
        "ls_iterations": int(opt.ls_iterations),
        "tolerance": float(opt.tolerance),
        "ls_tolerance": float(opt.ls_tolerance),
        "cone": mujoco.mjtCone(opt.cone).name.removeprefix("mjCONE_").lower(),
        "integrator": mujoco.mjtIntegrator(opt.integrator).name.removeprefix("mjINT_").lower(),
        "timestep": float(opt.timestep),
    }


@dataclasses.dataclass(frozen=True)
class NativeConsts:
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
    def from_model(cls, mj_model: mujoco.MjModel, config: EnvConfig) -> NativeConsts:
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


def body_targets_np(b: np.ndarray | float, k: NativeConsts) -> np.ndarray:
    """Numpy port of ``controller.body_targets``: joint targets (..., 12) for shifts (...)."""
    b = np.asarray(b, dtype=np.float64)
    feet = k.foot_rel - _FORWARD * b[..., None, None]  # (..., 4, 3)
    return leg_ik(feet, k.upper_len, k.lower_len, xp=np).reshape(*b.shape, 12)


def command_np(
    q_cmd: np.ndarray, b_cmd: np.ndarray | float, action: np.ndarray | int, k: NativeConsts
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


def observe_np(qpos: np.ndarray, qvel: np.ndarray, k: NativeConsts) -> np.ndarray:
    """Numpy port of ``env.observe``: (..., 4) (x, v, c, w) from (..., nq), (..., nv)."""
    c = torso_pitch_np(qpos[..., k.root_qpos + 3 : k.root_qpos + 7]) + qpos[..., k.pole_qpos]
    w = qvel[..., k.root_dof + 4] + qvel[..., k.pole_dof]
    x = qpos[..., k.root_qpos] - k.x0
    return np.stack([x, qvel[..., k.root_dof], c, w], axis=-1)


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
        damped = model.dof_damping.any() and not (
            model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
        )
        if model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER or damped:
            raise ValueError("RolloutPhysics recovers the warm start from explicit Euler's update")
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
    """What one batched control step returns (per env, before any reset)."""

    final_obs: np.ndarray  # (B, 4) observation after the step, before auto-reset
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
        k: NativeConsts,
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

    def advance(self, actions: np.ndarray) -> Transition:
        """One control step of every env (actions (B,)) without auto-reset: ``physics_step``."""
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
        self.obs = obs.copy()
        return Transition(
            final_obs=obs,
            reward=np.where(terminated, 0.0, 1.0),
            terminated=terminated,
            truncated=truncated,
            fault=fault,
            episode_length=np.where(terminated | truncated, self.t, 0),
        )

    def step(self, actions: np.ndarray) -> Transition:
        """One control step of every env (actions (B,)), auto-resetting the ended ones."""
        tr = self.advance(actions)
        rows = (tr.terminated | tr.truncated).nonzero()[0]
        if rows.size:
            self.reset(rows)
        return tr
