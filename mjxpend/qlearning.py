"""Tabular Q-learning pieces: discretiser, epsilon-greedy, batched TD scatter update.

Each function is single-purpose and pure so it can be tested alone; the trainer
composes them.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np


def discretize(obs: jax.Array, bins: tuple[int, ...], ranges: jax.Array) -> jax.Array:
    """Flat state index (int32) of one observation (D,); values past +-range clip to edges.

    Dimension ``d`` is split into ``bins[d]`` equal cells over ``[-ranges[d], ranges[d]]``;
    the outermost cells also hold everything beyond the range.
    """
    n = jnp.asarray(bins)  # (D,)
    frac = (obs + ranges) / (2 * ranges)  # (D,)
    # NaN maps to cell 0 rather than an out-of-range index; NaN states never learn anyway.
    frac = jnp.where(jnp.isfinite(frac), frac, 0.0)
    cell = jnp.clip(jnp.floor(frac * n), 0, n - 1).astype(jnp.int32)  # (D,)
    return jnp.ravel_multi_index(tuple(cell), bins, mode="clip").astype(jnp.int32)


def cell_centres(bins: tuple[int, ...], ranges: tuple[float, ...]) -> np.ndarray:
    """(S, D) the centre of every cell, in ``discretize``'s flat order (row-major)."""
    axes = [-r + (np.arange(n) + 0.5) * 2 * r / n for n, r in zip(bins, ranges, strict=True)]
    grid = np.meshgrid(*axes, indexing="ij")  # D arrays of shape bins
    return np.stack(grid, axis=-1).reshape(-1, len(bins))  # (S, D) SI units


def mirrored_rows(q: jax.Array, s: jax.Array, n_states: int) -> jax.Array:
    """(B, 2) rows ``s`` of the (K * S, 2) ``q`` averaged with their mirror cells', the
    actions swapped: ``policy.mirror_average``'s rows, read only where the envs are.

    Row ``s`` is cell c of the table starting at row (s // S) * S; its mirror cell is
    S - 1 - c of the same table.
    """
    first = (s // n_states) * n_states  # (B,) first row of each row's table
    mirror = 2 * first + n_states - 1 - s  # (B,) first + (S - 1 - c)
    return (q[s] + q[mirror][:, ::-1]) / 2.0


def select_action(key: jax.Array, q_row: jax.Array, epsilon: jax.Array) -> jax.Array:
    """Epsilon-greedy: a uniform random action with probability epsilon, else argmax.

    The paper's text states the probabilities the other way round; this follows the
    intended, standard meaning (explore with probability epsilon).
    """
    k_explore, k_action = jax.random.split(key)
    explore = jax.random.uniform(k_explore) < epsilon
    random_action = jax.random.randint(k_action, (), 0, q_row.shape[0])
    return jnp.where(explore, random_action, jnp.argmax(q_row)).astype(jnp.int32)


def td_targets(
    q: jax.Array,
    reward: jax.Array,
    next_state: jax.Array,
    terminated: jax.Array,
    gamma: jax.Array,
) -> jax.Array:
    """TD targets (B,): ``r + gamma * max_a Q(s', a)``, no bootstrap after termination.

    Truncated transitions bootstrap: the episode was cut by the time limit, not ended
    by the dynamics. ``next_state`` indexes the observation before auto-reset.
    """
    bootstrap = jnp.max(q[next_state], axis=-1)  # (B,)
    return reward + gamma * jnp.where(terminated, 0.0, bootstrap)  # (B,)


def in_episode(done: jax.Array) -> jax.Array:
    """(n, B) bool: step k of a window belongs to the episode of its oldest step (k = 0).

    True until and including the first ``done`` of each column, False after it.
    """
    return jnp.cumsum(done, axis=0) - done == 0


def nstep_targets(
    q: jax.Array,
    reward: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    next_state: jax.Array,
    gamma: jax.Array,
) -> jax.Array:
    """n-step TD targets (B,) for the oldest of ``n`` consecutive transitions per env.

    Inputs are (n, B), oldest first. The return sums ``gamma^k r_k`` up to the first
    episode end inside the window; it bootstraps with ``gamma^(k+1) max Q`` of that
    step's pre-reset next state when the end is a truncation (or the window is full
    and nothing ended), and not at all after a termination. Uncorrected for
    exploratory actions inside the window (as Peng's Q(lambda)); ``n = 1`` is
    ``td_targets``.
    """
    n, b = reward.shape
    alive = in_episode(done)  # (n, B)
    powers = gamma ** jnp.arange(n, dtype=q.dtype)[:, None]  # (n, 1)
    partial = jnp.sum(jnp.where(alive, powers * reward, 0.0), axis=0)  # (B,)
    first_end = done & alive  # (n, B), at most one True per column
    last = jnp.where(jnp.any(first_end, axis=0), jnp.argmax(first_end, axis=0), n - 1)  # (B,)
    cols = jnp.arange(b)
    bootstrap = jnp.max(q[next_state[last, cols]], axis=-1) * gamma ** (last + 1)  # (B,)
    no_bootstrap = terminated[last, cols] & first_end[last, cols]
    return partial + jnp.where(no_bootstrap, 0.0, bootstrap)


def td_update(
    q: jax.Array,
    state: jax.Array,
    action: jax.Array,
    target: jax.Array,
    alpha: jax.Array,
    mask: jax.Array | None = None,
    visits: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Batched Q update; returns (new Q (S, A), per-cell sample counts (S, A)).

    A cell hit by ``n`` transitions of the batch moves towards the mean of their
    targets: ``Q += rate * mean(delta)`` with the rate ``1 - (1 - alpha)^n``, exactly
    what ``n`` paper eq. 5 updates in a row towards that mean target give. One
    transition gives eq. 5 and duplicates never depend on which writer a scatter keeps.
    ``mask`` drops transitions (e.g. physics faults) entirely. With ``visits`` (S, A),
    the updates each cell had before, the rate is never below the sample average's
    ``n / (visits + 1 + n)`` (the initial value counts as one sample), so rarely visited
    cells keep learning after ``alpha`` has decayed.
    """
    mask = jnp.ones_like(target, dtype=bool) if mask is None else mask
    delta = jnp.where(mask, target - q[state, action], 0.0)  # (B,)
    weight = mask.astype(q.dtype)  # (B,)
    delta_sum = jnp.zeros_like(q).at[state, action].add(delta)  # (S, A)
    count = jnp.zeros_like(q).at[state, action].add(weight)  # (S, A)
    # Only the batch's cells move: the rate's power and the division run on B cells, not
    # on all S * A (86 -> 21 us per step at 64 envs and 12,288 cells). Duplicates write
    # the same value.
    sums, counts = delta_sum[state, action], count[state, action]  # (B,) each
    rate = 1.0 - (1.0 - alpha) ** counts  # (B,) n eq. 5 updates in a row
    if visits is not None:
        rate = jnp.maximum(rate, counts / (visits[state, action].astype(q.dtype) + 1.0 + counts))
    moved = q[state, action] + rate * sums / jnp.maximum(counts, 1.0)  # (B,)
    return q.at[state, action].set(moved), count.astype(jnp.int32)


def vote(rows: jax.Array) -> jax.Array:
    """Greedy action (int32) of K tables' rows (K, 2) for one cell: their majority vote.

    A tie (even K) goes to the sign of the summed advantage ``Q(s, 1) - Q(s, 0)``, and
    an exact tie to action 0; with one table this is ``argmax``.
    """
    k = rows.shape[0]
    ones = jnp.sum(jnp.argmax(rows, axis=-1))  # tables whose greedy action is 1
    advantage = jnp.sum(rows[:, 1] - rows[:, 0])
    return jnp.where(2 * ones == k, advantage > 0, 2 * ones > k).astype(jnp.int32)


def greedy_policy(
    q: jax.Array, bins: tuple[int, ...], ranges: jax.Array
) -> Callable[[jax.Array], jax.Array]:
    """Policy observation (4,) -> the K stacked tables' (K * S, 2) majority greedy action.

    ``q`` holds ``K = rows / prod(bins)`` tables, table k at rows k * S ... (k + 1) * S;
    one table (K = 1) is plain argmax, as in the paper. No exploration.
    """
    tables = q.reshape(-1, math.prod(bins), q.shape[-1])  # (K, S, 2)

    def policy(obs: jax.Array) -> jax.Array:
        # A policy input with --obs-history (4 + 5H,) starts with the observation.
        return vote(tables[:, discretize(obs[: len(bins)], bins, ranges)])

    return policy
