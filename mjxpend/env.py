"""Pure-functional MJX environment: an inverted pendulum on a quadruped's back.

Observation ``(x, v, c, w)`` (paper eq. 2): body displacement from the settled start
[m], body velocity [m/s], absolute pole tilt from vertical [rad], pole angular
velocity [rad/s].

Action: ``0`` moves the body backward, ``1`` forward, by ``delta`` metres per control
step (paper eq. 1). The body-shift controller turns the displacement into 12 joint
targets by leg IK with the feet planted, rate-limited to the robot's joint speed cap.

Reward: 1 while ``|x| < x_limit`` and ``|c| < angle_limit`` (paper eq. 3), 0 on the
terminating step.

Termination: ``terminated`` when ``|c| >= 4.1 deg`` or ``|x| >= 4.2 cm`` or the physics
produced a non-finite state; ``truncated`` when the episode reaches ``max_steps``
(12,000 by default, 60 s; the paper's 500 with ``--preset paper``) without
terminating. The two flags are never both set. After either, the env auto-resets to a
freshly drawn random start; ``final_obs`` keeps the observation before the reset for
learning.

Randomized physics (``EnvConfig.randomize``, ``randomize.py``): every reset draws the
episode's physics, sensing and actuation delay from ``EnvParams.randomize`` and carries
the draw in ``State.rand``. The policy then reads ``policy_obs(state)`` (noisy, biased)
while ``obs`` stays the true observation that termination, reward and every recorded
statistic use. Without it ``State.rand`` is None and nothing of it is traced.
"""

from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

# MJX probes for its optional Warp backend at import and prints the failure to stdout.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from mjxpend import controller, randomize
from mjxpend.controller import ControllerParams
from mjxpend.randomize import Randomized, Ranges
from mjxpend.robot import RobotGeometry, load_model, read_geometry
from mjxpend.task import PAST_STEP_DIM, EnvConfig


@struct.dataclass
class EnvParams:
    """Everything ``reset``/``step`` read; array fields may be vmapped (perturbations)."""

    model: mjx.Model
    init_qpos: jax.Array  # (nq,) settled standing pose, pole upright
    init_qvel: jax.Array  # (nv,)
    q_stand: jax.Array  # (12,) joint targets of the settled pose
    controller: ControllerParams  # body-shift increment, joint cap, leg lengths
    x0: jax.Array  # () settled body x, the origin of the observation
    angle_limit: jax.Array  # () [rad]
    x_limit: jax.Array  # () [m]
    init_angle: jax.Array  # () [rad]
    init_rate: jax.Array  # () [rad/s]
    # Static: they set shapes or index arrays, so they are part of the compiled program.
    substeps: int = struct.field(pytree_node=False)
    max_steps: int = struct.field(pytree_node=False)
    leg_ctrl: tuple[int, ...] = struct.field(pytree_node=False)
    leg_qpos: tuple[int, ...] = struct.field(pytree_node=False)  # in actuator order
    root_qpos: int = struct.field(pytree_node=False)
    root_dof: int = struct.field(pytree_node=False)
    pole_qpos: int = struct.field(pytree_node=False)
    pole_dof: int = struct.field(pytree_node=False)
    # Randomized physics: where each reset draws its episode from; None: the nominal robot.
    randomize: Ranges | None = None
    # Past steps the policy reads beside the observation (``EnvConfig.obs_history``).
    history: int = struct.field(pytree_node=False, default=0)

    @property
    def control_dt(self) -> jax.Array:
        """Seconds per control step."""
        return self.model.opt.timestep * self.substeps


@struct.dataclass
class State:
    """One environment's state; change it only with ``.replace``."""

    data: mjx.Data
    obs: jax.Array  # (4,) observation after auto-reset
    final_obs: jax.Array  # (4,) observation before auto-reset (== obs if no reset)
    q_cmd: jax.Array  # (12,) joint targets last sent
    b_cmd: jax.Array  # () body displacement last sent [m]
    reward: jax.Array  # ()
    terminated: jax.Array  # () bool
    truncated: jax.Array  # () bool
    physics_fault: jax.Array  # () bool, non-finite physics this step
    t: jax.Array  # () int32 steps taken in the current episode
    episode_length: jax.Array  # () int32 length of the episode that just ended, else 0
    key: jax.Array  # PRNG key for the next auto-reset
    rand: Randomized | None = None  # this episode's physics draw and sensing (randomize)
    # ``history`` > 0: the last H steps' (observation seen (4,), action as -1 / +1), oldest
    # first, of the current episode (zeros before its start), and of the pre-reset one.
    past: jax.Array | None = None  # (H, 5)
    final_past: jax.Array | None = None  # (H, 5)


# Native settling before the start pose is taken [s]: the robot sags during its first
# second (docs/physics.md), and the settled pose is the start and x = 0.
SETTLE_S = 1.5


def settle(
    mj_model: mujoco.MjModel, geom: RobotGeometry, seconds: float = SETTLE_S
) -> mujoco.MjData:
    """Stand the robot on its IK pose with the pole held upright until it stops sagging."""
    data = mujoco.MjData(mj_model)
    q = np.asarray(controller.stand_targets(geom))  # (12,)
    data.qpos[geom.qpos_adr] = q
    data.qpos[geom.root_qpos_adr + 2] = geom.standing_height
    data.ctrl[geom.actuator_ids] = q
    for _ in range(round(seconds / mj_model.opt.timestep)):
        # Hold the pole so the settled pose is the upright start the task begins from.
        data.qpos[geom.pole_qpos_adr] = 0.0
        data.qvel[geom.pole_dof_adr] = 0.0
        mujoco.mj_step(mj_model, data)
    data.qpos[geom.pole_qpos_adr] = 0.0
    data.qvel[:] = 0.0
    return data


def make_params(
    config: EnvConfig, mj_model: mujoco.MjModel | None = None, device: jax.Device | None = None
) -> EnvParams:
    """Compile the robot, settle it natively and pack everything ``step`` reads."""
    mj_model = load_model(config.robot) if mj_model is None else mj_model
    geom = read_geometry(mj_model)
    settled = settle(mj_model, geom)
    f32 = lambda v: jnp.asarray(v, dtype=jnp.float32)  # noqa: E731
    rand = None
    if config.randomize:
        ids = body_ids(mj_model, geom)
        rand = randomize.ranges(config.range_spec(), ids)
    return EnvParams(
        model=mjx.put_model(mj_model, device=device),
        init_qpos=f32(settled.qpos),
        init_qvel=f32(settled.qvel),
        q_stand=f32(controller.stand_targets(geom)),
        controller=controller.make_params(geom, config.delta_mm * 1e-3),
        x0=f32(settled.qpos[geom.root_qpos_adr]),
        angle_limit=f32(np.deg2rad(config.angle_limit_deg)),
        x_limit=f32(config.x_limit_cm * 1e-2),
        init_angle=f32(np.deg2rad(config.init_angle_deg)),
        init_rate=f32(np.deg2rad(config.init_rate_deg)),
        substeps=config.substeps,
        max_steps=config.max_steps,
        leg_ctrl=tuple(int(i) for i in geom.actuator_ids),
        leg_qpos=tuple(int(i) for i in geom.qpos_adr),
        root_qpos=geom.root_qpos_adr,
        root_dof=geom.root_dof_adr,
        pole_qpos=geom.pole_qpos_adr,
        pole_dof=geom.pole_dof_adr,
        randomize=rand,
        history=config.obs_history,
    )


def body_ids(mj_model: mujoco.MjModel, geom: RobotGeometry) -> randomize.Bodies:
    """The static body indices the physics change needs."""
    return randomize.bodies(geom.pole_body, geom.torso_body, mj_model.body_inertia[geom.pole_body])


def with_physics(params: EnvParams, p: randomize.Physics, ids: randomize.Bodies) -> EnvParams:
    """Env params of one episode's mechanics ``p`` (sensing and delay act in ``step``)."""
    return params.replace(
        model=randomize.apply_model(params.model, p, ids),
        controller=randomize.apply_controller(params.controller, p),
    )


def episode_params(state: State, params: EnvParams) -> EnvParams:
    """The params the physics of ``state``'s episode runs on (``params`` when nominal)."""
    if state.rand is None or params.randomize is None:
        return params
    return with_physics(params, state.rand.physics, params.randomize.bodies)


def seen_obs(state: State) -> jax.Array:
    """The observation the policy sees now (4,): sensed, or the true one when nominal."""
    return state.obs if state.rand is None else state.rand.obs


def with_past(seen: jax.Array, past: jax.Array | None) -> jax.Array:
    """The policy's input (..., 4 + 5H): ``seen`` (..., 4), then the past steps (..., H, 5)
    flattened (batched states too)."""
    if past is None:
        return seen
    return jnp.concatenate([seen, past.reshape(*past.shape[:-2], -1)], axis=-1)


def policy_obs(state: State) -> jax.Array:
    """What the policy reads (4 + 5H,): ``seen_obs``, then its past steps (``history``)."""
    return with_past(seen_obs(state), state.past)


def policy_final_obs(state: State) -> jax.Array:
    """What the policy read of the pre-reset state (``policy_obs`` of it)."""
    seen = state.final_obs if state.rand is None else state.rand.final_obs
    return with_past(seen, state.final_past)


def push_past(state: State, action: jax.Array) -> jax.Array | None:
    """The past steps (H, 5) after acting ``action`` on ``seen_obs(state)``, oldest dropped."""
    if state.past is None:
        return None
    move = 2.0 * action.astype(jnp.float32) - 1.0  # () backward -1, forward +1
    now = jnp.concatenate([seen_obs(state), move[None]])  # (5,)
    return jnp.concatenate([state.past[1:], now[None]])  # (H, 5), one env's


def _torso_pitch(quat: jax.Array) -> jax.Array:
    """Pitch (rotation about world y) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    # Tilt of the body z-axis in the world x-z plane.
    zx = 2 * (x * z + w * y)
    zz = 1 - 2 * (x * x + y * y)
    return jnp.arctan2(zx, zz)


def observe(data: mjx.Data, params: EnvParams) -> jax.Array:
    """Observation (x, v, c, w) from the physics state."""
    qpos, qvel = data.qpos, data.qvel
    quat = qpos[params.root_qpos + 3 : params.root_qpos + 7]
    c = _torso_pitch(quat) + qpos[params.pole_qpos]
    # The free joint's angular velocity is in the body frame; its y component is pitch rate.
    w = qvel[params.root_dof + 4] + qvel[params.pole_dof]
    x = qpos[params.root_qpos] - params.x0
    v = qvel[params.root_dof]
    return jnp.stack([x, v, c, w])  # (4,)


def _start_data(key: jax.Array, params: EnvParams) -> mjx.Data:
    """Physics state of a fresh episode: settled robot, pole at a random tilt and rate."""
    k_angle, k_rate = jax.random.split(key)
    angle = jax.random.uniform(k_angle, (), minval=-params.init_angle, maxval=params.init_angle)
    rate = jax.random.uniform(k_rate, (), minval=-params.init_rate, maxval=params.init_rate)
    quat = params.init_qpos[params.root_qpos + 3 : params.root_qpos + 7]
    hinge = angle - _torso_pitch(quat)  # absolute tilt = torso pitch + hinge angle
    qpos = params.init_qpos.at[params.pole_qpos].set(hinge)
    qvel = params.init_qvel.at[params.pole_dof].set(rate)
    ctrl = jnp.zeros(params.model.nu).at[jnp.array(params.leg_ctrl)].set(params.q_stand)
    data = mjx.make_data(params.model)
    return data.replace(qpos=qpos, qvel=qvel, ctrl=ctrl)


def reset(key: jax.Array, params: EnvParams) -> State:
    """Start an episode from a freshly drawn random start."""
    k_start, k_next = jax.random.split(key)
    data = _start_data(k_start, params)
    obs = observe(data, params)
    rand = None
    if params.randomize is not None:
        # Keys of their own: the start tilt and rate are those of the nominal env's reset.
        k_next, k_rand = jax.random.split(k_next)
        rand = randomize.start(k_rand, params.randomize, obs)
    false = jnp.array(False)
    past = jnp.zeros((params.history, PAST_STEP_DIM), jnp.float32) if params.history else None
    return State(
        data=data,
        obs=obs,
        final_obs=obs,
        q_cmd=params.q_stand,
        b_cmd=jnp.zeros(()),
        reward=jnp.zeros(()),
        terminated=false,
        truncated=false,
        physics_fault=false,
        t=jnp.zeros((), jnp.int32),
        episode_length=jnp.zeros((), jnp.int32),
        key=k_next,
        rand=rand,
        past=past,
        final_past=past,
    )


# The mjx.Data fields mjx.step reads (MuJoCo's "input" fields). It recomputes every
# other field (positions, inertias, contacts, constraint rows, forces) from these before
# reading it, so a reset or a freeze chooses only these rather than copying every field
# of every env each step: the same bits, a little less memory traffic
# (benchmarks/README.md, "Same bits, less work").
STEP_INPUTS = (
    "time",
    "qpos",
    "qvel",
    "act",
    "history",
    "qacc_warmstart",
    "plugin_state",
    "ctrl",
    "qfrc_applied",
    "xfrc_applied",
    "eq_active",
    "mocap_pos",
    "mocap_quat",
    "userdata",
)


def choose_inputs(pred: jax.Array, a: mjx.Data, b: mjx.Data) -> mjx.Data:
    """``b`` with ``a``'s ``STEP_INPUTS`` where ``pred``: the next step continues from ``a``.

    The derived fields stay ``b``'s until that step recomputes them from the inputs.
    """
    return b.replace(**{f: jnp.where(pred, getattr(a, f), getattr(b, f)) for f in STEP_INPUTS})


def episode_end(
    obs: jax.Array, fault: jax.Array, t: jax.Array, params: EnvParams
) -> tuple[jax.Array, jax.Array]:
    """(terminated, truncated) after step ``t``; truncation only if not terminated."""
    out = (jnp.abs(obs[2]) >= params.angle_limit) | (jnp.abs(obs[0]) >= params.x_limit)
    terminated = out | fault
    truncated = (t >= params.max_steps) & ~terminated
    return terminated, truncated


def physics_step(state: State, action: jax.Array, params: EnvParams) -> State:
    """Apply one control step without auto-reset (``obs`` is the true next observation).

    Under randomized physics the episode's mechanics apply, ``action`` reaches the
    controller after the episode's delay, and ``rand.obs`` is the sensed observation.
    """
    rand = state.rand
    past = push_past(state, action)  # what the policy saw and chose, before any delay
    params = episode_params(state, params)
    if rand is not None:
        action, pending = randomize.delay(rand.pending, action, rand.physics.delay)
    q_new, b_new = controller.command(
        state.q_cmd, state.b_cmd, action, params.controller, params.control_dt
    )
    ctrl_idx = jnp.array(params.leg_ctrl)

    def substep(data: mjx.Data, frac: jax.Array) -> tuple[mjx.Data, None]:
        # Interpolate the targets across the control step so joints never jump.
        q = state.q_cmd + frac * (q_new - state.q_cmd)  # (12,)
        data = data.replace(ctrl=data.ctrl.at[ctrl_idx].set(q))
        return mjx.step(params.model, data), None

    fracs = jnp.arange(1, params.substeps + 1) / params.substeps  # (substeps,)
    data, _ = jax.lax.scan(substep, state.data, fracs)
    obs = observe(data, params)
    fault = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
    t = state.t + 1
    terminated, truncated = episode_end(obs, fault, t, params)
    if rand is not None:
        k_sense, k_next = jax.random.split(rand.key)
        seen = randomize.sense(jnp.where(fault, jnp.zeros_like(obs), obs), rand.physics, k_sense)
        rand = rand.replace(obs=seen, final_obs=seen, pending=pending, key=k_next)
    return state.replace(
        data=data,
        obs=jnp.where(fault, jnp.zeros_like(obs), obs),
        final_obs=jnp.where(fault, jnp.zeros_like(obs), obs),
        q_cmd=q_new,
        b_cmd=b_new,
        reward=jnp.where(terminated, jnp.float32(0.0), jnp.float32(1.0)),
        terminated=terminated,
        truncated=truncated,
        physics_fault=fault,
        t=t,
        episode_length=jnp.where(terminated | truncated, t, 0),
        rand=rand,
        past=past,
        final_past=past,
    )


def step(state: State, action: jax.Array, params: EnvParams) -> State:
    """One control step with auto-reset to a fresh random start when the episode ends."""
    nxt = physics_step(state, action, params)
    done = nxt.terminated | nxt.truncated
    k_reset, k_keep = jax.random.split(state.key)
    fresh = reset(k_reset, params)
    key = k_keep

    def pick(a: jax.Array, b: jax.Array) -> jax.Array:
        return jnp.where(done, a, b)

    rand = nxt.rand
    if rand is not None:  # the fresh episode's draw; what the policy saw before it stays
        rand = jax.tree.map(pick, fresh.rand, rand).replace(final_obs=rand.final_obs)
    return nxt.replace(
        data=choose_inputs(done, fresh.data, nxt.data),
        obs=pick(fresh.obs, nxt.obs),
        q_cmd=pick(fresh.q_cmd, nxt.q_cmd),
        b_cmd=pick(fresh.b_cmd, nxt.b_cmd),
        t=pick(fresh.t, nxt.t),
        key=key,
        rand=rand,
        past=None if nxt.past is None else pick(fresh.past, nxt.past),
    )
