"""What the learning experiments share: training in memory with greedy evaluations."""

from __future__ import annotations

import time
from typing import Any

# JAX reads its environment when imported: the project's XLA flags must come first.
import mjxpend  # noqa: F401

# isort: split
import jax
import jax.numpy as jnp
import numpy as np

from mjxpend.config import PAPER_EPISODE_STEPS, TrainConfig
from mjxpend.evaluate import eval_key, greedy_summary, scorer
from mjxpend.loop import Chunk, run_chunks
from mjxpend.policy import RunArrays, run_policy, table_apply
from mjxpend.trainer import hyper_from_config, make_train


def policy_tables(config: TrainConfig, ts: Any) -> dict[str, np.ndarray]:
    """The tables a probe scores: the run's policy before selection, and the last table."""
    arrays = RunArrays.of(ts)
    return {which: run_policy(config, arrays, which).params for which in ("average", "last")}


def probe(
    config: TrainConfig,
    eval_every: int,
    episodes: int,
    q0: jax.Array | None = None,
    steps: int | None = None,
) -> list[dict[str, Any]]:
    """Train ``config`` (from table ``q0`` if given) and return one record per evaluation.

    Every ``eval_every`` chunks, and after the last, the run's policy as ``train.py``
    reads it before selection (``run_policy``'s ``average``) and the last table, read
    the same way, play ``episodes`` fresh episodes of ``steps`` steps (default: the
    paper's episode) from the training starts; nothing is checkpointed and no table is
    selected.
    """
    trainer = make_train(config)
    max_steps = PAPER_EPISODE_STEPS if steps is None else steps
    # The table is an argument: one compile for every evaluation.
    score = jax.jit(scorer(table_apply(config), trainer.params, episodes, max_steps))
    ts = jax.jit(trainer.init)(jax.random.key(config.seed))
    if q0 is not None:
        ts = ts.replace(q=jnp.array(q0, dtype=ts.q.dtype))  # a fresh buffer: chunk donates
    records: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def evaluate(chunk: Chunk) -> None:
        done = chunk.index + 1
        if done % eval_every and not chunk.final:
            return
        ts, key = chunk.state, eval_key(config.seed + done)
        tables = policy_tables(config, ts)
        greedy, last = (
            greedy_summary(np.asarray(score(t, key)), max_steps) for t in tables.values()
        )
        rec = {
            "env_steps": int(ts.env_steps),
            "episodes": int(ts.episodes),
            "window_mean": float(np.mean(np.asarray(ts.recent))),
            "epsilon": float(chunk.log.epsilon[-1]),
            "alpha": float(chunk.log.alpha[-1]),
            "solved_at_episode": int(ts.solved_at_episode),
            "solved_at_step": int(ts.solved_at_step),
            "greedy_success_rate": greedy["greedy_success_rate"],
            "greedy_mean_length": greedy["greedy_mean_length"],
            "last_table_success_rate": last["greedy_success_rate"],
            "wall_s": time.perf_counter() - t0,
        }
        records.append(rec)
        print(
            f"steps {rec['env_steps']:>9,} episodes {rec['episodes']:>6} "
            f"window {rec['window_mean']:6.1f} greedy {rec['greedy_success_rate']:.2f} "
            f"(mean length {rec['greedy_mean_length']:.0f}; last table "
            f"{rec['last_table_success_rate']:.2f})",
            flush=True,
        )

    chunk = jax.jit(trainer.chunk, donate_argnums=0)
    run_chunks(chunk, ts, hyper_from_config(config), range(config.num_chunks), [evaluate])
    return records
