"""Learning probe: does Q-learning keep a good table policy when it starts from one?

Builds the "LQR-majority" table for the configured bins — every cell takes the action
the LQR-sign controller chooses most often there — by DAgger-style rounds: collect
states with 10 % random actions, first under LQR, then under the current table,
label them with LQR's action, re-take the majority. Then sets Q = q_start + gap on the
table's action and trains from it with ``train.py``'s flags, evaluating the greedy
table every few chunks (``common.probe``). Prints the table's greedy success and
the learning curve; ``docs/learning.md`` reports one run of

python experiments/lqr_table_probe.py --robot model2 --alpha-min 0.02 --eps-decay-steps 1 \\
    --alpha-decay-steps 1 --total-steps 2000000 --no-stop-when-solved --n-step 1
"""

from __future__ import annotations

import sys

import common  # also applies the project's XLA flags before JAX starts
import jax
import jax.numpy as jnp
import numpy as np

from mjxpend import env as envlib
from mjxpend.cli import build_parser, config_from_args, fail
from mjxpend.config import ConfigError, TrainConfig, validate
from mjxpend.evaluate import rollout, success_rate, survived
from mjxpend.lqr import lqr_action, lqr_gain
from mjxpend.qlearning import discretize
from mjxpend.robot import load_model, read_geometry

COLLECT_ENVS = 256
COLLECT_EPS = 0.1


def lqr_majority_table(config: TrainConfig, rounds: int) -> tuple[np.ndarray, np.ndarray, list]:
    """(table (S,) int32, label counts (S,), greedy success after each round)."""
    params = envlib.make_params(config.env)
    gain = lqr_gain(read_geometry(load_model(config.robot)).pole_length, float(params.control_dt))
    bins, ranges = tuple(config.bins), jnp.asarray(config.obs_range)
    cells = jax.vmap(lambda o: discretize(o, bins, ranges))

    @jax.jit
    def collect(key: jax.Array, table: jax.Array, use_table: jax.Array) -> tuple:
        k_reset, k_run = jax.random.split(key)
        keys = jax.random.split(k_reset, COLLECT_ENVS)
        start = jax.vmap(envlib.reset, in_axes=(0, None))(keys, params)

        def one(carry: tuple, key: jax.Array) -> tuple:
            state, alive = carry
            k_act, k_explore = jax.random.split(key)
            label = jax.vmap(lambda o: lqr_action(o, gain))(state.obs)  # (E,)
            s = cells(state.obs)  # (E,)
            act = jnp.where(use_table, table[s], label)
            explore = jax.random.uniform(k_explore, (COLLECT_ENVS,)) < COLLECT_EPS
            act = jnp.where(explore, jax.random.randint(k_act, (COLLECT_ENVS,), 0, 2), act)
            nxt = jax.vmap(envlib.physics_step, in_axes=(0, 0, None))(
                state, act.astype(jnp.int32), params
            )
            still = alive & ~nxt.terminated & ~nxt.truncated
            return (nxt, still), (s, label, alive)

        alive0 = jnp.ones((COLLECT_ENVS,), bool)
        steps = jax.random.split(k_run, params.max_steps)
        return jax.lax.scan(one, (start, alive0), steps)[1]

    @jax.jit
    def success(table: jax.Array, key: jax.Array) -> jax.Array:
        def policy(obs: jax.Array) -> jax.Array:
            return table[discretize(obs, bins, ranges)]

        return success_rate(survived(rollout(policy, params, key, 100)), params.max_steps)

    n = config.n_states
    ones, total = np.zeros(n), np.zeros(n)
    table = jnp.zeros((n,), jnp.int32)
    history = []
    for r in range(rounds):
        s, label, alive = (np.asarray(a) for a in collect(jax.random.key(r), table, r > 0))
        ones += np.bincount(s[alive], weights=label[alive], minlength=n)
        total += np.bincount(s[alive], minlength=n)
        table = jnp.asarray((ones > total / 2).astype(np.int32))
        history.append(float(success(table, jax.random.key(10_000 + r))))
        print(
            f"round {r}: table greedy success {history[-1]:.2f}, cells labelled "
            f"{np.mean(total > 0):.2f}",
            flush=True,
        )
    return np.asarray(table), total, history


def main(argv: list[str] | None = None) -> int:
    """Build the LQR-majority table, then Q-learn from it and print the greedy curve."""
    parser = build_parser("lqr_table_probe.py", __doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=4, help="DAgger rounds")
    parser.add_argument("--gap", type=float, default=0.5, help="initial Q advantage of the table")
    parser.add_argument(
        "--q-init",
        type=float,
        default=None,
        help="initial Q of the non-table action (default: train.py's 1/(1-gamma))",
    )
    parser.add_argument("--eval-every", type=int, default=4, help="chunks between evaluations")
    ns = parser.parse_args(argv)
    rounds, gap, every, q_init = (
        ns.__dict__.pop(k) for k in ("rounds", "gap", "eval_every", "q_init")
    )
    if rounds <= 0 or every <= 0:
        fail("--rounds and --eval-every must be positive")
    try:
        config = validate(config_from_args(ns))
    except ConfigError as err:
        fail(str(err))
    table, _, _ = lqr_majority_table(config, rounds)
    base = config.q_start if q_init is None else q_init
    q0 = base + gap * jax.nn.one_hot(jnp.asarray(table), 2)  # (S, 2)
    q0 = jnp.tile(q0, (config.tables, 1))  # (K * S, 2): every table starts from it
    records = common.probe(config, every, 100, q0=q0)
    rates = [r["greedy_success_rate"] for r in records]
    print(f"after Q-learning: final greedy {rates[-1]:.2f}, best {max(rates):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
