"""Policies played in numpy, as an export file holds them and the native backend plays them.

``export`` builds these from a file's arrays; ``nativeeval`` plays them in MuJoCo C. A
policy maps its inputs (..., 4 + 5H) to actions (...) (0 backward, 1 forward); H = 0
but for a network trained with ``--obs-history H``, whose past steps ``PastSteps`` keeps.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mjxpend.task import PAST_STEP_DIM

# Policy inputs (..., 4 + 5H) -> actions (...); H = 0 but for a history network.
NumpyPolicy = Callable[[np.ndarray], np.ndarray]


def table_act(
    action: np.ndarray, bins: tuple[int, ...], obs_range: tuple[float, ...]
) -> NumpyPolicy:
    """Numpy policy of per-cell actions (S,): ``qlearning.discretize`` in float32, as JAX."""
    n = np.asarray(bins, np.float32)  # (4,)
    r = np.asarray(obs_range, np.float32)  # (4,)

    def act(obs: np.ndarray) -> np.ndarray:
        frac = (np.asarray(obs, np.float32) + r) / (2 * r)  # (..., 4)
        frac = np.where(np.isfinite(frac), frac, np.float32(0))
        cell = np.clip(np.floor(frac * n), 0, n - 1).astype(np.int64)  # (..., 4)
        return action[np.ravel_multi_index(tuple(np.moveaxis(cell, -1, 0)), bins)]

    return act


def lqr_act(gain: np.ndarray) -> NumpyPolicy:
    """Numpy LQR-sign policy (``lqr.lqr_action``): forward when ``-gain @ obs > 0``."""
    g = np.asarray(gain, np.float32)  # (4,)
    return lambda obs: (-(np.asarray(obs, np.float32) @ g) > 0).astype(np.uint8)


def network_act(
    arrays: dict[str, np.ndarray], hidden: list[int], obs_range: list[float]
) -> NumpyPolicy:
    """Numpy greedy policy of an exported actor: ``NetworkApply``'s forward pass."""
    scale = np.asarray(obs_range, np.float32)  # (F,) F = 4 + 5H
    layers = [
        (arrays[f"layer_{i}.kernel"], arrays[f"layer_{i}.bias"]) for i in range(len(hidden) + 1)
    ]

    def act(obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, np.float32) / scale  # (..., F)
        for kernel, bias in layers[:-1]:
            x = np.tanh(x @ kernel + bias)  # (..., width)
        logits = x @ layers[-1][0] + layers[-1][1]  # (..., 2)
        return np.argmax(logits, axis=-1).astype(np.uint8)  # ties: backward, as argmax in JAX

    return act


class PastSteps:
    """The last H steps of ``E`` episodes in numpy, as ``env.push_past`` keeps them on MJX.

    Each step is the observation the policy read and its action as -1 (backward) or +1
    (forward), oldest first, zeros before an episode's start. ``inputs`` is what a
    history network reads; with H = 0 it is the observation itself.
    """

    def __init__(self, episodes: int, history: int) -> None:
        self.steps = np.zeros((episodes, history, PAST_STEP_DIM), np.float32)  # (E, H, 5)

    def inputs(self, obs: np.ndarray) -> np.ndarray:
        """The policy's inputs (E, 4 + 5H): ``obs`` (E, 4), then the past steps flattened."""
        flat = self.steps.reshape(len(self.steps), -1)  # (E, 5H)
        return np.concatenate([np.asarray(obs, np.float32), flat], axis=1)

    def push(self, obs: np.ndarray, action: np.ndarray) -> None:
        """Record that the policy read ``obs`` (E, 4) and chose ``action`` (E,) of 0 / 1."""
        if self.steps.shape[1] == 0:
            return
        move = 2.0 * np.asarray(action, np.float32) - 1.0  # (E,) -1 backward, +1 forward
        now = np.concatenate([np.asarray(obs, np.float32), move[:, None]], axis=1)  # (E, 5)
        self.steps = np.concatenate([self.steps[:, 1:], now[:, None]], axis=1)

    def reset(self, rows: np.ndarray) -> None:
        """Empty the past of episodes ``rows`` (fresh starts)."""
        self.steps[rows] = 0.0
