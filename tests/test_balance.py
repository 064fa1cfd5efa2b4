"""Balance over long horizons: the voting tables, the capped criterion, presets, eval flags."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import EVAL_SHAPE

from mjxpend import cli, evalcli, traincli
from mjxpend.config import (
    PAPER_EPISODE_STEPS,
    PAPER_PRESET_BINS,
    ConfigError,
    TrainConfig,
    preset_config,
)
from mjxpend.evaluate import typical_and_worst
from mjxpend.lqr import lqr_action
from mjxpend.policy import RunArrays, fill_rare_cells, lqr_cell_table, read_policy, run_policy
from mjxpend.qlearning import cell_centres, discretize, greedy_policy, vote
from mjxpend.trainer import criterion_return


def test_criterion_counts_returns_up_to_500_steps() -> None:
    """An episode returns its rewards of the first 500 steps, however long it lasted."""
    length = jnp.array([10, 600, 500, 499, 12_000])
    terminated = jnp.array([True, False, True, False, True])
    got = np.asarray(criterion_return(length, terminated, PAPER_EPISODE_STEPS))
    # The terminating step pays 0; past 500 steps every counted step paid 1.
    np.testing.assert_array_equal(got, [9, 500, 499, 499, 500])


@pytest.mark.parametrize(
    "rows, expect",
    [
        ([[1.0, 2.0]], 1),  # one table: argmax
        ([[2.0, 1.0]], 0),
        ([[1.0, 1.0]], 0),  # an exact tie: action 0, as argmax
        ([[0.0, 1.0], [0.0, 1.0], [1.0, 0.0]], 1),  # majority
        ([[0.0, 0.1], [0.0, 0.1], [5.0, 0.0]], 1),  # the majority, not the largest value
        ([[0.0, 0.1], [0.0, 0.1], [5.0, 0.0], [5.0, 0.0]], 0),  # 2:2, summed advantage < 0
        ([[0.0, 3.0], [0.0, 3.0], [1.0, 0.0], [1.0, 0.0]], 1),  # 2:2, summed advantage > 0
    ],
)
def test_vote(rows: list[list[float]], expect: int) -> None:
    """The tables' majority greedy action; ties go to the summed advantage."""
    assert int(vote(jnp.asarray(rows))) == expect


def test_greedy_policy_votes_over_stacked_tables() -> None:
    """A (K * S, 2) array is K tables; the policy is their vote in the observation's cell."""
    bins, ranges = (1, 1, 2, 1), jnp.ones(4)
    n = 2  # cells: c < 0 and c >= 0
    one = jnp.zeros((n, 2)).at[:, 1].set(1.0)  # action 1 in both cells
    zero = jnp.zeros((n, 2)).at[:, 0].set(1.0)
    q = jnp.concatenate([one, zero, one])  # (3 * S, 2): 2 of 3 tables say 1
    assert int(greedy_policy(q, bins, ranges)(jnp.zeros(4))) == 1
    q = jnp.concatenate([zero, zero, one])
    assert int(greedy_policy(q, bins, ranges)(jnp.zeros(4))) == 0


def test_lqr_cell_table_acts_as_the_lqr_at_the_cell_centre() -> None:
    """Every observation gets the LQR-sign action of its cell's centre, from each of K tables."""
    config = TrainConfig(bins=(2, 3, 4, 4), obs_range=(0.04, 0.1, 0.02, 0.2), tables=3)
    gain = jnp.asarray([-3.0, -8.0, -40.0, -5.0])
    q = lqr_cell_table(config, gain)  # (K * S, 2)
    assert q.shape == (config.table_rows, 2)
    ranges = jnp.asarray(config.obs_range)
    policy = greedy_policy(jnp.asarray(q), config.bins, ranges)
    centres = cell_centres(config.bins, config.obs_range)  # (S, 4)
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.uniform(-1.5, 1.5, (200, 4)) * np.asarray(config.obs_range), jnp.float32)
    cell = jax.vmap(lambda o: discretize(o, config.bins, ranges))(obs)  # (200,)
    centre = jnp.asarray(centres, jnp.float32)[cell]  # (200, 4)
    expect = jax.vmap(lambda o: lqr_action(o, gain))(centre)  # (200,)
    np.testing.assert_array_equal(np.asarray(jax.vmap(policy)(obs)), np.asarray(expect))
    # Both actions occur: the table is the LQR's switching surface, not a constant.
    assert 0 < q[: config.n_states, 1].mean() < 1


FILL_BINS = (1, 1, 3, 4)  # 12 cells in a 3 x 4 grid of (c, w)


def _tables_voting(actions: np.ndarray, k: int = 2) -> np.ndarray:
    """(K * S, 2) K identical tables whose greedy action per cell is ``actions`` (S,)."""
    one = np.where(actions[:, None] == 1, [[0.0, 1.0]], [[1.0, 0.0]]).astype(np.float32)
    return np.tile(one + 50.0, (k, 1))


def _votes(q: np.ndarray, n_cells: int = int(np.prod(FILL_BINS))) -> np.ndarray:
    """(S,) each cell's vote over the tables stacked in ``q`` (K * S, 2)."""
    tables = jnp.asarray(q).reshape(-1, n_cells, 2)  # (K, S, 2)
    return np.asarray(jax.vmap(vote, in_axes=1)(tables))


def test_fill_rare_cells_takes_the_decided_neighbours_majority() -> None:
    """Rare cells take their decided neighbours' majority, ring by ring; the rest is kept."""
    learned = np.array([1, 1, 0, 0,
                        1, 0, 1, 0,
                        1, 1, 0, 0])  # fmt: skip
    visits = np.full((2 * 12, 2), 50.0)  # per table row and action: 200 a cell in all
    rare = [5, 6, 7]  # row 1, columns 1..3
    for cell in rare:
        visits[[cell, 12 + cell]] = 0.0
    q = _tables_voting(learned)
    out = fill_rare_cells(q, visits, FILL_BINS, min_visits=100)
    got = _votes(out)
    decided = [i for i in range(12) if i not in rare]
    np.testing.assert_array_equal(
        out.reshape(2, 12, 2)[:, decided], q.reshape(2, 12, 2)[:, decided]
    )
    # Cell 5: decided neighbours 1 (1), 9 (1), 4 (1): action 1. Cell 7: 3 (0), 11 (0): 0.
    # Cell 6 (2 -> 0, 10 -> 0, its rare neighbours not yet decided): 0.
    assert got[5] == 1 and got[6] == 0 and got[7] == 0
    # Every table agrees in a filled cell, and the row keeps the table's value scale.
    rows = out.reshape(2, 12, 2)[:, rare]  # (K, 3, 2)
    assert (np.argmax(rows, -1) == got[rare]).all()
    np.testing.assert_allclose(rows.mean(-1), 50.5, atol=1e-3)
    np.testing.assert_array_equal(fill_rare_cells(out, visits, FILL_BINS, 100), out)  # idempotent


def test_fill_rare_cells_grows_rings_and_keeps_a_table_without_rare_cells() -> None:
    """A rare cell two cells from any decided one is filled through the ring between."""
    learned = np.zeros(12, int)
    learned[[0, 1, 4]] = 1  # the decided corner votes forward
    visits = np.zeros((12, 2))
    visits[[0, 1, 4], :] = 500.0  # one table; only the corner cells are decided
    q = _tables_voting(learned, k=1)
    got = _votes(fill_rare_cells(q, visits, FILL_BINS, min_visits=100))
    np.testing.assert_array_equal(got, np.ones(12, int))  # the whole grid follows the corner
    busy = np.full((12, 2), 500.0)
    np.testing.assert_array_equal(fill_rare_cells(q, busy, FILL_BINS, 100), q)
    config = TrainConfig(bins=FILL_BINS, tables=1, mirror=False)
    np.testing.assert_array_equal(read_policy(config, q, visits), q)  # --fill-visits 0: off


def test_the_run_reads_its_tables_with_its_fill(tiny_trainer: SimpleNamespace) -> None:
    """``run_policy`` of a state: the gathered table, filled from its visits when asked."""
    config = dataclasses.replace(tiny_trainer.config, mirror=False)  # the fill alone
    k, n = config.tables, config.n_states
    q = np.zeros((k * n, 2), np.float32)
    q[:, 1] = 1.0  # forward in every cell of every table ...
    q[::n] = [1.0, 0.0]  # ... but backward in cell 0, which training barely visited
    visits = np.full((k * n, 2), 100, np.int32)
    visits[::n] = 0
    ts = tiny_trainer.init(jax.random.key(0))
    ts = ts.replace(q=jnp.asarray(q), visits=jnp.asarray(visits, ts.visits.dtype))
    plain = run_policy(config, RunArrays.of(ts), "last").params
    np.testing.assert_array_equal(plain, q)  # --fill-visits 0: the table as trained
    filled_config = dataclasses.replace(config, fill_visits=10)
    filled = run_policy(filled_config, RunArrays.of(ts), "last").params
    assert _votes(plain, n)[0] == 0 and _votes(filled, n)[0] == 1
    np.testing.assert_array_equal(_votes(filled, n)[1:], _votes(plain, n)[1:])


def test_each_env_learns_into_its_own_table(tiny_trainer: SimpleNamespace) -> None:
    """With K tables, env e updates only table e // (B / K): K disjoint row blocks."""
    config = tiny_trainer.config
    k, n = config.tables, config.n_states
    ts = tiny_trainer.init(jax.random.key(0))
    assert ts.q.shape == (k * n, 2) and k > 1
    ts, _ = tiny_trainer.chunk(ts, tiny_trainer.hyper)
    visits = np.asarray(ts.visits).reshape(k, n, 2).sum(axis=(1, 2))  # (K,)
    # The n-step window is full from iteration n_step - 1 on; from then every env's
    # oldest transition updates its own table once per step.
    updates = (config.chunk_iters - config.n_step + 1) * (config.num_envs // k)
    assert int(ts.physics_faults) == 0
    assert visits.tolist() == [updates] * k


def test_paper_preset_fields() -> None:
    """--preset paper: Table 2's minimums, eq. 5, 500-step episodes, one table, stop."""
    paper = preset_config("paper")
    assert (paper.eps_min, paper.alpha_min) == (None, None)
    assert (paper.n_step, paper.tables, paper.env.max_steps) == (1, 1, PAPER_EPISODE_STEPS)
    assert paper.stop_when_solved and not paper.count_alpha
    assert paper.select_every == 0 < TrainConfig().select_every  # its last table, as in the paper
    # The layout its README numbers were measured with, not the default's finer x bins.
    assert paper.bins == PAPER_PRESET_BINS != TrainConfig().bins
    parser = cli.build_parser("train.py", "test")
    config = cli.config_from_args(parser.parse_args(["--preset", "paper", "--robot", "model1"]))
    assert (config.eps_final, config.alpha_final) == (0.1, 0.1)  # the paper's model1 values
    # A flag beside the preset overrides it; the default preset is TrainConfig().
    config = cli.config_from_args(parser.parse_args(["--preset", "paper", "--n-step", "3"]))
    assert config.n_step == 3 and config.env.max_steps == PAPER_EPISODE_STEPS
    assert cli.config_from_args(parser.parse_args([])) == TrainConfig()
    with pytest.raises(ConfigError, match="unknown preset"):
        preset_config("fast")


def test_randomized_preset_fields() -> None:
    """--preset randomized: --randomize with the model-error recipe; flags still override."""
    robust = preset_config("randomized")
    default = TrainConfig()
    assert robust.env.randomize and not default.env.randomize
    assert robust.alpha_min == 0.001 > default.alpha_min
    assert (robust.total_steps, robust.gamma, robust.fill_visits) == (8_000_000, 0.995, 1000)
    assert robust.select_every == 0  # the recipe as measured, without selection
    # Everything else is the default's: the same layout, tables and episodes.
    assert (robust.bins, robust.tables, robust.env.max_steps) == (
        default.bins,
        default.tables,
        default.env.max_steps,
    )
    parser = cli.build_parser("train.py", "test")
    args = ["--preset", "randomized", "--robot", "model1", "--alpha-min", "0.002"]
    config = cli.config_from_args(parser.parse_args(args))
    assert config.robot == "model1" and config.env.randomize and config.alpha_min == 0.002


def test_one_env_preset_fields() -> None:
    """--preset one-env: one env and one table, coarse bins, decays to ε 0.001, acting
    mirror-averaged, stop when solved; flags still override."""
    one = preset_config("one-env")
    default = TrainConfig()
    assert (one.num_envs, one.tables, one.bins) == (1, 1, (4, 4, 8, 8))
    assert one.n_states < default.n_states  # coarser than the default's layout
    assert (one.eps_min, one.eps_decay_steps, one.alpha_decay_steps) == (0.001, 100_000, 60_000)
    assert one.mirror_acting and not default.mirror_acting
    assert one.stop_when_solved and one.select_every == 0
    assert one.env == default.env  # the task itself is the default's
    parser = cli.build_parser("train.py", "test")
    args = ["--preset", "one-env", "--robot", "model1", "--num-envs", "2"]
    config = cli.config_from_args(parser.parse_args(args))
    assert (config.robot, config.num_envs, config.bins) == ("model1", 2, (4, 4, 8, 8))


def test_unknown_preset_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    """A preset that does not exist: one usage line, exit 2."""
    with pytest.raises(SystemExit) as exc:
        cli.build_parser("train.py", "test").parse_args(["--preset", "fast"])
    assert exc.value.code == 2
    assert "invalid choice: 'fast'" in capsys.readouterr().err


def test_tuple_flags_name_as_many_values_as_they_take() -> None:
    """--help shows LO,HI for a range flag and A,B,C,D for an (x, v, c, w) flag."""
    text = cli.build_parser("train.py", "test").format_usage()
    assert "[--rand-friction LO,HI]" in text and "[--rand-pole-mass LO,HI]" in text
    assert "[--rand-noise A,B,C,D]" in text and "[--bins A,B,C,D]" in text


def test_typical_and_worst() -> None:
    """The lower-median episode and the shortest one, by index."""
    assert typical_and_worst(np.array([50, 10, 30, 40])) == (2, 1)
    assert typical_and_worst(np.array([7])) == (0, 0)


def eval_main(args: list[str]) -> int:
    """Run eval in-process; return the exit code."""
    try:
        return evalcli.main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


def test_eval_horizon_and_starts(tmp_path: Path) -> None:
    """--seconds sets the horizon, --init-*-deg the starts; eval.json records them."""
    out = tmp_path / "e.json"
    args = ["--controller", "lqr", "--robot", "model1", *EVAL_SHAPE, "--no-plots"]
    flags = ["--init-angle-deg", "0.2", "--init-rate-deg", "0.5"]  # EVAL_SHAPE: --seconds 1
    assert eval_main([*args, *flags, "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["max_steps"] == 200 and result["seconds"] == pytest.approx(1.0)
    assert (result["init_angle_deg"], result["init_rate_deg"]) == (0.2, 0.5)
    assert result["env"]["max_steps"] == 200
    # The LQR holds such small starts: every episode lasts the horizon.
    assert result["success_rate"] == 1.0
    assert result["median_survival_s"] == pytest.approx(1.0)
    assert result["paper_episode_success_rate"] is None  # a 200-step horizon holds no 500


@pytest.mark.parametrize(
    "flags, expect",
    [
        (["--seconds", "0"], "--seconds must be in (0, 600]"),
        (["--seconds", "601"], "--seconds must be in (0, 600]"),
        (["--init-angle-deg", "-1"], "start ranges must be >= 0, got --init-angle-deg -1"),
        (["--init-rate-deg", "nan"], "--init-rate-deg must be finite"),
        (["--init-angle-deg", "4.1"], "below the 4.1 deg termination tilt"),
        (["--fill-visits", "2"], "--fill-visits reads the table of a training DIR"),
        (["--seconds", "600", "--episodes", "1000"], "use fewer episodes or --seconds"),
    ],
)
def test_eval_flag_errors(flags: list[str], expect: str, capsys: pytest.CaptureFixture) -> None:
    """Bad horizons and starts: one line, exit 2, before anything compiles."""
    args = ["--controller", "lqr", "--robot", "model1", "--no-plots", *flags]
    assert eval_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0]


def test_chunk_average_is_the_policy(tiny_trainer: SimpleNamespace) -> None:
    """Each chunk moves avg_q by 1/N towards q; a checkpoint's policy is that average."""
    config = dataclasses.replace(tiny_trainer.config, mirror=False)  # arrays as stored
    n = config.average_chunks
    ts0 = tiny_trainer.init(jax.random.key(0))
    ts1, _ = tiny_trainer.chunk(ts0, tiny_trainer.hyper)
    expect = np.asarray(ts0.avg_q) + (np.asarray(ts1.q) - np.asarray(ts0.avg_q)) / n
    np.testing.assert_allclose(np.asarray(ts1.avg_q), expect, rtol=1e-6)
    assert not np.array_equal(np.asarray(ts1.avg_q), np.asarray(ts1.q))
    flat = {"q": np.asarray(ts1.q), "avg_q": np.asarray(ts1.avg_q)}
    for which in ("selected", "average"):
        policy = run_policy(config, RunArrays.of(flat), which)
        np.testing.assert_array_equal(policy.params, flat["avg_q"])
        assert policy.description.startswith("average")
    np.testing.assert_array_equal(run_policy(config, RunArrays.of(flat), "last").params, flat["q"])
    off = dataclasses.replace(config, average_chunks=0)
    assert run_policy(off, RunArrays.of(flat), "selected").description == "last table"


@pytest.mark.parametrize("rate", [0.94, 0.95])
def test_summary_hint_below_the_balance_target_names_the_measured_remedy(rate, capsys) -> None:
    """Below the 0.95 balance target: another --seed, or the default's selection if off."""
    summary = dict(
        robot="model2", seed=4, solved=True, solved_at_episode=4732, episodes=6784,
        env_steps=4_006_400, wall_s=100.0, compile_s=4.0, train_s=70.0, sps=57_000.0,
        greedy_success_rate=0.97, greedy_episodes=100, balance_success_rate=rate,
        balance_seconds=60.0, balance_median_s=60.0,
    )  # fmt: skip
    traincli.print_summary(TrainConfig(select_every=0), summary)
    out = capsys.readouterr().out
    assert f"balance: {rate:.2f} of 100 fresh 60 s episodes" in out
    hinted = "try another --seed" in out
    assert hinted == (rate < traincli.BALANCE_TARGET), out
    assert (traincli.SELECT_REMEDY in out) == hinted, out
    # A run that already selected is pointed to another seed only.
    selecting = dict(summary, selection_score=0.9, selected_env_step=2_048_000)
    selecting.update(selection_score_last_table=0.85)
    traincli.print_summary(TrainConfig(), selecting)
    out = capsys.readouterr().out
    assert ("try another --seed" in out) == hinted and traincli.SELECT_REMEDY not in out, out
    assert "the last table's selection score 0.85" in out, out


def test_the_default_selects_on_a_minute_and_the_remedy_restores_it() -> None:
    """The default selects on 60 s episodes from 2M steps on; the hint's flags are exactly it."""
    default = TrainConfig()
    assert default.select_every > 0 and default.select_seconds == default.balance_seconds == 60
    assert 0 < default.select_start_steps < default.total_steps
    parser = cli.build_parser("train.py", "test")
    off = cli.config_from_args(parser.parse_args(["--select-every", "0"]))
    assert off.select_every == 0
    back = cli.config_from_args(
        parser.parse_args(["--select-every", "0", *traincli.SELECT_REMEDY.split()])
    )
    assert back == default
