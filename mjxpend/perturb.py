"""Robustness studies, designed: the factors, their grids, and one episode's perturbation.

A study perturbs physics, sensing, delay, starts and pushes; ``study.run_study`` plays
it. Every episode carries its own ``Perturbation``. Factors not under study stay at
their nominal value (factor 1, no noise, bias or delay, the config's start tilt, no
push).

The physics goes through ``randomize`` (the code training's ``--randomize`` draws
with): each episode's env params hold ranges of zero width, so ``env.reset`` "draws"
exactly the episode's value and ``env.step`` applies it. ``randomize.NOTES`` lists the
approximations this takes (also written to robustness.json).

Two factor sets: ``factors`` (the task: masses, length, friction, start tilt, pushes;
``eval.py DIR --perturb``) and ``model_factors`` (model error: every physical
parameter, sensing and delay; ``experiments/robustness.py``, the long-horizon study of
nominal against randomized Q-tables and LQRs).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxpend import env as envlib
from mjxpend import randomize
from mjxpend.randomize import Bodies, Physics
from mjxpend.robot import RobotGeometry

PERTURB_SEED_OFFSET = 7_919  # robustness starts never share keys with the main evaluation
PUSH_WINDOW: tuple[int, int] = (50, 300)  # control steps in which the push lands
NOTES: tuple[str, ...] = (
    *randomize.NOTES,
    "The LQR gain keeps the nominal pole length: the nominal controller does not know the "
    "change; the re-designed LQR ('lqr_informed') does (see study.INFORMED_NOTES).",
    f"Push: a kick of the given size and random sign added to the pole hinge's angular "
    f"velocity just before one control step drawn uniformly from {list(PUSH_WINDOW)}.",
)
# The model-error study's references: value k of the noise (bias) factor is k times the
# largest std (bias) --randomize trains with (EnvConfig's defaults).
NOISE_REF: tuple[float, ...] = tuple(envlib.EnvConfig().rand_noise)
BIAS_REF: tuple[float, ...] = tuple(envlib.EnvConfig().rand_bias)


@dataclasses.dataclass(frozen=True)
class Factor:
    """One perturbed quantity: its grid, unit and the value that means 'unperturbed'."""

    name: str
    label: str
    unit: str
    values: tuple[float, ...]
    nominal: float


def factors(init_angle_deg: float) -> tuple[Factor, ...]:
    """The task study's factors; the tilt grid contains the config's own start range."""
    tilts = tuple(sorted({0.5, 1.0, 2.0, 3.0, 4.0, float(init_angle_deg)}))
    return (
        Factor("pole_mass", "pole mass", "x nominal", (0.5, 1.0, 2.0, 4.0, 8.0), 1.0),
        Factor("pole_length", "pole length", "x nominal", (0.7, 0.85, 1.0, 1.25, 1.5), 1.0),
        Factor("torso_mass", "torso mass", "x nominal", (0.5, 0.75, 1.0, 1.25, 1.5), 1.0),
        Factor("friction", "ground friction", "x nominal", (0.1, 0.3, 1.0, 1.5, 2.0), 1.0),
        Factor("init_tilt", "start tilt range", "deg", tilts, float(init_angle_deg)),
        Factor("push", "pole push", "deg/s", (0.0, 3.0, 6.0, 9.0, 12.0), 0.0),
    )


# Model-error grids per robot: each factor runs from nominal out to where the nominal LQR
# held a minute in fewer than half the starts of a probe, or to the physical limit noted
# in docs/robustness.md.
MODEL_GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "model2": {
        "pole_mass": (1.0, 4.0, 16.0, 64.0),  # the LQR never fell: x64 (32 kg) outweighs the robot
        "pole_length": (0.5, 1.0, 1.25, 1.5),
        "torso_mass": (1.0, 2.0, 2.5, 3.0),
        "friction": (0.02, 0.05, 0.1, 1.0, 2.0),
        "gain": (0.4, 0.7, 1.0, 2.0),
        "joint_speed": (0.1, 0.2, 0.5, 1.0),  # x0.1: a 1.7 deg/s cap, the body barely moves
        "noise": (0.0, 2.0, 4.0, 8.0),
        "bias": (0.0, 1.0, 2.0, 4.0),
        "delay": (0.0, 1.0, 2.0, 3.0, 4.0),
    },
}
# model1's shorter pole (0.6 m): its nominal LQR held x1.5 and fell only beyond x2.
MODEL_GRIDS["model1"] = {**MODEL_GRIDS["model2"], "pole_length": (0.5, 1.0, 2.0, 3.0)}
_MODEL_LABELS: dict[str, tuple[str, str, float]] = {
    "pole_mass": ("pole mass", "x nominal", 1.0),
    "pole_length": ("pole length", "x nominal", 1.0),
    "torso_mass": ("torso mass", "x nominal", 1.0),
    "friction": ("ground friction", "x nominal", 1.0),
    "gain": ("servo gain kp, kv", "x nominal", 1.0),
    "joint_speed": ("joint speed cap", "x nominal", 1.0),
    "noise": ("sensor noise std", "x the training range's largest", 0.0),
    "bias": ("sensor bias", "x the training range's largest", 0.0),
    "delay": ("actuation delay", "control steps (5 ms)", 0.0),
}


def model_factors(robot: str) -> tuple[Factor, ...]:
    """The model-error study's factors for ``robot`` (``MODEL_GRIDS``)."""
    grid_ = MODEL_GRIDS[robot]
    return tuple(
        Factor(name, *_MODEL_LABELS[name][:2], grid_[name], _MODEL_LABELS[name][2])
        for name in grid_
    )


@struct.dataclass
class Perturbation:
    """Per-episode perturbation (leading axis: episodes when batched)."""

    physics: Physics  # the episode's mechanics, sensing and delay
    init_angle: jax.Array  # () start tilt half-range [rad]
    push: jax.Array  # () signed kick to the pole hinge rate [rad/s]
    push_step: jax.Array  # () int32 control step before which the kick lands


def bodies(geom: RobotGeometry, params: envlib.EnvParams) -> Bodies:
    """Body ids and which principal moments of the pole are transverse (not axial)."""
    inertia = np.asarray(params.model.body_inertia[geom.pole_body])  # (3,)
    return randomize.bodies(geom.pole_body, geom.torso_body, inertia)


def nominal(params: envlib.EnvParams) -> dict[str, Any]:
    """Host field values of an unperturbed episode (physics fields by name)."""
    unperturbed = randomize.nominal()
    phys = {f.name: np.asarray(getattr(unperturbed, f.name)) for f in dataclasses.fields(Physics)}
    return {**phys, "init_angle": float(params.init_angle), "push": 0.0}


def cells(table: tuple[Factor, ...]) -> tuple[list[tuple[str, float] | None], list[list[int]]]:
    """(unique cells, per factor the cell of each value); None is the shared nominal cell.

    Every factor's nominal value is the same episode set, run once.
    """
    unique: list[tuple[str, float] | None] = [None]
    index: list[list[int]] = []
    for factor in table:
        row = []
        for value in factor.values:
            if value == factor.nominal and factor.name != "init_tilt":
                row.append(0)
            else:
                unique.append((factor.name, float(value)))
                row.append(len(unique) - 1)
        index.append(row)
    return unique, index


def _set(row: dict[str, Any], name: str, value: float) -> None:
    """Put one factor's value into a host row of episode fields."""
    if name == "init_tilt":
        row["init_angle"] = float(np.deg2rad(value))
    elif name == "push":
        row["push"] = float(np.deg2rad(value))
    elif name == "noise":
        row["noise"] = value * np.asarray(NOISE_REF, np.float32)
    elif name == "bias":
        row["bias"] = value * np.asarray(BIAS_REF, np.float32)
    elif name == "delay":
        row["delay"] = np.int32(round(value))
    else:
        row[name] = np.float32(value)


def grid(
    key: jax.Array, params: envlib.EnvParams, table: tuple[Factor, ...], episodes: int
) -> Perturbation:
    """Batch (C * episodes,) in ``cells(table)`` order, each cell's episodes together."""
    base = nominal(params)
    rows: list[dict[str, Any]] = []
    for cell in cells(table)[0]:
        row = dict(base)
        if cell is not None:
            _set(row, *cell)
        rows += [row] * episodes
    n = len(rows)
    k_sign, k_step = jax.random.split(key)
    sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (n,)), 1.0, -1.0)
    lo, hi = PUSH_WINDOW
    step = jax.random.randint(k_step, (n,), lo, min(hi, params.max_steps))
    stack = lambda name: np.stack([np.asarray(r[name]) for r in rows])  # noqa: E731
    physics = Physics(**{f.name: jnp.asarray(stack(f.name)) for f in dataclasses.fields(Physics)})
    return Perturbation(
        physics=physics,
        init_angle=jnp.asarray(stack("init_angle"), jnp.float32),
        push=jnp.asarray(stack("push"), jnp.float32) * sign,
        push_step=step.astype(jnp.int32),
    )


def max_delay(table: tuple[Factor, ...]) -> int:
    """The largest delay of the grid (static: the pending-action buffer's length)."""
    return max([round(v) for f in table if f.name == "delay" for v in f.values], default=0)


def apply(
    params: envlib.EnvParams, pert: Perturbation, ids: Bodies, delay_max: int = 0
) -> envlib.EnvParams:
    """Env params of one perturbed episode: ``reset`` draws exactly ``pert.physics``."""
    return params.replace(
        init_angle=pert.init_angle, randomize=randomize.fixed(pert.physics, ids, delay_max)
    )
