"""The one evaluation path: statistics, and run/sweep/eval all rolling out through it."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from helpers import MJX_TIMEOUT_S, fake_rollout, run_script

from mjxpend import evaluate, scoring, sweep
from mjxpend.config import PAPER_EPISODE_STEPS, TrainConfig
from mjxpend.env import EnvParams
from mjxpend.lqr import lqr_action, lqr_gain
from mjxpend.policy import Policy, table_apply
from mjxpend.robot import load_model, read_geometry

HORIZON = 10


@struct.dataclass
class FakeParams:
    """Stands in for ``EnvParams``: the fake episode reads only the horizon."""

    max_steps: int = struct.field(pytree_node=False)


def fake_episode(
    policy: evaluate.Act,
    params: FakeParams,
    key: jax.Array,
    steps: int,
    record: evaluate.Record | None = None,
    disturb: evaluate.Disturb | None = None,
) -> evaluate.Rollout:
    """An episode without MJX: full length if the policy picks action 1, else half."""
    act = policy(jnp.zeros(4))
    return fake_rollout(act, steps)


def test_success_rate_keeps_the_callers_precision() -> None:
    """Host lengths give float64 fractions, traced ones float32, both over the last axis."""
    length = np.array([[500, 499, 500, 10], [500, 500, 500, 500]])
    rate = evaluate.success_rate(length, 500)
    assert rate.dtype == np.float64 and rate.tolist() == [0.5, 1.0]
    traced = jax.jit(lambda x: evaluate.success_rate(x, 500))(jnp.asarray(length))
    np.testing.assert_allclose(np.asarray(traced), [0.5, 1.0])
    summary = evaluate.greedy_summary(length[0], 500)
    assert summary == {
        "greedy_episodes": 4,
        "greedy_success_rate": 0.5,
        "greedy_mean_length": pytest.approx(377.25),
    }


def test_summarize_a_fake_rollout() -> None:
    """eval.json's statistics: units converted, success measured against the horizon."""
    res = evaluate.Rollout(
        length=jnp.array([20, 5, 20], jnp.int32),
        terminated=jnp.array([False, True, False]),
        max_abs_angle=jnp.deg2rad(jnp.array([1.0, 4.2, 2.0])),
        mean_abs_angle=jnp.deg2rad(jnp.array([0.5, 1.0, 1.5])),
        max_abs_x=jnp.array([0.01, 0.03, 0.02]),
        physics_fault=jnp.array([False, True, False]),
        trajectory=None,
        steps=20,
    )
    got = evaluate.summarize(res, control_dt=0.005)
    assert got["episodes"] == 3 and got["min_length"] == 5 and got["max_length"] == 20
    assert got["seconds"] == pytest.approx(0.1) and got["median_survival_s"] == pytest.approx(0.1)
    assert got["mean_length"] == pytest.approx(15.0)
    assert got["success_rate"] == pytest.approx(2 / 3)
    assert got["mean_abs_angle_deg"] == pytest.approx(1.0, rel=1e-5)
    assert got["max_abs_angle_deg"] == pytest.approx(4.2, rel=1e-5)
    assert got["max_abs_x_cm"] == pytest.approx(3.0, rel=1e-5)
    assert got["physics_faults"] == 1
    assert got["paper_episode_success_rate"] is None  # 20 steps: no 500-step episode in it


def test_a_long_evaluation_reports_the_paper_episode_too() -> None:
    """60 s episodes: success over the horizon, and over their first 500 steps."""
    length = jnp.array([12_000, 499, 501, 6_000], jnp.int32)  # (E,) steps played
    zero = jnp.zeros(4)  # (E,) rad or m: not what this test reads
    res = evaluate.Rollout(
        length=length, terminated=length < 12_000, max_abs_angle=zero, mean_abs_angle=zero,
        max_abs_x=zero, physics_fault=jnp.zeros(4, bool), trajectory=None, steps=12_000,
    )  # fmt: skip
    got = evaluate.summarize(res, control_dt=0.005)
    assert got["success_rate"] == pytest.approx(0.25)
    assert got["paper_episode_success_rate"] == pytest.approx(0.75)


def test_success_is_surviving_the_horizon_everywhere() -> None:
    """A fall on the horizon's last step is a failure, for eval.json as for the study."""
    length = jnp.array([500, 500, 499], jnp.int32)
    terminated = jnp.array([False, True, True])
    zero = jnp.zeros(3)
    res = evaluate.Rollout(
        length=length, terminated=terminated, max_abs_angle=zero, mean_abs_angle=zero,
        max_abs_x=zero, physics_fault=jnp.zeros(3, bool), trajectory=None, steps=500,
    )  # fmt: skip
    np.testing.assert_array_equal(np.asarray(evaluate.survived(res)), [500, 499, 498])
    got = evaluate.summarize(res, control_dt=0.005)
    # The robustness study counts an episode that did not terminate: the same one.
    assert got["success_rate"] == pytest.approx(float(np.mean(~np.asarray(terminated))))


def test_run_sweep_and_eval_roll_out_through_one_episode(monkeypatch: pytest.MonkeyPatch) -> None:
    """Training's scoring, the sweep's and eval.py's all play ``evaluate.episode``."""
    monkeypatch.setattr(evaluate, "episode", fake_episode)
    config = TrainConfig()
    params = FakeParams(max_steps=HORIZON)
    good = jnp.zeros((config.table_rows, 2)).at[:, 1].set(1.0)  # greedy action 1 everywhere
    bad = jnp.zeros((config.table_rows, 2)).at[:, 0].set(1.0)
    score = scoring.make_scorer(config, params, 4, HORIZON)
    assert np.asarray(score(good, jax.random.key(0))).tolist() == [HORIZON] * 4
    # The fake's bad episodes terminate halfway: they survive one step less.
    assert np.asarray(score(bad, jax.random.key(0))).tolist() == [HORIZON // 2 - 1] * 4
    rates = sweep.greedy_success_batch(config, params, jnp.stack([good, bad]), 4)
    assert rates.tolist() == [1.0, 0.0]
    policy = Policy(table_apply(config), good, "all forward")
    res = evaluate.rollout_jit(policy.apply, policy.params, params, jax.random.key(0), 3)
    assert evaluate.summarize(res, control_dt=0.005)["success_rate"] == 1.0
    assert PAPER_EPISODE_STEPS > HORIZON  # the sweep's episodes are the fake's too


def test_scoring_compile_options_exist_in_this_jaxlib() -> None:
    """The run's scoring options name a real XLA:CPU option (a renamed one fails to compile)."""
    assert scoring.SCORING_CPU_OPTIONS == {"xla_cpu_use_fusion_emitters": False}
    scored = jax.jit(lambda x: 2.0 * x, compiler_options=scoring.SCORING_CPU_OPTIONS)
    assert float(scored(jnp.float32(1.5))) == 3.0
    with pytest.raises(Exception, match="No such compile option"):
        jax.jit(lambda x: x, compiler_options={"xla_cpu_no_such_option": False})(1.0)


@pytest.mark.timeout(MJX_TIMEOUT_S)
def test_horizon_is_independent_of_max_steps(params1: EnvParams) -> None:
    """An explicit horizon outlasts ``max_steps``, and the start range can be overridden."""
    gain = lqr_gain(read_geometry(load_model("model1")).pole_length, float(params1.control_dt))
    # A short max_steps keeps the rollout small: 12000 + 100 steps cost minutes on 2 cores.
    upright = params1.replace(init_angle=jnp.float32(0.0), init_rate=jnp.float32(0.0), max_steps=40)
    steps = upright.max_steps + 60

    def lqr(obs: jax.Array) -> jax.Array:
        return lqr_action(obs, gain)

    long_run = jax.jit(lambda key: evaluate.rollout(lqr, upright, key, 2, steps, trajectory=True))
    res = long_run(jax.random.key(0))
    assert res.steps == steps and res.trajectory.shape == (2, steps + 1, 4)
    np.testing.assert_allclose(np.asarray(res.trajectory[:, 0, 2:]), 0.0, atol=1e-6)
    length, terminated = np.asarray(res.length), np.asarray(res.terminated)
    # The env's truncation at max_steps does not end an episode: only a termination does.
    np.testing.assert_array_equal(length[~terminated], steps)
    assert not terminated.all(), length


def test_eval_cli_chooses_offscreen_gl_before_mujoco_loads() -> None:
    """Importing mjxpend loads no mujoco; eval's pipeline sets MUJOCO_GL before it does."""
    code = (
        "import sys, mjxpend; assert 'mujoco' not in sys.modules; "
        "import mjxpend.evalrun; from mujoco.rendering.classic import gl_context; "
        "print(gl_context._MUJOCO_GL)"
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    proc = run_script(["-c", code], timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "osmesa"
