"""Batched PPO on the MJX environments, in the tabular trainer's ``make_train`` shape.

One chunk is one PPO iteration: a rollout of ``chunk_iters`` steps in every environment
(``lax.scan`` over time, the single-env pieces ``vmap``-ed over envs), the advantages by
GAE, then ``update_epochs`` passes of ``num_minibatches`` clipped-surrogate Adam steps.
A minibatch holds ``chunk_iters / num_minibatches`` steps of every env, drawn by a
permutation of each env's own steps (keyed by its global index): sharded over devices
(``axis_name``), each shard gathers its envs' share and the summed gradients are
``psum``-ed, so every shard applies the same update, and the minibatches are the ones
one device draws. The chunk, the env, the episode counting and the paper's criterion are
the tabular trainer's (``trainer.ShardAxis``, ``count_episodes``, ``criterion_return``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjxpend import env as envlib
from mjxpend import network
from mjxpend.config import PAPER_EPISODE_STEPS
from mjxpend.ppoconfig import PPOConfig
from mjxpend.trainer import (
    ShardAxis,
    Trainer,
    count_episodes,
    criterion_return,
    env_step,
    fresh_counters,
)


@struct.dataclass
class Hyper:
    """Traced coefficients of the loss."""

    ent_coef: jax.Array  # ()
    vf_coef: jax.Array  # ()
    clip_eps: jax.Array  # ()


@struct.dataclass
class TrainState:
    """Everything that makes PPO training resumable bit for bit.

    The counters (``iteration`` … ``physics_faults``) and the selection fields have the
    tabular ``trainer.TrainState``'s names and meanings: the driver reads both alike.
    """

    actor: Any  # flax params of the policy network
    critic: Any  # flax params of the value network
    opt_state: Any  # Adam's state over {"actor", "critic"}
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
    best_actor: Any  # the actor selection kept (``--select-every``)
    best_score: jax.Array  # () its greedy success rate, -1 before any selection
    best_env_step: jax.Array  # () int32 env steps when it was kept, -1 before


@struct.dataclass
class StepLog:
    """Per-chunk outputs: per-step episode ends (T, B) and the update's mean figures."""

    done: jax.Array  # (T, B) bool
    returns: jax.Array  # (T, B) return of the episode that ended, else 0
    fault: jax.Array  # (T, B) bool
    entropy: jax.Array  # () mean policy entropy over the update [nats]
    approx_kl: jax.Array  # () mean KL(old || new) estimate
    clip_frac: jax.Array  # () fraction of samples whose ratio was clipped
    value_loss: jax.Array  # ()
    policy_loss: jax.Array  # ()


@struct.dataclass
class Batch:
    """Samples of one rollout; leading axes (T, B) or, in a minibatch, (N,)."""

    obs: jax.Array  # (..., 4) what the policy saw
    critic_in: jax.Array  # (..., F) what the critic reads (``critic_input``)
    action: jax.Array  # (...) int32
    log_prob: jax.Array  # (...) of the action under the rollout's policy
    value: jax.Array  # (...) critic's value of obs
    advantage: jax.Array  # (...)
    target: jax.Array  # (...) value target (advantage + value)


def hyper_from_config(config: PPOConfig) -> Hyper:
    """The traced coefficients a config asks for."""
    return Hyper(
        ent_coef=jnp.float32(config.ent_coef),
        vf_coef=jnp.float32(config.vf_coef),
        clip_eps=jnp.float32(config.clip_eps),
    )


def optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """Global-norm clipping, then Adam (its step size annealed with ``anneal_lr``)."""
    rate: float | optax.Schedule = config.learning_rate
    if config.anneal_lr:
        updates = config.num_chunks * config.update_epochs * config.num_minibatches
        rate = optax.linear_schedule(config.learning_rate, 0.0, updates)
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(rate))


def gae(
    reward: jax.Array,
    value: jax.Array,
    next_value: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """(advantages, value targets), each (T, B), by generalized advantage estimation.

    ``next_value`` is the critic's value of the step's next observation before any
    auto-reset: a truncated step bootstraps from it, a terminated one does not, and no
    advantage flows back across an episode's end (``done``); the last step of the rollout
    bootstraps from its own next value.
    """
    live = 1.0 - terminated.astype(jnp.float32)
    delta = reward + gamma * live * next_value - value  # (T, B)
    carry_on = gamma * lam * (1.0 - done.astype(jnp.float32))  # (T, B)

    def back(later: jax.Array, x: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        delta_t, carry_t = x
        adv = delta_t + carry_t * later
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, carry_on), reverse=True)
    return adv, adv + value


def ppo_loss(
    params: dict[str, Any],
    apply: network.NetworkApply,
    mb: Batch,
    hyper: Hyper,
    count: int,
) -> tuple[jax.Array, jax.Array]:
    """(loss, figures (5,)) of a minibatch (N,), as sums over it divided by ``count``.

    ``count`` is the minibatch's size over every shard: the shards' gradients sum
    (``psum``) to the gradient of the global minibatch mean. Figures: policy loss, value
    loss, entropy, approximate KL, clipped fraction.
    """
    logits = apply.logits(params["actor"], mb.obs)  # (N, 2)
    log_p = jax.nn.log_softmax(logits)  # (N, 2)
    new = jnp.take_along_axis(log_p, mb.action[:, None], axis=-1)[:, 0]  # (N,)
    log_ratio = new - mb.log_prob
    ratio = jnp.exp(log_ratio)
    clipped = jnp.clip(ratio, 1.0 - hyper.clip_eps, 1.0 + hyper.clip_eps)
    pg = -jnp.minimum(ratio * mb.advantage, clipped * mb.advantage)  # (N,)
    value = critic_value(params["critic"], apply, mb.critic_in)  # (N,)
    v_loss = 0.5 * jnp.square(value - mb.target)
    entropy = -jnp.sum(jnp.exp(log_p) * log_p, axis=-1)
    loss = jnp.sum(pg + hyper.vf_coef * v_loss - hyper.ent_coef * entropy) / count
    kl = (ratio - 1.0) - log_ratio
    off = (jnp.abs(ratio - 1.0) > hyper.clip_eps).astype(jnp.float32)
    figures = jnp.stack([jnp.sum(x) for x in (pg, v_loss, entropy, kl, off)]) / count
    return loss, figures


def critic_value(params: Any, apply: network.NetworkApply, features: jax.Array) -> jax.Array:
    """The critic's value (...) of its input features (..., F) (``critic_input``)."""
    return network.critic(apply.hidden).apply(params, features)[..., 0]


def fresh_state(config: PPOConfig, env_state: envlib.State, key: jax.Array) -> TrainState:
    """A state before any training: fresh networks and Adam, counters at zero."""
    k_actor, k_critic, k_train = jax.random.split(key, 3)
    actor = network.init_actor(config.hidden, k_actor, config.actor_inputs)
    critic = network.init_critic(config.hidden, k_critic, config.critic_inputs)
    return TrainState(
        actor=actor,
        critic=critic,
        opt_state=optimizer(config).init({"actor": actor, "critic": critic}),
        env_state=env_state,
        key=k_train,
        best_actor=actor,
        **fresh_counters(),
    )


def minibatch(data: Batch, perm: jax.Array, m: jax.Array, size: int) -> Batch:
    """Minibatch ``m`` (B * size,): each env's steps ``perm[e, m * size : (m + 1) * size]``.

    ``data`` is env-major (B, T, ...), ``perm`` (B, T) a permutation of each env's steps.
    """
    idx = jax.lax.dynamic_slice_in_dim(perm, m * size, size, axis=1)  # (B, size)

    def take(a: jax.Array) -> jax.Array:
        picked = jnp.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=1)
        return picked.reshape((-1, *a.shape[2:]))  # (B * size, ...)

    return jax.tree.map(take, data)


@dataclasses.dataclass(frozen=True)
class Setup:
    """What the pieces of one trainer share: the config, the env, the shard, the networks."""

    config: PPOConfig
    params: envlib.EnvParams  # host (numpy) params: trace-time constants
    axis: ShardAxis
    apply: network.NetworkApply
    tx: optax.GradientTransformation

    def env_params(self) -> envlib.EnvParams:
        """The env params as arrays (host params become constants, as in the tabular trainer)."""
        return jax.tree.map(jnp.asarray, self.params)


def init_state(setup: Setup, key: jax.Array) -> TrainState:
    """A fresh state: this shard's envs reset from ``key``, fresh networks and Adam."""
    k_env, k_train = jax.random.split(key)
    env_state = jax.vmap(envlib.reset, in_axes=(0, None))(
        setup.axis.local(jax.random.split(k_env, setup.config.num_envs)), setup.env_params()
    )
    return fresh_state(setup.config, env_state, k_train)


def act(setup: Setup, ts: TrainState, carry: tuple, _: None) -> tuple[tuple, tuple]:
    """One batched env step under the sampled policy; the transition it made."""
    config, apply = setup.config, setup.apply
    env_state, key = carry
    key, k_act = jax.random.split(key)
    obs = envlib.policy_obs(env_state)  # (B, F) what the policy reads
    rand = env_state.rand if config.privileged_critic else None
    seen = network.critic_input(
        config, env_state.obs if config.privileged_critic else obs, rand,
        None if rand is None else rand.pending,
    )  # fmt: skip
    logits = apply.logits(ts.actor, obs)  # (B, 2)
    keys = setup.axis.local(jax.random.split(k_act, config.num_envs))
    action = jax.vmap(jax.random.categorical)(keys, logits).astype(jnp.int32)  # (B,)
    log_prob = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], -1)[:, 0]
    nxt = env_step(env_state, action, setup.env_params())
    done = nxt.terminated | nxt.truncated
    # The pre-reset next state, of the same episode as ``seen`` (its draw; after an
    # auto-reset the pending actions are the fresh episode's: then the old ones stand in).
    pending = None
    if rand is not None:
        pending = jnp.where(done[:, None], rand.pending, nxt.rand.pending)
    final = network.critic_input(
        config, nxt.final_obs if config.privileged_critic else envlib.policy_final_obs(nxt),
        rand, pending,
    )  # fmt: skip
    next_value = critic_value(ts.critic, apply, final)  # (B,) of the pre-reset state
    returns = criterion_return(nxt.episode_length, nxt.terminated, PAPER_EPISODE_STEPS)
    out = (obs, seen, action, log_prob, nxt.reward, nxt.terminated, done, next_value)
    return (nxt, key), (*out, jnp.where(done, returns, 0.0), nxt.physics_fault)


def rollout_batch(
    setup: Setup, ts: TrainState, key: jax.Array
) -> tuple[envlib.State, Batch, tuple]:
    """The chunk's rollout as a batch (T, B) with GAE; (done, returns, fault) (T, B)."""
    config = setup.config
    (env_state, _), steps = jax.lax.scan(
        lambda c, x: act(setup, ts, c, x), (ts.env_state, key), None, config.chunk_iters
    )
    obs, seen, action, log_prob, reward, terminated, done, next_value, returns, fault = steps
    value = critic_value(ts.critic, setup.apply, seen)  # (T, B)
    # Rewards scaled by (1 - gamma): values lie in [0, 1] rather than up to 100.
    adv, target = gae(
        reward * (1.0 - config.gamma), value, next_value, terminated, done,
        config.gamma, config.gae_lambda,
    )  # fmt: skip
    count = float(config.num_envs * config.chunk_iters)
    sums = setup.axis.reduce(jnp.stack([jnp.sum(adv), jnp.sum(jnp.square(adv))])) / count
    mean, std = sums[0], jnp.sqrt(jnp.maximum(sums[1] - sums[0] ** 2, 0.0))
    adv = (adv - mean) / (std + 1e-8)  # normalised over the whole rollout, every shard
    batch = Batch(obs, seen, action, log_prob, value, adv, target)
    return env_state, batch, (done, returns, fault)


def update(
    setup: Setup, ts: TrainState, data: Batch, key: jax.Array, hyper: Hyper
) -> tuple[TrainState, jax.Array]:
    """``update_epochs`` passes of minibatch Adam steps; the mean figures (5,)."""
    config, axis = setup.config, setup.axis
    size = config.minibatch_steps
    data = jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), data)  # (B, T, ...) env-major
    local_ids = axis.local(jnp.arange(config.num_envs))  # (B_local,) global env indices

    def sgd(carry: tuple, m: jax.Array, perm: jax.Array) -> tuple[tuple, jax.Array]:
        nets, opt_state = carry
        mb = minibatch(data, perm, m, size)
        count = config.num_envs * size  # the global minibatch
        grads, figures = jax.grad(ppo_loss, has_aux=True)(nets, setup.apply, mb, hyper, count)
        grads, figures = axis.reduce(grads), axis.reduce(figures)
        updates, opt_state = setup.tx.update(grads, opt_state, nets)
        return (optax.apply_updates(nets, updates), opt_state), figures

    def epoch(carry: tuple, k: jax.Array) -> tuple[tuple, jax.Array]:
        # Each env's own permutation of its steps, keyed by its global index.
        steps = config.chunk_iters
        perm = jax.vmap(lambda e: jax.random.permutation(jax.random.fold_in(k, e), steps))(
            local_ids
        )  # (B_local, T)
        ms = jnp.arange(config.num_minibatches)
        return jax.lax.scan(lambda c, m: sgd(c, m, perm), carry, ms)

    start = ({"actor": ts.actor, "critic": ts.critic}, ts.opt_state)
    keys = jax.random.split(key, config.update_epochs)
    (nets, opt_state), figures = jax.lax.scan(epoch, start, keys)
    ts = ts.replace(actor=nets["actor"], critic=nets["critic"], opt_state=opt_state)
    return ts, jnp.mean(figures, axis=(0, 1))


def chunk(setup: Setup, ts: TrainState, hyper: Hyper) -> tuple[TrainState, StepLog]:
    """One PPO iteration: the rollout, the update, the episodes counted."""
    config, axis = setup.config, setup.axis
    start_steps = ts.env_steps
    key, k_roll, k_update = jax.random.split(ts.key, 3)
    env_state, data, (done, returns, fault) = rollout_batch(setup, ts, k_roll)
    ts, figures = update(setup, ts, data, k_update, hyper)
    ts = ts.replace(
        env_state=env_state,
        key=key,
        iteration=ts.iteration + config.chunk_iters,
        env_steps=ts.env_steps + config.chunk_iters * config.num_envs,
    )
    # Sharded, the episodes of every shard cross the axis once per chunk; the log keeps
    # this shard's envs (the sharded program's output spec assembles them).
    ts = count_episodes(ts, axis.gather(done), axis.gather(returns), start_steps)
    faults = jnp.sum(axis.gather(fault)).astype(jnp.int32)
    ts = ts.replace(physics_faults=ts.physics_faults + faults)
    pg, v_loss, entropy, kl, off = figures
    return ts, StepLog(done, returns, fault, entropy, kl, off, v_loss, pg)


def make_train(
    config: PPOConfig,
    params: envlib.EnvParams | None = None,
    axis_name: str | None = None,
    num_shards: int = 1,
) -> Trainer:
    """Build the init and chunk functions of ``config`` (not yet jitted).

    With ``axis_name`` they run per shard inside ``shard_map``: each shard steps
    ``num_envs / num_shards`` environments, the networks and Adam are replicated, and the
    gradients and advantage statistics are summed over the axis.
    """
    params = envlib.make_params(config.env) if params is None else params
    n_envs = config.num_envs
    if n_envs % num_shards:
        raise ValueError(f"num_envs {n_envs} is not divisible by {num_shards} shards")
    setup = Setup(
        config=config,
        params=params,
        axis=ShardAxis(axis_name, n_envs, n_envs // num_shards),
        apply=network.NetworkApply(tuple(config.hidden), config.input_scale),
        tx=optimizer(config),
    )
    return Trainer(
        config=config,
        params=params,
        init=functools.partial(init_state, setup),
        chunk=functools.partial(chunk, setup),
    )
