"""The CPU benchmark and the experiments run end to end; the native peer is fair."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import native_peer as peer
from mjxpend import controller, native
from mjxpend import env as envlib
from mjxpend.config import TrainConfig
from mjxpend.env import EnvConfig
from mjxpend.qlearning import discretize, nstep_targets, td_targets, td_update
from mjxpend.robot import load_model
from mjxpend.trainer import hyper_from_config, schedules

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "benchmarks"
EXPERIMENTS = ROOT / "experiments"
SMOKE_TIMEOUT_S = 600
# Unoptimised XLA compiles several times faster; the smoke run checks plumbing, not speed.
SMOKE_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def _positive(value: object) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def _run_bench(script: Path, *args: str) -> subprocess.CompletedProcess:
    """Run a script under ``timeout`` with the fast-compile XLA flags."""
    cmd = ["timeout", str(SMOKE_TIMEOUT_S), sys.executable, str(script), *args]
    flags = " ".join([os.environ.get("XLA_FLAGS", ""), SMOKE_XLA_FLAGS]).strip()
    proc = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        cwd=ROOT,
        # The checkout's package, not whichever one an editable install points at.
        env=os.environ | {"XLA_FLAGS": flags, "PYTHONPATH": str(ROOT)},
        timeout=SMOKE_TIMEOUT_S + 15,
        check=False,
    )
    assert proc.returncode == 0, f"{script.name} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    return proc


@pytest.mark.slow  # the benchmark smoke: sps.py end to end, worker processes included
@pytest.mark.timeout(SMOKE_TIMEOUT_S + 30)
def test_sps_smoke(tmp_path: Path) -> None:
    """sps.py on one tiny batch writes JSON, markdown and plot with positive figures."""
    out, md, png = tmp_path / "sps.json", tmp_path / "sps.md", tmp_path / "sps.png"
    _run_bench(
        BENCH / "sps.py",
        "--num-envs=4",  # 4 tables of 1 env: train.py's default shards them over the cores
        "--steps=2",
        "--repeats=1",
        "--native-steps=20",
        "--procs=2",
        # Time-to-first-step needs three more fresh compiles: too slow for this budget.
        "--no-first-step",
        f"--json={out}",
        f"--md={md}",
        f"--plot={png}",
    )
    result = json.loads(out.read_text())

    for key in ("cpu_model", "nproc", "jax", "mujoco", "mujoco_mjx", "xla_flags"):
        assert key in result["machine"], key
    assert result["machine"]["nproc"] > 0
    assert result["machine"]["jax_compilation_cache_enabled"] is False
    assert result["ratio_num_envs"] == 4
    assert _positive(result["ratio_train_vs_native_peer"])
    assert _positive(result["ratio_train_all_cores_vs_one"])
    assert result["train_one_core"][0]["devices"] == 1
    assert _positive(result["ratio_mjx_vs_rollout"])
    for engine in ("mjx_physics", "mjx_control", "train", "train_one_core", "rollout"):
        (row,) = result[engine]
        assert row["num_envs"] == 4
        assert _positive(row["physics_steps_per_s"]), engine
        assert _positive(row["control_steps_per_s"]), engine
        assert len(row["times_s"]) == 1
    for engine in ("mjx_physics", "mjx_control", "train"):
        assert _positive(result[engine][0]["compile_s"]), engine
    assert result["rollout"][0]["threads"] == 2
    (procs,) = result["mjx_physics_procs"]  # 4 envs over 2 pinned worker processes
    assert procs["processes"] == 2 and procs["num_envs"] == 4
    assert _positive(procs["physics_steps_per_s"]) and _positive(procs["window_s"])
    assert _positive(result["ratio_mjx_procs_vs_rollout"])
    assert _positive(result["native_peer"]["control_steps_per_s"])
    runs = result["native_peer"]["runs_control_steps_per_s"]
    assert len(runs) == 2 and result["native_peer"]["control_steps_per_s"] == max(runs)
    assert _positive(result["compile"]["train_compile_s"])
    batched = result["native_batched_peer"]
    assert batched["num_envs"] == 4 and _positive(batched["control_steps_per_s"])
    # Both backends, measured before and after the MJX figures; the fastest is the peer.
    assert sorted(r["physics"] for r in batched["runs"]) == ["data", "data", "rollout", "rollout"]
    assert batched["control_steps_per_s"] == max(r["control_steps_per_s"] for r in batched["runs"])
    assert result["native_batched_peer_control_steps_per_s"] == batched["control_steps_per_s"]
    assert _positive(result["ratio_train_vs_native_batched_peer"])
    # The headline ratios come from the paired rounds: one call of each engine in turn.
    paired = result["paired"]
    assert paired["num_envs"] == 4 and paired["rounds"] == 2  # 2 x --repeats
    assert paired["native_batched_peer_physics"] in ("data", "rollout")
    assert sorted(paired["times_s"]) == ["native_batched_peer", "train", "train_one_core"]
    assert all(len(t) == 2 and all(map(_positive, t)) for t in paired["times_s"].values())
    t = paired["times_s"]
    rounds = [p / x for p, x in zip(t["native_batched_peer"], t["train"], strict=True)]
    assert paired["rounds_train_vs_native_batched_peer"] == pytest.approx(rounds)
    assert paired["ratio_train_vs_native_batched_peer"] == pytest.approx(sum(rounds) / 2)
    for key in ("ratio_train_vs_native_batched_peer", "ratio_train_all_cores_vs_one"):
        assert result[key] == paired[key] and _positive(result[key + "_blocks"])
    assert "Paired rounds (2 rounds at 4 envs" in md.read_text()
    (ratio,) = result["ratios"]["per_num_envs"]
    assert all(_positive(ratio[k]) for k in ("train_vs_native_peer", "mjx_vs_rollout"))
    assert "ratio_train_vs_native_peer" in md.read_text()
    assert "ratio_train_vs_native_batched_peer" in md.read_text()
    assert "ratio_train_all_cores_vs_one" in md.read_text()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The reporting half re-renders the saved result, measuring nothing: the same markdown.
    md_again, png_again = tmp_path / "again.md", tmp_path / "again.png"
    _run_bench(BENCH / "sps_report.py", str(out), f"--md={md_again}", f"--plot={png_again}")
    assert md_again.read_text() == md.read_text()
    assert png_again.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_native_peer_matches_jax(params1: envlib.EnvParams) -> None:
    """The numpy ports the native peer uses (``mjxpend.native``) agree with the JAX originals."""
    env_config = EnvConfig(robot="model1")
    k = native.NativeConsts.from_model(load_model("model1"), env_config)
    np.testing.assert_allclose(k.init_qpos, params1.init_qpos, atol=1e-6)
    np.testing.assert_allclose(k.q_stand, params1.q_stand, atol=1e-6)
    np.testing.assert_allclose(k.control_dt, float(params1.control_dt), rtol=1e-6)
    assert k.x0 == pytest.approx(float(params1.x0), abs=1e-6)

    rng = np.random.default_rng(0)
    for _ in range(20):
        q_cmd = k.q_stand + rng.normal(0.0, 0.02, 12)
        b_cmd, action = float(rng.normal(0.0, 0.01)), int(rng.integers(2))
        q_np, b_np = native.command_np(q_cmd, b_cmd, action, k)
        q_jx, b_jx = controller.command(
            jnp.asarray(q_cmd, jnp.float32),
            jnp.float32(b_cmd),
            jnp.int32(action),
            params1.controller,
            params1.control_dt,
        )
        np.testing.assert_allclose(q_np, q_jx, atol=1e-5)
        assert b_np == pytest.approx(float(b_jx), abs=1e-6)

        qpos = k.init_qpos + rng.normal(0.0, 0.01, k.init_qpos.shape)
        qvel = rng.normal(0.0, 0.1, k.init_qvel.shape)
        data = SimpleNamespace(qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel))
        np.testing.assert_allclose(
            native.observe_np(qpos, qvel, k), envlib.observe(data, params1), atol=1e-5
        )

    config = TrainConfig(env=env_config)
    ranges = np.asarray(config.obs_range)
    obs = rng.uniform(-2.0, 2.0, (200, 4)).astype(np.float32) * ranges
    obs[0, 1] = np.nan
    for o in obs:
        expected = int(discretize(jnp.asarray(o), config.bins, jnp.asarray(ranges, jnp.float32)))
        assert peer.discretize_np(o.astype(np.float64), config.bins, ranges) == expected

    # The exponential decays of epsilon and alpha (trainer._decay), past their ends too.
    eps_fn, alpha_fn = schedules(config)
    hyper = hyper_from_config(config)
    learner = peer.NativePeer(config)
    eps_steps, alpha_steps = config.eps_decay_steps, config.alpha_decay_steps
    for t in (0, 1_000, eps_steps // 2, eps_steps - 1, eps_steps, alpha_steps, 10**7):
        learner.env_steps = t
        assert learner.epsilon() == pytest.approx(float(eps_fn(jnp.int32(t), hyper)), abs=1e-5)
        assert learner.alpha() == pytest.approx(float(alpha_fn(jnp.int32(t), hyper)), abs=1e-5)
    assert learner.epsilon() == pytest.approx(config.eps_final)  # decayed: the floor
    learner.env_steps = 0
    assert learner.epsilon() == learner.alpha() == pytest.approx(1.0)

    # One-step TD targets (the 1-env peer's), terminations and truncations mixed.
    q = rng.normal(50.0, 5.0, (6, 2))  # (S, A)
    reward = rng.integers(0, 2, 32).astype(np.float64)  # (B,)
    next_state = rng.integers(0, 6, 32)  # (B,)
    terminated = rng.random(32) < 0.3  # (B,)
    want = td_targets(
        jnp.asarray(q, jnp.float32),
        jnp.asarray(reward, jnp.float32),
        jnp.asarray(next_state),
        jnp.asarray(terminated),
        jnp.float32(0.9),
    )
    got = peer.td_targets_np(q, reward, next_state, terminated, 0.9)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert np.all(got[terminated] == reward[terminated])  # no bootstrap after a fall

    learner.run(300)
    assert learner.env_steps == 300
    assert learner.episodes > 0
    assert int(learner.visits.sum()) == 300 - learner.physics_faults


def test_batched_peer_steps_like_one_env_peer() -> None:
    """8 envs stepped by mujoco.rollout or a thread pool = 8 one-env peers, same actions."""
    # 12 steps per episode: the comparison crosses a truncation and its auto-reset.
    env_config = EnvConfig(robot="model1", max_steps=12)
    model = load_model("model1")
    k = native.NativeConsts.from_model(model, env_config)
    n, steps = 8, 30
    batched = {
        kind: native.NativeEnvs(model, k, n, np.random.default_rng(1), physics=kind, threads=2)
        for kind in native.PHYSICS
    }
    singles = [native.NativeEnvs(model, k, 1, np.random.default_rng(2)) for _ in range(n)]
    actions = np.random.default_rng(3).integers(0, 2, (steps, n))  # (T, B)
    for t in range(steps):
        if t % env_config.max_steps == 0:
            # The same fresh start everywhere (the rngs differ), then identical actions.
            qpos, qvel = singles[0].start_pose(n)
            for envs in batched.values():
                envs.reset(np.arange(n), (qpos, qvel))
            for i, one in enumerate(singles):
                one.reset(np.array([0]), (qpos[i : i + 1], qvel[i : i + 1]))
        out = {kind: envs.step(actions[t]) for kind, envs in batched.items()}
        ones = [one.step(actions[t, i : i + 1]) for i, one in enumerate(singles)]
        want_obs = np.concatenate([o.final_obs for o in ones])  # (B, 4)
        want_done = np.concatenate([o.truncated for o in ones])  # (B,)
        for kind, tr in out.items():
            # rollout recovers MuJoCo's warm start from the velocities: equal to ~1e-13.
            np.testing.assert_allclose(tr.final_obs, want_obs, rtol=0, atol=1e-9, err_msg=kind)
            np.testing.assert_array_equal(tr.truncated, want_done)
            np.testing.assert_array_equal(tr.terminated, np.zeros(n, bool))
            np.testing.assert_array_equal(tr.reward, np.ones(n))
        if want_done.all():
            assert (t + 1) % env_config.max_steps == 0
            for envs in batched.values():
                # Fresh auto-reset: t = 0, standing targets, a start inside the start range.
                np.testing.assert_array_equal(envs.t, np.zeros(n))
                np.testing.assert_array_equal(envs.q_cmd, np.tile(k.q_stand, (n, 1)))
                assert np.all(np.abs(envs.obs[:, 2]) <= k.init_angle + 1e-9)
                np.testing.assert_array_equal(out["rollout"].episode_length, np.full(n, 12))
    assert all(o.t[0] == steps % env_config.max_steps for o in singles)


def test_batched_peer_update_matches_jax() -> None:
    """The numpy batched TD update and n-step targets equal the JAX ones on hand-built data."""
    rng = np.random.default_rng(0)
    q0 = rng.normal(50.0, 5.0, (6, 2))  # (S, A)
    # Cell (1, 0) three times, (4, 1) twice, one masked transition on (2, 1).
    state = np.array([1, 1, 4, 1, 2, 4, 0])
    action = np.array([0, 0, 1, 0, 1, 1, 1])
    target = np.array([60.0, 40.0, 55.0, 52.0, 10.0, 45.0, 48.0])
    mask = np.array([True, True, True, True, False, True, True])
    # Prior visits under which the sample-average floor n / (visits + 1 + n) binds on
    # (1, 0) (3/4 > 1 - 0.7^3) and on (0, 1) (1/2 > 0.3), not on (4, 1) (2/10 < 1 - 0.7^2).
    visits = np.zeros((6, 2), np.int64)
    visits[4, 1] = 7
    moved = {}
    for vis in (None, visits):
        q_np = moved[vis is None] = q0.copy()
        cells, count = peer.td_update_np(q_np, state, action, target, 0.3, mask, vis)
        q_jx, count_jx = td_update(
            jnp.asarray(q0, jnp.float32),
            jnp.asarray(state),
            jnp.asarray(action),
            jnp.asarray(target, jnp.float32),
            jnp.float32(0.3),
            mask=jnp.asarray(mask),
            visits=None if vis is None else jnp.asarray(vis),
        )
        np.testing.assert_allclose(q_np, q_jx, rtol=1e-5, err_msg=f"visits {vis is not None}")
        full = np.zeros(q0.size, np.int64)
        full[cells] = count
        np.testing.assert_array_equal(full.reshape(q0.shape), count_jx)
    floor = moved[False] != moved[True]  # where the visit counts changed the step
    np.testing.assert_array_equal(floor.nonzero(), ([0, 1], [1, 0]))
    # By hand: (1, 0) moves by 1 - 0.7^3 of the mean delta of its three targets.
    q_np = q0.copy()
    peer.td_update_np(q_np, state, action, target, 0.3, mask)
    mean_delta = np.mean([60.0, 40.0, 52.0]) - q0[1, 0]
    assert q_np[1, 0] == pytest.approx(q0[1, 0] + (1 - 0.7**3) * mean_delta)
    assert q_np[2, 1] == q0[2, 1]  # masked: untouched

    # n-step targets of a 5-step window: terminations, truncations and full windows.
    n, b = 5, 64
    reward = rng.integers(0, 2, (n, b)).astype(np.float64)  # (n, B)
    terminated = rng.random((n, b)) < 0.15
    done = terminated | (rng.random((n, b)) < 0.1)
    next_state = rng.integers(0, 6, (n, b))
    got = peer.nstep_targets_np(q0, reward, terminated, done, next_state, 0.9)
    want = nstep_targets(
        jnp.asarray(q0, jnp.float32),
        jnp.asarray(reward, jnp.float32),
        jnp.asarray(terminated),
        jnp.asarray(done),
        jnp.asarray(next_state),
        jnp.float32(0.9),
    )
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_batched_trainer_learns_into_its_tables() -> None:
    """A 8-env, 2-table, 3-step NativeTrainer: every kept transition lands in its own table."""
    env_config = EnvConfig(robot="model1", max_steps=20)
    config = TrainConfig(env=env_config, num_envs=8, tables=2, n_step=3)
    trainer = peer.NativeTrainer(config, physics="rollout", threads=2)
    trainer.run(40)
    assert trainer.env_steps == 320 and trainer.iteration == 40
    assert trainer.episodes >= 8  # every env truncates at 20 steps, if not earlier
    assert trainer.physics_faults == 0
    # The 3-step window learns from iteration 2 on: 38 updates per env, envs 0-3 into
    # table 0 and envs 4-7 into table 1.
    s = config.n_states
    per_table = trainer.visits.reshape(2, s, 2).sum(axis=(1, 2))  # (tables,)
    np.testing.assert_array_equal(per_table, [38 * 4, 38 * 4])
    # Q starts at 1 / (1 - gamma), the return of never falling: a cell no transition
    # reached keeps it bit for bit, and no target (rewards <= 1) rises above it.
    np.testing.assert_array_equal(trainer.q[trainer.visits == 0], config.q_start)
    assert trainer.q.max() <= config.q_start * (1 + 1e-12)
    assert 0 < int((trainer.visits > 0).sum()) <= 2 * 38 * 4


@pytest.mark.slow  # the benchmark smoke: greedy_probe.py end to end on model2
@pytest.mark.timeout(SMOKE_TIMEOUT_S + 30)
def test_greedy_probe_smoke(tmp_path: Path) -> None:
    """greedy_probe.py trains a tiny run and records greedy success in [0, 1] per evaluation."""
    out = tmp_path / "probe.json"
    proc = _run_bench(
        EXPERIMENTS / "greedy_probe.py",
        "--robot=model2",
        "--num-envs=2",
        "--chunk-iters=5",
        "--total-steps=20",
        "--max-steps=10",
        "--tables=1",  # 2 envs: one table
        "--eval-seconds=0.05",  # 10 steps of 5 ms
        "--eval-every=1",
        "--eval-episodes=2",
        f"--json={out}",
    )
    records = json.loads(out.read_text())["records"]
    assert [r["env_steps"] for r in records] == [10, 20]  # 2 chunks of 5 steps x 2 envs
    for rec in records:
        assert 0.0 <= rec["greedy_success_rate"] <= 1.0
        assert 1 <= rec["greedy_mean_length"] <= 10
    assert "final greedy" in proc.stdout


@pytest.mark.slow  # the experiment smoke: failing_starts.py end to end on a tiny run
@pytest.mark.timeout(SMOKE_TIMEOUT_S + 30)
def test_failing_starts_smoke(tmp_path: Path, tiny_run) -> None:
    """failing_starts.py plays the run, the LQR and the LQR cells on the same starts."""
    out = tmp_path / "failing.json"
    proc = _run_bench(
        EXPERIMENTS / "failing_starts.py",
        str(tiny_run.dir),
        "--episodes=3",
        "--steps=20",
        f"--json={out}",
    )
    report = json.loads(out.read_text())
    results = report["results"]
    assert set(results) == {str(tiny_run.dir), "lqr_cells", "lqr"}
    assert results["lqr"]["success_rate"] == 1.0  # 0.1 s from a 1 deg start: the LQR holds
    for res in results.values():
        assert len(res["failed"]) == round(3 * (1.0 - res["success_rate"]))
        assert all(0 < r["steps"] < 20 and abs(r["c0_deg"]) <= 1.0 for r in res["failed"])
    assert "starts failed by more than one controller" in proc.stdout


@pytest.mark.parametrize("flags", [["--n-step", "3"], ["--randomize"], ["--tables=2"]])
def test_native_peer_refuses_train_flags(flags: list[str], capsys) -> None:
    """The peer trains train.py's defaults only: any other train.py flag is one line, exit 2."""
    with pytest.raises(SystemExit) as exc:
        peer.main(["--robot", "model1", *flags])
    assert exc.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""  # refused before training: no result printed
    (line,) = captured.err.strip().splitlines()
    assert "default configuration only" in line and " ".join(flags) in line


def test_native_peer_command_line_runs(tmp_path: Path, capsys) -> None:
    """The flags the peer takes train the default config: one chunk of 4 envs, JSON out."""
    out = tmp_path / "peer.json"
    args = ["--robot", "model1", "--num-envs", "4", "--total-steps", "8", "--threads", "1"]
    assert peer.main([*args, f"--json={out}"]) == 0
    result = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == result
    chunk = TrainConfig().chunk_iters  # 8 steps: one chunk, run to its end
    assert result["env_steps"] == result["budget_env_steps"] == 4 * chunk
    assert result["num_envs"] == 4 and result["physics"] == "rollout" and result["threads"] == 1
    assert not result["solved"] and result["solved_at_episode"] == -1
    assert result["physics_faults"] == 0 and _positive(result["sps"])


def test_levers_command_line() -> None:
    """experiments/levers.py finds the benchmarks' helpers from any directory."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [sys.executable, str(EXPERIMENTS / "levers.py"), "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT / "tests",
        env=env,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "--groups" in proc.stdout and "trajectory error" in proc.stdout


PPO_SPS_PRESET = """
import sys
sys.path.insert(0, "benchmarks")
import ppo_sps
cfgs = ppo_sps.configs("model1", 8, 5, "randomized")
table, net = cfgs["table"].env, cfgs["ppo"].env
assert table.randomize and net.randomize and net.obs_history == 4, (table, net)
assert {c.env.robot for c in cfgs.values()} == {"model1"}
assert {(c.num_envs, c.chunk_iters) for c in cfgs.values()} == {(8, 5)}
assert ppo_sps.configs("model1", 8, 5)["ppo"].env.obs_history == 0
print("presets ok")
"""


def test_ppo_sps_times_either_presets_chunks() -> None:
    """``ppo_sps.py --preset randomized`` times both learners' randomized configs (the
    network's reads its past), on the asked robot and shape; ``--wall`` refuses it."""
    script = [sys.executable, "-c", PPO_SPS_PRESET]
    proc = subprocess.run(script, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "presets ok" in proc.stdout, proc.stderr[-2000:]
    argv = [sys.executable, str(BENCH / "ppo_sps.py"), "--wall", "--preset", "randomized"]
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--preset is for steps/s" in proc.stderr, proc.stderr
