"""Randomized physics (``--randomize``): per-env and per-episode draws inside their ranges,
sensing and delay that reach the policy and not the true state, the study's shared starts.

One randomized batched step (``SMALL`` envs of model1) is compiled once for the module;
every test here that steps reuses it with ranges of the same shapes. Its compile takes
30-130 s on this machine, so the stepping tests are marked slow.
"""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MJX_TIMEOUT_S, SMALL

from mjxpend import env as envlib
from mjxpend import perturb, randomize, study
from mjxpend.config import ConfigError, TrainConfig, validate
from mjxpend.env import EnvConfig
from mjxpend.randomize import Physics

pytestmark = pytest.mark.timeout(MJX_TIMEOUT_S)


@pytest.fixture(scope="module")
def rand() -> SimpleNamespace:
    """Randomized model1 params and their jitted batch reset and step."""
    config = EnvConfig(robot="model1", randomize=True)
    params = envlib.make_params(config)
    return SimpleNamespace(
        config=config,
        params=params,
        reset=jax.jit(jax.vmap(envlib.reset, in_axes=(0, None))),
        step=jax.jit(jax.vmap(envlib.step, in_axes=(0, 0, None))),
    )


def _in_range(phys: Physics, spec: randomize.RangeSpec) -> None:
    for name in randomize.FACTOR_FIELDS:
        lo, hi = getattr(spec, name)
        v = np.asarray(getattr(phys, name))
        assert np.all((v >= lo) & (v <= hi)), name
    noise, bias = np.asarray(phys.noise), np.asarray(phys.bias)
    assert np.all((noise >= 0) & (noise <= np.asarray(spec.noise, np.float32)))
    assert np.all(np.abs(bias) <= np.asarray(spec.bias, np.float32))
    delay = np.asarray(phys.delay)
    assert np.all((delay >= 0) & (delay <= spec.max_delay))


def test_draws_stay_inside_ranges_and_cover_them(rand: SimpleNamespace) -> None:
    """Many resets: every field inside its range, spread over it, every delay value drawn."""
    state = rand.reset(jax.random.split(jax.random.key(0), 512), rand.params)
    spec = rand.config.range_spec()
    _in_range(state.rand.physics, spec)
    for name in randomize.FACTOR_FIELDS:
        lo, hi = getattr(spec, name)
        v = np.asarray(getattr(state.rand.physics, name))
        assert v.min() < lo + 0.1 * (hi - lo) and v.max() > hi - 0.1 * (hi - lo), name
    assert set(np.asarray(state.rand.physics.delay).tolist()) == set(range(spec.max_delay + 1))
    # The start tilt and rate are the nominal env's: the draw has keys of its own.
    nominal = envlib.make_params(dataclasses.replace(rand.config, randomize=False))
    plain = jax.vmap(envlib.reset, in_axes=(0, None))(
        jax.random.split(jax.random.key(0), 4), nominal
    )
    np.testing.assert_array_equal(plain.obs, state.obs[:4])
    assert plain.rand is None


@pytest.mark.slow  # compiles the randomized batched step (30-130 s)
def test_physics_differs_per_env_and_per_episode(rand: SimpleNamespace) -> None:
    """Each env has its own draw, kept within the episode; the auto-reset draws anew."""
    state = rand.reset(jax.random.split(jax.random.key(1), SMALL), rand.params)
    first = state.rand.physics
    for name in randomize.FACTOR_FIELDS:
        assert np.unique(np.asarray(getattr(first, name))).size == SMALL, name
    actions = jnp.zeros(SMALL, jnp.int32)
    for _ in range(2):
        state = rand.step(state, actions, rand.params)
        # Within the episode the draw stays.
        np.testing.assert_array_equal(state.rand.physics.pole_mass, first.pole_mass)
    # A zero tilt limit ends every episode on this step (a traced field: no recompile).
    state = rand.step(state, actions, rand.params.replace(angle_limit=jnp.float32(0.0)))
    assert np.all(np.asarray(state.terminated)) and np.all(np.asarray(state.t) == 0)
    second = state.rand.physics
    _in_range(second, rand.config.range_spec())
    for name in randomize.FACTOR_FIELDS:
        assert np.all(np.asarray(getattr(second, name)) != np.asarray(getattr(first, name)))


def test_physics_reaches_the_model() -> None:
    """Each factor scales the intended model or controller fields, and only those."""
    params = envlib.make_params(EnvConfig(robot="model1"))
    ids = envlib.body_ids(envlib.load_model("model1"), _geom())
    p = randomize.nominal().replace(
        pole_mass=jnp.float32(2.0),
        pole_length=jnp.float32(1.5),
        torso_mass=jnp.float32(1.25),
        friction=jnp.float32(0.5),
        gain=jnp.float32(0.6),
        joint_speed=jnp.float32(0.7),
    )
    new = envlib.with_physics(params, p, ids)
    m0, m1 = params.model, new.model
    pole, torso = ids.pole, ids.torso
    assert float(m1.body_mass[pole]) == pytest.approx(2.0 * float(m0.body_mass[pole]))
    assert float(m1.body_mass[torso]) == pytest.approx(1.25 * float(m0.body_mass[torso]))
    np.testing.assert_allclose(m1.body_ipos[pole], 1.5 * np.asarray(m0.body_ipos[pole]))
    ratio = np.asarray(m1.body_inertia[pole]) / np.asarray(m0.body_inertia[pole])
    np.testing.assert_allclose(sorted(ratio), [2.0, 2.0 * 1.5**2, 2.0 * 1.5**2], rtol=1e-5)
    np.testing.assert_allclose(m1.geom_friction[:, 0], 0.5 * np.asarray(m0.geom_friction[:, 0]))
    np.testing.assert_allclose(m1.geom_friction[:, 1:], m0.geom_friction[:, 1:])
    gain0, bias0 = np.asarray(m0.actuator_gainprm), np.asarray(m0.actuator_biasprm)
    np.testing.assert_allclose(m1.actuator_gainprm[:, 0], 0.6 * gain0[:, 0])
    np.testing.assert_allclose(m1.actuator_biasprm[:, 1:3], 0.6 * bias0[:, 1:3])
    np.testing.assert_allclose(
        new.controller.max_joint_speed, 0.7 * np.asarray(params.controller.max_joint_speed)
    )
    # The nominal draw changes nothing.
    same = envlib.with_physics(params, randomize.nominal(), ids).model
    for field in ("body_mass", "body_inertia", "body_ipos", "geom_friction", "actuator_biasprm"):
        np.testing.assert_array_equal(getattr(same, field), getattr(m0, field))


def _geom():
    from mjxpend.robot import load_model, read_geometry

    return read_geometry(load_model("model1"))


def _fixed(params: envlib.EnvParams, **fields: object) -> envlib.EnvParams:
    """``params`` whose every episode gets exactly the nominal physics but ``fields``."""
    p = randomize.nominal().replace(**{k: jnp.asarray(v) for k, v in fields.items()})
    r = params.randomize
    return params.replace(randomize=randomize.fixed(p, r.bodies, r.max_delay))


def _run(rand: SimpleNamespace, params: envlib.EnvParams, actions: np.ndarray) -> list:
    """States after each of ``actions`` (T, B) from the same starts (no episode ends)."""
    state = rand.reset(jax.random.split(jax.random.key(2), SMALL), params)
    out = [state]
    for a in actions:
        state = rand.step(state, jnp.asarray(a, jnp.int32), params)
        out.append(state)
    return out


@pytest.mark.slow  # compiles the randomized batched step (30-130 s)
def test_noise_and_bias_reach_the_policy_not_the_true_state(rand: SimpleNamespace) -> None:
    """Sensing changes what the policy sees by bias + noise; the true state is untouched."""
    actions = np.random.default_rng(0).integers(0, 2, (6, SMALL))
    noise = np.array([1e-3, 1e-2, 2e-3, 2e-2], np.float32)
    bias = np.array([2e-3, -1e-2, 3e-3, 0.05], np.float32)
    clean = _run(rand, _fixed(rand.params), actions)
    sensed = _run(rand, _fixed(rand.params, noise=noise, bias=bias), actions)
    errors = []
    for c, s in zip(clean, sensed, strict=True):
        np.testing.assert_array_equal(c.obs, s.obs)  # the true observation
        np.testing.assert_array_equal(c.data.qpos, s.data.qpos)
        np.testing.assert_array_equal(c.rand.obs, c.obs)  # no noise: the policy sees the truth
        np.testing.assert_array_equal(envlib.policy_obs(s), s.rand.obs)
        errors.append(np.asarray(s.rand.obs - s.obs) - bias)  # (B, 4) the noise
    errors = np.concatenate(errors)  # (T * B, 4)
    assert np.all(np.abs(errors.mean(axis=0)) < 4 * noise / np.sqrt(len(errors)) + 1e-6)
    np.testing.assert_allclose(errors.std(axis=0), noise, rtol=0.35)


@pytest.mark.slow  # compiles the randomized batched step (30-130 s)
def test_delay_shifts_the_applied_actions(rand: SimpleNamespace) -> None:
    """With delay d the true trajectory is that of the actions shifted by d steps."""
    actions = np.random.default_rng(1).integers(0, 2, (6, SMALL))
    d = rand.params.randomize.max_delay
    delayed = _run(rand, _fixed(rand.params, delay=np.int32(d)), actions)
    first = np.tile(np.asarray(randomize.initial_pending(d))[:, None], (1, SMALL))  # (d, B)
    shifted = np.concatenate([first, actions[:-d]])
    direct = _run(rand, _fixed(rand.params), shifted)
    for a, b in zip(delayed, direct, strict=True):
        np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
        np.testing.assert_array_equal(a.obs, b.obs)
    # Without a delay the actions act at once: the trajectories part.
    assert not np.array_equal(_run(rand, _fixed(rand.params), actions)[-1].obs, delayed[-1].obs)


def test_randomize_ranges_are_validated() -> None:
    """Bad ranges are one ConfigError naming the flag; the defaults pass."""
    validate(TrainConfig(env=EnvConfig(randomize=True)))
    for field, value, flag in (
        ("rand_pole_mass", (2.0, 1.0), "--rand-pole-mass"),
        ("rand_friction", (0.0, 1.0), "--rand-friction"),
        ("rand_noise", (0.1, 0.1, -0.1, 0.1), "--rand-noise"),
        ("rand_bias", (0.1, 0.1), "--rand-bias"),
        ("rand_max_delay", -1, "--rand-max-delay"),
    ):
        with pytest.raises(ConfigError, match=flag):
            validate(TrainConfig(env=EnvConfig(randomize=True, **{field: value})))


def test_nominal_env_state_has_no_randomized_part() -> None:
    """Without --randomize nothing of it is in the params or the state (no new leaves)."""
    params = envlib.make_params(EnvConfig(robot="model1"))
    assert params.randomize is None
    state = jax.eval_shape(envlib.reset, jax.random.key(0), params)
    assert state.rand is None


def test_study_cells_share_the_nominal_and_cover_every_value() -> None:
    """The model-error grid: one nominal cell shared by every factor, one cell per value."""
    table = perturb.model_factors("model1")
    unique, index = perturb.cells(table)
    assert unique[0] is None
    assert sum(len(f.values) for f in table) == sum(len(r) for r in index)
    for factor, row in zip(table, index, strict=True):
        for value, c in zip(factor.values, row, strict=True):
            assert (c == 0) == (value == factor.nominal)
            if c:
                assert unique[c] == (factor.name, value)
    params = envlib.make_params(EnvConfig(robot="model1"))
    perts = perturb.grid(jax.random.key(0), params, table, episodes=2)
    assert perts.push.shape == (2 * len(unique),)
    phys = perts.physics
    for c, cell in enumerate(unique):
        rows = slice(2 * c, 2 * c + 2)
        changed = [
            f.name
            for f in dataclasses.fields(Physics)
            if not np.array_equal(
                np.asarray(getattr(phys, f.name))[rows],
                np.broadcast_to(np.asarray(getattr(randomize.nominal(), f.name)),
                                np.asarray(getattr(phys, f.name))[rows].shape),
            )
        ]  # fmt: skip
        assert changed == ([] if cell is None else [cell[0]])


def test_informed_lqr_knows_length_bias_and_delay() -> None:
    """The re-designed LQR: gain of the true length, the bias removed, a d-step prediction."""
    from mjxpend.lqr import linear_model, lqr_gain

    table = perturb.model_factors("model1")
    params = envlib.make_params(EnvConfig(robot="model1"))
    perts = perturb.grid(jax.random.key(0), params, table, episodes=1)
    length, dt = 0.6, 0.005
    known = study.informed(perts, length, dt)
    unique, _ = perturb.cells(table)
    for c, cell in enumerate(unique):
        name, value = cell if cell is not None else ("", 0.0)
        want_len = length * (value if name == "pole_length" else 1.0)
        np.testing.assert_allclose(known.gain[c], lqr_gain(want_len, dt), rtol=1e-6)
        d = int(value) if name == "delay" else 0
        a, _ = linear_model(want_len, 9.81, dt)
        np.testing.assert_allclose(known.predict[c], np.linalg.matrix_power(a, d), rtol=1e-5)
        want_bias = value * np.asarray(perturb.BIAS_REF) if name == "bias" else np.zeros(4)
        np.testing.assert_allclose(known.bias[c], want_bias, rtol=1e-6)


@pytest.mark.slow
def test_study_runs_every_controller_on_the_same_starts() -> None:
    """A tiny study: every controller meets the same starts; the nominal cell is shared."""
    from mjxpend.config import TrainConfig
    from mjxpend.lqr import lqr_gain
    from mjxpend.policy import mixed_policy, policy_params

    cfg = TrainConfig(env=EnvConfig(robot="model1", max_steps=20))
    params = envlib.make_params(cfg.env)
    geom = _geom()
    gain = lqr_gain(geom.pole_length, float(params.control_dt))
    q = np.random.default_rng(0).normal(size=(cfg.table_rows, 2)).astype(np.float32)
    controllers = {
        "qlearning": policy_params(cfg, q, gain, "qlearning"),
        "lqr": policy_params(cfg, None, gain, "lqr"),
        "lqr_informed": "lqr_informed",
    }
    small = tuple(
        dataclasses.replace(f, values=f.values[:2])
        for f in perturb.model_factors("model1")
        if f.name in ("pole_length", "delay")
    )
    _, results, starts = study.run_study(
        mixed_policy(cfg), controllers, params, geom, 1.0, 3, 0, lambda _: None,
        table=small, with_starts=True,
    )  # fmt: skip
    first = starts["qlearning"]  # (N, 4)
    assert first.shape == (3 * len(perturb.cells(small)[0]), 4)
    for name in controllers:
        np.testing.assert_array_equal(starts[name], first)
    # Each cell repeats the same 3 starts, which differ from each other.
    cells = first.reshape(-1, 3, 4)
    np.testing.assert_array_equal(cells, np.broadcast_to(cells[:1], cells.shape))
    assert np.unique(cells[0, :, 2]).size == 3
    for name in controllers:
        assert set(results[name]) == {"pole_length", "delay"}
    # Where the re-designed LQR equals the nominal one (delay 0), so do the numbers.
    assert (
        results["lqr_informed"]["delay"]["success_rate"][0]
        == (results["lqr"]["delay"]["success_rate"][0])
    )


@pytest.mark.slow
def test_randomized_training_run_checkpoints_and_resumes(tmp_path) -> None:
    """A tiny --randomize run: per-env draws in the checkpoint, resume bit for bit."""
    from helpers import tiny_config

    from mjxpend import checkpoint
    from mjxpend.run import run

    env = EnvConfig(robot="model1", randomize=True, max_steps=40)
    a, b = tmp_path / "a", tmp_path / "b"
    run(tiny_config(a, env=env, total_steps=8 * 25 * 2), progress=False, final_eval=0)
    run(tiny_config(a, env=env, total_steps=8 * 25 * 4, resume=True), progress=False, final_eval=0)
    run(tiny_config(b, env=env, total_steps=8 * 25 * 4), progress=False, final_eval=0)
    _, fa, _, _ = checkpoint.load(a, None)
    _, fb, _, _ = checkpoint.load(b, None)
    np.testing.assert_array_equal(fa["q"], fb["q"])
    masses = fa["env_state_rand_physics_pole_mass"]  # (B,)
    assert np.unique(masses).size == SMALL
    lo, hi = env.rand_pole_mass
    assert np.all((masses >= lo) & (masses <= hi))
