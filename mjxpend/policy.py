"""Evaluated policies as ``(params, obs) -> action``: a greedy Q-table or the LQR baseline.

One hashable ``MixedPolicy`` per table layout serves both controllers: which one acts
is a traced flag of ``PolicyParams``, so every checkpoint of a layout and the LQR
baseline share one compiled rollout (``evaluate.rollout_jit``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxpend.config import TrainConfig
from mjxpend.lqr import lqr_action
from mjxpend.qlearning import cell_centres, greedy_policy


@struct.dataclass
class PolicyParams:
    """Traced inputs of the policy: one compiled rollout serves both controllers."""

    q: jax.Array  # (S, 2) Q-table (zeros for the LQR baseline)
    gain: jax.Array  # (4,) LQR gain
    use_lqr: jax.Array  # () bool


@dataclasses.dataclass(frozen=True)
class MixedPolicy:
    """``(PolicyParams, obs) -> action``: greedy Q-table or LQR-sign, per a traced flag.

    Hashable by value, so jitted functions taking it as a static argument compile once
    per table layout and serve both controllers and every checkpoint of that layout.
    """

    bins: tuple[int, ...]
    obs_range: tuple[float, ...]

    def __call__(self, pp: PolicyParams, obs: jax.Array) -> jax.Array:
        """Action (int32) for one observation (4,)."""
        ranges = jnp.asarray(self.obs_range, dtype=jnp.float32)
        greedy = greedy_policy(pp.q, self.bins, ranges)(obs)
        return jnp.where(pp.use_lqr, lqr_action(obs, pp.gain), greedy).astype(jnp.int32)


def mixed_policy(config: TrainConfig) -> MixedPolicy:
    """The policy for ``config``'s table layout."""
    return MixedPolicy(tuple(config.bins), tuple(float(r) for r in config.obs_range))


def policy_params(
    config: TrainConfig, q: np.ndarray | None, gain: jax.Array, controller: str
) -> PolicyParams:
    """Inputs that select ``controller``; without a table ``q`` the table is zeros."""
    if q is not None:
        table = jnp.asarray(q, dtype=jnp.float32)
    else:
        table = jnp.zeros((config.table_rows, 2), jnp.float32)
    return PolicyParams(q=table, gain=gain, use_lqr=jnp.array(controller == "lqr"))


def lqr_cell_table(config: TrainConfig, gain: jax.Array) -> np.ndarray:
    """(K * S, 2) tables that act as the LQR-sign policy does at each cell's centre.

    The LQR written into ``config``'s layout: what a table of these cells can hold at
    best, with no learning (the value 1 marks the chosen action; the K tables agree).
    """
    centres = jnp.asarray(cell_centres(tuple(config.bins), tuple(config.obs_range)))  # (S, 4)
    action = np.asarray(jax.vmap(lambda o: lqr_action(o, gain))(centres.astype(jnp.float32)))
    one = np.eye(2, dtype=np.float32)[action]  # (S, 2) one-hot
    return np.tile(one, (config.tables, 1))  # (K * S, 2)
