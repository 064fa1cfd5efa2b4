"""Per-episode physics: what differs from the nominal robot, its ranges, how it is applied.

One code path serves training under randomized physics (``--randomize``: ``env.reset``
draws a ``Physics`` per episode and per environment from ``Ranges``) and the robustness
study (``perturb``: ranges of zero width, so the draw is the episode's fixed value).

* Mechanics change through the ``mjx.Model`` fields ``mjx.step`` reads (``apply_model``)
  and the controller's joint speed cap (``apply_controller``).
* Sensing: the policy sees ``obs + bias + noise`` (``sense``); termination, reward and
  every recorded statistic use the true observation.
* Actuation delay: the action chosen at step t reaches the controller at step t + d
  (``delay``), d drawn per episode in 0 .. ``max_delay`` (static: it sets a buffer shape).

Approximations are listed in ``NOTES`` (also written to robustness.json).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxpend.task import FACTOR_FIELDS, RangeSpec

if TYPE_CHECKING:
    from mujoco import mjx

    from mjxpend.controller import ControllerParams

NOTES: tuple[str, ...] = (
    "Mass factors scale a body's body_mass and body_inertia together (same shape, denser "
    "material); body/dof_invweight0, used only to scale constraint softness, stay nominal.",
    "Pole length: the pole touches nothing, so its geom only matters for drawing. A uniform "
    "rod of length s*L has its centre of mass at s*L/2 and transverse inertia m(sL)^2/12, so "
    "the pole's body_ipos is scaled by s and its two transverse principal moments by s^2 "
    "(the axial moment, from the capsule radius, stays).",
    "Friction: a contact takes the larger friction of its two geoms, so scaling only the feet "
    "would change nothing while the floor's is as large; the factor scales the sliding "
    "friction of every geom (floor and feet).",
    "Actuator gain: the factor scales every leg servo's stiffness kp (gainprm[0], "
    "-biasprm[1]) and damping kv (-biasprm[2]) together; the force limit stays.",
    "Joint speed cap: the factor scales the controller's per-step joint target change limit "
    "(Table 1's cap), so the body moves more slowly when it binds.",
    "Sensor noise and bias: the policy sees obs + bias + std * N(0, 1) on (x, v, c, w), a new "
    "draw of the noise every control step; termination, reward and recorded states are true.",
    "Actuation delay: the action chosen at control step t reaches the controller at step "
    "t + d; the first d steps of an episode play alternating forward/backward actions.",
    "Every episode starts from the nominal settled pose, so a heavier or lighter torso or a "
    "weaker servo begins with a small sag transient; that is part of what is tested.",
)


@struct.dataclass
class Physics:
    """One episode's physics and sensing (leading axis: episodes or envs when batched)."""

    pole_mass: jax.Array  # () factor
    pole_length: jax.Array  # () factor
    torso_mass: jax.Array  # () factor
    friction: jax.Array  # () factor on the sliding friction of every geom
    gain: jax.Array  # () factor on the servos' kp and kv
    joint_speed: jax.Array  # () factor on the joint speed cap
    noise: jax.Array  # (4,) sensor noise std on (x, v, c, w) [m, m/s, rad, rad/s]
    bias: jax.Array  # (4,) sensor offset on (x, v, c, w) [m, m/s, rad, rad/s]
    delay: jax.Array  # () int32 actuation delay [control steps]


def nominal() -> Physics:
    """The unperturbed robot: every factor 1, no noise, no bias, no delay."""
    one = jnp.float32(1.0)
    zeros = jnp.zeros(4, jnp.float32)
    return Physics(one, one, one, one, one, one, zeros, zeros, jnp.int32(0))


@struct.dataclass
class Bodies:
    """Static indices and shapes the physics change needs from the robot."""

    pole: int = struct.field(pytree_node=False)
    torso: int = struct.field(pytree_node=False)
    pole_transverse: tuple[bool, bool, bool] = struct.field(pytree_node=False)


def bodies(pole_body: int, torso_body: int, pole_inertia: np.ndarray) -> Bodies:
    """Body ids and which principal moments (3,) of the pole are transverse (not axial)."""
    axial = int(np.argmin(np.asarray(pole_inertia)))
    return Bodies(
        pole=int(pole_body),
        torso=int(torso_body),
        pole_transverse=tuple(i != axial for i in range(3)),
    )


@struct.dataclass
class Ranges:
    """Where ``draw`` takes each episode's physics from: ``lo`` .. ``hi`` per field."""

    lo: Physics
    hi: Physics
    bodies: Bodies
    max_delay: int = struct.field(pytree_node=False)  # sets the pending-action buffer (D,)


def ranges(spec: RangeSpec, ids: Bodies) -> Ranges:
    """Array ranges of a host spec."""
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    lo = {name: f32(getattr(spec, name)[0]) for name in FACTOR_FIELDS}
    hi = {name: f32(getattr(spec, name)[1]) for name in FACTOR_FIELDS}
    noise, bias = np.asarray(spec.noise, np.float32), np.asarray(spec.bias, np.float32)
    return Ranges(
        lo=Physics(**lo, noise=f32(0 * noise), bias=f32(-bias), delay=jnp.int32(0)),
        hi=Physics(**hi, noise=f32(noise), bias=f32(bias), delay=jnp.int32(spec.max_delay)),
        bodies=ids,
        max_delay=int(spec.max_delay),
    )


def fixed(physics: Physics, ids: Bodies, max_delay: int) -> Ranges:
    """Ranges of zero width: every draw is ``physics`` (the robustness study's episodes)."""
    return Ranges(lo=physics, hi=physics, bodies=ids, max_delay=max_delay)


def draw(key: jax.Array, r: Ranges) -> Physics:
    """One episode's physics, every field uniform in its range (delay: an integer)."""
    names = [f.name for f in dataclasses.fields(Physics)]
    keys = dict(zip(names, jax.random.split(key, len(names)), strict=True))
    out = {}
    for name in names:
        lo, hi = getattr(r.lo, name), getattr(r.hi, name)
        if name == "delay":
            out[name] = jax.random.randint(keys[name], (), lo, hi + 1, jnp.int32)
        else:
            out[name] = jax.random.uniform(keys[name], jnp.shape(lo), jnp.float32, lo, hi)
    return Physics(**out)


def apply_model(model: mjx.Model, p: Physics, ids: Bodies) -> mjx.Model:
    """The ``mjx.Model`` of one episode's mechanics (see ``NOTES`` for the physics)."""
    s = p.pole_length
    transverse = jnp.asarray(ids.pole_transverse)
    pole_inertia_scale = p.pole_mass * jnp.where(transverse, s * s, 1.0)  # (3,)
    gain = jnp.stack([jnp.float32(1.0), p.gain, p.gain])  # (3,) on biasprm[:, 0:3]
    return model.replace(
        body_mass=model.body_mass.at[ids.pole]
        .multiply(p.pole_mass)
        .at[ids.torso]
        .multiply(p.torso_mass),
        body_inertia=model.body_inertia.at[ids.pole]
        .multiply(pole_inertia_scale)
        .at[ids.torso]
        .multiply(p.torso_mass),
        body_ipos=model.body_ipos.at[ids.pole].multiply(s),
        geom_friction=model.geom_friction.at[:, 0].multiply(p.friction),
        actuator_gainprm=model.actuator_gainprm.at[:, 0].multiply(p.gain),
        actuator_biasprm=model.actuator_biasprm.at[:, 0:3].multiply(gain),
    )


def apply_controller(ctrl: ControllerParams, p: Physics) -> ControllerParams:
    """The controller params of one episode: the joint speed cap scaled."""
    return ctrl.replace(max_joint_speed=ctrl.max_joint_speed * p.joint_speed)


def sense(obs: jax.Array, p: Physics, key: jax.Array) -> jax.Array:
    """What the policy sees (4,) of the true observation ``obs`` (4,)."""
    return obs + p.bias + p.noise * jax.random.normal(key, (4,), jnp.float32)


def initial_pending(max_delay: int) -> jax.Array:
    """Pending actions (D,) at an episode's start: alternating, so the body nets no shift."""
    return (jnp.arange(max_delay) % 2).astype(jnp.int32)


def delay(pending: jax.Array, action: jax.Array, d: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(action applied now, new pending (D,)): the one chosen ``d`` steps ago, oldest first."""
    buf = jnp.concatenate([pending, action.astype(jnp.int32)[None]])  # (D + 1,)
    return buf[pending.shape[0] - d], buf[1:]


@struct.dataclass
class Randomized:
    """The per-episode part of an env's state under randomized physics or sensing."""

    physics: Physics  # this episode's draw
    obs: jax.Array  # (4,) what the policy sees (after auto-reset)
    final_obs: jax.Array  # (4,) what the policy saw of the pre-reset state
    pending: jax.Array  # (D,) int32 actions chosen but not yet applied, oldest first
    key: jax.Array  # PRNG key of the next sensor noise


def start(key: jax.Array, r: Ranges, true_obs: jax.Array) -> Randomized:
    """A fresh episode's draw and its first sensed observation."""
    k_draw, k_sense, k_next = jax.random.split(key, 3)
    physics = draw(k_draw, r)
    seen = sense(true_obs, physics, k_sense)
    return Randomized(
        physics=physics,
        obs=seen,
        final_obs=seen,
        pending=initial_pending(r.max_delay),
        key=k_next,
    )
