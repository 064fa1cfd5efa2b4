"""Vmapped policy evaluation on fresh episodes (no exploration, no auto-reset)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from mjxpend import env as envlib

Policy = Callable[[jax.Array], jax.Array]  # observation (4,) -> action ()


@struct.dataclass
class Rollout:
    """Per-episode results of an evaluation (leading axis: episodes)."""

    length: jax.Array  # (E,) int32 steps survived, max_steps if never terminated
    max_abs_angle: jax.Array  # (E,) rad
    mean_abs_angle: jax.Array  # (E,) rad, over the steps alive
    max_abs_x: jax.Array  # (E,) m
    physics_fault: jax.Array  # (E,) bool
    obs: jax.Array  # (T, E, 4) observations after each step (frozen after the end)
    actions: jax.Array  # (T, E) int32


def rollout(policy: Policy, params: envlib.EnvParams, key: jax.Array, episodes: int) -> Rollout:
    """Run ``policy`` greedily on ``episodes`` fresh starts for ``params.max_steps`` steps."""
    states = jax.vmap(envlib.reset, in_axes=(0, None))(jax.random.split(key, episodes), params)

    def one_step(carry: tuple[envlib.State, jax.Array], _: None):
        state, alive = carry
        action = jax.vmap(policy)(state.obs)  # (E,)
        nxt = jax.vmap(envlib.physics_step, in_axes=(0, 0, None))(state, action, params)
        # Freeze finished episodes so their statistics stop at the terminal step.
        nxt = jax.tree.map(lambda a, b: jnp.where(_bcast(alive, a), a, b), nxt, state)
        still = alive & ~nxt.terminated & ~nxt.truncated
        return (nxt, still), (nxt.obs, action, alive, nxt.terminated, nxt.physics_fault)

    alive0 = jnp.ones((episodes,), bool)
    _, (obs, actions, alive, term, fault) = jax.lax.scan(
        one_step, (states, alive0), None, params.max_steps
    )
    steps_alive = jnp.sum(alive, axis=0)  # (E,)
    terminated = jnp.any(term & alive, axis=0)
    abs_c = jnp.where(alive, jnp.abs(obs[..., 2]), 0.0)  # (T, E)
    abs_x = jnp.where(alive, jnp.abs(obs[..., 0]), 0.0)  # (T, E)
    return Rollout(
        length=jnp.where(terminated, steps_alive, params.max_steps).astype(jnp.int32),
        max_abs_angle=jnp.max(abs_c, axis=0),
        mean_abs_angle=jnp.sum(abs_c, axis=0) / jnp.maximum(steps_alive, 1),
        max_abs_x=jnp.max(abs_x, axis=0),
        physics_fault=jnp.any(fault & alive, axis=0),
        obs=obs,
        actions=actions,
    )


def _bcast(mask: jax.Array, like: jax.Array) -> jax.Array:
    """Broadcast a per-episode mask (E,) against an array with leading axis E."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - 1))
