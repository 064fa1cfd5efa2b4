"""What a run plays: a policy, observation (4,) -> action, as a hashable apply and its params.

``run_policy`` is the one place that says which table of a run (a ``TrainState`` or a
checkpoint) is the policy, and how it is read (``--mirror``, ``--fill-visits``):
training's selection and final test, ``eval.py``, sweeps, the experiments and the
robustness study all take their table from it. A ``Policy`` pairs a static,
hashable-by-value apply (``TableApply``, ``LqrApply``) with traced params, so one
compiled rollout serves every checkpoint of a layout (``evaluate.rollout_jit``).

``MixedPolicy`` is one apply for both a table and the LQR, chosen by a traced flag: the
robustness study plays every controller through one compiled program.

A network run (``ppoconfig.PPOConfig``) plays its actor through ``network.NetworkApply``:
``run_policy``, ``policy_apply``, ``policy_shapes`` and ``mixed_policy`` pick the kind
from the config, so every path above plays a network as it plays a table.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxpend import network
from mjxpend.config import TrainConfig
from mjxpend.lqr import lqr_action
from mjxpend.ppoconfig import PPOConfig, is_network
from mjxpend.qlearning import cell_centres, greedy_policy, vote


class PolicyApply(Protocol):
    """``(params, obs (4,)) -> action ()``, hashable by value (a static jit argument)."""

    def __call__(self, params: Any, obs: jax.Array) -> jax.Array: ...


@dataclasses.dataclass(frozen=True)
class TableApply:
    """The K stacked tables' (K * S, 2) majority greedy action (``qlearning.greedy_policy``)."""

    bins: tuple[int, ...]
    obs_range: tuple[float, ...]

    def __call__(self, q: jax.Array, obs: jax.Array) -> jax.Array:
        """Action (int32) for one observation (4,)."""
        ranges = jnp.asarray(self.obs_range, dtype=jnp.float32)  # (4,)
        return greedy_policy(jnp.asarray(q), self.bins, ranges)(obs)


@dataclasses.dataclass(frozen=True)
class LqrApply:
    """The LQR-sign baseline: params are the gain (4,)."""

    def __call__(self, gain: jax.Array, obs: jax.Array) -> jax.Array:
        """Action (int32) for one observation (4,)."""
        return lqr_action(obs, gain)


@dataclasses.dataclass(frozen=True)
class Policy:
    """A controller, observation (4,) -> action: ``apply`` (static) with ``params`` (traced)."""

    apply: PolicyApply
    params: Any
    description: str

    def __call__(self, obs: jax.Array) -> jax.Array:
        """Action (int32) for one observation (4,)."""
        return self.apply(self.params, obs)


def table_apply(config: TrainConfig) -> TableApply:
    """The greedy apply of ``config``'s table layout."""
    return TableApply(tuple(config.bins), tuple(float(r) for r in config.obs_range))


def network_apply(config: PPOConfig) -> network.NetworkApply:
    """The greedy apply of ``config``'s actor network."""
    return network.NetworkApply(tuple(config.hidden), config.input_scale)


def policy_apply(config: TrainConfig | PPOConfig) -> PolicyApply:
    """The greedy apply of a run's policy: its table layout's, or its network's."""
    return network_apply(config) if is_network(config) else table_apply(config)


def policy_shapes(config: TrainConfig | PPOConfig) -> Any:
    """Shapes of the params ``policy_apply(config)`` takes (``jax.ShapeDtypeStruct`` leaves)."""
    if is_network(config):
        return network.actor_shapes(config.hidden, config.actor_inputs)
    return jax.ShapeDtypeStruct((config.table_rows, 2), jnp.float32)  # (K * S, 2)


def lqr_policy(gain: jax.Array) -> Policy:
    """The LQR baseline as a policy."""
    return Policy(LqrApply(), jnp.asarray(gain, jnp.float32), "LQR baseline")


@dataclasses.dataclass(frozen=True)
class RunArrays:
    """The tables of a run on the host: from a ``TrainState`` or a checkpoint's arrays."""

    q: np.ndarray  # (K * S, 2) the last tables
    avg_q: np.ndarray | None  # (K * S, 2) their chunk average (absent in old checkpoints)
    best_q: np.ndarray | None  # (K * S, 2) the table selection kept
    best_score: float  # its selection score, -1 before any selection
    best_env_step: int  # env steps when it was kept, -1 before
    visits: np.ndarray | None  # (K * S, 2) update counts

    @classmethod
    def of(cls, arrays: Mapping[str, Any] | Any) -> RunArrays:
        """From checkpoint arrays (a mapping) or a ``TrainState`` (its attributes)."""
        get = arrays.get if isinstance(arrays, Mapping) else lambda n: getattr(arrays, n, None)
        # Copies: a state's buffers may be donated to the next chunk.
        host = lambda n: None if get(n) is None else np.array(get(n))  # noqa: E731
        score, step = get("best_score"), get("best_env_step")
        return cls(
            q=np.array(get("q")),
            avg_q=host("avg_q"),
            best_q=host("best_q"),
            best_score=-1.0 if score is None else float(np.asarray(score)),
            best_env_step=-1 if step is None else int(np.asarray(step)),
            visits=host("visits"),
        )


def has_selected(config: TrainConfig, arrays: RunArrays) -> bool:
    """Whether the run holds a table selection kept (``--select-every``)."""
    return config.select_every > 0 and arrays.best_q is not None and arrays.best_score >= 0


@dataclasses.dataclass(frozen=True)
class NetworkArrays:
    """The actors of a network run on the host: from a ``ppo.TrainState`` or a checkpoint."""

    actor: Any  # the last actor's params
    best_actor: Any  # the actor selection kept
    best_score: float  # its selection score, -1 before any selection
    best_env_step: int  # env steps when it was kept, -1 before

    @classmethod
    def of(cls, config: PPOConfig, arrays: Mapping[str, Any] | Any) -> NetworkArrays:
        """From checkpoint arrays (a mapping, ``checkpoint.flatten_state``'s) or a state."""
        if isinstance(arrays, Mapping):
            from mjxpend.checkpoint import unflatten_state  # orbax: only for a checkpoint

            shapes = network.actor_shapes(config.hidden, config.actor_inputs)
            nets = unflatten_state(arrays, {"actor": shapes, "best_actor": shapes})
            get = lambda n: nets[n] if n in nets else arrays[n]  # noqa: E731
        else:
            get = lambda n: getattr(arrays, n)  # noqa: E731
        return cls(
            actor=network.host(get("actor")),
            best_actor=network.host(get("best_actor")),
            best_score=float(np.asarray(get("best_score"))),
            best_env_step=int(np.asarray(get("best_env_step"))),
        )


def network_policy(config: PPOConfig, arrays: Any, which: str = "selected") -> Policy:
    """A network run's policy: the actor selection kept (``selected``), else the last.

    A network is not averaged over chunks, so ``average`` (what selection scores) is the
    last actor too.
    """
    nets = arrays if isinstance(arrays, NetworkArrays) else NetworkArrays.of(config, arrays)
    apply = network_apply(config)
    if which == "selected" and config.select_every > 0 and nets.best_score >= 0:
        desc = (
            f"selected network (selection score {nets.best_score:.2f} at env step "
            f"{nets.best_env_step:,})"
        )
        return Policy(apply, nets.best_actor, desc)
    return Policy(apply, nets.actor, "last network")


def run_policy(
    config: TrainConfig | PPOConfig, arrays: RunArrays | Any, which: str = "selected"
) -> Policy:
    """The run's policy: ``which`` of ``choices.TABLES``, read as ``config`` reads tables.

    ``arrays`` is a ``RunArrays``, or a state or checkpoint arrays of either learner; a
    network run's policy is ``network_policy``'s.

    ``selected`` is the run's policy: the table selection kept when selection ran, else
    the chunk average when the run averaged, else the last table; ``average`` is the
    average (else the last table), which is what selection scores; ``last`` the last.
    Tables are read by ``read_policy`` (``--mirror``, ``--fill-visits``); the selected
    one was read so when selection scored it (mirror-averaging it again changes nothing,
    and brings a table selected without ``--mirror`` to it).
    """
    if is_network(config):
        return network_policy(config, arrays, which)
    if not isinstance(arrays, RunArrays):
        arrays = RunArrays.of(arrays)
    apply = table_apply(config)
    if which == "selected" and has_selected(config, arrays):
        desc = (
            f"selected table (selection score {arrays.best_score:.2f} at env step "
            f"{arrays.best_env_step:,})"
        )
        best = arrays.best_q
        table = mirror_average(best, config.n_states) if config.mirror else best
        return Policy(apply, np.asarray(table, np.float32), desc)
    read = ", mirror-averaged" if config.mirror else ""
    read += f", cells under {config.fill_visits} visits filled" if config.fill_visits else ""
    averaged = config.average_chunks > 0 and arrays.avg_q is not None
    if which in ("selected", "average") and averaged:
        desc = f"average of the tables over ~{config.average_chunks} chunks{read}"
        source = arrays.avg_q
    else:
        desc, source = f"last table{read}", arrays.q
    table = read_policy(config, source, arrays.visits)
    return Policy(apply, np.asarray(table, np.float32), desc)


@struct.dataclass
class PolicyParams:
    """Traced inputs of the policy: one compiled rollout serves both controllers."""

    q: Any  # (K * S, 2) Q-tables, or a network's actor params (zeros for the LQR baseline)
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


@dataclasses.dataclass(frozen=True)
class LearnedOrLqr:
    """``MixedPolicy`` for any learned apply (a network's): ``learned(pp.q, obs)`` or the LQR."""

    learned: PolicyApply

    def __call__(self, pp: PolicyParams, obs: jax.Array) -> jax.Array:
        """Action (int32) for one observation (4,)."""
        own = self.learned(pp.q, obs)
        return jnp.where(pp.use_lqr, lqr_action(obs, pp.gain), own).astype(jnp.int32)


def mixed_policy(config: TrainConfig | PPOConfig) -> MixedPolicy | LearnedOrLqr:
    """The policy-or-LQR apply for ``config``'s table layout (or its network)."""
    if is_network(config):
        return LearnedOrLqr(network_apply(config))
    return MixedPolicy(tuple(config.bins), tuple(float(r) for r in config.obs_range))


def policy_params(
    config: TrainConfig | PPOConfig, q: Any | None, gain: jax.Array, controller: str
) -> PolicyParams:
    """Inputs that select ``controller``; without a table (or network) ``q``, zeros."""
    if q is None:
        q = jax.tree.map(lambda s: np.zeros(s.shape, np.float32), policy_shapes(config))
    table = jax.tree.map(lambda a: jnp.asarray(a, dtype=jnp.float32), q)
    return PolicyParams(q=table, gain=gain, use_lqr=jnp.array(controller == "lqr"))


def lqr_cell_table(config: TrainConfig, gain: jax.Array) -> np.ndarray:
    """(K * S, 2) tables that act as the LQR-sign policy does at each cell's centre.

    The LQR written into ``config``'s layout: what a table of these cells can hold at
    best, with no learning (the value 1 marks the chosen action; the K tables agree).
    """
    centres = cell_centres(tuple(config.bins), tuple(config.obs_range))  # (S, 4)
    action = np.asarray(jax.vmap(lambda o: lqr_action(o, gain))(jnp.asarray(centres, jnp.float32)))
    one = np.eye(2, dtype=np.float32)[action]  # (S, 2) one-hot
    return np.tile(one, (config.tables, 1))  # (K * S, 2)


def fill_rare_cells(
    q: np.ndarray, visits: np.ndarray, bins: tuple[int, ...], min_visits: int
) -> np.ndarray:
    """(K * S, 2) ``q`` with each cell visited fewer than ``min_visits`` times re-voted.

    A rare cell's values rest on a handful of updates (or on the initial value), so its
    greedy action is close to a coin flip. Rings grow outwards from the cells with
    enough visits (``visits`` (K * S, 2), summed over tables and actions): each rare cell
    next to a decided one takes the majority action of its decided neighbours along the
    4 axes (a tie keeps its own vote). Its rows are rewritten so that every table agrees,
    around the row's mean value. Idempotent, and the identity when no cell is rare.
    """
    n_cells = math.prod(bins)
    tables = np.asarray(q, np.float32).reshape(-1, n_cells, 2)  # (K, S, 2)
    seen = np.asarray(visits).reshape(-1, n_cells, 2).sum(axis=(0, 2)).reshape(bins)  # (bins)
    own = np.asarray(jax.vmap(vote, in_axes=1)(jnp.asarray(tables))).reshape(bins)  # (bins)
    sign = np.where(own > 0, 1.0, -1.0)  # (bins) +1 forward, -1 backward
    decided = seen >= min_visits
    filled = np.where(decided, sign, 0.0)
    while not decided.all():
        # ``filled`` is 0 wherever undecided, so the neighbours' sum counts decided ones only.
        total = sum(_neighbour(filled, a, s) for a in range(len(bins)) for s in (1, -1))
        count = sum(_neighbour(decided * 1.0, a, s) for a in range(len(bins)) for s in (1, -1))
        ring = ~decided & (count > 0)
        if not ring.any():  # nothing decided at all: leave the rest as learned
            break
        filled = np.where(ring, np.where(total == 0, sign, np.sign(total)), filled)
        decided = decided | ring
    action = np.where(decided, filled > 0, own > 0).reshape(-1)  # (S,) bool
    rare = (seen < min_visits).reshape(-1)  # (S,)
    mean = tables.mean(axis=-1)  # (K, S)
    # A gap of 1e-3 decides every table's argmax without moving the row's value scale.
    gap = np.where(action, 1e-3, -1e-3).astype(np.float32)  # (S,)
    rewritten = np.stack([mean - gap, mean + gap], axis=-1)  # (K, S, 2)
    out = np.where(rare[None, :, None], rewritten, tables)
    return out.reshape(-1, 2)


def _neighbour(a: np.ndarray, axis: int, shift: int) -> np.ndarray:
    """``a`` moved one cell along ``axis`` (no wrap-around: the edge takes zeros)."""
    out = np.roll(a, shift, axis)
    edge = [slice(None)] * a.ndim
    edge[axis] = 0 if shift == 1 else -1
    out[tuple(edge)] = 0.0
    return out


def mirror_cells(a: np.ndarray, n_states: int) -> np.ndarray:
    """(K * S, 2) ``a`` with every cell's row taken from its mirror cell, actions swapped.

    The mirror of (x, v, c, w) is (-x, -v, -c, -w): bin i of a dimension of n bins over
    a symmetric range maps to bin n - 1 - i, so in the row-major flat order cell s of a
    table maps to S - 1 - s, and the forward action to the backward one.
    """
    tables = np.asarray(a).reshape(-1, n_states, 2)  # (K, S, 2)
    return tables[:, ::-1, ::-1].reshape(-1, 2)


def mirror_average(q: np.ndarray, n_states: int) -> np.ndarray:
    """(K * S, 2) each table's values averaged with its mirror image's (``mirror_cells``).

    The result is symmetric (its own mirror image), so applying it twice changes nothing.
    """
    q = np.asarray(q, np.float32)
    return (q + mirror_cells(q, n_states)) / np.float32(2.0)


def read_policy(config: TrainConfig, q: np.ndarray, visits: np.ndarray | None) -> np.ndarray:
    """The table as the policy reads it: ``--mirror`` averaging, then ``--fill-visits``.

    Mirrored, a cell counts its mirror cell's visits as its own.
    """
    q = np.asarray(q)
    if config.mirror:
        q = mirror_average(q, config.n_states)
        visits = None if visits is None else visits + mirror_cells(visits, config.n_states)
    if not config.fill_visits or visits is None:
        return q
    return fill_rare_cells(q, visits, tuple(config.bins), config.fill_visits)
