"""The task's definition as plain data: ``EnvConfig`` and its randomization ranges.

JAX-free and MuJoCo-free on purpose: ``config`` builds the command lines from these
fields and validates them before anything heavy loads, so ``train.py --help`` and a
usage error answer at once. ``env.make_params`` turns an ``EnvConfig`` into arrays and
``randomize.ranges`` a ``RangeSpec``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

from mjxpend.choices import check_robot

OBS_DIM = 4  # the observation (x, v, c, w)
PAST_STEP_DIM = OBS_DIM + 1  # one past step of --obs-history: the observation seen, the action
MAX_OBS_HISTORY = 16  # --obs-history: past steps the policy may read
FACTOR_FIELDS: tuple[str, ...] = (
    "pole_mass",
    "pole_length",
    "torso_mass",
    "friction",
    "gain",
    "joint_speed",
)


@dataclasses.dataclass(frozen=True)
class RangeSpec:
    """Host description of the ranges (from ``EnvConfig``); ``ranges`` makes them arrays."""

    pole_mass: tuple[float, float]
    pole_length: tuple[float, float]
    torso_mass: tuple[float, float]
    friction: tuple[float, float]
    gain: tuple[float, float]
    joint_speed: tuple[float, float]
    noise: tuple[float, float, float, float]  # max std; each episode draws U(0, max)
    bias: tuple[float, float, float, float]  # half-width; each episode draws U(-b, b)
    max_delay: int  # each episode draws d uniformly from 0 .. max_delay


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Task definition: robot, control period, action size, start distribution, limits."""

    robot: str = dataclasses.field(default="model2", metadata={"help": "model1 or model2"})
    substeps: int = dataclasses.field(
        default=1, metadata={"help": "5 ms physics steps per control step (docs/learning.md)"}
    )
    delta_mm: float = dataclasses.field(
        default=0.5, metadata={"help": "body increment per control step [mm]"}
    )
    init_angle_deg: float = dataclasses.field(
        default=1.0, metadata={"help": "start pole tilt drawn from U(-a, a) [deg]"}
    )
    init_rate_deg: float = dataclasses.field(
        default=2.0, metadata={"help": "start pole rate drawn from U(-r, r) [deg/s]"}
    )
    angle_limit_deg: float = dataclasses.field(
        default=4.1, metadata={"help": "episode ends at |c| >= this [deg]"}
    )
    x_limit_cm: float = dataclasses.field(
        default=4.2, metadata={"help": "episode ends at |x| >= this [cm]"}
    )
    max_steps: int = dataclasses.field(
        default=12_000,
        metadata={
            "help": "training episodes are truncated after this many control steps "
            "(12,000 = 60 s at 5 ms; the paper's episode is 500)"
        },
    )
    randomize: bool = dataclasses.field(
        default=False,
        metadata={
            "help": "draw the physics, sensing and actuation delay per episode and per env "
            "from the --rand-* ranges (docs/robustness.md)"
        },
    )
    rand_pole_mass: tuple[float, ...] = dataclasses.field(
        default=(0.5, 2.0), metadata={"help": "--randomize: pole mass factor range LO,HI"}
    )
    rand_pole_length: tuple[float, ...] = dataclasses.field(
        default=(0.8, 1.25), metadata={"help": "--randomize: pole length factor range LO,HI"}
    )
    rand_torso_mass: tuple[float, ...] = dataclasses.field(
        default=(0.75, 1.25), metadata={"help": "--randomize: torso mass factor range LO,HI"}
    )
    rand_friction: tuple[float, ...] = dataclasses.field(
        default=(0.2, 1.5),
        metadata={"help": "--randomize: ground friction factor range LO,HI (every geom)"},
    )
    rand_gain: tuple[float, ...] = dataclasses.field(
        default=(0.6, 1.5), metadata={"help": "--randomize: servo kp/kv factor range LO,HI"}
    )
    rand_joint_speed: tuple[float, ...] = dataclasses.field(
        default=(0.7, 1.3), metadata={"help": "--randomize: joint speed cap factor range LO,HI"}
    )
    rand_noise: tuple[float, ...] = dataclasses.field(
        default=(0.0005, 0.005, 0.001, 0.01),
        metadata={
            "help": "--randomize: largest sensor noise std on x,v,c,w (m, m/s, rad, rad/s); "
            "each episode draws U(0, max)"
        },
    )
    rand_bias: tuple[float, ...] = dataclasses.field(
        default=(0.001, 0.005, 0.001, 0.005),
        metadata={
            "help": "--randomize: largest sensor bias on x,v,c,w (m, m/s, rad, rad/s); "
            "each episode draws U(-b, b)"
        },
    )
    rand_max_delay: int = dataclasses.field(
        default=2,
        metadata={"help": "--randomize: actuation delay drawn from 0..N control steps"},
    )

    obs_history: int = dataclasses.field(
        default=0,
        metadata={
            "help": "past steps the policy reads beside the observation: each the "
            "observation it saw then and the action it took (--algo ppo; docs/neural.md, "
            "'Observation history'; 0 = the observation alone)"
        },
    )

    def __post_init__(self) -> None:
        check_robot(self.robot)

    def range_spec(self) -> RangeSpec:
        """The --rand-* ranges as one host spec."""
        return RangeSpec(
            pole_mass=tuple(self.rand_pole_mass),
            pole_length=tuple(self.rand_pole_length),
            torso_mass=tuple(self.rand_torso_mass),
            friction=tuple(self.rand_friction),
            gain=tuple(self.rand_gain),
            joint_speed=tuple(self.rand_joint_speed),
            noise=tuple(self.rand_noise),
            bias=tuple(self.rand_bias),
            max_delay=self.rand_max_delay,
        )


# Fields a stored ``EnvConfig`` may hold although they were deleted, and the value under
# which an env stepped exactly as it does today (``config.RETIRED_FIELDS`` says more).
RETIRED_ENV_FIELDS: dict[str, float] = {"init_x_cm": 0.0, "cut_steps": 0.0, "settle_s": 1.5}


def check_env(env: EnvConfig) -> list[tuple[bool, str]]:
    """(ok, message) checks of the task's fields, by what they mean (``config.validate``)."""
    finite = {
        name: getattr(env, name)
        for name in ("delta_mm", "init_angle_deg", "init_rate_deg", "angle_limit_deg", "x_limit_cm")
    }
    return [
        *((math.isfinite(v), f"--{n.replace('_', '-')} must be finite") for n, v in finite.items()),
        (env.substeps > 0, f"--substeps must be positive, got {env.substeps}"),
        (env.delta_mm > 0, f"--delta-mm must be positive, got {env.delta_mm}"),
        (env.max_steps > 0, f"--max-steps must be positive, got {env.max_steps}"),
        (env.angle_limit_deg > 0 and env.x_limit_cm > 0, "limits must be positive"),
        (
            env.init_angle_deg >= 0 and env.init_rate_deg >= 0,
            f"start ranges must be >= 0, got --init-angle-deg {env.init_angle_deg:g} and "
            f"--init-rate-deg {env.init_rate_deg:g}",
        ),
        (
            0 <= env.obs_history <= MAX_OBS_HISTORY,
            f"--obs-history must be in 0..{MAX_OBS_HISTORY}, got {env.obs_history}",
        ),
        # Such a start can terminate before the policy acts.
        (
            env.init_angle_deg < env.angle_limit_deg,
            f"--init-angle-deg must be below the {env.angle_limit_deg:g} deg termination "
            f"tilt, got {env.init_angle_deg:g}",
        ),
    ]


def check_spec(spec: RangeSpec, max_delay: int) -> list[tuple[bool, str]]:
    """(ok, message) checks of a range spec, for ``config.validate``."""
    checks: list[tuple[bool, str]] = []
    for name in FACTOR_FIELDS:
        v: Sequence[float] = getattr(spec, name)
        flag = "--rand-" + name.replace("_", "-")
        ok = len(v) == 2 and all(math.isfinite(x) for x in v) and 0 < v[0] <= v[1]
        checks.append((ok, f"{flag} needs LO,HI with 0 < LO <= HI, got {v}"))
    for name in ("noise", "bias"):
        v = getattr(spec, name)
        ok = len(v) == 4 and all(math.isfinite(x) for x in v) and all(x >= 0 for x in v)
        checks.append((ok, f"--rand-{name} needs 4 values >= 0 (x,v,c,w), got {v}"))
    checks.append(
        (
            0 <= spec.max_delay <= max_delay,
            f"--rand-max-delay must be in 0..{max_delay}, got {spec.max_delay}",
        )
    )
    return checks
