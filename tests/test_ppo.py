"""The neural learner (``--algo ppo``): its pieces alone, a tiny run, resume, eval, bad input.

The runs use the tiny shape of ``helpers.py`` (8 envs of model1, 25-step chunks, 4
chunks): one compiled PPO chunk serves the module (``ppo_run`` and the resume test share
it through the persistent compilation cache), one compiled rollout the eval tests.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import EVAL_SHAPE, MJX_TIMEOUT_S, SMALL, tiny_flags

from mjxpend import checkpoint, evalcli, export, network, ppo, traincli
from mjxpend.config import ConfigError, TrainConfig, validate
from mjxpend.env import EnvConfig
from mjxpend.policy import mixed_policy, policy_apply, policy_params, run_policy
from mjxpend.ppoconfig import PPOConfig, algo_of, ppo_preset, validate_ppo
from mjxpend.run import run
from mjxpend.stored import config_diff, config_from_dict, config_to_dict

pytestmark = pytest.mark.timeout(MJX_TIMEOUT_S)


def ppo_config(ckpt_dir: Path, **kw) -> PPOConfig:
    """The tiny shape for PPO: 8 envs of model1, 4 chunks of 25 steps, 5 minibatches."""
    base = dict(
        env=EnvConfig(robot="model1"),
        num_envs=SMALL,
        chunk_iters=25,
        num_minibatches=5,
        total_steps=SMALL * 25 * 4,
        ckpt_every=2,
        select_every=0,
        select_episodes=100,
        select_seconds=0.0,
        select_start_steps=0,
        balance_seconds=0.5,
        ckpt_dir=str(ckpt_dir),
    )
    base.update(kw)
    return PPOConfig(**base)


def ppo_flags(ckpt_dir: Path, total_steps: int = 800) -> list[str]:
    """``ppo_config`` on the command line."""
    return [
        "--algo", "ppo", "--robot", "model1", "--num-envs", str(SMALL), "--chunk-iters", "25",
        "--num-minibatches", "5", "--ckpt-every", "2", "--select-every", "0",
        "--balance-seconds", "0.5", "--total-steps", str(total_steps), "--ckpt-dir", str(ckpt_dir),
    ]  # fmt: skip


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """One finished tiny PPO ``run()`` (4 chunks, checkpoints at 50 and 100); read-only."""
    out = tmp_path_factory.mktemp("ppo_run") / "run"
    summary = run(ppo_config(out), progress=False, final_eval=0)
    return SimpleNamespace(dir=out, summary=summary)


def _arrays(ckpt_dir: Path) -> dict[str, np.ndarray]:
    return checkpoint.load(ckpt_dir)[1]


# --- the learner's pieces alone ---------------------------------------------------------


def test_gae_matches_a_hand_computation() -> None:
    """GAE over 3 steps of 2 envs: a truncation bootstraps, a termination does not, and no
    advantage crosses an episode's end."""
    g, lam = 0.9, 0.8
    reward = jnp.array([[1.0, 1.0], [1.0, 0.0], [1.0, 1.0]])  # (T, B)
    value = jnp.array([[0.5, 0.4], [0.6, 0.3], [0.7, 0.2]])
    next_value = jnp.array([[0.6, 0.3], [0.9, 0.1], [0.8, 0.5]])  # pre-reset next values
    terminated = jnp.array([[False, False], [False, True], [False, False]])
    done = jnp.array([[False, False], [True, True], [False, False]])  # env 0 truncated at t=1
    adv, target = ppo.gae(reward, value, next_value, terminated, done, g, lam)
    # env 0: t=2 is a fresh episode; t=1 truncated (bootstraps 0.9); t=0 continues into t=1.
    d0 = [1 + g * 0.6 - 0.5, 1 + g * 0.9 - 0.6, 1 + g * 0.8 - 0.7]
    a0 = [d0[0] + g * lam * d0[1], d0[1], d0[2]]
    # env 1: t=1 terminated (no bootstrap), so t=0 stops there too.
    d1 = [1 + g * 0.3 - 0.4, 0 - 0.3, 1 + g * 0.5 - 0.2]
    a1 = [d1[0] + g * lam * d1[1], d1[1], d1[2]]
    want = np.stack([a0, a1], axis=1)
    np.testing.assert_allclose(np.asarray(adv), want, atol=1e-6)
    np.testing.assert_allclose(np.asarray(target), want + np.asarray(value), atol=1e-6)


def _tiny_batch(apply: network.NetworkApply, nets: dict) -> ppo.Batch:
    obs = jnp.array([[0.01, 0.0, 0.005, 0.1], [-0.02, 0.05, -0.01, 0.0], [0.0, 0.0, 0.0, 0.0]])
    logits = apply.logits(nets["actor"], obs)
    action = jnp.array([1, 0, 1], jnp.int32)
    log_prob = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], -1)[:, 0]
    value = ppo.critic_value(nets["critic"], apply, network.scaled(obs, apply.obs_scale))
    adv = jnp.array([1.0, -0.5, 0.25])
    features = network.scaled(obs, apply.obs_scale)
    return ppo.Batch(obs, features, action, log_prob, value, adv, value + 0.1)


def test_loss_on_a_tiny_batch_matches_numpy() -> None:
    """At the rollout's own params (ratio 1) the loss is -mean(adv) + vf * 0.5 * 0.1² -
    ent * mean(entropy), and a step beyond the clip gets no policy gradient."""
    apply = network.NetworkApply((8,), (0.042, 0.12, 0.02, 0.267))
    nets = {
        "actor": network.init_actor(apply.hidden, jax.random.key(1)),
        "critic": network.init_critic(apply.hidden, jax.random.key(2)),
    }
    mb = _tiny_batch(apply, nets)
    hyper = ppo.Hyper(jnp.float32(0.01), jnp.float32(0.5), jnp.float32(0.2))
    loss, figures = ppo.ppo_loss(nets, apply, mb, hyper, 3)
    p = np.asarray(jax.nn.softmax(apply.logits(nets["actor"], mb.obs)))
    entropy = -(p * np.log(p)).sum(-1).mean()
    want = -np.mean(np.asarray(mb.advantage)) + 0.5 * 0.5 * 0.01 - 0.01 * entropy
    np.testing.assert_allclose(float(loss), want, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(figures)[[1, 2, 3, 4]], [0.005, entropy, 0, 0], atol=1e-6)
    # Every ratio pushed past 1 + eps with a positive advantage: the clip holds the surrogate.
    far = mb.replace(log_prob=mb.log_prob - 1.0, advantage=jnp.ones(3))
    grads = jax.grad(lambda n: ppo.ppo_loss(n, apply, far, hyper.replace(ent_coef=0.0), 3)[0])(nets)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads["actor"]))


def test_mlp_apply_is_greedy_scaled_and_hashable() -> None:
    """The greedy action is the argmax of the logits of the scaled observation; the apply is
    hashable by value (one compile per shape) and its params have the layer sizes."""
    scale = (0.042, 0.12, 0.02, 0.267)
    apply = network.NetworkApply((16, 8), scale)
    assert apply == network.NetworkApply((16, 8), scale)
    assert hash(apply) == hash(network.NetworkApply((16, 8), scale))
    params = network.init_actor(apply.hidden, jax.random.key(0))
    kernels = [leaf.shape for leaf in jax.tree.leaves(params) if leaf.ndim == 2]
    assert sorted(kernels) == sorted([(4, 16), (16, 8), (8, 2)])
    obs = jnp.array([0.01, -0.02, 0.004, 0.1])
    raw = network.actor(apply.hidden).apply(params, obs / jnp.asarray(scale))
    np.testing.assert_allclose(np.asarray(apply.logits(params, obs)), np.asarray(raw), rtol=1e-6)
    assert int(apply(params, obs)) == int(jnp.argmax(raw))
    # A fresh actor is near a fair coin (small head), so exploration starts wide.
    assert float(jnp.abs(raw[1] - raw[0])) < 0.1


def test_obs_history_widens_the_networks_input_only() -> None:
    """--obs-history 3: the actor and critic read 4 + 5 * 3 inputs scaled per past step; a
    table, the LQR and the study's correction read the observation alone; a table's config
    and the gym interfaces refuse it in one line."""
    from mjxpend.envs.gymnax_env import env_config
    from mjxpend.evalrun import read_choices
    from mjxpend.lqr import lqr_action
    from mjxpend.policy import PolicyParams
    from mjxpend.qlearning import greedy_policy
    from mjxpend.study import Informed, StudyPolicy

    config = PPOConfig(env=EnvConfig(obs_history=3))
    scale = (0.042, 0.12, 0.02, 0.267)
    assert config.actor_inputs == config.critic_inputs == 19
    assert config.input_scale == scale + (*scale, 1.0) * 3
    apply = policy_apply(config)
    assert apply.history == 3 and policy_apply(PPOConfig()).history == 0
    actor = network.init_actor(config.hidden, jax.random.key(0), config.actor_inputs)
    obs = jax.random.normal(jax.random.key(1), (19,)) * 0.01  # (F,)
    assert apply.logits(actor, obs).shape == (2,)
    assert network.critic_input(config, obs).shape == (19,)
    table = TrainConfig(bins=(2, 2, 2, 2), tables=1)
    q = jax.random.normal(jax.random.key(2), (table.table_rows, 2))
    ranges = jnp.asarray(table.obs_range)
    read = greedy_policy(q, table.bins, ranges)
    gain = jnp.asarray([1.0, -2.0, 30.0, 4.0])
    for k in range(8):
        o = jax.random.normal(jax.random.key(10 + k), (19,)) * 0.02
        assert int(read(o)) == int(read(o[:4]))
        assert int(lqr_action(o, gain)) == int(lqr_action(o[:4], gain))
    got: list[jax.Array] = []
    corrected = StudyPolicy(lambda pp, o: got.append(o) or jnp.int32(0))
    known = Informed(gain=gain, predict=2.0 * jnp.eye(4), bias=jnp.full(4, 0.01))
    shared = PolicyParams(q=q, gain=gain, use_lqr=jnp.array(False))
    corrected((shared, known), obs)
    np.testing.assert_allclose(got[0], jnp.concatenate([2.0 * (obs[:4] - 0.01), obs[4:]]))
    with pytest.raises(ConfigError, match="--obs-history 1 is for --algo ppo"):
        validate(TrainConfig(env=EnvConfig(obs_history=1)))
    with pytest.raises(ConfigError, match=r"--obs-history must be in 0\.\.16"):
        validate_ppo(PPOConfig(env=EnvConfig(obs_history=17)))
    for flags in ({"backend": "native", "export": None}, {"backend": "mjx", "export": "p.npz"}):
        ns = SimpleNamespace(fill_visits=None, mirror=None, dir="DIR", **flags)
        assert read_choices(config, {}, ns) is config  # native and export play it too
    with pytest.raises(ConfigError, match="gym interfaces observe"):
        env_config("model2", None, {"obs_history": 2})


def test_balance_remedy_names_each_learners_levers() -> None:
    """A network run below the balance bar is pointed at its own docs, not the table's
    selection or --tables."""
    network_hint = traincli.balance_remedy(PPOConfig(select_every=0))
    assert "neural.md" in network_hint and "--select" not in network_hint
    table_hint = traincli.balance_remedy(TrainConfig(select_every=0))
    assert traincli.SELECT_REMEDY in table_hint and "--tables" in table_hint


def test_minibatches_cover_every_step_once() -> None:
    """The minibatches of one pass take each env's steps exactly once, size per env each."""
    steps, envs, m = 10, 3, 5
    data = jnp.arange(envs * steps).reshape(envs, steps)  # (B, T) env-major ids
    perm = jax.vmap(
        lambda e: jax.random.permutation(jax.random.fold_in(jax.random.key(0), e), steps)
    )(jnp.arange(envs))
    seen = [np.asarray(ppo.minibatch(data, perm, jnp.int32(i), steps // m)) for i in range(m)]
    assert all(s.shape == (envs * steps // m,) for s in seen)
    np.testing.assert_array_equal(np.sort(np.concatenate(seen)), np.arange(envs * steps))
    for s in seen:  # every env contributes steps // m of its own steps
        np.testing.assert_array_equal(np.bincount(s // steps, minlength=envs), [steps // m] * envs)


def test_annealed_step_size_falls_linearly_to_zero_over_the_run(tmp_path: Path) -> None:
    """With ``anneal_lr`` (the default) Adam's steps shrink linearly over the run's updates,
    ending at zero; without it they stay at the learning rate. A constant gradient makes
    each Adam step its step size, so the updates read the schedule directly."""
    config = ppo_config(tmp_path, update_epochs=2)
    updates = 4 * 2 * 5  # the run's chunks x epochs x minibatches
    assert (config.num_chunks, config.update_epochs, config.num_minibatches) == (4, 2, 5)
    assert PPOConfig().anneal_lr and not ppo_preset("randomized").anneal_lr
    randomized = ppo_preset("randomized").env  # the study's network: wider sensing, history
    assert randomized.randomize and randomized.obs_history == 4 and randomized.rand_max_delay == 3
    assert randomized.rand_noise == tuple(4 * n for n in EnvConfig().rand_noise)
    assert PPOConfig().env.obs_history == 0

    def steps(cfg: PPOConfig) -> np.ndarray:
        opt = ppo.optimizer(cfg)
        params = jnp.zeros(())
        state = opt.init(params)
        out = []
        for _ in range(updates + 1):
            step, state = opt.update(jnp.ones(()), state, params)
            out.append(float(-step))
        return np.asarray(out)

    lr = config.learning_rate
    rate = lr * (1.0 - np.arange(updates + 1) / updates)  # the linear schedule, clipped at 0
    np.testing.assert_allclose(steps(config), np.maximum(rate, 0.0), rtol=1e-3, atol=1e-9)
    constant = steps(dataclasses.replace(config, anneal_lr=False))
    np.testing.assert_allclose(constant, lr, rtol=1e-3)


def test_config_checks_and_stored_kind(tmp_path: Path) -> None:
    """The network's config is checked like the table's; its JSON says which learner wrote
    it, and a table's JSON without the marker (an old checkpoint) loads as a table's."""
    config = ppo_config(tmp_path)
    data = json.loads(json.dumps(config_to_dict(config)))
    assert data["algo"] == "ppo" and config_from_dict(data) == config
    # A network stored before anneal_lr existed trained at a constant step size.
    before = {k: v for k, v in data.items() if k != "anneal_lr"}
    assert config.anneal_lr and not config_from_dict(before).anneal_lr
    old = {k: v for k, v in config_to_dict(TrainConfig()).items() if k != "algo"}
    assert algo_of(config_from_dict(old)) == "qlearning"
    assert config_diff(TrainConfig(), config) == ["algo"]
    with pytest.raises(ConfigError, match="algo 'dqn'"):
        config_from_dict({**data, "algo": "dqn"})
    with pytest.raises(ConfigError, match="multiple of --num-minibatches"):
        validate_ppo(dataclasses.replace(config, num_minibatches=4))
    with pytest.raises(ConfigError, match="unknown config field"):
        config_from_dict({**data, "tables": 4})


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--learning-rate", "0"], "--learning-rate must be positive"),
        (["--gamma", "1.0"], "--gamma must be in [0, 1)"),
        (["--gae-lambda", "1.5"], "--gae-lambda must be in [0, 1]"),
        (["--hidden", "64,0"], "--hidden widths must be in 1..4096"),
        (["--num-envs", "0"], "--num-envs must be in 1..65536"),
        (["--chunk-iters", "24"], "must be a multiple of --num-minibatches"),
        (["--init-angle-deg", "4.1"], "--init-angle-deg must be below the 4.1 deg"),
        (["--robot", "model9"], "unknown robot 'model9'"),
        (["--eps-min", "0.3"], "unrecognized arguments: --eps-min"),  # a table's flag
        (["--sweep", "gamma=0.9"], "unrecognized arguments: --sweep"),
        (["--preset", "paper"], "invalid choice: 'paper'"),
    ],
)
def test_bad_network_flags_are_one_line_exit_2(tmp_path, capsys, flags, message) -> None:
    """The network's flags get the table's checks: one line naming the problem, exit 2."""
    with pytest.raises(SystemExit) as exc:
        traincli.main([*ppo_flags(tmp_path / "x"), *flags])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "x" / "checkpoints").exists()


def test_help_lists_each_learners_flags(capsys) -> None:
    """``--help`` (the table's) keeps at most 50 flags with ``--algo``; ``--algo ppo --help``
    lists the network's."""
    for argv, present, absent in (
        (["--help"], ("--algo", "--bins", "--sweep"), ("--gae-lambda", "--obs-history")),
        (
            ["--algo", "ppo", "--help"],
            ("--algo", "--gae-lambda", "--hidden", "--obs-history"),
            ("--bins",),
        ),
    ):
        with pytest.raises(SystemExit) as exc:
            traincli.main(argv)
        assert exc.value.code == 0
        text = capsys.readouterr().out
        flags = [line.split()[0] for line in text.splitlines() if line.startswith("  --")]
        assert all(f in flags for f in present) and not any(f in flags for f in absent), flags
        if argv == ["--help"]:
            assert len(flags) <= 50, len(flags)


# --- runs: train, resume, evaluate, the kind mismatch ------------------------------------


def test_tiny_run_writes_a_network_checkpoint(ppo_run: SimpleNamespace) -> None:
    """``run()`` trains PPO through the table's driver: summary, metrics, config, arrays."""
    summary, out = ppo_run.summary, ppo_run.dir
    assert summary["env_steps"] == SMALL * 25 * 4 and summary["checkpoint_step"] == 100
    assert summary == json.loads((out / "summary.json").read_text())
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == 4 and all(math.isfinite(x["entropy"]) for x in lines)
    assert 0.0 < lines[0]["entropy"] <= math.log(2) + 1e-6  # two actions, a near-fair coin
    assert json.loads((out / "config.json").read_text())["algo"] == "ppo"
    config, flat, step, _ = checkpoint.load(out)
    assert isinstance(config, PPOConfig) and step == 100
    checkpoint.check_arrays(config, flat, step)
    policy = run_policy(config, flat, "selected")
    assert isinstance(policy.apply, network.NetworkApply) and policy.description == "last network"
    assert int(flat["episodes"]) == summary["episodes"]


def test_resume_is_exact(tmp_path: Path, ppo_run: SimpleNamespace) -> None:
    """A run cut after its first checkpoint and resumed equals the run in one go: every
    array bit for bit, the optimizer's step count (the annealed step size) included."""
    cut = tmp_path / "a"
    shutil.copytree(ppo_run.dir, cut)
    newest = max((cut / "checkpoints").iterdir(), key=lambda p: int(p.name))
    shutil.rmtree(newest)  # lost with the interruption: the run resumes from step 50
    two = run(ppo_config(cut, resume=True), progress=False, final_eval=0)
    assert two["env_steps"] == ppo_run.summary["env_steps"]
    assert two["episodes"] == ppo_run.summary["episodes"]
    a, b = _arrays(cut), _arrays(ppo_run.dir)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_kind_mismatch_on_resume_is_one_line_exit_2(
    tmp_path: Path, ppo_run: SimpleNamespace, tiny_run: SimpleNamespace, capsys
) -> None:
    """A network checkpoint resumed with the table's flags, and a table's with ``--algo
    ppo``: one line naming the checkpoint's learner, exit 2, before anything compiles."""
    net, table = tmp_path / "net", tmp_path / "table"
    shutil.copytree(ppo_run.dir, net)
    shutil.copytree(tiny_run.dir, table)
    for argv, wrote in (
        ([*tiny_flags(net, total_steps=1600), "--resume"], "ppo"),
        ([*ppo_flags(table, total_steps=1600), "--resume"], "qlearning"),
    ):
        with pytest.raises(SystemExit) as exc:
            traincli.main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert f"written by --algo {wrote}" in err and f"resume it with --algo {wrote}" in err


def test_eval_plays_a_network_checkpoint(tmp_path: Path, ppo_run: SimpleNamespace, capsys) -> None:
    """``eval.py DIR`` on a network checkpoint picks the network by itself: the rollout, the
    figures (the action map on the table's slice) and eval.json; table flags are refused."""
    out = tmp_path / "eval"
    code = evalcli.main([str(ppo_run.dir), *EVAL_SHAPE, "--out-dir", str(out)])
    assert code == 0
    result = json.loads((out / "eval.json").read_text())
    assert result["policy"] == "last network" and result["checkpoint_step"] == 100
    assert result["controller"] == "network"
    assert result["episodes"] == 4 and result["max_steps"] == 200
    for name in ("trajectory.png", "learning_curve.png", "policy.png"):
        assert (out / name).stat().st_size > 10_000, name
    with pytest.raises(SystemExit) as exc:
        evalcli.main([str(ppo_run.dir), *EVAL_SHAPE, "--fill-visits", "10"])
    assert exc.value.code == 2
    assert "--fill-visits reads a Q-table" in capsys.readouterr().err


def test_network_policy_everywhere_is_one_apply(ppo_run: SimpleNamespace) -> None:
    """Scoring, the robustness study's policy-or-LQR and eval take the one network apply."""
    config, flat, _, _ = checkpoint.load(ppo_run.dir)
    policy = run_policy(config, flat, "selected")
    assert policy_apply(config) == policy.apply
    both = mixed_policy(config)
    obs = jnp.array([0.003, 0.01, -0.004, 0.05])
    pp = policy_params(config, policy.params, jnp.ones(4), "qlearning")
    assert int(both(pp, obs)) == int(policy(obs))
    lqr = policy_params(config, None, jnp.array([1.0, 1.0, 1.0, 1.0]), "lqr")
    assert int(both(lqr, obs)) == int(-jnp.dot(jnp.ones(4), obs) > 0)  # lqr.lqr_action's sign


SHARDED_VS_ONE = """
import jax, numpy as np
jax.config.update("jax_num_cpu_devices", 4)
from jax.sharding import Mesh
from mjxpend import checkpoint, distributed, ppo
from mjxpend.env import EnvConfig
from mjxpend.ppoconfig import PPOConfig
cfg = PPOConfig(env=EnvConfig(robot="model1"), num_envs=8, chunk_iters=25, num_minibatches=5)
hyper = ppo.hyper_from_config(cfg)
one = ppo.make_train(cfg)
chunk = jax.jit(one.chunk)
ts = jax.jit(one.init)(jax.random.key(0))
ts1, _ = chunk(ts, hyper)
mesh = Mesh(np.array(jax.devices()[:4]), (distributed.AXIS,))
init_fn, chunk_fn = distributed.make_sharded(cfg, mesh)[:2]
h = distributed.place(mesh, hyper, jax.tree.map(lambda _: distributed.P(), hyper))
st = init_fn(distributed.replicated(mesh, np.int32(0)))
a, b = checkpoint.flatten_state(ts), checkpoint.flatten_state(st)
assert all(np.array_equal(a[k], b[k]) for k in a), "fresh states differ"
st1, _ = chunk_fn(st, h)
a, b = checkpoint.flatten_state(ts1), checkpoint.flatten_state(st1)
# The same rollout (the update comes after it), then the same minibatches: the weights
# differ only by the order the shards' gradient sums add in.
env = [k for k in a if k.startswith("env_state")]
assert all(np.array_equal(a[k], b[k]) for k in env), "rollouts differ"
nets = [k for k in a if k.startswith(("actor", "critic"))]
worst = max(float(np.max(np.abs(a[k] - b[k]))) for k in nets)
moved = max(float(np.max(np.abs(a[k] - checkpoint.flatten_state(ts)[k]))) for k in nets)
assert worst < 1e-5 < moved, (worst, moved)
print("close", worst, moved)
"""


@pytest.mark.slow  # two compiles of the PPO chunk in a 4-device process
def test_sharded_update_matches_one_device() -> None:
    """PPO on 4 host devices (gradients psum-ed) takes the rollout and the minibatches of
    one device: the env states are identical and the weights agree to rounding."""
    import subprocess
    import sys

    from helpers import ROOT, train_codegen_env

    proc = subprocess.run(
        [sys.executable, "-c", SHARDED_VS_ONE], cwd=ROOT, capture_output=True, text=True,
        timeout=MJX_TIMEOUT_S, env=train_codegen_env(),
    )  # fmt: skip
    assert proc.returncode == 0 and "close" in proc.stdout, proc.stderr[-3000:]


@pytest.mark.slow  # a study program of its own (the network apply), beside the table's
def test_study_plays_a_network_beside_the_lqr(ppo_run: SimpleNamespace) -> None:
    """The robustness study plays a network through its own apply on the LQR's starts."""
    from mjxpend import env as envlib
    from mjxpend import perturb, study
    from mjxpend.lqr import lqr_gain
    from mjxpend.robot import load_model, read_geometry

    config, flat, _, _ = checkpoint.load(ppo_run.dir)
    table = TrainConfig(env=EnvConfig(robot="model1", max_steps=20))
    params = envlib.make_params(table.env)
    geom = read_geometry(load_model("model1"))
    gain = lqr_gain(geom.pole_length, float(params.control_dt))
    net = run_policy(config, flat, "selected").params
    controllers = {
        "network_randomized": policy_params(config, net, gain, "qlearning"),
        "lqr": policy_params(table, None, gain, "lqr"),
    }
    small = tuple(
        dataclasses.replace(f, values=f.values[:2])
        for f in perturb.model_factors("model1")
        if f.name in ("noise", "delay")
    )
    _, results, starts = study.run_study(
        mixed_policy(table), controllers, params, geom, 1.0, 3, 0, lambda _: None,
        table=small, with_starts=True, policies={"network_randomized": mixed_policy(config)},
    )  # fmt: skip
    np.testing.assert_array_equal(starts["network_randomized"], starts["lqr"])
    assert set(results["network_randomized"]) == {"noise", "delay"}
    # 20 steps: the LQR holds every start; the tiny untrained network falls in some.
    assert results["lqr"]["noise"]["success_rate"][0] == 1.0
    rates = results["network_randomized"]["delay"]["success_rate"]
    assert all(0.0 <= r <= 1.0 for r in rates)


def test_privileged_critic_reads_the_draw_the_policy_does_not() -> None:
    """``--privileged-critic`` under ``--randomize``: the critic's features hold the true
    state, the episode's draw and its pending actions (``critic_inputs`` of them); without
    it, or on the nominal robot, they are the scaled observation the actor reads."""
    from mjxpend import randomize

    env = EnvConfig(robot="model1", randomize=True, rand_max_delay=2)
    config = PPOConfig(env=env, privileged_critic=True)
    physics = randomize.nominal().replace(
        pole_length=jnp.float32(4.0), delay=jnp.int32(1), bias=jnp.asarray(env.rand_bias)
    )
    rand = SimpleNamespace(physics=physics)
    obs = jnp.array([0.042, 0.0, -0.02, 0.267])
    got = np.asarray(network.critic_input(config, obs, rand, jnp.array([0, 1])))
    assert got.shape == (config.critic_inputs,) == (4 + 6 + 4 + 4 + 1 + 2,)
    np.testing.assert_allclose(got[:4], [1, 0, -1, 1], rtol=1e-6)  # scaled by --obs-range
    np.testing.assert_allclose(got[4:10], [0, 1, 0, 0, 0, 0], atol=1e-6)  # log4 factors
    np.testing.assert_allclose(got[10:14], 0.0)  # no noise
    np.testing.assert_allclose(got[14:18], 1.0, rtol=1e-6)  # the default bias maximum
    np.testing.assert_allclose(got[18:], [0.5, -1.0, 1.0])  # delay 1 of 2, pending 0 then 1
    plain = dataclasses.replace(config, privileged_critic=False)
    assert plain.critic_inputs == 4
    np.testing.assert_array_equal(np.asarray(network.critic_input(plain, obs, rand)), got[:4])


def test_network_exports_and_plays_in_numpy_and_natively(
    tmp_path: Path, ppo_run: SimpleNamespace
) -> None:
    """``--export`` of a network run: numpy's forward pass acts as the MJX apply, and the
    file plays on MJX and natively with the run's own results on the same starts."""
    path = tmp_path / "net.npz"
    assert evalcli.main([str(ppo_run.dir), "--export", str(path)]) == 0
    exported = export.read(path)
    assert exported.header["kind"] == "network" and exported.header["hidden"] == [64, 64]
    config, flat, _, _ = checkpoint.load(ppo_run.dir)
    policy = run_policy(config, flat, "selected")
    # Observations across the trained range and beyond it (scaled inputs up to about +-3).
    obs = np.random.default_rng(0).uniform(-3, 3, (4096, 4)) * np.asarray(config.obs_range)
    obs = obs.astype(np.float32)
    ours = np.asarray(jax.vmap(policy.apply, in_axes=(None, 0))(policy.params, jnp.asarray(obs)))
    theirs = exported.act()(obs)
    assert np.mean(ours == theirs) >= 0.999  # float32 matmuls of two libraries: near-ties
    results = {}
    for name, extra in (("run", [str(ppo_run.dir)]), ("file", ["--policy", str(path)])):
        for backend in ("mjx", "native"):
            out = tmp_path / f"{name}_{backend}.json"
            argv = [*extra, *EVAL_SHAPE, "--no-plots", "--json", str(out), "--backend", backend]
            assert evalcli.main([*argv, *(["--solver", "mjx"] if backend == "native" else [])]) == 0
            results[name, backend] = json.loads(out.read_text())["success_rate"]
    assert results["run", "mjx"] == results["file", "mjx"]
    assert results["run", "native"] == results["file", "native"]


@pytest.mark.slow
def test_eval_perturb_plays_a_network_beside_the_lqr(
    tmp_path: Path, ppo_run: SimpleNamespace
) -> None:
    """``eval.py DIR --perturb`` on a network checkpoint: the task's study with the network
    and the LQR on every factor value, its JSON and figure."""
    out = tmp_path / "eval"
    argv = [str(ppo_run.dir), *EVAL_SHAPE, "--no-plots", "--out-dir", str(out)]
    assert evalcli.main([*argv, "--perturb", "--perturb-episodes", "2"]) == 0
    report = json.loads((out / "robustness.json").read_text())
    assert report["factors"], report
    for name, factor in report["factors"].items():
        for controller in ("network", "lqr"):
            rates = factor[controller]["success_rate"]
            assert len(rates) == len(factor["values"]), name
            assert all(0.0 <= r <= 1.0 for r in rates), (name, controller)
    assert (out / "robustness.png").stat().st_size > 10_000
    result = json.loads((out / "eval.json").read_text())
    assert set(result["robustness_nominal_success"]) == {"network", "lqr"}
