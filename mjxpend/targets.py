"""The TD targets a batched step learns from: this step's one-step targets, or the
oldest transition of each env's n-step window (``History``).

The window lives in the ``TrainState`` (resume stays exact); ``batch_targets`` pushes
the step into it and returns the transitions the scatter update learns from.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from mjxpend import env as envlib
from mjxpend.config import TrainConfig
from mjxpend.qlearning import in_episode, nstep_targets, td_targets


@struct.dataclass
class History:
    """The last ``n_step`` transitions of every env (n-step targets), oldest first."""

    state: jax.Array  # (n, B) int32 cell
    action: jax.Array  # (n, B) int32
    reward: jax.Array  # (n, B)
    terminated: jax.Array  # (n, B) bool
    done: jax.Array  # (n, B) bool, terminated or truncated
    next_state: jax.Array  # (n, B) int32 cell of the pre-reset next observation
    fault: jax.Array  # (n, B) bool physics fault

    @classmethod
    def empty(cls, n: int, b: int) -> History:
        """An all-zero window; the trainer skips updates until it is full."""
        ints, flags = jnp.zeros((n, b), jnp.int32), jnp.zeros((n, b), bool)
        return cls(ints, ints, jnp.zeros((n, b), jnp.float32), flags, flags, ints, flags)

    def push(self, *new: jax.Array) -> History:
        """Drop the oldest transition and append ``new`` (fields in declaration order)."""
        old = [getattr(self, f.name) for f in dataclasses.fields(self)]
        return History(*(jnp.concatenate([o[1:], x[None]]) for o, x in zip(old, new, strict=True)))


@struct.dataclass
class Targets:
    """The transitions an iteration learns from, with their TD targets."""

    state: jax.Array  # (B,) int32 cell
    action: jax.Array  # (B,) int32
    target: jax.Array  # (B,)
    keep: jax.Array  # (B,) bool, False: the transition leaves the table alone


def window_targets(
    config: TrainConfig, q: jax.Array, history: History, iteration: jax.Array, gamma: jax.Array
) -> Targets:
    """n-step targets (B,) of a window's oldest transitions; kept once the window is full."""
    target = nstep_targets(
        q, history.reward, history.terminated, history.done, history.next_state, gamma
    )
    # The oldest transition learns once the window is full, unless a physics fault lies
    # inside its episode's part of the window.
    faulty = jnp.any(history.fault & in_episode(history.done), axis=0)  # (B,)
    full = iteration >= config.n_step - 1
    return Targets(
        state=history.state[0], action=history.action[0], target=target, keep=full & ~faulty
    )


def batch_targets(
    config: TrainConfig,
    q: jax.Array,
    history: History | None,
    iteration: jax.Array,
    s: jax.Array,
    actions: jax.Array,
    nxt: envlib.State,
    s_next: jax.Array,
    gamma: jax.Array,
) -> tuple[History | None, Targets]:
    """(new history, batch): this step's one-step targets, or the n-step window's oldest.

    ``s`` (B,) are the cells acted in, ``nxt`` the stepped envs and ``s_next`` (B,) the
    cells of their pre-reset next observations; ``history`` is None for one-step TD.
    """
    if history is None:
        target = td_targets(q, nxt.reward, s_next, nxt.terminated, gamma)  # (B,)
        return None, Targets(state=s, action=actions, target=target, keep=~nxt.physics_fault)
    history = history.push(
        s,
        actions,
        nxt.reward,
        nxt.terminated,
        nxt.terminated | nxt.truncated,
        s_next,
        nxt.physics_fault,
    )
    return history, window_targets(config, q, history, iteration, gamma)
