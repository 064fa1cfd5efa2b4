"""Q-learning pieces alone: discretiser, epsilon-greedy, scatter TD update, solve window."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxpend.config import TrainConfig
from mjxpend.qlearning import (
    cell_centres,
    discretize,
    nstep_targets,
    select_action,
    td_targets,
    td_update,
)
from mjxpend.trainer import hyper_from_config, schedules, update_recent

BINS = (2, 3, 4, 5)
RANGES = jnp.array([1.0, 1.0, 2.0, 0.5])


def test_discretize_edges_and_clipping() -> None:
    """Cells split the range evenly; values past the range land in the edge cells."""
    assert int(discretize(jnp.array([-0.5, -1.0, -2.0, -0.5]), BINS, RANGES)) == 0
    far_low = jnp.array([-9.0, -9.0, -9.0, -9.0])
    far_high = jnp.array([9.0, 9.0, 9.0, 9.0])
    assert int(discretize(far_low, BINS, RANGES)) == 0
    assert int(discretize(far_high, BINS, RANGES)) == int(np.prod(BINS)) - 1
    # Upper boundary of the range belongs to the last cell (clipped), not past it.
    at_edge = jnp.array([1.0, 1.0, 2.0, 0.5])
    assert int(discretize(at_edge, BINS, RANGES)) == int(np.prod(BINS)) - 1
    # 0 on an even bin count sits at the start of the upper-middle cell.
    idx = discretize(jnp.array([0.0, 0.0, 0.0, 0.0]), BINS, RANGES)
    assert tuple(int(i) for i in np.unravel_index(int(idx), BINS)) == (1, 1, 2, 2)
    # Just below a boundary stays in the lower cell.
    idx = discretize(jnp.array([-1e-4, 0.0, 0.0, 0.0]), BINS, RANGES)
    assert np.unravel_index(int(idx), BINS)[0] == 0
    assert int(discretize(jnp.array([jnp.nan, 0.0, 0.0, 0.0]), BINS, RANGES)) >= 0


def test_cell_centres_are_the_middle_of_discretize_cells() -> None:
    """Centre i lies in cell i, half a cell from either edge of it."""
    centres = cell_centres(BINS, tuple(float(r) for r in RANGES))  # (S, 4)
    assert centres.shape == (int(np.prod(BINS)), 4)
    cells = jax.vmap(lambda o: discretize(o, BINS, RANGES))(jnp.asarray(centres, jnp.float32))
    np.testing.assert_array_equal(np.asarray(cells), np.arange(len(centres)))
    width = 2 * np.asarray(RANGES) / np.asarray(BINS)  # (4,) cell size
    np.testing.assert_allclose(centres[0], -np.asarray(RANGES) + width / 2, rtol=1e-6)
    np.testing.assert_allclose(centres[-1], np.asarray(RANGES) - width / 2, rtol=1e-6)


def test_epsilon_greedy_statistics() -> None:
    """With epsilon e, the greedy action is taken with probability 1 - e/2 (2 actions)."""
    q_row = jnp.array([0.0, 1.0])
    keys = jax.random.split(jax.random.key(0), 20_000)
    pick = jax.jit(jax.vmap(select_action, in_axes=(0, None, None)))
    for eps in (0.0, 0.2, 1.0):
        actions = np.asarray(pick(keys, q_row, jnp.float32(eps)))
        greedy = np.mean(actions == 1)
        assert greedy == pytest.approx(1 - eps / 2, abs=0.015)


def test_td_targets_terminated_vs_truncated() -> None:
    """Termination does not bootstrap; truncation does."""
    q = jnp.array([[1.0, 3.0], [5.0, 2.0]])
    nxt = jnp.array([1, 1])
    reward = jnp.array([1.0, 1.0])
    terminated = jnp.array([True, False])  # second: truncated (or alive) -> bootstrap
    target = td_targets(q, reward, nxt, terminated, jnp.float32(0.9))
    np.testing.assert_allclose(np.asarray(target), [1.0, 1.0 + 0.9 * 5.0])


def test_scatter_update_matches_hand_computed_with_duplicates() -> None:
    """A cell hit n times moves like n eq. 5 steps towards the mean of its targets."""
    q = jnp.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]])
    state = jnp.array([0, 0, 1, 0, 2])
    action = jnp.array([1, 1, 0, 0, 1])
    target = jnp.array([3.0, 5.0, 6.0, 2.0, 9.0])
    mask = jnp.array([True, True, True, True, False])
    new, count = td_update(q, state, action, target, jnp.float32(0.5), mask)
    want = np.array(q)
    want[0, 1] = 1.0 + (1 - 0.5**2) * (4.0 - 1.0)  # two hits towards their mean target 4
    want[1, 0] = 2.0 + 0.5 * (6.0 - 2.0)
    want[0, 0] = 0.0 + 0.5 * (2.0 - 0.0)
    np.testing.assert_allclose(np.asarray(new), want)  # masked (2, 1) untouched
    np.testing.assert_array_equal(np.asarray(count), [[1, 2], [1, 0], [0, 0]])
    twice = 1.0 + 0.5 * (4.0 - 1.0)  # the same as two eq. 5 updates in a row
    assert float(new[0, 1]) == pytest.approx(twice + 0.5 * (4.0 - twice))


def test_count_alpha_keeps_rare_cells_at_the_sample_average() -> None:
    """With visits, a cell moves at least n/(visits+1+n) of the way; busy cells keep alpha."""
    q = jnp.array([[0.0, 10.0], [2.0, 3.0]])
    state = jnp.array([0, 0, 1])
    action = jnp.array([1, 1, 0])
    target = jnp.array([13.0, 17.0, 6.0])
    visits = jnp.array([[0, 2], [1000, 0]], dtype=jnp.int32)
    alpha = jnp.float32(0.01)
    new, _ = td_update(q, state, action, target, alpha, visits=visits)
    want = np.array(q)
    # (0, 1): 2 earlier updates plus the initial value = 3 samples of mean 10; two new
    # samples of mean 15 make the 5-sample average 12.
    want[0, 1] = (3 * 10.0 + 13.0 + 17.0) / 5
    # (1, 0): after 1000 updates the sample-average rate 1/1002 is below alpha.
    want[1, 0] = 2.0 + 0.01 * (6.0 - 2.0)
    np.testing.assert_allclose(np.asarray(new), want, rtol=1e-6)
    plain, _ = td_update(q, state, action, target, alpha)
    assert float(plain[0, 1]) == pytest.approx(10.0 + (1 - 0.99**2) * 5.0)


def test_single_transition_is_paper_eq5() -> None:
    """One transition reproduces Q += alpha [r + gamma max Q(s') - Q]."""
    q = jnp.array([[0.5, 1.0], [2.0, 4.0]])
    target = td_targets(q, jnp.array([1.0]), jnp.array([1]), jnp.array([False]), 0.99)
    new, _ = td_update(q, jnp.array([0]), jnp.array([0]), target, jnp.float32(0.1))
    assert float(new[0, 0]) == pytest.approx(0.5 + 0.1 * (1.0 + 0.99 * 4.0 - 0.5))


def test_solved_window_counts_in_completion_order() -> None:
    """The window rolls over completions in env order and finds the first solving one."""
    recent = jnp.full((4,), 300.0)
    done = jnp.array([True, False, True, True])
    returns = jnp.array([500.0, 0.0, 500.0, 100.0])
    new, first = update_recent(recent, jnp.int32(10), done, returns, 400.0)
    np.testing.assert_allclose(np.asarray(new), [300.0, 500.0, 500.0, 100.0])
    # Windows: [300,300,300,500]=350, [300,300,500,500]=400 -> solved at episode 12.
    assert int(first) == 12
    _, first = update_recent(recent, jnp.int32(1), done, returns, 400.0)
    assert int(first) == 0  # fewer than 4 episodes in total: not a full window yet


def test_schedules_reach_their_floor() -> None:
    """The exponential decays start at 1 and end at the floor (epsilon and alpha)."""
    config = TrainConfig(eps_decay_steps=100, alpha_decay_steps=200)
    hyper = hyper_from_config(config)
    epsilon, alpha = schedules(config)
    assert float(epsilon(jnp.int32(0), hyper)) == pytest.approx(1.0)
    assert float(alpha(jnp.int32(0), hyper)) == pytest.approx(1.0)
    assert float(epsilon(jnp.int32(100), hyper)) == pytest.approx(config.eps_final, abs=1e-2)
    assert float(epsilon(jnp.int32(10_000), hyper)) == pytest.approx(config.eps_final)
    assert float(alpha(jnp.int32(10_000), hyper)) == pytest.approx(config.alpha_final)
    mid = float(epsilon(jnp.int32(50), hyper))
    # Exponential: 1 % of the span left at the end, 10 % at half of it.
    assert mid == pytest.approx(config.eps_final + (1 - config.eps_final) * 0.1, rel=1e-4)


def test_nstep_targets_hand_computed() -> None:
    """n-step returns stop at an episode end; terminations do not bootstrap, truncations do."""
    q = jnp.array([[1.0, 2.0], [4.0, 3.0], [0.0, 5.0]])
    g = 0.5
    # Three envs, windows of 3 steps (rows: oldest first).
    reward = jnp.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    terminated = jnp.array([[False, True, False], [False, False, False], [False, False, False]])
    truncated = jnp.array([[False, False, False], [False, False, True], [False, False, False]])
    done = terminated | truncated
    nxt = jnp.array([[0, 1, 2], [1, 0, 2], [2, 1, 0]])
    target = nstep_targets(q, reward, terminated, done, nxt, g)
    want = [
        1 + g + g**2 + g**3 * 5.0,  # env 0: full window, bootstrap max Q(2) = 5 at gamma^3
        1.0,  # env 1: terminated at the first step, no bootstrap, later steps ignored
        1 + g + g**2 * 5.0,  # env 2: truncated at step 1, bootstrap max Q(2) at gamma^2
    ]
    np.testing.assert_allclose(np.asarray(target), want, rtol=1e-6)
    # A window of one is the one-step target.
    one = nstep_targets(q, reward[:1], terminated[:1], done[:1], nxt[:1], g)
    np.testing.assert_allclose(
        np.asarray(one), np.asarray(td_targets(q, reward[0], nxt[0], terminated[0], g))
    )
