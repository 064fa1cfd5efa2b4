"""The learner interface: what the one driver (``run.py``) needs of a learner, per learner.

``train.py`` drives the tabular Q-learner (``trainer.py``) and PPO (``ppo.py``) through
the same code: ``programs.make_programs`` builds either's programs from its ``Learner``
(``make_train``, the traced hyperparameters, the state's partition specs), the loop's
callbacks read its chunk figures (``record``, ``bar``) and selection keeps the best policy
in its ``best_field``. What a run *plays* is the policy side, decided in one place too:
``policy.run_policy``, ``policy.policy_apply`` and ``policy.policy_shapes``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import PartitionSpec as P

from mjxpend import distributed, ppo, trainer
from mjxpend.ppoconfig import is_network


@dataclasses.dataclass(frozen=True)
class Learner:
    """One learner's pieces, as the driver, the programs and selection use them."""

    name: str  # the stored config's "algo"
    label: str  # how outputs name its policy ("table", "network")
    make_train: Callable[..., trainer.Trainer]  # (config, params, axis_name, num_shards)
    hyper: Callable[[Any], Any]  # config -> the chunk's traced hyperparameters
    specs: Callable[[Any, Any, int], Any]  # (state template, config, shards) -> its specs
    log_specs: Callable[[], Any]  # partition specs of a chunk's log
    record: Callable[[Any], dict[str, float]]  # a chunk's log -> its metrics.jsonl figures
    bar: tuple[tuple[str, str, str], ...]  # (bar name, record key, format) on the progress bar
    best_field: str  # the state field that holds the policy selection kept


def _table_record(log: trainer.StepLog) -> dict[str, float]:
    """The schedules' values at the chunk's last step."""
    last = lambda a: float(np.asarray(a)[-1])  # noqa: E731
    return {"epsilon": last(log.epsilon), "alpha": last(log.alpha)}


def _ppo_record(log: ppo.StepLog) -> dict[str, float]:
    """The update's mean figures."""
    names = ("entropy", "approx_kl", "clip_frac", "value_loss", "policy_loss")
    return {name: float(np.asarray(getattr(log, name))) for name in names}


def ppo_specs(template: ppo.TrainState, config: Any, shards: int) -> ppo.TrainState:
    """Partition specs: the env states split over the axis; networks, Adam, counters replicated."""
    spec = jax.tree.map(lambda _: P(), template)
    return spec.replace(env_state=jax.tree.map(lambda _: P(distributed.AXIS), template.env_state))


def ppo_log_specs() -> ppo.StepLog:
    """Partition specs of a PPO chunk's log: per-step arrays have envs on the second axis."""
    per_env, one = P(None, distributed.AXIS), P()
    return ppo.StepLog(per_env, per_env, per_env, one, one, one, one, one)


TABULAR = Learner(
    name="qlearning",
    label="table",
    make_train=trainer.make_train,
    hyper=trainer.hyper_from_config,
    specs=distributed.specs,
    log_specs=distributed.log_specs,
    record=_table_record,
    bar=(("eps", "epsilon", ".3f"), ("alpha", "alpha", ".3f")),
    best_field="best_q",
)
PPO = Learner(
    name="ppo",
    label="network",
    make_train=ppo.make_train,
    hyper=ppo.hyper_from_config,
    specs=ppo_specs,
    log_specs=ppo_log_specs,
    record=_ppo_record,
    bar=(("ent", "entropy", ".3f"), ("kl", "approx_kl", ".4f")),
    best_field="best_actor",
)


def learner_of(config: Any) -> Learner:
    """The learner that trains ``config``: PPO for a ``PPOConfig``, else the table."""
    return PPO if is_network(config) else TABULAR
