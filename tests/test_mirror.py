"""--mirror: each cell's mirror cell, the mirror-averaged read, the symmetry it rests on."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MJX_TIMEOUT_S

from mjxpend import env as envlib
from mjxpend.config import TrainConfig, preset_config
from mjxpend.policy import RunArrays, mirror_average, mirror_cells, read_policy, run_policy
from mjxpend.qlearning import discretize, mirrored_rows
from mjxpend.stored import RESUMABLE_FIELDS, config_diff, config_from_dict, config_to_dict


def test_the_mirror_cell_holds_the_negated_observation() -> None:
    """Cell s of a table holds obs exactly when cell S - 1 - s holds -obs (any bins)."""
    for bins in ((8, 6, 16, 16), (3, 5, 4, 7)):
        config = TrainConfig(bins=bins)
        ranges = jnp.asarray(config.obs_range, jnp.float32)
        # Inside and beyond the ranges (edge cells clip); never exactly on a cell boundary.
        obs = jax.random.uniform(jax.random.key(1), (500, 4), minval=-1.3, maxval=1.3) * ranges
        cell = jax.vmap(lambda o, b=bins, r=ranges: discretize(o, b, r))
        np.testing.assert_array_equal(cell(-obs), config.n_states - 1 - cell(obs))
        index = np.arange(2 * config.n_states * 2).reshape(-1, 2)  # (K * S, 2), K = 2
        mirrored = mirror_cells(index, config.n_states)
        n = config.n_states
        assert mirrored[0, 0] == index[n - 1, 1] and mirrored[n, 1] == index[2 * n - 1, 0]


def test_mirror_average_is_symmetric_and_swaps_the_action() -> None:
    """The averaged table is its own mirror image, idempotent, and its greedy actions mirror."""
    config = TrainConfig(bins=(4, 2, 6, 6), tables=2)
    q = np.asarray(jax.random.normal(jax.random.key(0), (config.table_rows, 2)), np.float32)
    sym = mirror_average(q, config.n_states)
    np.testing.assert_array_equal(mirror_cells(sym, config.n_states), sym)
    np.testing.assert_array_equal(mirror_average(sym, config.n_states), sym)
    act = np.argmax(sym.reshape(2, -1, 2), -1)  # (K, S)
    np.testing.assert_array_equal(act, 1 - act[:, ::-1])
    np.testing.assert_allclose(sym.sum(), q.sum(), rtol=1e-5)  # an average, not a rescale
    assert not np.array_equal(sym, q)


def test_read_policy_mirrors_by_default_and_not_in_the_presets() -> None:
    """The default reads mirror-averaged; the paper and randomized presets as learned."""
    assert TrainConfig().mirror
    assert not preset_config("paper").mirror and not preset_config("randomized").mirror
    config = TrainConfig(bins=(4, 2, 6, 6), tables=1)
    q = np.asarray(jax.random.normal(jax.random.key(2), (config.table_rows, 2)), np.float32)
    np.testing.assert_array_equal(read_policy(config, q, None), mirror_average(q, config.n_states))
    off = dataclasses.replace(config, mirror=False)
    np.testing.assert_array_equal(read_policy(off, q, None), q)


def test_fill_counts_the_mirror_cells_visits() -> None:
    """Mirrored, a cell never visited but whose mirror cell was is not a rare cell."""
    config = TrainConfig(bins=(4, 2, 6, 6), tables=1, fill_visits=10)
    n = config.n_states
    q = np.zeros((n, 2), np.float32)
    q[: n // 2, 1] = 1.0  # forward in the first half, backward in its mirror (the second)
    q[n // 2 :, 0] = 1.0
    visits = np.zeros((n, 2), np.int32)
    visits[: n // 2] = 100  # only the first half was visited
    read = read_policy(config, q, visits)
    np.testing.assert_array_equal(np.argmax(read, -1), np.argmax(q, -1))
    # Without the mirror the unvisited half is rare: it takes its neighbours' vote.
    unmirrored = read_policy(dataclasses.replace(config, mirror=False), q, visits)
    assert (np.argmax(unmirrored[n // 2 :], -1) == 1).any()


def test_mirror_acting_reads_the_rows_the_policy_reads() -> None:
    """--mirror-acting: the rows training acts on are mirror_average's rows, per table."""
    config = TrainConfig(bins=(4, 2, 6, 6), tables=2)
    n = config.n_states
    q = np.asarray(jax.random.normal(jax.random.key(3), (config.table_rows, 2)), np.float32)
    offset = np.repeat(np.arange(2) * n, 50)  # (B,) 50 envs per table
    s = offset + np.asarray(jax.random.randint(jax.random.key(4), (100,), 0, n))  # (B,)
    rows = mirrored_rows(jnp.asarray(q), jnp.asarray(s), n)
    np.testing.assert_allclose(np.asarray(rows), mirror_average(q, n)[s], rtol=1e-6)
    assert not np.allclose(np.asarray(rows), q[s])
    assert not TrainConfig().mirror_acting  # the default trains on its own rows


def test_stored_configs_before_mirror_read_their_tables_as_learned() -> None:
    """A checkpoint's config written before --mirror existed reads without it; resumes."""
    stored = config_to_dict(TrainConfig())
    del stored["mirror"]
    old = config_from_dict(stored)
    assert not old.mirror
    assert config_from_dict(config_to_dict(TrainConfig())).mirror
    assert "mirror" in RESUMABLE_FIELDS and config_diff(old, TrainConfig()) == []


def test_the_selected_table_is_read_mirrored_once() -> None:
    """run_policy: a selected table stored mirrored comes back unchanged, else mirrored."""
    config = TrainConfig(bins=(4, 2, 6, 6), tables=1, select_every=5)
    q = np.asarray(jax.random.normal(jax.random.key(3), (config.table_rows, 2)), np.float32)
    sym = mirror_average(q, config.n_states)
    flat = {"q": q, "best_q": sym, "best_score": np.float32(0.9), "best_env_step": 8}
    np.testing.assert_array_equal(run_policy(config, RunArrays.of(flat)).params, sym)
    raw = {**flat, "best_q": q}
    np.testing.assert_array_equal(run_policy(config, RunArrays.of(raw)).params, sym)
    last = run_policy(config, RunArrays.of(flat), "last")
    np.testing.assert_array_equal(last.params, sym)
    assert last.description == "last table, mirror-averaged"


COMPARED_STEPS = 60  # control steps, 0.3 s


@pytest.mark.timeout(MJX_TIMEOUT_S)
def test_the_task_is_mirror_symmetric(params1, step_jit, reset_jit) -> None:
    """From a mirrored start, mirrored actions give the mirrored (x, v, c, w) within 2 %.

    What ``--mirror`` rests on: the robot, its controller and the pole behave the same
    fore and aft (the settled torso pitch is the one thing not mirrored).
    """
    p = params1

    def mirrored(s: envlib.State) -> envlib.State:
        qpos, qvel = s.data.qpos, s.data.qvel
        torso_pitch = s.obs[2] - qpos[p.pole_qpos]  # c = torso pitch + hinge
        torso_rate = s.obs[3] - qvel[p.pole_dof]
        data = s.data.replace(
            qpos=qpos.at[p.pole_qpos].set(-s.obs[2] - torso_pitch),
            qvel=qvel.at[p.pole_dof].set(-s.obs[3] - torso_rate),
        )
        obs = envlib.observe(data, p)
        return s.replace(data=data, obs=obs, final_obs=obs)

    actions = np.random.default_rng(0).integers(0, 2, 200)
    for k in range(2):
        a = reset_jit(jax.random.key(k), p)
        b = mirrored(a)
        np.testing.assert_allclose(np.asarray(b.obs), -np.asarray(a.obs), atol=1e-7)
        path_a, path_b = [np.asarray(a.obs)], [np.asarray(b.obs)]
        for act in actions:
            a, b = step_jit(a, jnp.int32(act), p), step_jit(b, jnp.int32(1 - act), p)
            if bool(a.terminated | a.truncated | b.terminated | b.truncated):
                break
            path_a.append(np.asarray(a.obs))
            path_b.append(np.asarray(b.obs))
        obs_a, obs_b = np.array(path_a), np.array(path_b)  # (T, 4) each
        assert len(obs_a) > COMPARED_STEPS  # long enough for the pole to move a lot
        scale = np.abs(obs_a).max(axis=0)  # (4,) SI units
        # Over the first 0.3 s: the unstable pole amplifies any difference (float
        # rounding, the torso's settled pitch) the longer the paths run.
        gap = np.abs(obs_a + obs_b)[:COMPARED_STEPS].max(axis=0)  # (4,)
        assert (gap <= 0.02 * scale).all()
