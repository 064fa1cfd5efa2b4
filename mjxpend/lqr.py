"""LQR baseline: a classical controller acting through the same two actions.

The pole is linearised as a uniform rod on a pivot that the body accelerates:
``c'' = (3 g / 2 L) c - (3 / 2 L) a``, with the body acceleration ``a`` as input and
state ``(x, v, c, w)``. A discrete LQR gain ``K`` gives the desired acceleration
``a = -K s``; the policy moves forward when that is positive and backward otherwise
(the sign of the LQR command, the only choice the 2-action space allows).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_Q: tuple[float, float, float, float] = (10000.0, 1000.0, 1000.0, 10.0)
DEFAULT_R: float = 1.0


def linear_model(pole_length: float, gravity: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation (A (4,4), B (4,1)) of the pole-on-body model."""
    k = 1.5 / pole_length
    a_c = np.array(
        [[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, k * gravity, 0]], dtype=np.float64
    )
    b_c = np.array([[0.0], [1.0], [0.0], [-k]])
    # Matrix exponential of the augmented system by scaling and squaring of a Taylor series.
    n = 4
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = a_c * dt
    aug[:n, n:] = b_c * dt
    sq = 8
    m = aug / 2**sq
    expm = np.eye(n + 1)
    term = np.eye(n + 1)
    for i in range(1, 20):
        term = term @ m / i
        expm = expm + term
    for _ in range(sq):
        expm = expm @ expm
    return expm[:n, :n], expm[:n, n:]


def dlqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Discrete LQR gain (1, 4) by iterating the Riccati equation to convergence."""
    p = q.copy()
    for _ in range(100_000):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p_next = q + a.T @ p @ (a - b @ k)
        if np.max(np.abs(p_next - p)) < 1e-10 * max(1.0, np.max(np.abs(p))):
            p = p_next
            break
        p = p_next
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


def lqr_gain(
    pole_length: float,
    dt: float,
    gravity: float = 9.81,
    q: tuple[float, ...] = DEFAULT_Q,
    r: float = DEFAULT_R,
) -> jax.Array:
    """LQR gain (4,) for a robot with the given pole length and control period."""
    a, b = linear_model(pole_length, gravity, dt)
    k = dlqr(a, b, np.diag(q), np.array([[r]]))
    return jnp.asarray(k[0], dtype=jnp.float32)


def lqr_action(obs: jax.Array, gain: jax.Array) -> jax.Array:
    """Action (int32) of the LQR-sign policy for one observation (4,); the rest of a
    policy input with ``--obs-history`` (4 + 5H,) it does not read."""
    return (-(gain @ obs[: gain.shape[-1]]) > 0).astype(jnp.int32)
