"""The neural policy's network: a flax MLP on the scaled observation, and its greedy apply.

``NetworkApply`` is the policy apply of a network run (``policy.run_policy``): hashable by
value (its layer sizes and observation scales), so one compiled rollout serves every
checkpoint of a shape, as ``policy.TableApply`` does for tables. The observation is
divided by fixed scales (``--obs-range``, the table's binned half-widths), not by running
statistics: the scales are known and a fixed map keeps a checkpoint self-contained.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mjxpend.ppoconfig import PPOConfig
from mjxpend.task import OBS_DIM, PAST_STEP_DIM, EnvConfig

ACTIONS = 2  # 0: body backward, 1: forward (env.py)


class MLP(nn.Module):
    """Tanh MLP: ``hidden`` layers then a linear head of ``out`` units."""

    hidden: tuple[int, ...]
    out: int
    head_scale: float = 1.0  # orthogonal init scale of the head (0.01: a near-uniform policy)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """(..., in) -> (..., out)."""
        for width in self.hidden:
            dense = nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)))
            x = nn.tanh(dense(x))
        head = nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.head_scale))
        return head(x)


def actor(hidden: Sequence[int]) -> MLP:
    """The policy network: 2 logits; a small head starts it near a fair coin."""
    return MLP(tuple(hidden), ACTIONS, head_scale=0.01)


def critic(hidden: Sequence[int]) -> MLP:
    """The value network: one output."""
    return MLP(tuple(hidden), 1, head_scale=1.0)


def scaled(obs: jax.Array, obs_scale: Sequence[float]) -> jax.Array:
    """The network's input: the policy's input (..., F) over its fixed scales (F,), ~[-1, 1]."""
    return obs / jnp.asarray(obs_scale, jnp.float32)


@dataclasses.dataclass(frozen=True)
class NetworkApply:
    """Greedy action of the actor network: ``(actor params, obs (F,)) -> argmax logits``.

    ``obs_scale`` has one scale per input: F = 4, or 4 + 5H with ``--obs-history H``.
    """

    hidden: tuple[int, ...]
    obs_scale: tuple[float, ...]

    @property
    def history(self) -> int:
        """Past steps the network reads beside the observation."""
        return (len(self.obs_scale) - OBS_DIM) // PAST_STEP_DIM

    def logits(self, params: Any, obs: jax.Array) -> jax.Array:
        """Action logits (..., 2) of the policy's inputs (..., F)."""
        return actor(self.hidden).apply(params, scaled(obs, self.obs_scale))

    def __call__(self, params: Any, obs: jax.Array) -> jax.Array:
        """Action (int32) for one input (F,): the more likely one (ties: backward)."""
        return jnp.argmax(self.logits(params, obs), axis=-1).astype(jnp.int32)


def init_actor(hidden: Sequence[int], key: jax.Array, inputs: int = OBS_DIM) -> Any:
    """Fresh actor params for ``inputs`` features (4, or 4 + 5H with a history)."""
    return actor(hidden).init(key, jnp.zeros((inputs,), jnp.float32))


def init_critic(hidden: Sequence[int], key: jax.Array, inputs: int = OBS_DIM) -> Any:
    """Fresh critic params for ``inputs`` features (the scaled observation: 4)."""
    return critic(hidden).init(key, jnp.zeros((inputs,), jnp.float32))


def actor_shapes(hidden: Sequence[int], inputs: int = OBS_DIM) -> Any:
    """Shapes and dtypes of the actor's params (``jax.ShapeDtypeStruct`` leaves)."""
    return jax.eval_shape(lambda k: init_actor(hidden, k, inputs), jax.random.key(0))


def param_count(params: Any) -> int:
    """Number of scalars in a params tree."""
    return int(sum(np.prod(np.shape(leaf)) for leaf in jax.tree.leaves(params)))


def host(params: Any) -> Any:
    """A host (numpy float32) copy of a params tree: a state's buffers may be donated."""
    return jax.tree.map(lambda a: np.array(a, np.float32), params)


def check_finite(params: Mapping[str, Any] | Any) -> bool:
    """Whether every value of a params tree is finite."""
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in jax.tree.leaves(params))


# Scales of the privileged features: the default --rand-noise and --rand-bias maxima.
NOISE_SCALE, BIAS_SCALE = EnvConfig().rand_noise, EnvConfig().rand_bias


def critic_input(
    config: PPOConfig, obs: jax.Array, rand: Any = None, pending: jax.Array | None = None
) -> jax.Array:
    """The critic's features (..., F): ``obs`` (..., 4) scaled as the actor's input, and
    with ``--privileged-critic`` under ``--randomize`` the episode's draw ``rand.physics``
    (log factors, noise and bias over the default maxima, the delay) and its ``pending``
    actions: what makes a delayed, mis-sensed episode's state Markov for the value."""
    if not (config.privileged_critic and rand is not None):
        return scaled(obs, config.input_scale)  # (..., F) what the actor reads
    seen = scaled(obs, config.obs_range)  # (..., 4) the true observation
    p = rand.physics
    factors = jnp.stack(
        [p.pole_mass, p.pole_length, p.torso_mass, p.friction, p.gain, p.joint_speed], -1
    )  # (..., 6)
    delay = p.delay.astype(jnp.float32) / max(config.env.rand_max_delay, 1)  # (...)
    return jnp.concatenate(
        [
            seen,
            jnp.log(factors) / jnp.log(4.0),  # a factor of 4 either way -> +-1
            p.noise / jnp.asarray(NOISE_SCALE, jnp.float32),
            p.bias / jnp.asarray(BIAS_SCALE, jnp.float32),
            delay[..., None],
            2.0 * pending.astype(jnp.float32) - 1.0,  # (..., D) the actions on their way
        ],
        axis=-1,
    )
