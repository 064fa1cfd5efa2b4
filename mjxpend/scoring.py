"""The run's greedy scoring: the programs selection and the final test play, and the test.

A scoring program is ``(policy params, key) -> survived (E,)`` of the run's policy apply
(``policy.policy_apply``: a table's or a network's) on fresh episodes: one shape serves
selection and the final test (``final_batch``). It compiles on a worker thread beside the
training chunk (``CompiledAside``), with XLA:CPU's elemental emitters
(``SCORING_CPU_OPTIONS``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from mjxpend import env as envlib
from mjxpend.config import PAPER_EPISODE_STEPS
from mjxpend.evaluate import (
    Scorer,
    eval_key,
    greedy_summary,
    horizon_steps,
    scorer,
    scorer_sharded,
    success_rate,
)
from mjxpend.policy import Policy, policy_apply, policy_shapes
from mjxpend.ppoconfig import RunConfig

# XLA:CPU's elemental emitters for the run's greedy scoring (selection, final test): in
# a 20 x 60 s rollout they compiled ~2 s faster and ran ~10 % faster than the default
# fusion emitters (docs/learning.md, "Time: the 90 s target"). Training keeps the default
# code generation: under these options a sharded chunk rounds apart from one device's
# (docs/physics.md, "XLA flags"), and scoring learns nothing.
SCORING_CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def make_scorer(
    config: RunConfig,
    params: envlib.EnvParams,
    episodes: int,
    steps: int,
    mesh: Mesh | None = None,
) -> Scorer:
    """Jitted ``(policy params, key) -> survived (E,)`` of the run's greedy policy; compiles once.

    With a ``mesh`` whose size divides ``episodes`` the episodes are split over its
    devices. On the CPU it compiles with ``SCORING_CPU_OPTIONS``.
    """
    apply = policy_apply(config)
    options = SCORING_CPU_OPTIONS if jax.default_backend() == "cpu" else None
    if mesh is not None and episodes % mesh.devices.size == 0:
        fn = scorer_sharded(apply, params, episodes, steps, mesh)
    else:
        fn = scorer(apply, params, episodes, steps)
    return jax.jit(fn, compiler_options=options)


class CompiledAside:
    """A scoring program compiled on a worker thread; a call waits for the compile.

    The run starts it before it compiles the training chunk: XLA compiles one program
    mostly on one core, so on two cores the two compiles overlap (docs/learning.md, "The
    scoring program compiles beside the chunk"). A compile error is raised by the first
    call; a ``fn`` that is not jitted (no ``lower``) is called as it is.
    """

    def __init__(self, fn: Scorer, config: RunConfig) -> None:
        table = policy_shapes(config)  # (K * S, 2) tables, or a network's params
        self._compiled: Callable[[Any, jax.Array], jax.Array] = fn
        self._error: BaseException | None = None
        lower = getattr(fn, "lower", None)

        def compile_() -> None:
            try:
                self._compiled = lower(table, jax.random.key(0)).compile()
            except Exception as err:  # re-raised on the calling thread
                self._error = err

        self._thread: threading.Thread | None = None
        if lower is not None:
            # Not a daemon: a run stopped meanwhile exits once the compile returns (XLA
            # cannot be interrupted), never with a thread inside XLA at shutdown.
            self._thread = threading.Thread(target=compile_, name="compile-eval")
            self._thread.start()

    def __call__(self, q: Any, key: jax.Array) -> jax.Array:
        """Steps survived (E,) by the greedy policy ``q`` (a table (K * S, 2) or a network's
        params) from ``key``'s starts."""
        if self._thread is not None:
            self._thread.join()
        if self._error is not None:
            raise self._error
        return self._compiled(jax.tree.map(lambda a: np.asarray(a, np.float32), q), key)


def balance_steps(config: RunConfig, control_dt: float) -> int:
    """Steps of the final balance test (``--balance-seconds``); 0 skips it."""
    return horizon_steps(config.balance_seconds, control_dt) if config.balance_seconds else 0


def final_horizon(config: RunConfig, control_dt: float) -> int:
    """Steps of the final test's episodes: the longer of the paper's and the balance test's."""
    return max(PAPER_EPISODE_STEPS, balance_steps(config, control_dt))


def selection_steps(config: RunConfig, control_dt: float) -> int:
    """Steps of a selection episode: ``--select-seconds`` (at least one), or the paper's."""
    if config.select_seconds:
        return horizon_steps(config.select_seconds, control_dt)
    return PAPER_EPISODE_STEPS


def final_batch(config: RunConfig, control_dt: float, episodes: int) -> int:
    """Episodes per call of the final test: selection's own program where its shape fits.

    Selection (20 episodes of a minute by default) and the final test (100 of a minute)
    share one compiled program, called ``episodes // batch`` times: a compile of the
    greedy rollout costs more than the calls it would save.
    """
    fits = (
        config.select_every
        and selection_steps(config, control_dt) == final_horizon(config, control_dt)
        and episodes % config.select_episodes == 0
    )
    return config.select_episodes if fits else episodes


def final_evaluation(
    config: RunConfig, control_dt: float, policy: Policy, score: Scorer, calls: int
) -> dict[str, Any]:
    """The run's policy on fresh training starts (never selection's): ``calls`` batches.

    ``score`` is one program of ``final_horizon`` steps (``make_scorer``); it serves the
    paper's episode and the balance test: a greedy episode has no randomness after its
    start, so surviving the first 500 steps of a longer one is surviving a 500-step
    episode. Batch ``i`` starts from ``fold_in(eval_key(seed), i)``.
    """
    balance = balance_steps(config, control_dt)
    key = eval_key(config.seed)
    alive = np.concatenate(
        [np.asarray(score(policy.params, jax.random.fold_in(key, i))) for i in range(calls)]
    )  # (calls * E,) steps survived
    out = greedy_summary(alive, PAPER_EPISODE_STEPS)
    if balance:
        out.update(
            balance_seconds=config.balance_seconds,
            balance_success_rate=float(success_rate(alive, balance)),
            balance_median_s=float(np.median(np.minimum(alive, balance)) * control_dt),
        )
    return out
