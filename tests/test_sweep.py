"""Sweeps: a vmapped grid equals separate runs; memory and grammar are checked."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MJX_TIMEOUT_S, tiny_config

from mjxpend import sweep
from mjxpend.config import ConfigError, TrainConfig
from mjxpend.policy import mirror_average
from mjxpend.task import EnvConfig
from mjxpend.trainer import Hyper, TrainState, hyper_from_config

pytestmark = pytest.mark.timeout(MJX_TIMEOUT_S)
# TrainState fields a sweep's scoring never reads.
PLACEHOLDERS = (
    "env_state", "key", "iteration", "env_steps", "episodes", "recent", "solved",
    "solved_at_episode", "solved_at_step", "physics_faults", "best_q", "best_score",
    "best_env_step",
)  # fmt: skip


def test_vmapped_runs_equal_separate_runs(tiny_trainer) -> None:
    """Run i of the sweep's vmap(init), vmap(chunk) equals that run alone (2 chunks).

    The runs alone are the shared trainer's compiled init and chunk (conftest); the
    sweep's vmapped pair is the only new compile.
    """
    trainer = tiny_trainer.trainer
    seeds = jnp.array([0, 1])
    hyper = Hyper(
        eps_min=jnp.array([0.1, 0.01]),
        alpha_min=jnp.array([0.3, 0.1]),
        gamma=jnp.array([0.99, 0.9]),
    )
    keys = jax.vmap(jax.random.key)(seeds)
    batched = jax.jit(jax.vmap(trainer.init))(keys)  # as sweep._train_grid builds them
    chunk = jax.jit(jax.vmap(trainer.chunk))
    for _ in range(2):
        batched, _ = chunk(batched, hyper)
    for i in range(2):
        h = jax.tree.map(lambda x, i=i: x[i], hyper)
        alone = tiny_trainer.init(jax.random.key(int(seeds[i])))
        for _ in range(2):
            alone, _ = tiny_trainer.chunk(alone, h)
        np.testing.assert_allclose(np.asarray(batched.q[i]), np.asarray(alone.q), atol=1e-5)
        assert int(batched.episodes[i]) == int(alone.episodes)
        assert int(batched.env_steps[i]) == int(alone.env_steps) == 2 * 25 * 8
    assert not np.allclose(np.asarray(batched.q[0]), np.asarray(batched.q[1]))


@pytest.mark.slow  # end to end: a 4-run sweep and its 4 x 100-episode greedy evaluation
def test_run_sweep_writes_results(tmp_path) -> None:
    """run_sweep trains the grid and writes sweep.json with one object per run."""
    config = tiny_config(tmp_path, total_steps=8 * 25 * 2)
    results = sweep.run_sweep(config, sweep.parse_grid(["eps_min=0.1,0.01"]), seeds=2)
    saved = json.loads((tmp_path / "sweep.json").read_text())
    assert saved == results and len(saved) == 4
    for key in ("eps_min", "alpha_min", "seed", "solved", "solved_at_episode",
                "greedy_success_rate"):  # fmt: skip
        assert key in saved[0]
    assert {r["seed"] for r in saved} == {0, 1}
    assert "| 0.1 |" in (tmp_path / "sweep.md").read_text()


def test_sweep_scores_each_runs_policy_table(tmp_path) -> None:
    """A sweep scores what train.py's run would use: the chunk average, not the last q;
    the last q with --average-chunks 0; rare cells filled with --fill-visits."""
    config = tiny_config(tmp_path, mirror=False)  # tiny_config averages chunks
    assert config.average_chunks > 0
    last = np.zeros((2, config.table_rows, 2), np.float32)  # (R, K * S, 2) for 2 runs
    average = np.tile(np.float32([1.0, 2.0]), (2, config.table_rows, 1))  # action 1 everywhere
    visits = np.full(last.shape, 1000, np.int32)
    ts = TrainState(q=last, avg_q=average, visits=visits, **dict.fromkeys(PLACEHOLDERS))
    np.testing.assert_array_equal(sweep.policy_tables(config, ts), average)
    no_average = tiny_config(tmp_path, average_chunks=0, mirror=False)
    np.testing.assert_array_equal(sweep.policy_tables(no_average, ts), last)
    # Run 1, cell 0 in every table: action 0, never visited; its neighbours say action 1.
    rows = np.arange(config.tables) * config.n_states  # cell 0 of each table
    odd = average.copy()
    odd[1, rows] = (5.0, 0.0)
    rare = visits.copy()
    rare[1, rows] = 0
    fill = tiny_config(tmp_path, fill_visits=100, mirror=False)
    filled = sweep.policy_tables(fill, ts.replace(avg_q=odd, visits=rare))
    assert (filled[1, rows, 1] > filled[1, rows, 0]).all()  # re-voted to its neighbours'
    np.testing.assert_array_equal(filled[0], odd[0])  # run 0 has no rare cell
    np.testing.assert_array_equal(sweep.policy_tables(config, ts.replace(avg_q=odd)), odd)
    mirrored = sweep.policy_tables(tiny_config(tmp_path), ts.replace(avg_q=odd))  # the default
    expect = [mirror_average(t, config.n_states) for t in odd]
    np.testing.assert_array_equal(mirrored, expect)


def test_sweep_grammar_and_memory_refusal(tmp_path, monkeypatch) -> None:
    """Bad --sweep items and grids that would not fit are clear errors."""
    with pytest.raises(ConfigError, match="NAME=V1,V2"):
        sweep.parse_grid(["lr=0.1"])
    with pytest.raises(ConfigError, match="must be numbers"):
        sweep.parse_grid(["eps_min=a,b"])
    with pytest.raises(ConfigError, match=r"eps-min must be in \[0, 1\]"):
        sweep.expand(tiny_config(tmp_path), {"eps_min": [2.0]}, 1)
    monkeypatch.setattr(sweep, "MEMORY_LIMIT_BYTES", 1024)
    with pytest.raises(ConfigError, match="GiB of state"):
        sweep.run_sweep(tiny_config(tmp_path), {"eps_min": [0.1]}, seeds=2)


def test_hyper_from_config_resolves_paper_defaults(tmp_path) -> None:
    """Unset eps/alpha minimums ('paper') take the paper's per-robot values."""
    h = hyper_from_config(tiny_config(tmp_path, eps_min=None, alpha_min=None))
    assert float(h.eps_min) == pytest.approx(0.1) and float(h.alpha_min) == pytest.approx(0.1)
    # The defaults are the balance round's: set values, the same for both robots.
    default = TrainConfig()
    for robot in ("model1", "model2"):
        h = hyper_from_config(tiny_config(tmp_path, env=EnvConfig(robot=robot)))
        assert float(h.eps_min) == pytest.approx(default.eps_min)
        assert float(h.alpha_min) == pytest.approx(default.alpha_min)
