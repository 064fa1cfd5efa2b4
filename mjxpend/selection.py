"""Best-table selection (``--select-every``): score the run's policy, keep the best one.

The averaged table can hold a minute at 2M transitions and lose it by 3M
(docs/learning.md, "Selection by default"), so every ``--select-every`` chunks from
``--select-start-steps`` on, and after the last chunk, the policy table plays fresh
episodes, and the best-scoring one (ties: the newer) is kept in the ``TrainState``.
Training never reads it: ``--resume`` still reproduces the Q-tables bit for bit.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from mjxpend.evaluate import Scorer, success_rate
from mjxpend.learners import learner_of
from mjxpend.policy import run_policy
from mjxpend.ppoconfig import RunConfig

# Selection evaluations draw their own starts: the final evaluation stays independent.
SELECT_SEED_OFFSET = 20_011


def selection_due(config: RunConfig, chunk: int, env_steps: int, last: bool) -> bool:
    """Whether selection scores the table after ``chunk`` (the run's last: always).

    Otherwise every ``--select-every`` chunks, from ``--select-start-steps`` env steps on.
    """
    if not config.select_every:
        return False
    periodic = (chunk + 1) % config.select_every == 0
    return last or (periodic and env_steps >= config.select_start_steps)


def select_best(
    config: RunConfig, ts: Any, score: Scorer, chunk: int, steps: int
) -> tuple[Any, float]:
    """Score the run's candidate on fresh starts; keep it if it ties or wins.

    The candidate is the policy before selection (``run_policy``'s ``average``: the
    chunk average, else the last table), read as the run reads tables. Ties go to the
    newer table (more training behind the same score). The starts depend on (seed,
    chunk) only, so a run resumed after Ctrl-C scores the same tables on the same starts
    as an uninterrupted one. A network run's candidate is its current actor, kept in the
    state's ``best_actor`` (``learners.Learner.best_field``).
    """
    key = jax.random.fold_in(jax.random.key(config.seed + SELECT_SEED_OFFSET), chunk)
    # On the host, a copy: a table sharded over devices (cores.py) evaluates on one like
    # any other, and best_q must not share a buffer the chunk donates.
    table = run_policy(config, ts, "average").params  # (K * S, 2), or a network's params
    value = float(success_rate(np.asarray(score(table, key)), steps))
    # Compared as stored (float32): 0.97 in float64 is below float32(0.97), a lost tie.
    if np.float32(value) >= np.asarray(ts.best_score, np.float32):
        field = learner_of(config).best_field
        kept = jax.tree.map(lambda a, b: jax.device_put(a, b.sharding), table, getattr(ts, field))
        ts = ts.replace(
            **{field: kept},
            best_score=jax.device_put(np.float32(value), ts.best_score.sharding),
            best_env_step=jax.device_put(np.int32(int(ts.env_steps)), ts.best_env_step.sharding),
        )
    return ts, value
