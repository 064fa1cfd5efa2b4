"""Trainer contracts: learning smoke test, exact resume, CLI, bad input."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MJX_TIMEOUT_S, fake_rollout, run_script, tiny_config, tiny_flags

from mjxpend import checkpoint, evaluate, scoring, traincli
from mjxpend import run as run_module
from mjxpend.config import PAPER_EPISODE_STEPS, ConfigError, TrainConfig
from mjxpend.env import make_params
from mjxpend.evaluate import rollout
from mjxpend.policy import read_policy
from mjxpend.qlearning import greedy_policy
from mjxpend.run import run
from mjxpend.selection import select_best
from mjxpend.stored import RETIRED_AT, config_from_dict, config_to_dict
from mjxpend.trainer import TrainState, hyper_from_config, make_train

pytestmark = pytest.mark.timeout(MJX_TIMEOUT_S)


def _q(ckpt_dir) -> np.ndarray:
    _, flat, _, _ = checkpoint.load(ckpt_dir)
    return flat["q"]


@pytest.mark.slow  # learning: 60 chunks of 16 envs, a second shape, 32-episode rollouts
def test_learning_smoke(tmp_path) -> None:
    """A tiny batch learns: the greedy policy outlives the random one clearly."""
    # One table and the paper's eps/alpha floors: 24k transitions are too few for the
    # default's four tables and small alpha to show anything.
    config = tiny_config(
        tmp_path, num_envs=16, total_steps=16 * 25 * 60, tables=1, eps_min=None, alpha_min=None
    )
    trainer = make_train(config)
    ts = jax.jit(trainer.init)(jax.random.key(0))
    chunk = jax.jit(trainer.chunk)
    hyper = hyper_from_config(config)
    for _ in range(config.num_chunks):
        ts, _ = chunk(ts, hyper)
    ranges = jnp.asarray(config.obs_range)
    key = jax.random.key(99)
    steps = PAPER_EPISODE_STEPS  # the paper's episode, not the 60 s training one
    learned = rollout(greedy_policy(ts.q, config.bins, ranges), trainer.params, key, 32, steps)
    coin = rollout(lambda o: (o[3] > 1e9).astype(jnp.int32), trainer.params, key, 32, steps)
    learned_len = float(np.mean(np.asarray(learned.length)))
    random_like = float(np.mean(np.asarray(coin.length)))
    assert np.all(np.isfinite(np.asarray(ts.q)))
    assert int(ts.episodes) > 100
    assert learned_len > 1.5 * random_like, (learned_len, random_like)


def test_resume_is_exact(tmp_path, tiny_run) -> None:
    """N steps, then --resume to 2N, equals 2N in one go (bit for bit)."""
    n = 8 * 25 * 2
    one = run(tiny_config(tmp_path / "a", total_steps=n), progress=False, final_eval=0)
    assert one["env_steps"] == n
    two = run(
        tiny_config(tmp_path / "a", total_steps=2 * n, resume=True), progress=False, final_eval=0
    )
    ref = tiny_run.summary  # tiny_config's 2N steps in one go (conftest)
    assert two["env_steps"] == ref["env_steps"] == 2 * n
    np.testing.assert_array_equal(_q(tmp_path / "a"), _q(tiny_run.dir))
    assert two["episodes"] == ref["episodes"]


@pytest.mark.slow  # end to end: a train.py process compiling training, selection, balance test
def test_cli_smoke_writes_outputs(tmp_path) -> None:
    """train.py with a tiny budget exits 0 and writes checkpoints, metrics, summary."""
    out = tmp_path / "ck"
    proc = run_script(["train.py", *tiny_flags(out), "--select-every", "2"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    for key in ("robot", "seed", "solved", "solved_at_episode", "episodes", "env_steps",
                "wall_s", "compile_s", "sps", "greedy_success_rate", "selection_score",
                "selection_score_last_table", "balance_success_rate", "balance_seconds",
                "balance_median_s"):  # fmt: skip
        assert key in summary
    # Chunks 2 and 4 (the last) are scored; a tie goes to the newer table.
    assert summary["selected_env_step"] in (400, 800) and 0.0 <= summary["selection_score"] <= 1.0
    assert summary["env_steps"] == 800 and summary["robot"] == "model1"
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 4 and all("epsilon" in json.loads(x) for x in lines)
    assert json.loads((out / "config.json").read_text())["num_envs"] == 8
    # 800 transitions cannot train a table that balances: the run says so and points on.
    assert summary["balance_seconds"] == 0.5 and summary["balance_success_rate"] < 0.95
    assert "balance below 0.95" in proc.stdout


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--robot", "model9"], "unknown robot 'model9'; valid robots: model1, model2"),
        (["--num-envs", "0"], "--num-envs must be in 1..65536"),
        (["--num-envs", "100000000"], "--num-envs must be in 1..65536"),
        (["--total-steps", "-5"], "--total-steps must be positive"),
        (["--eps-min", "1.5"], "--eps-min must be in [0, 1]"),
        (["--alpha-min", "-0.1"], "--alpha-min must be in [0, 1]"),
        (["--gamma", "1.0"], "--gamma must be in [0, 1)"),
        (["--bins", "6,0,10,10"], "--bins must all be positive"),
        (["--bins", "1000,1000,1000,1000"], "GiB"),
        (["--bins", "a,b"], "comma-separated ints"),
        (["--fill-visits", "-1"], "--fill-visits must be >= 0"),
        (["--init-angle-deg", "4.1"], "--init-angle-deg must be below the 4.1 deg"),
        (["--delta-mm", "inf"], "--delta-mm must be finite"),
        (["--cut-steps", "10"], "unrecognized arguments"),  # a deleted lever
        (["--no-such-flag"], "unrecognized arguments"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, flags, message) -> None:
    """User mistakes print one line naming the problem and exit 2 (no traceback)."""
    with pytest.raises(SystemExit) as exc:
        traincli.main(["--ckpt-dir", str(tmp_path / "x"), *flags])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "x" / "checkpoints").exists()  # failed before any work


def test_ckpt_dir_that_is_a_file(tmp_path, capsys) -> None:
    """A --ckpt-dir that is a file is refused before compiling."""
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit) as exc:
        traincli.main(["--ckpt-dir", str(f)])
    assert exc.value.code == 2
    assert "is not a directory" in capsys.readouterr().err


def test_ckpt_dir_not_writable(tmp_path, capsys, monkeypatch) -> None:
    """An unwritable --ckpt-dir is refused before compiling."""
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    import os

    if os.access(d, os.W_OK):  # root ignores permissions: emulate the OS refusal instead
        from pathlib import Path

        real = Path.write_text

        def deny(self, *a, **k):
            if self.parent == d:
                raise PermissionError(13, "Permission denied")
            return real(self, *a, **k)

        monkeypatch.setattr(Path, "write_text", deny)
    with pytest.raises(SystemExit) as exc:
        traincli.main(["--ckpt-dir", str(d)])
    assert exc.value.code == 2
    assert "not writable" in capsys.readouterr().err


def test_resume_with_mismatched_config_names_fields(copy_run, capsys) -> None:
    """--resume with other shapes or hyperparameters says which fields differ."""
    flags = tiny_flags(copy_run(), total_steps=400)
    with pytest.raises(SystemExit) as exc:
        traincli.main([*flags, "--resume", "--gamma", "0.9", "--bins", "4,4,8,8"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "gamma" in err and "bins" in err and "differ" in err


def test_existing_checkpoints_are_not_overwritten(copy_run, capsys) -> None:
    """Without --resume a directory holding checkpoints is refused."""
    with pytest.raises(SystemExit) as exc:
        traincli.main(tiny_flags(copy_run(), total_steps=400))
    assert exc.value.code == 2 and "--resume" in capsys.readouterr().err


def test_config_json_round_trip_and_rejects_bad_fields(tmp_path) -> None:
    """Checkpoint configs are validated: unknown or ill-typed fields are rejected."""
    config = tiny_config(tmp_path)
    data = json.loads(json.dumps(config_to_dict(config)))
    assert config_from_dict(data) == config
    with pytest.raises(ConfigError, match="unknown config field"):
        config_from_dict({**data, "exec": "os.system('x')"})
    with pytest.raises(ConfigError, match="must be an int"):
        config_from_dict({**data, "num_envs": "8"})
    with pytest.raises(ConfigError, match="unknown robot"):
        config_from_dict({**data, "env": {**data["env"], "robot": "r2d2"}})


def test_nstep_window_fills_before_learning(tmp_path, tiny_trainer) -> None:
    """With n-step targets the oldest transition learns only once n steps are in the window."""
    config = tiny_trainer.config  # the shared shape: 8 envs, 25 iterations, 10-step targets
    n, iters, envs = config.n_step, config.chunk_iters, config.num_envs
    assert (n, iters, envs) == (10, 25, 8)
    ts = tiny_trainer.init(jax.random.key(0))
    assert ts.history is not None and ts.history.state.shape == (n, envs)
    ts, _ = tiny_trainer.chunk(ts, tiny_trainer.hyper)
    assert int(ts.iteration) == iters
    assert int(ts.physics_faults) == 0
    assert int(np.asarray(ts.visits).sum()) == (iters - n + 1) * envs  # iterations 10..25
    one = make_train(tiny_config(tmp_path, n_step=1))
    assert jax.eval_shape(one.init, jax.random.key(0)).history is None


def _bare_state(q: jax.Array, env_steps: int) -> TrainState:
    """A TrainState with only the fields selection reads; the rest are placeholders."""
    zero = jnp.zeros((), jnp.int32)
    return TrainState(
        q=q, visits=None, env_state=None, key=None, iteration=zero,
        env_steps=jnp.int32(env_steps), episodes=zero, recent=None, solved=None,
        solved_at_episode=zero, solved_at_step=zero, physics_faults=zero,
        avg_q=None, best_q=jnp.zeros_like(q), best_score=jnp.float32(-1.0),
        best_env_step=zero - 1,
    )  # fmt: skip


# A layout of 3 cells read as learned: selection scores the state's last table as it is.
BARE = TrainConfig(bins=(1, 1, 3, 1), tables=1, mirror=False, average_chunks=0, select_every=1)


def test_selection_keeps_the_best_table() -> None:
    """select_best keeps a table that ties or beats the best score, as its own copy."""
    scores = iter([0.5, 0.25, 0.5])
    seen_keys = []

    def fake_eval(q: jax.Array, key: jax.Array) -> jax.Array:
        seen_keys.append(np.asarray(jax.random.key_data(key)))
        return jnp.where(jnp.arange(4) < 4 * next(scores), 500, 10)  # (4,) lengths

    ts = _bare_state(jnp.full((3, 2), 1.0), env_steps=10)
    ts, score = select_best(BARE, ts, fake_eval, 0, 500)
    assert score == 0.5 and float(ts.best_score) == 0.5 and int(ts.best_env_step) == 10
    assert ts.best_q.unsafe_buffer_pointer() != ts.q.unsafe_buffer_pointer()
    ts = ts.replace(q=jnp.full((3, 2), 2.0), env_steps=jnp.int32(20))
    ts, score = select_best(BARE, ts, fake_eval, 1, 500)
    assert score == 0.25 and int(ts.best_env_step) == 10  # worse: the old table stays
    np.testing.assert_array_equal(ts.best_q, np.full((3, 2), 1.0))
    ts = ts.replace(q=jnp.full((3, 2), 3.0), env_steps=jnp.int32(30))
    ts, _ = select_best(BARE, ts, fake_eval, 2, 500)
    assert int(ts.best_env_step) == 30  # a tie goes to the newer table
    np.testing.assert_array_equal(ts.best_q, np.full((3, 2), 3.0))
    # Each evaluation draws its own starts.
    assert not np.array_equal(seen_keys[0], seen_keys[1])


def test_selection_tie_goes_to_the_newer_table_at_any_score() -> None:
    """A tie at a score float32 cannot hold exactly (0.97 of 100) still keeps the newer."""

    def fake_eval(q: jax.Array, key: jax.Array) -> jax.Array:
        return jnp.where(jnp.arange(100) < 97, 500, 10)  # (100,) lengths: 0.97

    ts = _bare_state(jnp.full((3, 2), 1.0), env_steps=10)
    ts, score = select_best(BARE, ts, fake_eval, 0, 500)
    ts = ts.replace(q=jnp.full((3, 2), 2.0), env_steps=jnp.int32(20))
    ts, again = select_best(BARE, ts, fake_eval, 1, 500)
    assert score == again == pytest.approx(0.97)
    assert int(ts.best_env_step) == 20
    np.testing.assert_array_equal(ts.best_q, np.full((3, 2), 2.0))


def _fake_episode(policy, params, key, steps, record=None, disturb=None) -> evaluate.Rollout:
    """An episode without MJX: it lasts ``steps`` if the policy moves forward at a random
    observation of ``key``, else half; so a table's score depends on the table."""
    act = policy(jax.random.normal(key, (4,)) * jnp.array([0.02, 0.1, 0.04, 0.3]))
    return fake_rollout(act, steps)


def test_run_selects_the_best_evaluated_table(tmp_path, monkeypatch) -> None:
    """With --select-every 1 the summary's selection is the best per-chunk score.

    The selection's episodes are faked (no MJX program to compile): what is checked is
    the run's choice, saving and reporting of tables; the greedy MJX evaluation itself
    is eval.py's rollout (tests/test_eval.py) and runs for real in ``-m slow``'s
    train.py runs with selection.
    """
    monkeypatch.setattr(evaluate, "episode", _fake_episode)
    config = tiny_config(tmp_path, select_every=1, select_episodes=16, total_steps=8 * 25 * 3)
    summary = run(config, progress=False, final_eval=0)
    records = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    scores = [r["selection_score"] for r in records]
    assert len(scores) == 3
    assert summary["selection_score"] == max(scores)
    assert summary["selection_score_last_table"] == scores[-1]
    best = max(i for i, s in enumerate(scores) if s == max(scores))
    assert summary["selected_env_step"] == records[best]["env_steps"]
    _, flat, _, _ = checkpoint.load(tmp_path)
    assert flat["best_q"].shape == flat["q"].shape
    if best == len(scores) - 1:
        # Selection scores the run's policy table: the chunk average (--average-chunks),
        # as the policy reads it (--mirror).
        read = read_policy(config, flat["avg_q"], flat["visits"])
        np.testing.assert_array_equal(flat["best_q"], read)


def test_selection_waits_for_its_start_and_plays_its_own_horizon(tmp_path, monkeypatch) -> None:
    """--select-start-steps skips earlier chunks (the last is always scored);
    --select-seconds sets the selection's horizon, and a selection shaped like the final
    test (100 episodes of its horizon) builds one program for both."""
    horizons: list[int] = []
    built: list[tuple[int, int]] = []

    def recording_episode(policy, params, key, steps, record=None, disturb=None):
        horizons.append(steps)  # traced once per program
        return _fake_episode(policy, params, key, steps, record, disturb)

    def counting_eval(config, params, episodes, steps, mesh=None):
        built.append((episodes, steps))
        return real_make(config, params, episodes, steps, mesh)

    real_make = run_module.make_scorer
    monkeypatch.setattr(evaluate, "episode", recording_episode)
    monkeypatch.setattr(run_module, "make_scorer", counting_eval)
    per_chunk = 8 * 25  # env steps per chunk of tiny_config
    config = tiny_config(
        tmp_path,
        select_every=2,
        select_episodes=100,
        select_seconds=2.5,  # 500 steps: the final test's horizon (the paper's episode here)
        select_start_steps=2 * per_chunk + 1,
        total_steps=5 * per_chunk,
    )
    summary = run(config)
    records = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    scored = [r["env_steps"] for r in records if "selection_score" in r]
    # Due at chunks 2 and 4 (every 2nd); chunk 2 is before the start; chunk 5 is the last.
    assert scored == [4 * per_chunk, 5 * per_chunk]
    steps = round(2.5 / float(make_params(config.env).control_dt))
    assert steps == PAPER_EPISODE_STEPS
    assert set(horizons) == {steps} and built == [(100, steps)]
    assert summary["greedy_episodes"] == 100 and "balance_success_rate" in summary


def test_the_final_test_calls_selections_program_in_batches(tmp_path, monkeypatch) -> None:
    """Selection of 20 minute-long episodes and the final test of 100 share one program:
    the final test is five calls of it, each from its own fresh starts."""
    built: list[tuple[int, int]] = []
    starts: list[np.ndarray] = []

    def counting_eval(config, params, episodes, steps, mesh=None):
        built.append((episodes, steps))
        inner = real_make(config, params, episodes, steps, mesh)

        def evaluate_(q, key):
            starts.append(np.asarray(jax.random.key_data(key)))
            return inner(q, key)

        return evaluate_

    real_make = run_module.make_scorer
    monkeypatch.setattr(evaluate, "episode", _fake_episode)
    monkeypatch.setattr(run_module, "make_scorer", counting_eval)
    config = tiny_config(
        tmp_path, select_every=1, select_episodes=20, select_seconds=2.5, total_steps=8 * 25
    )
    steps = round(2.5 / float(make_params(config.env).control_dt))  # the paper's episode
    assert scoring.final_horizon(config, float(make_params(config.env).control_dt)) == steps
    summary = run(config)
    assert built == [(20, steps)]
    assert summary["greedy_episodes"] == 100 and "balance_success_rate" in summary
    finals = starts[1:]  # the one selection (the last chunk), then the final test
    assert len(finals) == 5 and len({f.tobytes() for f in finals}) == 5
    # Too few final episodes for whole batches: the final test gets its own program.
    built.clear()
    run(tiny_config(tmp_path / "b", select_every=1, select_episodes=20, select_seconds=2.5,
                    total_steps=8 * 25), final_eval=30)  # fmt: skip
    assert built == [(20, steps), (30, steps)]


def test_q_starts_at_the_largest_return() -> None:
    """Every table entry starts at 1/(1-gamma), the return of never failing (optimistic)."""
    assert TrainConfig().q_start == pytest.approx(100.0)
    assert TrainConfig(gamma=0.995).q_start == pytest.approx(200.0)


def test_stored_configs_with_deleted_fields_load_where_they_trained_as_today() -> None:
    """A checkpoint's config may hold fields deleted since: at today's behaviour they are
    dropped; any other value is refused by name, pointing at the commit that had them."""
    stored = config_to_dict(TrainConfig())
    old = {**stored, "schedule": "exponential", "q_init": None, "keep_checkpoints": 7}
    old["env"] = {**stored["env"], "init_x_cm": 0.0, "cut_steps": 0.0, "settle_s": 1.5}
    assert config_from_dict(old) == TrainConfig()
    for field, value in (("td_operator", "advantage"), ("eps_spread", 0.5), ("q_init", 7.0)):
        with pytest.raises(ConfigError, match=f"{field} = .*{RETIRED_AT}"):
            config_from_dict({**stored, field: value})
    with pytest.raises(ConfigError, match=f"env.cut_steps = 500.0.*{RETIRED_AT}"):
        config_from_dict({**stored, "env": {**stored["env"], "cut_steps": 500.0}})


def test_an_evaluation_compiled_aside_plays_as_its_jit() -> None:
    """``scoring.CompiledAside``: the program compiled on a worker thread returns what the
    jitted function does; a function without ``lower`` is called as is; a compile
    error is raised by the call, on the caller's thread."""
    config = TrainConfig(bins=(3, 2, 4, 5), tables=2)

    def lengths(q: jax.Array, key: jax.Array) -> jax.Array:
        noise = jax.random.uniform(key, (3,))  # (E,) one per "episode"
        return jnp.sum(q) + noise

    q = np.arange(config.table_rows * 2, dtype=np.float32).reshape(-1, 2)  # (K * S, 2)
    key = jax.random.key(7)
    aside = scoring.CompiledAside(jax.jit(lengths), config)
    np.testing.assert_array_equal(aside(q, key), jax.jit(lengths)(q, key))
    plain = scoring.CompiledAside(lengths, config)
    np.testing.assert_array_equal(plain(q, key), lengths(q, key))
    broken = scoring.CompiledAside(jax.jit(lambda q, key: q @ jnp.ones(3)), config)
    with pytest.raises(TypeError):
        broken(q, key)
