"""Robustness studies, run: controllers on one grid of perturbed episodes (``perturb``).

Every episode carries its own ``perturb.Perturbation`` (vmapped), so one compiled
rollout covers every factor value at once, and every controller meets the same starts,
pushes and noise: a paired comparison. The controllers are ``StudyPolicy`` params: a
Q-table or the nominal LQR through ``policy.MixedPolicy``, a network through
``policy.LearnedOrLqr`` (``run_study``'s ``policies``), or the LQR re-designed per
episode with its true parameters (``informed``).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxpend import env as envlib
from mjxpend import evaluate
from mjxpend.evaluate import PolicyApply
from mjxpend.lqr import linear_model, lqr_gain
from mjxpend.perturb import (
    BIAS_REF,
    NOISE_REF,
    NOTES,
    PERTURB_SEED_OFFSET,
    PUSH_WINDOW,
    Factor,
    Perturbation,
    apply,
    bodies,
    cells,
    factors,
    grid,
    max_delay,
)
from mjxpend.policy import LearnedOrLqr, MixedPolicy, PolicyParams
from mjxpend.randomize import Bodies
from mjxpend.robot import RobotGeometry

INFORMED_NOTES: tuple[str, ...] = (
    "The re-designed LQR knows the episode's true parameters wherever its design model has "
    "them: its gain is designed for the true pole length; it subtracts the true sensor bias; "
    "under a delay of d steps it acts on the state its linear model predicts d steps ahead "
    "(zero input, body velocity held). The pole-on-body model has no pole mass, torso mass, "
    "friction, servo gain or joint speed cap, and the sign policy no noise model, so on "
    "those factors it is the nominal LQR (the same episodes, the same numbers).",
)


@struct.dataclass
class Informed:
    """Per-episode inputs of ``StudyPolicy``: what a controller knows of the episode."""

    gain: jax.Array  # (4,) LQR gain
    predict: jax.Array  # (4, 4) map from the (debiased) sensed state to the acted-on state
    bias: jax.Array  # (4,) sensor offset the controller removes


@dataclasses.dataclass(frozen=True)
class StudyPolicy:
    """``((PolicyParams, Informed), obs) -> action``: ``MixedPolicy`` on a corrected state.

    With ``predict = I``, ``bias = 0`` and the nominal gain it acts exactly as
    ``MixedPolicy`` (the Q-tables and the nominal LQR).
    """

    inner: MixedPolicy | LearnedOrLqr

    def __call__(self, pp: tuple[PolicyParams, Informed], obs: jax.Array) -> jax.Array:
        """Action (int32) for one sensed policy input (4,) or (4 + 5H,): the observation
        corrected, the past steps of ``--obs-history`` as they are."""
        shared, known = pp
        n = known.bias.shape[-1]  # the observation's 4 come first
        seen = known.predict @ (obs[:n] - known.bias)  # (4,)
        return self.inner(shared.replace(gain=known.gain), jnp.concatenate([seen, obs[n:]]))


def uninformed(gain: jax.Array, n: int) -> Informed:
    """Per-episode inputs (n,) that change nothing: the nominal gain, no correction."""
    return Informed(
        gain=jnp.tile(jnp.asarray(gain, jnp.float32), (n, 1)),
        predict=jnp.tile(jnp.eye(4, dtype=jnp.float32), (n, 1, 1)),
        bias=jnp.zeros((n, 4), jnp.float32),
    )


def informed(perts: Perturbation, pole_length: float, control_dt: float) -> Informed:
    """Per-episode inputs (n,) of the LQR re-designed with each episode's true parameters."""
    # float64: a float32 factor 1 times the length must give the nominal length exactly.
    lengths = np.asarray(perts.physics.pole_length, np.float64) * pole_length  # (n,)
    delays = np.asarray(perts.physics.delay)  # (n,)
    gains, predicts = {}, {}
    for length, d in {(float(a), int(b)) for a, b in zip(lengths, delays, strict=True)}:
        gains.setdefault(length, np.asarray(lqr_gain(length, control_dt)))
        a, _ = linear_model(length, 9.81, control_dt)
        predicts[(length, d)] = np.linalg.matrix_power(a, d).astype(np.float32)
    pairs = list(zip(lengths.tolist(), delays.tolist(), strict=True))
    return Informed(
        gain=jnp.asarray(np.stack([gains[le] for le, _ in pairs]), jnp.float32),
        predict=jnp.asarray(np.stack([predicts[(le, d)] for le, d in pairs]), jnp.float32),
        bias=jnp.asarray(perts.physics.bias, jnp.float32),
    )


def episode(
    policy: PolicyApply,
    policy_params: Any,
    params: envlib.EnvParams,
    pert: Perturbation,
    key: jax.Array,
    ids: Bodies,
    delay_max: int = 0,
) -> evaluate.Rollout:
    """One perturbed greedy episode (``evaluate.episode``, horizon ``params.max_steps``).

    ``rollout.terminated`` False means the episode survived: one that terminates on its
    last step has the full length but did not survive.
    """
    p = apply(params, pert, ids, delay_max)

    def push(state: envlib.State) -> envlib.State:
        kick = jnp.where(state.t == pert.push_step, pert.push, 0.0)
        qvel = state.data.qvel.at[p.pole_dof].add(kick)
        return state.replace(data=state.data.replace(qvel=qvel))

    act = functools.partial(policy, policy_params)
    return evaluate.episode(act, p, key, p.max_steps, disturb=push)


@functools.partial(jax.jit, static_argnames=("policy", "ids", "episodes", "delay_max"))
def study(
    policy: PolicyApply,
    shared: Any,
    per_episode: Any,
    params: envlib.EnvParams,
    perts: Perturbation,
    key: jax.Array,
    ids: Bodies,
    episodes: int,
    delay_max: int = 0,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(lengths (N,), survived (N,), true start observations (N, 4)), one per ``perts`` (N,).

    The policy acts on ``(shared, per_episode[i])``. Each block of ``episodes``
    perturbations starts from the same ``episodes`` starts (``split(key, episodes)``), so
    values, factors and controllers are compared on the same starts. ``policy`` must be
    hashable by value: every call with the same shapes reuses one compilation.
    """
    n = perts.push.shape[0]
    keys = jax.random.split(key, episodes)[jnp.arange(n) % episodes]  # (N,)

    def one(pert: Perturbation, known: Any, k: jax.Array) -> tuple[jax.Array, ...]:
        res = episode(policy, (shared, known), params, pert, k, ids, delay_max)
        start = envlib.reset(k, apply(params, pert, ids, delay_max)).obs  # the episode's start
        return res.length, ~res.terminated, start

    return jax.vmap(one)(perts, per_episode, keys)


def summarize(
    table: tuple[Factor, ...], episodes: int, lengths: np.ndarray, survived: np.ndarray
) -> dict[str, dict[str, list[float]]]:
    """Per factor: success rate and mean length for each grid value."""
    _, index = cells(table)
    out: dict[str, dict[str, list[float]]] = {}
    for factor, row in zip(table, index, strict=True):
        block = lambda a, c: a[c * episodes : (c + 1) * episodes]  # noqa: E731
        out[factor.name] = {
            "success_rate": [float(np.mean(block(survived, c))) for c in row],
            "mean_length": [float(np.mean(block(lengths, c))) for c in row],
        }
    return out


def run_study(
    policy: MixedPolicy | LearnedOrLqr,
    controllers: dict[str, Any],
    params: envlib.EnvParams,
    geom: RobotGeometry,
    init_angle_deg: float,
    episodes: int,
    seed: int,
    log: Callable[[str], None],
    table: tuple[Factor, ...] | None = None,
    with_starts: bool = False,
    policies: dict[str, MixedPolicy | LearnedOrLqr] | None = None,
) -> tuple[Any, ...]:
    """(factors, per-controller ``summarize``) of the study; ``controllers``: name -> params.

    With ``with_starts`` a third item maps each controller to its episodes' true start
    observations (N, 4). ``policies`` names the controllers played through another apply
    than ``policy`` (a network beside tables: its params are that apply's).

    A controller's params are ``PolicyParams`` (the nominal LQR gain for an LQR), or the
    string ``"lqr_informed"``: the LQR re-designed per episode (``informed``), run only
    where that differs from the nominal LQR (``controllers`` must then hold ``"lqr"``).
    Every controller meets the same starts, pushes and noise: a paired comparison.
    """
    ids = bodies(geom, params)
    table = factors(init_angle_deg) if table is None else table
    delay_max = max_delay(table)
    k_grid, k_run = jax.random.split(jax.random.key(seed + PERTURB_SEED_OFFSET))
    perts = grid(k_grid, params, table, episodes)
    n = int(perts.push.shape[0])
    wrapped = StudyPolicy(policy)
    own = {name: StudyPolicy(p) for name, p in (policies or {}).items()}
    results: dict[str, Any] = {}
    raw: dict[str, tuple[np.ndarray, ...]] = {}
    for name, pp in controllers.items():
        t0 = time.perf_counter()
        if isinstance(pp, str):
            lengths, survived, starts = _informed_run(
                wrapped, controllers["lqr"], raw["lqr"], params, perts, k_run, ids, geom,
                episodes, delay_max, log,
            )  # fmt: skip
        else:
            log(f"perturb: {name} on {n} episodes ({len(table)} factors)")
            out = study(own.get(name, wrapped), pp, uninformed(pp.gain, n), params, perts,
                        k_run, ids, episodes, delay_max)  # fmt: skip
            lengths, survived, starts = (np.asarray(a) for a in out)
        raw[name] = (lengths, survived, starts)
        results[name] = summarize(table, episodes, lengths, survived)
        log(f"perturb: {name} done in {time.perf_counter() - t0:.1f}s")
    if with_starts:
        return table, results, {name: r[2] for name, r in raw.items()}
    return table, results


def _informed_run(
    policy: StudyPolicy,
    lqr_params: PolicyParams,
    lqr_raw: tuple[np.ndarray, ...],
    params: envlib.EnvParams,
    perts: Perturbation,
    key: jax.Array,
    ids: Bodies,
    geom: RobotGeometry,
    episodes: int,
    delay_max: int,
    log: Callable[[str], None],
) -> tuple[np.ndarray, ...]:
    """Raw results of the re-designed LQR: rerun only the cells where it differs."""
    known = informed(perts, geom.pole_length, float(params.control_dt))
    nominal_gain = np.asarray(lqr_params.gain)
    differs = (
        np.any(np.abs(np.asarray(known.gain) - nominal_gain) > 0, axis=1)
        | np.any(np.asarray(known.bias) != 0, axis=1)
        | (np.asarray(perts.physics.delay) > 0)
    )  # (N,)
    cell_differs = differs.reshape(-1, episodes).any(axis=1)  # (C,)
    lengths, survived, starts = (a.copy() for a in lqr_raw)
    picked = np.repeat(cell_differs, episodes)
    if not picked.any():
        return lengths, survived, starts
    log(f"perturb: lqr_informed on {int(picked.sum())} episodes (the rest equal lqr)")
    sub = jax.tree.map(lambda a: a[picked], perts)
    sub_known = jax.tree.map(lambda a: a[picked], known)
    out = study(policy, lqr_params, sub_known, params, sub, key, ids, episodes, delay_max)
    lengths[picked], survived[picked], starts[picked] = (np.asarray(a) for a in out)
    return lengths, survived, starts


def report(
    table: tuple[Factor, ...], results: dict[str, Any], episodes: int, seed: int
) -> dict[str, Any]:
    """The robustness.json body (without the robot and checkpoint it describes)."""
    notes = list(NOTES) + (list(INFORMED_NOTES) if "lqr_informed" in results else [])
    return {
        "episodes_per_value": episodes,
        "seed": seed,
        "push_window_steps": list(PUSH_WINDOW),
        "noise_ref": list(NOISE_REF),
        "bias_ref": list(BIAS_REF),
        "approximations": notes,
        "factors": {
            f.name: {
                "label": f.label,
                "unit": f.unit,
                "nominal": f.nominal,
                "values": list(f.values),
                **{c: results[c][f.name] for c in results},
            }
            for f in table
        },
    }
