"""The gymnax env (``mjxpend.envs.gymnax_env``): its API, bad input, and that it is train.py's env.

One compiled shape: ``SMALL`` envs of model1 with 16-step episodes from starts tilted up
to 3.9 deg and turning at up to 30 deg/s, so 40 steps cross truncations, terminations
and their auto-resets.
"""

from __future__ import annotations

import copy
import json

import jax
import numpy as np
import pytest
from helpers import MJX_TIMEOUT_S, SMALL, run_script

gymnax = pytest.importorskip("gymnax", reason="the gym extra (pip install -e '.[gym]')")

from mjxpend import env as envlib  # noqa: E402
from mjxpend.choices import UnknownRobotError  # noqa: E402
from mjxpend.envs import ENV_IDS, GymnaxParams, MjxpendGymnax, legacy_step_api  # noqa: E402
from mjxpend.trainer import env_step  # noqa: E402

STEPS = 40
SHORT = {"max_steps": 16, "init_angle_deg": 3.9, "init_rate_deg": 30.0}
BAD_ENV, BAD_VALUE = SMALL - 1, 2  # the env given an out-of-range action at step 0
# Two programs of the same ops, which XLA fuses and so rounds apart (measured: 1.6e-6 on
# rates after 40 steps); the flags and rewards agree exactly.
PROGRAM_ATOL = 1e-5


@pytest.fixture(scope="module")
def short() -> MjxpendGymnax:
    """model1 with the short episodes of this file."""
    return MjxpendGymnax("model1", **SHORT)


def test_make_and_spaces(short: MjxpendGymnax) -> None:
    """``gymnax.make`` returns the env and its params; the spaces are gymnax's, bounded."""
    env, params = gymnax.make(ENV_IDS["model1"], **SHORT)
    assert isinstance(env, MjxpendGymnax) and isinstance(params, GymnaxParams)
    assert env == short and hash(env) == hash(short)  # one config, one jit cache
    assert set(ENV_IDS.values()) <= set(gymnax.registered_envs)
    assert params.max_steps_in_episode == 16 and env.name == "mjxpend/model1"
    act, obs = env.action_space(params), env.observation_space(params)
    assert isinstance(act, gymnax.environments.spaces.Discrete) and act.n == 2
    assert isinstance(obs, gymnax.environments.spaces.Box) and obs.shape == (4,)
    high = np.asarray(obs.high)
    # Positions to twice the termination limits (CartPole's convention), rates unbounded.
    np.testing.assert_allclose(high[[0, 2]], [0.084, np.deg2rad(8.2)], rtol=1e-6)
    assert np.all(np.isfinite(high)) and np.all(high[[1, 3]] > 1e38)
    np.testing.assert_array_equal(np.asarray(obs.low), -high)
    # A deep copy (rejax copies its config) is the same env, also behind the 0.x adapter.
    wrapped = copy.deepcopy(legacy_step_api(env))
    assert wrapped._env == env and wrapped.default_params is env.default_params


def test_bad_config_and_ids() -> None:
    """An unknown id, robot or option is one clear line from gymnax or mjxpend."""
    with pytest.raises(ValueError, match="mjxpend/model3 is not in registered gymnax"):
        gymnax.make("mjxpend/model3")
    with pytest.raises(UnknownRobotError, match="unknown robot 'model3'; valid robots"):
        MjxpendGymnax("model3")
    with pytest.raises(TypeError, match=r"unknown option\(s\) max_step;"):
        MjxpendGymnax("model1", max_step=5)


def test_bad_actions_outside_jit(short: MjxpendGymnax) -> None:
    """A wrong value, dtype or shape raises before anything is stepped."""
    obs, state = short.reset(jax.random.key(0))
    cases = [
        (2, ValueError, r"Discrete\(2\) \(0 or 1\), got 2"),
        (-1, ValueError, "got -1"),
        (1.0, TypeError, "integer of Discrete"),
        (np.array([1, 0]), ValueError, r"scalar of Discrete\(2\), got shape \(2,\)"),
    ]
    for action, err, message in cases:
        with pytest.raises(err, match=message) as info:
            short.step(jax.random.key(1), state, action)
        assert "\n" not in str(info.value)
    assert np.all(np.isfinite(np.asarray(obs)))


@pytest.mark.timeout(MJX_TIMEOUT_S)
def test_rollout_matches_train_env(short: MjxpendGymnax) -> None:
    """A random-policy ``jit(vmap)`` rollout of the gymnax env is train.py's env, step for step.

    The same reset keys and actions through ``vmap(env.reset)`` and ``trainer.env_step``
    give the same observations, rewards, flags and pre-reset observations; env
    ``BAD_ENV`` gets an out-of-range action at step 0, which the gymnax env steps as
    action 1 with that step's outputs NaN (it cannot raise under jit). ``step_env``,
    gymnax's hook that ``step`` does not use, gives the same first physics step.
    """
    params = short.default_params
    keys = jax.random.split(jax.random.key(0), SMALL)
    actions = jax.random.randint(jax.random.key(1), (STEPS, SMALL), 0, 2)  # (T, N)
    bad = actions.at[0, BAD_ENV].set(BAD_VALUE)
    raw_actions = actions.at[0, BAD_ENV].set(1)

    @jax.jit
    def gymnax_rollout(keys: jax.Array, acts: jax.Array) -> tuple:
        obs0, state = jax.vmap(short.reset, in_axes=(0, None))(keys, params)
        step = jax.vmap(short.step, in_axes=(None, 0, 0, None))

        def one(state, a):
            obs, state, reward, term, trunc, info = step(None, state, a, params)
            return state, (obs, reward, term, trunc, info["final_observation"], info)

        # gymnax's own hook, unused by step: the physics step of step 0 without the reset.
        hook = jax.vmap(short.step_env, in_axes=(None, 0, 0, None))(None, state, acts[0], params)
        return obs0, hook[0], jax.lax.scan(one, state, acts)[1]

    @jax.jit
    def raw_rollout(keys: jax.Array, acts: jax.Array) -> tuple:
        state = jax.vmap(envlib.reset, in_axes=(0, None))(keys, params.physics)

        def one(s, a):
            s = env_step(s, a, params.physics)
            return s, (
                envlib.policy_obs(s), s.reward, s.terminated, s.truncated,
                envlib.policy_final_obs(s),
            )  # fmt: skip

        return envlib.policy_obs(state), jax.lax.scan(one, state, acts)[1]

    (g0, hook_obs, (g_obs, g_rew, g_term, g_trunc, g_final, info)), (r0, raw) = jax.device_get(
        (gymnax_rollout(keys, bad), raw_rollout(keys, raw_actions))
    )
    r_obs, r_rew, r_term, r_trunc, r_final = raw
    np.testing.assert_allclose(g0, r0, atol=PROGRAM_ATOL, rtol=0)
    poisoned = np.zeros((STEPS, SMALL), bool)
    poisoned[0, BAD_ENV] = True
    np.testing.assert_array_equal(info["invalid_action"], poisoned)
    assert np.all(np.isnan(g_obs[0, BAD_ENV])) and np.isnan(g_rew[0, BAD_ENV])
    assert np.all(np.isnan(g_final[0, BAD_ENV]))
    ok = ~poisoned
    np.testing.assert_allclose(g_obs[ok], r_obs[ok], atol=PROGRAM_ATOL, rtol=0)
    np.testing.assert_allclose(g_final[ok], r_final[ok], atol=PROGRAM_ATOL, rtol=0)
    np.testing.assert_array_equal(g_rew[ok], r_rew[ok])
    np.testing.assert_array_equal(g_term, r_term)
    np.testing.assert_array_equal(g_trunc, r_trunc)
    np.testing.assert_array_equal(info["terminated"], g_term)
    np.testing.assert_array_equal(info["truncated"], g_trunc)
    # The rollout crossed both kinds of ends, never both at once, each an auto-reset:
    # the observation after it is a fresh start, the one before it is in final_observation.
    assert g_term.any() and g_trunc.any() and not (g_term & g_trunc).any()
    ended = g_term | g_trunc
    assert np.all(np.any(g_obs[ok & ended] != g_final[ok & ended], axis=1))
    np.testing.assert_array_equal(g_obs[ok & ~ended], g_final[ok & ~ended])
    # Every observation the policy saw lies in the declared space.
    space = short.observation_space(params)
    low, high = np.asarray(space.low), np.asarray(space.high)
    seen = np.concatenate([g_obs[ok], g_final[ok]])
    assert np.all((seen >= low) & (seen <= high))
    # A termination's final observation is past a limit.
    last = g_final[ok & g_term]  # (E, 4)
    x_limit, angle_limit = float(params.physics.x_limit), float(params.physics.angle_limit)
    assert np.all((np.abs(last[:, 0]) >= x_limit) | (np.abs(last[:, 2]) >= angle_limit))
    # step_env is the same physics step, before any reset (the bad action is clipped there).
    np.testing.assert_allclose(hook_obs[ok[0]], r_final[0][ok[0]], atol=PROGRAM_ATOL, rtol=0)


@pytest.mark.timeout(MJX_TIMEOUT_S)
def test_randomized_physics_is_sensed() -> None:
    """``randomize=True`` (train.py's ``--randomize``): the policy sees the sensed observation."""
    env, params = gymnax.make(ENV_IDS["model1"], randomize=True)
    assert params.physics.randomize is not None
    obs, state = env.reset(jax.random.key(0), params)
    obs1, state1, reward, terminated, truncated, info = env.step(None, state, 1, params)
    # Sensing noise and bias: what the policy sees is not the true observation.
    assert not np.array_equal(np.asarray(obs), np.asarray(state.env.obs))
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(state.env.rand.obs))
    np.testing.assert_array_equal(np.asarray(obs1), np.asarray(state1.env.rand.obs))
    np.testing.assert_array_equal(
        np.asarray(info["final_observation"]), np.asarray(state1.env.rand.final_obs)
    )
    assert float(reward) == 1.0 and not bool(terminated) and not bool(truncated)


@pytest.mark.slow
def test_rejax_example_trains_unchanged(tmp_path) -> None:
    """``examples/rejax_train.py`` runs rejax's jitted PPO on the env and evaluates it."""
    pytest.importorskip("rejax", reason="the example's learner (pip install rejax==0.1.3)")
    out = tmp_path / "ppo.json"
    args = ["examples/rejax_train.py", "--robot", "model1", "--total-timesteps", "16384",
            "--num-envs", "64", "--progress-prints", "1", "--episodes", "4", "--seconds", "1",
            "--json", str(out)]  # fmt: skip
    proc = run_script(args, timeout=400)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["transitions"] == 16384 and result["learner"].startswith("rejax 0.1")
    assert result["eval"]["episodes"] == 4 and 0 < result["eval"]["mean_length"] <= 200
