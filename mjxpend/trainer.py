"""Batched tabular Q-learning on MJX environments, in the ``make_train(config)`` shape.

One iteration acts in every environment, steps the physics and applies one batched
scatter update to the shared Q-table. ``Trainer.chunk`` is a jitted ``lax.scan`` over
``config.chunk_iters`` iterations; Python only loops over chunks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TypeVar

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mjxpend import env as envlib
from mjxpend.config import TrainConfig
from mjxpend.qlearning import (
    advantage_gap,
    discretize,
    in_episode,
    nstep_targets,
    select_action,
    td_targets,
    td_update,
)

RowsT = TypeVar("RowsT", jax.Array, np.ndarray)  # int row indices, any shape


@struct.dataclass
class Hyper:
    """Traced hyperparameters: a sweep vmaps over these."""

    eps_min: jax.Array
    alpha_min: jax.Array
    gamma: jax.Array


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
class TrainState:
    """Everything that makes training resumable bit for bit."""

    q: jax.Array  # (K * S, 2) the K Q-tables stacked, table k at rows k * S ...
    visits: jax.Array  # (K * S, 2) int32 update counts
    env_state: envlib.State  # batched (B,)
    key: jax.Array
    iteration: jax.Array  # () int32 batched steps done
    env_steps: jax.Array  # () int32 transitions done
    episodes: jax.Array  # () int32 completed episodes
    recent: jax.Array  # (W,) returns of the last W completed episodes, oldest first
    solved: jax.Array  # () bool
    solved_at_episode: jax.Array  # () int32, -1 until solved
    solved_at_step: jax.Array  # () int32 env steps when solved, -1 until solved
    physics_faults: jax.Array  # () int32
    # Best-table selection (``run.py``, ``--select-every``): the table whose greedy
    # evaluation scored highest so far; the chunk carries these through untouched.
    avg_q: jax.Array  # (K * S, 2) exponential average of q over chunks (``average_chunks``)
    best_q: jax.Array  # (K * S, 2)
    best_score: jax.Array  # () greedy success rate of best_q, -1 before any evaluation
    best_env_step: jax.Array  # () int32 env steps when best_q was taken, -1 before
    history: History | None = None  # only with n_step > 1


@struct.dataclass
class StepLog:
    """Per-iteration outputs of a chunk (stacked over the scan)."""

    done: jax.Array  # (B,) bool
    returns: jax.Array  # (B,) return of the episode that ended, else 0
    fault: jax.Array  # (B,) bool, the physics step failed (the env was reset)
    epsilon: jax.Array  # ()
    alpha: jax.Array  # ()


def hyper_from_config(config: TrainConfig) -> Hyper:
    """The traced hyperparameters a config asks for."""
    return Hyper(
        eps_min=jnp.float32(config.eps_final),
        alpha_min=jnp.float32(config.alpha_final),
        gamma=jnp.float32(config.gamma),
    )


def _shape(config: TrainConfig, steps: int) -> optax.Schedule:
    """Unit schedule 1 -> 0 of the configured shape (optax), scaled by the caller."""
    steps = max(int(steps), 1)
    if config.schedule == "linear":
        return optax.linear_schedule(1.0, 0.0, steps)
    if config.schedule == "cosine":
        return optax.cosine_decay_schedule(1.0, steps)
    # Exponential: down to 1% of the span at ``steps``, then clamped to 0.
    decay = optax.exponential_decay(1.0, steps, 0.01)
    return lambda t: jnp.where(t < steps, decay(t), 0.0)


def schedules(config: TrainConfig) -> tuple[Callable, Callable]:
    """(epsilon(t, hyper), alpha(t, hyper)) as functions of transitions done."""
    eps_shape = _shape(config, config.eps_decay_steps)
    alpha_shape = _shape(config, config.alpha_decay_steps)

    def epsilon(t: jax.Array, hyper: Hyper) -> jax.Array:
        return hyper.eps_min + (1.0 - hyper.eps_min) * eps_shape(t)

    def alpha(t: jax.Array, hyper: Hyper) -> jax.Array:
        return hyper.alpha_min + (1.0 - hyper.alpha_min) * alpha_shape(t)

    return epsilon, alpha


def tables_per_shard(config: TrainConfig, num_shards: int) -> bool:
    """Whether each of ``num_shards`` shards holds whole tables, learned by its own envs only.

    Env e learns into table e // (B / K) alone, so when the shards split the K tables
    evenly every table lives on the shard that steps its envs, and no TD sum crosses
    shards; otherwise every shard holds all tables and the sums are ``psum``-ed.
    """
    return num_shards > 1 and config.tables % num_shards == 0


def eps_floor_scales(config: TrainConfig) -> jax.Array:
    """(B,) each env's factor on the ε floor (``--eps-spread``); all ones without it.

    Spread within each table's envs, so every table learns from the same mix: env e's
    floor falls evenly from eps_min (its table's first env) to (1 - spread) * eps_min.
    """
    per_table = config.num_envs // config.tables
    rank = (jnp.arange(config.num_envs) % per_table) / max(per_table - 1, 1)  # (B,) in [0, 1]
    return 1.0 - config.eps_spread * rank  # (B,)


def policy_table(config: TrainConfig, ts: TrainState) -> jax.Array:
    """The run's policy table before selection: the chunk average, or the last table."""
    return ts.avg_q if config.average_chunks else ts.q


def env_step(env_state: envlib.State, actions: jax.Array, params: envlib.EnvParams) -> envlib.State:
    """Step a batch of environments (B,) with auto-reset."""
    return jax.vmap(envlib.step, in_axes=(0, 0, None))(env_state, actions, params)


def update_recent(
    recent: jax.Array, episodes: jax.Array, done: jax.Array, returns: jax.Array, target: float
) -> tuple[jax.Array, jax.Array]:
    """Append this step's completed returns (env order) to the window; find a solve.

    Returns the new window and the 1-based index of the first completed episode at
    which the window mean reached ``target`` during this step (0 if none).
    """
    window = recent.shape[0]
    order = jnp.argsort(~done, stable=True)  # completed first, in env order
    fresh = returns[order]  # (B,)
    n_done = jnp.sum(done)
    seq = jnp.concatenate([recent, fresh])  # (W + B,)
    csum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seq)])  # (W + B + 1,)
    m = jnp.arange(fresh.shape[0])  # (B,)
    sums = csum[window + 1 + m] - csum[1 + m]  # window ending at the m-th new episode
    valid = (m < n_done) & (episodes + m + 1 >= window)
    hit = valid & (sums >= target * window)
    first = jnp.where(jnp.any(hit), episodes + jnp.argmax(hit) + 1, 0)
    new_recent = jax.lax.dynamic_slice(seq, (n_done,), (window,))
    return new_recent, first.astype(jnp.int32)


def criterion_return(length: jax.Array, terminated: jax.Array, cap: int) -> jax.Array:
    """The paper's return of an episode: its rewards within the first ``cap`` steps.

    Every step pays 1 except a terminating one, so an episode of ``length`` steps
    returns ``length - terminated``; one that lasts past ``cap`` steps returns ``cap``,
    which keeps the criterion (mean 400 over 50 episodes of 500 steps) the paper's
    number when training episodes are longer.
    """
    full = (length - terminated.astype(length.dtype)).astype(jnp.float32)
    return jnp.minimum(full, jnp.float32(cap))


@struct.dataclass
class Targets:
    """The transitions an iteration learns from, with their TD targets."""

    state: jax.Array  # (B,) int32 cell
    action: jax.Array  # (B,) int32
    target: jax.Array  # (B,)
    keep: jax.Array  # (B,) bool, False: the transition leaves the table alone


def one_step_targets(
    config: TrainConfig,
    q: jax.Array,
    s: jax.Array,
    actions: jax.Array,
    nxt: envlib.State,
    s_next: jax.Array,
    gamma: jax.Array,
) -> Targets:
    """One-step TD targets (B,) of the cells ``s`` acted in, ``s_next`` reached."""
    target = td_targets(
        q,
        nxt.reward,
        s_next,
        nxt.terminated,
        gamma,
        state=s,
        action=actions,
        operator=config.td_operator,
        beta=config.al_beta,
    )
    return Targets(state=s, action=actions, target=target, keep=~nxt.physics_fault)


def window_targets(
    config: TrainConfig, q: jax.Array, history: History, iteration: jax.Array, gamma: jax.Array
) -> Targets:
    """n-step targets (B,) of a window's oldest transitions; kept once the window is full."""
    target = nstep_targets(
        q, history.reward, history.terminated, history.done, history.next_state, gamma
    )
    if config.td_operator == "advantage":
        target = target - advantage_gap(q, history.state[0], history.action[0], config.al_beta)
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
        return None, one_step_targets(config, q, s, actions, nxt, s_next, gamma)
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


def mirror_rows(rows: RowsT, n_states: int) -> RowsT:
    """Rows of the mirror cells, (x, v, c, w) -> (-x, -v, -c, -w), in the same table.

    Cell ``s`` of a table of ``n_states`` cells mirrors to ``n_states - 1 - s`` (as
    ``policy.mirror_cells``); table ``k``'s block of rows stays table ``k``'s. Plain
    arithmetic: numpy rows too (the native peer's).
    """
    return rows - 2 * (rows % n_states) + (n_states - 1)


def mirrored_targets(
    config: TrainConfig,
    q: jax.Array,
    history: History | None,
    iteration: jax.Array,
    s: jax.Array,
    actions: jax.Array,
    nxt: envlib.State,
    s_next: jax.Array,
    gamma: jax.Array,
) -> Targets:
    """``batch_targets``'s batch (B,) seen in the mirror (``--mirror-updates``).

    The mirror cells, the other action, the same rewards and ends: ``history`` is the
    window ``batch_targets`` returned (None for one-step TD), and the targets bootstrap
    from the mirror cells' values.
    """
    n = config.n_states
    if history is None:
        twin_s, twin_next = mirror_rows(s, n), mirror_rows(s_next, n)
        return one_step_targets(config, q, twin_s, 1 - actions, nxt, twin_next, gamma)
    twin = history.replace(
        state=mirror_rows(history.state, n),
        action=1 - history.action,
        next_state=mirror_rows(history.next_state, n),
    )
    return window_targets(config, q, twin, iteration, gamma)


@dataclasses.dataclass(frozen=True)
class Trainer:
    """The compiled pieces of a training run."""

    config: TrainConfig
    params: envlib.EnvParams
    init: Callable[[jax.Array], TrainState]
    chunk: Callable[[TrainState, Hyper], tuple[TrainState, StepLog]]
    train: Callable[[jax.Array, Hyper], tuple[TrainState, StepLog]]


def make_train(
    config: TrainConfig,
    params: envlib.EnvParams | None = None,
    axis_name: str | None = None,
    num_shards: int = 1,
) -> Trainer:
    """Build init/chunk/train functions for ``config`` (not yet jitted).

    With ``axis_name`` the functions run per shard inside ``shard_map``: each shard
    steps ``num_envs / num_shards`` environments, the TD sums and counts are summed
    over the axis and completed episodes gathered, so every shard keeps the same table
    and the run follows the same update semantics as one unsharded batch.
    """
    params = envlib.make_params(config.env) if params is None else params
    # A random cut never shortens the part of an episode the paper's criterion counts.
    params = params.replace(cut_after=config.criterion_steps)
    bins = tuple(config.bins)
    ranges = jnp.asarray(config.obs_range, dtype=jnp.float32)  # (4,)
    n_envs = config.num_envs
    if n_envs % num_shards:
        raise ValueError(f"num_envs {n_envs} is not divisible by {num_shards} shards")
    n_local = n_envs // num_shards
    own_tables = axis_name is not None and tables_per_shard(config, num_shards)
    # With own tables a shard holds only its K / D tables, indexed from its first row.
    rows = config.table_rows // num_shards if own_tables else config.table_rows
    epsilon_fn, alpha_fn = schedules(config)
    cells = jax.vmap(lambda o: discretize(o, bins, ranges))
    # Env e learns into table e // (B / tables): its cells start at that table's first row.
    envs_per_table = n_envs // config.tables
    table_offset = (jnp.arange(n_envs) // envs_per_table) * config.n_states  # (B,)
    eps_scale = eps_floor_scales(config)  # (B,)

    def local(x: jax.Array) -> jax.Array:
        """This shard's slice of a per-env array built for the whole batch."""
        if axis_name is None:
            return x
        return x[jax.lax.axis_index(axis_name) * n_local + jnp.arange(n_local)]

    def gather(x: jax.Array) -> jax.Array:
        """Per-env values (T, B_local) of every shard, in global env order (T, B)."""
        return x if axis_name is None else jax.lax.all_gather(x, axis_name, axis=1, tiled=True)

    def reduce(x: jax.Array) -> jax.Array:
        return x if axis_name is None else jax.lax.psum(x, axis_name)

    def env_params() -> envlib.EnvParams:
        # Host (numpy) params become trace-time constants: the multi-process path needs it.
        return jax.tree.map(jnp.asarray, params)

    def batch_cells(obs: jax.Array) -> jax.Array:
        """Row of each env's own table (B_local,) for observations (B_local, 4)."""
        # A shard's first env opens its first table, so the local offsets are table_offset's.
        offset = table_offset[:n_local] if own_tables else local(table_offset)
        return offset + cells(obs)

    def init(key: jax.Array) -> TrainState:
        k_env, k_train = jax.random.split(key)
        env_state = jax.vmap(envlib.reset, in_axes=(0, None))(
            local(jax.random.split(k_env, n_envs)), env_params()
        )
        zero = jnp.zeros((), jnp.int32)
        q = jnp.full((rows, 2), config.q_start, jnp.float32)
        return TrainState(
            q=q,
            visits=jnp.zeros((rows, 2), jnp.int32),
            env_state=env_state,
            key=k_train,
            iteration=zero,
            env_steps=zero,
            episodes=zero,
            recent=jnp.zeros((config.solved_window,), jnp.float32),
            solved=jnp.array(False),
            solved_at_episode=zero - 1,
            solved_at_step=zero - 1,
            physics_faults=zero,
            avg_q=q,
            best_q=q,
            best_score=jnp.float32(-1.0),
            best_env_step=zero - 1,
            history=History.empty(config.n_step, n_local) if config.n_step > 1 else None,
        )

    def iteration(ts: TrainState, hyper: Hyper) -> tuple[TrainState, StepLog]:
        key, k_act = jax.random.split(ts.key)
        eps = epsilon_fn(ts.env_steps, hyper)  # () the schedule at the eps_min floor
        alpha = alpha_fn(ts.env_steps, hyper)
        s = batch_cells(envlib.policy_obs(ts.env_state))  # (B,) what the policy sees
        env_eps, eps_axis = eps, None  # one epsilon for every env
        if config.eps_spread:
            floors = hyper.replace(eps_min=hyper.eps_min * local(eps_scale))  # (B_local,)
            env_eps, eps_axis = epsilon_fn(ts.env_steps, floors), 0  # (B_local,)
        actions = jax.vmap(select_action, in_axes=(0, 0, eps_axis))(
            local(jax.random.split(k_act, n_envs)), ts.q[s], env_eps
        )  # (B,)
        nxt = env_step(ts.env_state, actions, env_params())
        s_next = batch_cells(envlib.policy_final_obs(nxt))  # (B,) pre-reset next state
        history, batch = batch_targets(
            config, ts.q, ts.history, ts.iteration, s, actions, nxt, s_next, hyper.gamma
        )
        if config.mirror_updates:  # (2B,): every transition and its mirror image
            twin = mirrored_targets(
                config, ts.q, history, ts.iteration, s, actions, nxt, s_next, hyper.gamma
            )
            batch = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), batch, twin)
        q, count = td_update(
            ts.q,
            batch.state,
            batch.action,
            batch.target,
            alpha,
            mask=batch.keep,
            mode=config.batch_update,
            reduce=None if own_tables or axis_name is None else reduce,
            visits=ts.visits if config.count_alpha else None,
        )
        done = nxt.terminated | nxt.truncated  # (B,)
        returns = criterion_return(nxt.episode_length, nxt.terminated, config.criterion_steps)
        returns = jnp.where(done, returns, 0.0)  # (B,)
        ts = ts.replace(
            q=q,
            visits=ts.visits + count,
            env_state=nxt,
            key=key,
            iteration=ts.iteration + 1,
            env_steps=ts.env_steps + n_envs,
            history=history,
        )
        log = StepLog(done=done, returns=returns, fault=nxt.physics_fault, epsilon=eps, alpha=alpha)
        return ts, log

    def count_episodes(ts: TrainState, log: StepLog, start_steps: jax.Array) -> TrainState:
        """The chunk's completed episodes, step by step in env order, into the window.

        Done once per chunk, after the scan: sharded, the episodes of every shard cross
        the axis in one gather per chunk instead of one per step.
        """
        done, returns = gather(log.done), gather(log.returns)  # (T, B)
        steps = start_steps + n_envs * (1 + jnp.arange(done.shape[0], dtype=jnp.int32))  # (T,)

        def one_step(ts: TrainState, x: tuple[jax.Array, ...]) -> tuple[TrainState, None]:
            done_t, returns_t, env_steps = x
            recent, first = update_recent(
                ts.recent, ts.episodes, done_t, returns_t, config.solved_return
            )
            newly = (first > 0) & ~ts.solved
            return ts.replace(
                episodes=ts.episodes + jnp.sum(done_t).astype(jnp.int32),
                recent=recent,
                solved=ts.solved | newly,
                solved_at_episode=jnp.where(newly, first, ts.solved_at_episode),
                solved_at_step=jnp.where(newly, env_steps, ts.solved_at_step),
            ), None

        ts, _ = jax.lax.scan(one_step, ts, (done, returns, steps))
        faults = jnp.sum(gather(log.fault)).astype(jnp.int32)
        return ts.replace(physics_faults=ts.physics_faults + faults)

    def shift_history(ts: TrainState, sign: int) -> TrainState:
        """Move the history's cells between global rows (the state) and this shard's rows.

        The state keeps global rows, so a checkpoint resumes on any number of shards;
        inside the chunk a shard indexes its own block of tables from row 0.
        """
        if not own_tables or ts.history is None:
            return ts
        base = sign * jax.lax.axis_index(axis_name) * rows
        h = ts.history
        return ts.replace(history=h.replace(state=h.state + base, next_state=h.next_state + base))

    def chunk(ts: TrainState, hyper: Hyper) -> tuple[TrainState, StepLog]:
        start_steps = ts.env_steps
        ts = shift_history(ts, -1)
        ts, log = jax.lax.scan(lambda c, _: iteration(c, hyper), ts, None, config.chunk_iters)
        ts = count_episodes(shift_history(ts, 1), log, start_steps)
        if config.average_chunks:
            ts = ts.replace(avg_q=ts.avg_q + (ts.q - ts.avg_q) / config.average_chunks)
        return ts, log

    def train(key: jax.Array, hyper: Hyper) -> tuple[TrainState, StepLog]:
        def body(ts: TrainState, _: None) -> tuple[TrainState, StepLog]:
            return chunk(ts, hyper)

        return jax.lax.scan(body, init(key), None, config.num_chunks)

    return Trainer(config=config, params=params, init=init, chunk=chunk, train=train)
