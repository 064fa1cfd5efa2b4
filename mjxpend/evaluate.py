"""Policy evaluation on fresh episodes: the one rollout and its statistics.

Every evaluation goes through ``episode``: training's selection and final test
(``scoring``), sweeps, ``eval.py`` (table, figures, video, robustness study) and the
experiments. Success is one thing everywhere: an episode succeeds over ``steps`` steps
when it survives them, that is, when ``survived`` (its length, less a terminating last
step) reaches ``steps``. An episode starts from ``reset``, explores never, never auto-resets, and
lasts ``steps`` control steps unless it terminates first. The horizon is a static
argument, so a long evaluation does not need another ``EnvParams.max_steps`` (the
env's truncation flag is ignored here: the horizon ends the episode). A start
distribution of its own is ``params.replace(init_angle=..., init_rate=...)``.

Memory: the scan carries per-episode statistics; a trajectory ``(E, T + 1, ...)`` is
kept only when asked for.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from mjxpend import env as envlib
from mjxpend.config import PAPER_EPISODE_STEPS
from mjxpend.policy import PolicyApply

Act = Callable[[jax.Array], jax.Array]  # observation (4,) -> action ()
Record = Callable[[envlib.State], Any]  # what a trajectory keeps of each state
Disturb = Callable[[envlib.State], envlib.State]  # applied before each step's physics
# (policy params, key) -> steps each episode survived (E,): the scoring programs.
Scorer = Callable[[Any, jax.Array], jax.Array]

FINAL_EVAL_EPISODES = 100
EVAL_SEED_OFFSET = 10_007  # evaluation starts never share keys with training


@struct.dataclass
class Rollout:
    """Per-episode results of an evaluation (leading axis: episodes, when batched)."""

    length: jax.Array  # (E,) int32 steps survived: ``steps`` if never terminated
    terminated: jax.Array  # (E,) bool, a termination within the horizon
    max_abs_angle: jax.Array  # (E,) rad, including the terminating step
    mean_abs_angle: jax.Array  # (E,) rad, over the steps alive
    max_abs_x: jax.Array  # (E,) m
    physics_fault: jax.Array  # (E,) bool
    trajectory: Any  # (E, T + 1, ...) ``record`` of the start and each step, or None
    steps: int = struct.field(pytree_node=False)  # the horizon T


def episode(
    policy: Act,
    params: envlib.EnvParams,
    key: jax.Array,
    steps: int,
    record: Record | None = None,
    disturb: Disturb | None = None,
) -> Rollout:
    """One episode from ``reset(key, params)`` for at most ``steps`` steps (unbatched).

    ``record`` picks what the trajectory keeps of each state (None: no trajectory);
    ``disturb`` changes the state just before each step's physics (e.g. a push).
    """
    start = envlib.reset(key, params)
    zero = jnp.zeros((), jnp.float32)
    false = jnp.array(False)

    def one_step(carry: tuple, _: None) -> tuple[tuple, Any]:
        state, alive, length, terminated, max_c, sum_c, max_x, fault = carry
        action = policy(envlib.policy_obs(state))  # sensed under randomized physics
        moved = state if disturb is None else disturb(state)
        nxt = envlib.physics_step(moved, action, params)
        # Freeze a finished episode: its statistics and recorded states stop at its end.
        # Of the physics only the step inputs freeze: a derived field (a position, a
        # contact) recorded after the end is that of a step from the frozen state.
        frozen = jax.tree.map(
            lambda a, b: jnp.where(alive, a, b), nxt.replace(data=None), state.replace(data=None)
        )
        nxt = frozen.replace(data=envlib.choose_inputs(~alive, state.data, nxt.data))
        abs_c = jnp.where(alive, jnp.abs(nxt.obs[2]), 0.0)
        abs_x = jnp.where(alive, jnp.abs(nxt.obs[0]), 0.0)
        carry = (
            nxt,
            alive & ~nxt.terminated,
            length + alive.astype(jnp.int32),
            terminated | (alive & nxt.terminated),
            jnp.maximum(max_c, abs_c),
            sum_c + abs_c,
            jnp.maximum(max_x, abs_x),
            fault | (alive & nxt.physics_fault),
        )
        return carry, None if record is None else record(nxt)

    init = (start, jnp.array(True), jnp.zeros((), jnp.int32), false, zero, zero, zero, false)
    final, recorded = jax.lax.scan(one_step, init, None, steps)
    _, _, length, terminated, max_c, sum_c, max_x, fault = final
    trajectory = None
    if record is not None:
        trajectory = jax.tree.map(
            lambda first, rest: jnp.concatenate([first[None], rest]), record(start), recorded
        )
    return Rollout(
        length=length,
        terminated=terminated,
        max_abs_angle=max_c,
        mean_abs_angle=sum_c / jnp.maximum(length, 1),
        max_abs_x=max_x,
        physics_fault=fault,
        trajectory=trajectory,
        steps=steps,
    )


def horizon_steps(seconds: float, control_dt: float) -> int:
    """Control steps of an episode ``seconds`` long (the nearest count, at least one)."""
    return max(1, round(seconds / control_dt))


def observation(state: envlib.State) -> jax.Array:
    """The observation (4,) of a state: what ``rollout(..., trajectory=True)`` keeps."""
    return state.obs


def rollout(
    policy: Act,
    params: envlib.EnvParams,
    key: jax.Array,
    episodes: int,
    steps: int | None = None,
    trajectory: bool = False,
) -> Rollout:
    """``episodes`` fresh episodes of ``policy`` (horizon: ``steps``, or ``max_steps``).

    Episode ``i`` starts from ``reset(split(key, episodes)[i], params)``. With
    ``trajectory`` the observations (E, T + 1, 4) from each start on are kept.
    """
    horizon = params.max_steps if steps is None else steps
    record = observation if trajectory else None
    keys = jax.random.split(key, episodes)
    return jax.vmap(lambda k: episode(policy, params, k, horizon, record))(keys)


@functools.partial(jax.jit, static_argnames=("policy", "episodes", "steps", "trajectory"))
def rollout_jit(
    policy: PolicyApply,
    policy_params: Any,
    params: envlib.EnvParams,
    key: jax.Array,
    episodes: int,
    steps: int | None = None,
    trajectory: bool = False,
) -> Rollout:
    """Jitted ``rollout`` of ``policy(policy_params, obs)``.

    ``policy`` must be hashable by value: every call with the same shapes reuses one
    compilation, whatever the policy's parameters.
    """
    act = functools.partial(policy, policy_params)
    return rollout(act, params, key, episodes, steps, trajectory)


def survived(res: Rollout) -> jax.Array:
    """Steps each episode survived (E,): its length, less the step that terminated it."""
    return res.length - res.terminated.astype(res.length.dtype)


def scorer(apply: PolicyApply, params: envlib.EnvParams, episodes: int, steps: int) -> Scorer:
    """Pure ``(policy params, key) -> survived (E,)`` of ``episodes`` fresh episodes (jit it)."""

    def score(pp: Any, key: jax.Array) -> jax.Array:
        return survived(rollout(functools.partial(apply, pp), params, key, episodes, steps))

    return score


def scorer_sharded(
    apply: PolicyApply, params: envlib.EnvParams, episodes: int, steps: int, mesh: Mesh
) -> Scorer:
    """``scorer`` with the episodes split over ``mesh`` (1-D): one share per device.

    The same starts (``split(key, episodes)``) and the same episodes as on one device;
    ``episodes`` must be a multiple of the mesh size.
    """
    axis = mesh.axis_names[0]
    host = jax.tree.map(np.asarray, params)  # constants, not arrays committed to one device

    def share(pp: Any, keys: jax.Array) -> jax.Array:
        act = functools.partial(apply, pp)
        here = jax.tree.map(jnp.asarray, host)
        return jax.vmap(lambda k: survived(episode(act, here, k, steps)))(keys)

    # MJX's internal conds mix per-shard and replicated values; skip the vma type check.
    spread = jax.shard_map(
        share, mesh=mesh, in_specs=(P(), P(axis)), out_specs=P(axis), check_vma=False
    )

    def score(pp: Any, key: jax.Array) -> jax.Array:
        return spread(pp, jax.random.split(key, episodes))

    return score


def eval_key(seed: int) -> jax.Array:
    """Key of a run's greedy evaluation starts, apart from every training key."""
    return jax.random.key(seed + EVAL_SEED_OFFSET)


def success_rate(survived_steps: Any, steps: int) -> Any:
    """Fraction of episodes (last axis) that survived ``steps`` steps (``survived``).

    Host arrays give a numpy float64, traced ones a traced float32.
    """
    return (survived_steps >= steps).mean(axis=-1)


def greedy_summary(survived_steps: np.ndarray, steps: int) -> dict[str, Any]:
    """The ``greedy_*`` figures of training summaries from host ``survived`` (E,)."""
    return {
        "greedy_episodes": int(survived_steps.size),
        "greedy_success_rate": float(success_rate(survived_steps, steps)),
        "greedy_mean_length": float(np.mean(np.minimum(survived_steps, steps))),
    }


def typical_and_worst(length: np.ndarray) -> tuple[int, int]:
    """Indices of the median-length episode (the lower median) and the shortest one."""
    order = np.argsort(length, kind="stable")  # (E,) shortest first
    return int(order[(length.size - 1) // 2]), int(order[0])


def summarize(res: Rollout, control_dt: float) -> dict[str, Any]:
    """Episode statistics of a rollout (angles in degrees, displacement in cm, time in s)."""
    length = np.asarray(res.length)
    alive = np.asarray(survived(res))  # (E,)
    return {
        "episodes": int(length.size),
        "seconds": res.steps * control_dt,
        "median_survival_s": float(np.median(alive) * control_dt),
        "mean_length": float(np.mean(length)),
        "min_length": int(np.min(length)),
        "max_length": int(np.max(length)),
        "success_rate": float(success_rate(alive, res.steps)),
        # An evaluation episode is decided by its start key (no exploration): surviving
        # the first 500 steps of a longer one is surviving the paper's episode from it.
        "paper_episode_success_rate": (
            float(success_rate(alive, PAPER_EPISODE_STEPS))
            if res.steps >= PAPER_EPISODE_STEPS
            else None
        ),
        "mean_abs_angle_deg": float(np.rad2deg(np.mean(np.asarray(res.mean_abs_angle)))),
        "max_abs_angle_deg": float(np.rad2deg(np.max(np.asarray(res.max_abs_angle)))),
        "max_abs_x_cm": float(100.0 * np.max(np.asarray(res.max_abs_x))),
        "physics_faults": int(np.sum(np.asarray(res.physics_fault))),
    }
