"""Body-shift controller: a body displacement becomes 12 rate-limited joint targets.

The feet stay where they stood; each leg's target is the analytic IK of its foot
relative to the displaced hip. The joint targets change by at most
``max_joint_speed * control_dt`` per control step; when that cap binds, every joint is
scaled by the same factor so the legs stay coordinated, and the body command is scaled
with them, so the next command grows from what was actually sent (no wind-up).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from mjxpend.robot import RobotGeometry, leg_ik

if TYPE_CHECKING:
    from mjxpend.env import EnvParams


def nominal_feet(geom: RobotGeometry) -> np.ndarray:
    """Foot centres relative to each hip when standing: straight below, on the floor."""
    depth = geom.standing_height - geom.foot_radius
    return np.tile(np.array([0.0, 0.0, -depth]), (len(geom.hip_pos), 1))  # (4, 3)


def stand_targets(geom: RobotGeometry) -> np.ndarray:
    """Joint targets (12,) of the standing pose."""
    q = leg_ik(jnp.asarray(nominal_feet(geom)), geom.upper_len, geom.lower_len)  # (4, 3)
    return np.asarray(q).reshape(-1)


def body_targets(b: jax.Array, params: EnvParams) -> jax.Array:
    """Joint targets (12,) that shift the body forward by ``b`` metres, feet planted."""
    feet = params.foot_rel - jnp.array([1.0, 0.0, 0.0]) * b  # (4, 3)
    return leg_ik(feet, params.upper_len, params.lower_len).reshape(-1)  # (12,)


def command(
    q_cmd: jax.Array, b_cmd: jax.Array, action: jax.Array, params: EnvParams
) -> tuple[jax.Array, jax.Array]:
    """New (joint targets (12,), body command) after ``action`` (0 back, 1 forward)."""
    direction = 2.0 * action.astype(jnp.float32) - 1.0
    b_target = b_cmd + direction * params.delta
    dq = body_targets(b_target, params) - q_cmd  # (12,)
    max_dq = params.max_joint_speed * params.control_dt
    scale = jnp.minimum(1.0, max_dq / jnp.maximum(jnp.max(jnp.abs(dq)), 1e-12))
    return q_cmd + scale * dq, b_cmd + scale * (b_target - b_cmd)
