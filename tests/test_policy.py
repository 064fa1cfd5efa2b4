"""One policy for one checkpoint: every path that plays a run's table plays the same array."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path
from types import ModuleType, SimpleNamespace

import jax
import numpy as np
import pytest
from helpers import EVAL_SHAPE, MJX_TIMEOUT_S, ROOT

from mjxpend import checkpoint, evalcli, evalrun, run, sweep
from mjxpend.policy import Policy, RunArrays, TableApply, run_policy
from mjxpend.selection import select_best
from mjxpend.trainer import TrainState

pytestmark = pytest.mark.timeout(MJX_TIMEOUT_S)


def _experiment(name: str) -> ModuleType:
    """An ``experiments/`` script as a module (they import their ``common`` by path)."""
    folder = str(ROOT / "experiments")
    if folder not in sys.path:
        sys.path.insert(0, folder)
    spec = importlib.util.spec_from_file_location(f"experiments_{name}", f"{folder}/{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _state(flat: dict[str, np.ndarray], tiny_trainer: SimpleNamespace) -> TrainState:
    """The checkpoint's arrays as the ``TrainState`` training would resume."""
    template = jax.eval_shape(tiny_trainer.trainer.init, jax.random.key(0))
    return checkpoint.unflatten_state(flat, template)


def _recorder(seen: list[np.ndarray], episodes: int = 4):
    """A scoring program that records the table it is asked to play and plays nothing."""

    def score(table: np.ndarray, key: jax.Array) -> np.ndarray:
        seen.append(np.array(table))
        return np.full(episodes, 500)  # (E,) steps survived

    return score


@pytest.mark.parametrize("fill_visits", [None, 3])
def test_every_path_plays_the_same_table_of_a_checkpoint(
    tiny_run: SimpleNamespace, tiny_trainer: SimpleNamespace, tmp_path: Path, fill_visits: int
) -> None:
    """Training's selection and final test, eval.py, a sweep, the experiments' probe and
    the robustness study take one checkpoint's policy from ``run_policy``: one array."""
    config, flat, _, _ = checkpoint.load(tiny_run.dir)
    if fill_visits is not None:  # a read-time choice, applied on every path alike
        config = dataclasses.replace(config, fill_visits=fill_visits)
    assert config.mirror and config.average_chunks and not config.select_every
    expected = run_policy(config, RunArrays.of(flat)).params
    ts = _state(flat, tiny_trainer)
    played: dict[str, np.ndarray] = {}

    seen: list[np.ndarray] = []
    select_best(dataclasses.replace(config, select_every=1), ts, _recorder(seen), 0, 500)
    played["selection"] = seen.pop()
    run._final_scores(config, 0.005, ts, _recorder(seen, 100), calls=1)
    played["final test"] = seen.pop()

    flags = [str(tiny_run.dir), *EVAL_SHAPE, "--out-dir", str(tmp_path / "e")]
    flags += [] if fill_visits is None else ["--fill-visits", str(fill_visits)]
    parser = evalcli.build_parser()
    target = evalrun.resolve(parser.parse_args(flags))
    assert isinstance(target.policy, Policy) and isinstance(target.policy.apply, TableApply)
    played["eval.py"] = target.policy.params

    batched = jax.tree.map(lambda a: a[None], ts)  # a sweep of one run
    played["sweep"] = sweep.policy_tables(config, batched)[0]
    played["experiments"] = _experiment("common").policy_tables(config, ts)["average"]
    robustness = _experiment("robustness")
    _, table, _, _ = robustness.load_table(tiny_run.dir, config.robot, fill_visits)
    played["robustness study"] = table

    for path, table in played.items():
        np.testing.assert_array_equal(table, expected, err_msg=path)
    last = run_policy(config, RunArrays.of(flat), "last").params
    assert not np.array_equal(expected, last)  # the average, not the last table
