"""Learning probe: greedy success of the Q-table every few chunks of training.

Takes every ``train.py`` flag (same generated parser) plus ``--eval-every`` and
``--eval-episodes``. Trains in memory (no checkpoints), and after every
``--eval-every`` chunks runs the greedy table on fresh episodes. Prints one line per
evaluation and, with ``--json``, writes all of them; the numbers in
``docs/learning.md`` ("What is still missing") come from it, e.g.

python benchmarks/greedy_probe.py --robot model2 --alpha-min 0.02 --total-steps 1500000 --n-step 1
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

import common  # noqa: F401  (project XLA flags before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from mjxpend.cli import build_parser, config_from_args, fail
from mjxpend.config import ConfigError, TrainConfig, config_to_dict, validate
from mjxpend.evaluate import rollout
from mjxpend.qlearning import discretize
from mjxpend.trainer import hyper_from_config, make_train

EVAL_SEED_OFFSET = 10_007


def probe(
    config: TrainConfig, eval_every: int, episodes: int, q0: jax.Array | None = None
) -> list[dict[str, Any]]:
    """Train ``config`` (from table ``q0`` if given) and return one record per evaluation."""
    trainer = make_train(config)
    hyper = hyper_from_config(config)
    bins, ranges = tuple(config.bins), jnp.asarray(config.obs_range)
    max_steps = trainer.params.max_steps

    def greedy_lengths(q: jax.Array, key: jax.Array) -> jax.Array:
        def policy(obs: jax.Array) -> jax.Array:
            return jnp.argmax(q[discretize(obs, bins, ranges)]).astype(jnp.int32)

        return rollout(policy, trainer.params, key, episodes).length  # (E,)

    evaluate = jax.jit(greedy_lengths)  # q is an argument: one compile for every call
    chunk = jax.jit(trainer.chunk, donate_argnums=0)
    ts = jax.jit(trainer.init)(jax.random.key(config.seed))
    if q0 is not None:
        ts = ts.replace(q=jnp.array(q0, dtype=ts.q.dtype))  # a fresh buffer: chunk donates
    records: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for i in range(1, config.num_chunks + 1):
        ts, log = chunk(ts, hyper)
        if i % eval_every and i != config.num_chunks:
            continue
        key = jax.random.key(config.seed + EVAL_SEED_OFFSET + i)
        length = np.asarray(evaluate(ts.q, key))
        rec = {
            "env_steps": int(ts.env_steps),
            "episodes": int(ts.episodes),
            "window_mean": float(np.mean(np.asarray(ts.recent))),
            "epsilon": float(log.epsilon[-1]),
            "alpha": float(log.alpha[-1]),
            "solved_at_episode": int(ts.solved_at_episode),
            "greedy_success_rate": float(np.mean(length >= max_steps)),
            "greedy_mean_length": float(np.mean(length)),
            "wall_s": time.perf_counter() - t0,
        }
        records.append(rec)
        print(
            f"steps {rec['env_steps']:>9,} episodes {rec['episodes']:>6} "
            f"window {rec['window_mean']:6.1f} greedy {rec['greedy_success_rate']:.2f} "
            f"(mean length {rec['greedy_mean_length']:.0f})",
            flush=True,
        )
    return records


def main(argv: list[str] | None = None) -> int:
    """Parse train.py flags plus the probe's own and print the greedy curve."""
    parser = build_parser("greedy_probe.py", __doc__.splitlines()[0])
    parser.add_argument("--eval-every", type=int, default=6, help="chunks between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--json", default=None, help="write the records here")
    ns = parser.parse_args(argv)
    every, episodes = ns.__dict__.pop("eval_every"), ns.__dict__.pop("eval_episodes")
    out = ns.__dict__.pop("json")
    if every <= 0 or episodes <= 0:
        fail("--eval-every and --eval-episodes must be positive")
    try:
        config = validate(config_from_args(ns))
    except ConfigError as err:
        fail(str(err))
    records = probe(config, every, episodes)
    rates = [r["greedy_success_rate"] for r in records]
    print(f"final greedy {rates[-1]:.2f}, best {max(rates):.2f}, mean {np.mean(rates):.2f}")
    if out:
        with open(out, "w") as fh:
            json.dump({"config": config_to_dict(config), "records": records}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
