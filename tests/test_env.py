"""Environment contracts: MJX vs native, limits, termination, auto-reset, jit/vmap."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from helpers import MJX_TIMEOUT_S, SMALL

from mjxpend import controller
from mjxpend import env as envlib
from mjxpend.env import mjx
from mjxpend.numpypolicy import PastSteps
from mjxpend.robot import load_model, read_geometry

pytestmark = pytest.mark.timeout(MJX_TIMEOUT_S)


def _actions(n: int) -> np.ndarray:
    """A fixed forward/backward pattern that keeps the body inside the limits."""
    return np.array([(t // 5) % 2 for t in range(n)], dtype=np.int32)


def test_mjx_matches_native_mujoco(params1, step_jit, reset_jit) -> None:
    """1 s of the same commands: MJX and native MuJoCo agree on body and pole.

    ``step`` (the auto-resetting step every other test compiles) is ``physics_step`` until
    an episode ends; wider limits (traced parameters: the same compiled program) keep this
    one from ending.
    """
    wide = params1.replace(
        angle_limit=jnp.asarray(np.pi / 2, params1.angle_limit.dtype),
        x_limit=jnp.asarray(1.0, params1.x_limit.dtype),
    )
    state = reset_jit(jax.random.key(3), params1)
    model = load_model("model1")
    g = read_geometry(model)
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(state.data.qpos)
    data.qvel[:] = np.asarray(state.data.qvel)
    data.ctrl[:] = np.asarray(state.data.ctrl)
    n_ctrl = round(1.0 / float(params1.control_dt))
    for a in _actions(n_ctrl):
        q_prev = np.asarray(state.q_cmd)
        state = step_jit(state, jnp.int32(a), wide)
        assert not bool(state.terminated | state.truncated) and int(state.t) > 0
        q_new = np.asarray(state.q_cmd)
        for k in range(params1.substeps):
            frac = (k + 1) / params1.substeps
            data.ctrl[g.actuator_ids] = q_prev + frac * (q_new - q_prev)
            mujoco.mj_step(model, data)
        obs = np.asarray(state.obs)
        assert abs(obs[0] - (data.qpos[0] - float(params1.x0))) < 1e-3
    np.testing.assert_allclose(np.asarray(state.data.qpos), data.qpos, atol=2e-3)
    hinge = data.qpos[g.pole_qpos_adr]
    assert abs(np.asarray(state.data.qpos)[g.pole_qpos_adr] - hinge) < np.deg2rad(0.05)


def test_rate_limit_never_exceeded(params1) -> None:
    """Joint targets never move faster than the Table 1 cap, whatever the actions."""
    cap = float(params1.controller.max_joint_speed * params1.control_dt)
    # 1 m/s asked: the cap must bind.
    big = params1.controller.replace(delta=jnp.float32(0.02))
    dt = params1.control_dt
    q, b = params1.q_stand, jnp.zeros(())
    cmd = jax.jit(controller.command)
    for a in [1] * 30 + [0] * 60 + [1, 0] * 10:
        q_new, b_new = cmd(q, b, jnp.int32(a), big, dt)
        assert float(jnp.max(jnp.abs(q_new - q))) <= cap * (1 + 1e-5)
        q, b = q_new, b_new
    # The body command follows what was sent (to first order while the cap binds), so it
    # never runs ahead of the joints; once the cap releases, targets and command agree.
    np.testing.assert_allclose(
        np.asarray(controller.body_targets(b, big)), np.asarray(q), atol=5e-3
    )
    for a in [1, 0] * 20:
        q, b = cmd(q, b, jnp.int32(a), params1.controller, dt)
    assert float(jnp.max(jnp.abs(q - controller.body_targets(b, params1.controller)))) < 1e-4


def test_termination_exactly_at_thresholds(params1) -> None:
    """|c| >= 4.1 deg or |x| >= 4.2 cm terminates; just inside does not."""
    lim_c, lim_x = float(params1.angle_limit), float(params1.x_limit)
    t = jnp.int32(1)
    no = jnp.array(False)

    def ends(x: float, c: float) -> bool:
        obs = jnp.array([x, 0.0, c, 0.0], jnp.float32)
        return bool(envlib.episode_end(obs, no, t, params1)[0])

    assert ends(0.0, lim_c) and ends(0.0, -lim_c) and ends(lim_x, 0.0) and ends(-lim_x, 0.0)
    below_c = float(np.nextafter(np.float32(lim_c), np.float32(0)))
    below_x = float(np.nextafter(np.float32(lim_x), np.float32(0)))
    assert not ends(below_x, below_c)
    term, trunc = envlib.episode_end(jnp.zeros(4), jnp.array(True), t, params1)
    assert bool(term) and not bool(trunc)  # a physics fault terminates


def test_truncation_at_max_steps(params1) -> None:
    """Step max_steps truncates a live episode; a terminating step max_steps is not truncated."""
    zeros = jnp.zeros(4)
    no = jnp.array(False)
    last = params1.max_steps  # 12000: 60 s training episodes
    for t, want in ((last - 1, False), (last, True)):
        term, trunc = envlib.episode_end(zeros, no, jnp.int32(t), params1)
        assert not bool(term) and bool(trunc) == want
    term, trunc = envlib.episode_end(jnp.array([0.0, 0, 1.0, 0]), no, jnp.int32(last), params1)
    assert bool(term) and not bool(trunc)


def test_truncation_through_step(params1, step_jit, reset_jit) -> None:
    """The episode counter reaches max_steps inside ``step`` and reports truncation."""
    state = reset_jit(jax.random.key(0), params1)
    state = state.replace(t=state.t + (params1.max_steps - 1))  # as a jit output: no retrace
    nxt = step_jit(state, jnp.int32(0), params1)
    assert bool(nxt.truncated) and not bool(nxt.terminated)
    assert int(nxt.episode_length) == params1.max_steps
    assert int(nxt.t) == 0  # auto-reset


def test_auto_reset_fresh_start_keeps_terminal_obs(params1, step_jit, reset_jit) -> None:
    """A terminating step returns the pre-reset obs in final_obs and a new random start."""
    state = reset_jit(jax.random.key(1), params1)
    tilt = float(params1.angle_limit) + 0.01
    qpos = state.data.qpos.at[params1.pole_qpos].set(tilt)
    state = state.replace(data=state.data.replace(qpos=qpos))
    starts = []
    for _ in range(3):
        nxt = step_jit(state, jnp.int32(1), params1)
        assert bool(nxt.terminated) and not bool(nxt.truncated)
        assert abs(float(nxt.final_obs[2])) >= float(params1.angle_limit)
        assert abs(float(nxt.obs[2])) <= float(params1.init_angle) + 1e-3
        assert int(nxt.t) == 0 and float(nxt.reward) == 0.0
        starts.append(float(nxt.obs[2]))
        state = state.replace(key=nxt.key)  # same terminal physics, advanced key
    assert len(set(starts)) == 3  # never a cached start


def test_jit_matches_no_jit(params1, step_jit, reset_jit) -> None:
    """The same key and actions give the same state with and without jit.

    Without ``jax.jit`` the step runs op by op, as JAX runs any function; only its
    ``lax.scan`` over physics substeps compiles, as a scan always does. Fully op by op
    (``jax.disable_jit``) is ``-m slow``: about a minute of CPU for one MJX step.
    """
    key = jax.random.key(7)
    a = reset_jit(key, params1)
    b = envlib.reset(key, params1)
    np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
    # One step: each op-by-op call compiles its scan anew (the state is a constant in it).
    a = step_jit(a, jnp.int32(1), params1)
    b = envlib.step(b, jnp.int32(1), params1)
    np.testing.assert_allclose(np.asarray(a.obs), np.asarray(b.obs), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.data.qpos), np.asarray(b.data.qpos), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(a.q_cmd), np.asarray(b.q_cmd))
    assert int(a.t) == int(b.t) == 1 and not bool(a.terminated) and not bool(b.terminated)


@pytest.mark.slow  # one MJX step op by op: thousands of tiny compiles, ~1 min of CPU
def test_disable_jit_matches_jit(params1, step_jit, reset_jit) -> None:
    """Under ``jax.disable_jit`` (every scan unrolled in Python) the step matches too."""
    key = jax.random.key(7)
    a = step_jit(reset_jit(key, params1), jnp.int32(1), params1)
    with jax.disable_jit():
        b = envlib.step(envlib.reset(key, params1), jnp.int32(1), params1)
    np.testing.assert_allclose(np.asarray(a.obs), np.asarray(b.obs), atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.data.qpos), np.asarray(b.data.qpos), atol=1e-6)


def test_step_reads_only_its_inputs(params1, step_jit, reset_jit) -> None:
    """A state whose derived physics fields are zeroed steps exactly as the original.

    That is what lets a reset (``step``) and a finished evaluation episode choose only
    ``STEP_INPUTS``: stale positions, contacts and constraint rows never reach the
    next episode.
    """
    assert set(envlib.STEP_INPUTS) <= {f.name for f in dataclasses.fields(mjx.Data)}
    state = reset_jit(jax.random.key(3), params1)
    for t in range(3):  # mid-episode: every derived field holds a real value
        state = step_jit(state, jnp.int32(t % 2), params1)
    blank = mjx.make_data(params1.model)
    inputs = {f: getattr(state.data, f) for f in envlib.STEP_INPUTS}
    derived_only = state.replace(data=blank.replace(**inputs))
    assert float(jnp.abs(state.data.xpos).sum()) > 0.0  # the original has positions
    assert float(jnp.abs(derived_only.data.xpos).sum()) == 0.0  # the copy has none
    a, b = state, derived_only
    for _ in range(3):
        a, b = step_jit(a, jnp.int32(1), params1), step_jit(b, jnp.int32(1), params1)
        for name in ("qpos", "qvel", "qacc_warmstart", "xpos"):
            np.testing.assert_array_equal(
                np.asarray(getattr(a.data, name)), np.asarray(getattr(b.data, name))
            )
        np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))


def test_vmap_matches_python_loop(params1, step_jit, reset_jit, batch_step_jit) -> None:
    """A vmapped batch equals stepping each environment alone."""
    keys = jax.random.split(jax.random.key(11), SMALL)
    actions = jnp.arange(SMALL, dtype=jnp.int32) % 2
    alone = [reset_jit(k, params1) for k in keys]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *alone)
    batch = batch_step_jit(batch, actions, params1)
    for i in range(SMALL):
        one = step_jit(alone[i], actions[i], params1)
        np.testing.assert_allclose(np.asarray(batch.obs[i]), np.asarray(one.obs), atol=1e-6)
        np.testing.assert_allclose(
            np.asarray(batch.data.qpos[i]), np.asarray(one.data.qpos), atol=1e-6
        )


def test_reset_draws_within_start_range(params1, reset_jit) -> None:
    """Start tilts and rates are uniform within the configured ranges, pole-only."""
    keys = jax.random.split(jax.random.key(5), 256)
    obs = np.stack([np.asarray(reset_jit(k, params1).obs) for k in keys])
    assert obs.shape == (256, 4)
    c = obs[:, 2]
    w = obs[:, 3]
    assert np.all(np.abs(c) <= float(params1.init_angle) + 1e-6)
    assert np.all(np.abs(w) <= float(params1.init_rate) + 1e-6)
    assert c.std() > 0.3 * float(params1.init_angle)  # genuinely random
    np.testing.assert_allclose(obs[:, 0], 0.0, atol=1e-6)


@pytest.mark.parametrize("robot", ["model2"])
def test_unknown_fields_do_not_leak(robot: str) -> None:
    """Params for another robot pick up that robot's geometry."""
    p = envlib.make_params(envlib.EnvConfig(robot=robot))
    g = read_geometry(load_model(robot))
    assert float(p.controller.upper_len) == pytest.approx(g.upper_len)
    assert float(p.controller.max_joint_speed) == pytest.approx(g.max_joint_speed)


def test_obs_history_holds_the_episodes_past_steps(params1, step_jit, reset_jit) -> None:
    """--obs-history 2: the policy reads the observation, then its last two (observation
    seen, action as -1 / +1), oldest first, zeros before the start; an auto-reset starts
    the fresh episode's empty and keeps the ended episode's in ``policy_final_obs``."""
    params = params1.replace(history=2)
    s0 = reset_jit(jax.random.key(3), params)
    np.testing.assert_array_equal(envlib.policy_obs(s0), np.r_[s0.obs, np.zeros(10)])
    s1 = step_jit(s0, jnp.int32(1), params)
    s2 = step_jit(s1, jnp.int32(0), params)
    want = np.stack([np.r_[s0.obs, 1.0], np.r_[s1.obs, -1.0]])  # (2, 5)
    np.testing.assert_array_equal(s2.past, want)
    np.testing.assert_array_equal(envlib.policy_obs(s2), np.r_[s2.obs, want.ravel()])
    tilt = float(params.angle_limit) + 0.01  # the next step terminates
    fall = s2.replace(data=s2.data.replace(qpos=s2.data.qpos.at[params.pole_qpos].set(tilt)))
    s3 = step_jit(fall, jnp.int32(1), params)
    assert bool(s3.terminated) and int(s3.t) == 0
    np.testing.assert_array_equal(s3.past, np.zeros((2, 5)))  # the fresh episode's
    ended = np.stack([want[1], np.r_[fall.obs, 1.0]])
    np.testing.assert_array_equal(envlib.policy_final_obs(s3), np.r_[s3.final_obs, ended.ravel()])
    assert reset_jit(jax.random.key(3), params1).past is None  # no history: nothing carried
    # Numpy's PastSteps (the exported policy's, played natively) keeps the same steps.
    numpy_past = PastSteps(1, 2)
    for state, action in ((s0, 1), (s1, 0)):
        read = numpy_past.inputs(state.obs[None])[0]  # (4 + 10,)
        np.testing.assert_array_equal(read, envlib.policy_obs(state))
        numpy_past.push(np.asarray(state.obs)[None], np.array([action]))
    np.testing.assert_array_equal(numpy_past.inputs(s2.obs[None])[0], envlib.policy_obs(s2))
    numpy_past.reset(np.array([0]))
    np.testing.assert_array_equal(numpy_past.steps, np.zeros((1, 2, 5)))
