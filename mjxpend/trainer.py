"""Batched tabular Q-learning on MJX environments, in the ``make_train(config)`` shape.

One iteration acts in every environment, steps the physics and applies one batched
scatter update to the Q-tables. ``Trainer.chunk`` is a jitted ``lax.scan`` over
``config.chunk_iters`` iterations; Python only loops over chunks (``loop.run_chunks``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjxpend import env as envlib
from mjxpend.config import PAPER_EPISODE_STEPS, SOLVED_RETURN, SOLVED_WINDOW, TrainConfig
from mjxpend.qlearning import discretize, mirrored_rows, select_action, td_update
from mjxpend.targets import History, batch_targets


@struct.dataclass
class Hyper:
    """Traced hyperparameters: a sweep vmaps over these."""

    eps_min: jax.Array
    alpha_min: jax.Array
    gamma: jax.Array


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
    avg_q: jax.Array  # (K * S, 2) exponential average of q over chunks (``average_chunks``)
    # Best-table selection (``selection.py``, ``--select-every``): the table whose greedy
    # evaluation scored highest so far; the chunk carries these through untouched.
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


def _decay(steps: int) -> optax.Schedule:
    """Unit schedule 1 -> 0: exponential down to 1 % of the span at ``steps``, then 0."""
    steps = max(int(steps), 1)
    decay = optax.exponential_decay(1.0, steps, 0.01)
    return lambda t: jnp.where(t < steps, decay(t), 0.0)


def schedules(config: TrainConfig) -> tuple[Callable, Callable]:
    """(epsilon(t, hyper), alpha(t, hyper)) as functions of transitions done."""
    eps_shape = _decay(config.eps_decay_steps)
    alpha_shape = _decay(config.alpha_decay_steps)

    def epsilon(t: jax.Array, hyper: Hyper) -> jax.Array:
        return hyper.eps_min + (1.0 - hyper.eps_min) * eps_shape(t)

    def alpha(t: jax.Array, hyper: Hyper) -> jax.Array:
        return hyper.alpha_min + (1.0 - hyper.alpha_min) * alpha_shape(t)

    return epsilon, alpha


def tables_per_shard(config: TrainConfig, num_shards: int) -> bool:
    """Whether each of ``num_shards`` shards holds whole tables, learned by its own envs only.

    Env e learns into table e // (B / K) alone, so when the shards split the K tables
    evenly every table lives on the shard that steps its envs, and no TD sum crosses
    shards; otherwise every shard holds all tables and learns every shard's transitions.
    """
    return num_shards > 1 and config.tables % num_shards == 0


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


def count_episodes(
    ts: TrainState, done: jax.Array, returns: jax.Array, start_steps: jax.Array
) -> TrainState:
    """A chunk's completed episodes (T, B), step by step in env order, into the window.

    ``start_steps`` is the transition count before the chunk; a solve is stamped with
    the count after the batched step that completed it.
    """
    n_envs = done.shape[1]
    steps = start_steps + n_envs * (1 + jnp.arange(done.shape[0], dtype=jnp.int32))  # (T,)

    def one_step(ts: TrainState, x: tuple[jax.Array, ...]) -> tuple[TrainState, None]:
        done_t, returns_t, env_steps = x
        recent, first = update_recent(ts.recent, ts.episodes, done_t, returns_t, SOLVED_RETURN)
        newly = (first > 0) & ~ts.solved
        return ts.replace(
            episodes=ts.episodes + jnp.sum(done_t).astype(jnp.int32),
            recent=recent,
            solved=ts.solved | newly,
            solved_at_episode=jnp.where(newly, first, ts.solved_at_episode),
            solved_at_step=jnp.where(newly, env_steps, ts.solved_at_step),
        ), None

    ts, _ = jax.lax.scan(one_step, ts, (done, returns, steps))
    return ts


@dataclasses.dataclass(frozen=True)
class ShardAxis:
    """Where one shard's envs sit in the batch: the identity without a mesh axis."""

    name: str | None  # the ``shard_map`` axis, or None for one unsharded batch
    n_envs: int  # the global batch
    n_local: int  # this shard's envs

    def local(self, x: jax.Array) -> jax.Array:
        """This shard's slice of a per-env array built for the whole batch."""
        if self.name is None:
            return x
        return x[jax.lax.axis_index(self.name) * self.n_local + jnp.arange(self.n_local)]

    def gather(self, x: jax.Array) -> jax.Array:
        """Per-env values (T, B_local) of every shard, in global env order (T, B)."""
        return x if self.name is None else jax.lax.all_gather(x, self.name, axis=1, tiled=True)

    def gather_batch(self, x: jax.Array) -> jax.Array:
        """Per-env values (B_local, ...) of every shard, in global env order (B, ...)."""
        return x if self.name is None else jax.lax.all_gather(x, self.name, axis=0, tiled=True)

    def reduce(self, x: jax.Array) -> jax.Array:
        """The sum of ``x`` over the shards."""
        return x if self.name is None else jax.lax.psum(x, self.name)


def shift_history(ts: TrainState, base: jax.Array) -> TrainState:
    """The history's cells moved by ``base`` rows (a shard's block of tables <-> global)."""
    if ts.history is None:
        return ts
    h = ts.history
    return ts.replace(history=h.replace(state=h.state + base, next_state=h.next_state + base))


def fresh_counters() -> dict[str, jax.Array]:
    """The counters, the solved window and the selection score every learner starts with.

    Both learners' states carry these fields under these names: the driver, selection
    and the summary read them alike.
    """
    zero = jnp.zeros((), jnp.int32)
    return dict(
        iteration=zero,
        env_steps=zero,
        episodes=zero,
        recent=jnp.zeros((SOLVED_WINDOW,), jnp.float32),  # (W,) returns, oldest first
        solved=jnp.array(False),
        solved_at_episode=zero - 1,
        solved_at_step=zero - 1,
        physics_faults=zero,
        best_score=jnp.float32(-1.0),
        best_env_step=zero - 1,
    )


def fresh_state(
    config: TrainConfig, rows: int, env_state: envlib.State, key: jax.Array, n_local: int
) -> TrainState:
    """A state before any training: tables at ``q_start``, counters at zero."""
    q = jnp.full((rows, 2), config.q_start, jnp.float32)
    return TrainState(
        q=q,
        visits=jnp.zeros((rows, 2), jnp.int32),
        env_state=env_state,
        key=key,
        avg_q=q,
        best_q=q,
        **fresh_counters(),
        history=History.empty(config.n_step, n_local) if config.n_step > 1 else None,
    )


@dataclasses.dataclass(frozen=True)
class Trainer:
    """The pure pieces of a training run (jit them at the top: ``run.make_programs``)."""

    config: TrainConfig
    params: envlib.EnvParams
    init: Callable[[jax.Array], TrainState]
    chunk: Callable[[TrainState, Hyper], tuple[TrainState, StepLog]]


def make_train(
    config: TrainConfig,
    params: envlib.EnvParams | None = None,
    axis_name: str | None = None,
    num_shards: int = 1,
) -> Trainer:
    """Build the init and chunk functions of ``config`` (not yet jitted).

    With ``axis_name`` they run per shard inside ``shard_map`` and each shard steps
    ``num_envs / num_shards`` environments. When the shards split the tables evenly
    (``tables_per_shard``) each shard holds only the tables its own envs learn into;
    otherwise every shard holds them all and every step's transitions (a few numbers per
    env, not the tables) are gathered, so each shard makes the whole batch's update.
    Completed episodes are gathered once per chunk, so either way the run is the one an
    unsharded batch of the same global size makes.
    """
    params = envlib.make_params(config.env) if params is None else params
    bins = tuple(config.bins)
    ranges = jnp.asarray(config.obs_range, dtype=jnp.float32)  # (4,)
    n_envs = config.num_envs
    if n_envs % num_shards:
        raise ValueError(f"num_envs {n_envs} is not divisible by {num_shards} shards")
    axis = ShardAxis(axis_name, n_envs, n_envs // num_shards)
    own_tables = axis_name is not None and tables_per_shard(config, num_shards)
    # Otherwise every shard holds every table and learns every shard's transitions.
    shared_tables = axis_name is not None and not own_tables
    # With own tables a shard holds only its K / D tables, indexed from its first row.
    rows = config.table_rows // num_shards if own_tables else config.table_rows
    epsilon_fn, alpha_fn = schedules(config)
    cells = jax.vmap(lambda o: discretize(o, bins, ranges))
    # Env e learns into table e // (B / tables): its cells start at that table's first row.
    envs_per_table = n_envs // config.tables
    table_offset = (jnp.arange(n_envs) // envs_per_table) * config.n_states  # (B,)

    def env_params() -> envlib.EnvParams:
        # Host (numpy) params become trace-time constants: the multi-process path needs it.
        return jax.tree.map(jnp.asarray, params)

    def batch_cells(obs: jax.Array) -> jax.Array:
        """Row of each env's own table (B_local,) for observations (B_local, 4)."""
        # A shard's first env opens its first table, so the local offsets are table_offset's.
        offset = table_offset[: axis.n_local] if own_tables else axis.local(table_offset)
        return offset + cells(obs)

    def acting_rows(q: jax.Array, s: jax.Array) -> jax.Array:
        """(B_local, 2) the values the envs act on at rows ``s``: their own, or with
        ``mirror_acting`` the mirror-averaged ones the policy reads."""
        if not config.mirror_acting:
            return q[s]
        return mirrored_rows(q, s, config.n_states)

    def init(key: jax.Array) -> TrainState:
        k_env, k_train = jax.random.split(key)
        env_state = jax.vmap(envlib.reset, in_axes=(0, None))(
            axis.local(jax.random.split(k_env, n_envs)), env_params()
        )
        return fresh_state(config, rows, env_state, k_train, axis.n_local)

    def iteration(ts: TrainState, hyper: Hyper) -> tuple[TrainState, StepLog]:
        key, k_act = jax.random.split(ts.key)
        eps = epsilon_fn(ts.env_steps, hyper)  # () the schedule at the eps_min floor
        alpha = alpha_fn(ts.env_steps, hyper)
        s = batch_cells(envlib.policy_obs(ts.env_state))  # (B,) what the policy sees
        actions = jax.vmap(select_action, in_axes=(0, 0, None))(
            axis.local(jax.random.split(k_act, n_envs)), acting_rows(ts.q, s), eps
        )  # (B,)
        nxt = env_step(ts.env_state, actions, env_params())
        s_next = batch_cells(envlib.policy_final_obs(nxt))  # (B,) pre-reset next state
        history, batch = batch_targets(
            config, ts.q, ts.history, ts.iteration, s, actions, nxt, s_next, hyper.gamma
        )
        if shared_tables:  # every shard learns the whole batch into its copy of the tables
            batch = jax.tree.map(axis.gather_batch, batch)  # (B,) in global env order
        q, count = td_update(
            ts.q,
            batch.state,
            batch.action,
            batch.target,
            alpha,
            mask=batch.keep,
            visits=ts.visits if config.count_alpha else None,
        )
        done = nxt.terminated | nxt.truncated  # (B,)
        returns = criterion_return(nxt.episode_length, nxt.terminated, PAPER_EPISODE_STEPS)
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

    def chunk(ts: TrainState, hyper: Hyper) -> tuple[TrainState, StepLog]:
        start_steps = ts.env_steps
        # The state keeps global rows, so a checkpoint resumes on any number of shards;
        # inside the chunk a shard with its own tables indexes them from row 0.
        base = jax.lax.axis_index(axis_name) * rows if own_tables else None
        if base is not None:
            ts = shift_history(ts, -base)
        ts, log = jax.lax.scan(lambda c, _: iteration(c, hyper), ts, None, config.chunk_iters)
        if base is not None:
            ts = shift_history(ts, base)
        # Sharded, the episodes of every shard cross the axis once per chunk, not per step.
        done, returns = axis.gather(log.done), axis.gather(log.returns)  # (T, B)
        ts = count_episodes(ts, done, returns, start_steps)
        faults = jnp.sum(axis.gather(log.fault)).astype(jnp.int32)
        ts = ts.replace(physics_faults=ts.physics_faults + faults)
        if config.average_chunks:
            ts = ts.replace(avg_q=ts.avg_q + (ts.q - ts.avg_q) / config.average_chunks)
        return ts, log

    return Trainer(config=config, params=params, init=init, chunk=chunk)
