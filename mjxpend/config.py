"""Training configuration: one frozen dataclass, the single home of every default.

The command line of ``train.py`` is generated from these fields (see ``cli.py``);
checkpoints store the config as JSON and ``config_from_dict`` validates it back.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

from mjxpend.choices import BATCH_UPDATES, ROBOTS, SCHEDULES, TD_OPERATORS
from mjxpend.task import EnvConfig, check_spec

# Paper section 4 (Table 2 and 4.2): minimum exploration and learning rates per robot.
PAPER_EPS_MIN: dict[str, float] = {"model1": 0.1, "model2": 0.01}
PAPER_ALPHA_MIN: dict[str, float] = {"model1": 0.1, "model2": 0.3}
MAX_NUM_ENVS = 65_536
MAX_TABLE_BYTES = 4 * 2**30
MAX_N_STEP = 1000
MAX_BALANCE_SECONDS = 3600.0
MAX_DELAY_STEPS = 50  # --rand-max-delay: the pending-action buffer every env carries
# Seeds stay far inside int32: selection and sweeps add offsets to them.
MAX_SEED = 2**30
# The paper's episode: 500 steps, the length its criterion (mean 400 over 50) is set for.
PAPER_EPISODE_STEPS = 500
# Fields a resumed run may change: the budget and where/how it is saved.
RESUMABLE_FIELDS: frozenset[str] = frozenset(
    {
        "total_steps",
        "stop_when_solved",
        "ckpt_dir",
        "keep_checkpoints",
        "resume",
        "ckpt_every",
        "balance_seconds",
        "devices",
        "mirror",  # read-time only: the trained arrays are the same either way
    }
)
# Fields a stored config may lack (written before they existed), and the values that
# reproduce how those runs read their tables.
STORED_BEFORE: dict[str, Any] = {"mirror": False}


class ConfigError(ValueError):
    """A configuration value a user supplied is out of its valid range."""


def _help(text: str, **kw: Any) -> Any:
    return dataclasses.field(metadata={"help": text}, **kw)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run; the CLI is generated from these fields."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    num_envs: int = _help("environments stepped in parallel", default=256)
    seed: int = _help("PRNG seed", default=0)
    total_steps: int = _help(
        "budget in env transitions, cumulative across --resume (rounded up to whole chunks)",
        default=3_072_000,
    )
    chunk_iters: int = _help("batched steps per jitted chunk (progress period)", default=50)
    tables: int = _help(
        "Q-tables learned side by side, each from --num-envs / --tables of the environments; "
        "the policy is their majority vote (1 = one table, as in the paper; docs/learning.md)",
        default=4,
    )
    devices: int = _help(
        "host CPU devices (cores) the envs and tables are sharded over, bit-identical to one; "
        "0: the largest divisor of --tables up to 2 per core (mjxpend/cores.py)",
        default=0,
    )
    ckpt_every: int = _help("save a checkpoint every this many chunks", default=20)
    eps_min: float | None = _help(
        "final epsilon ('paper': the paper's value for the robot)", default=0.3
    )
    alpha_min: float | None = _help(
        "final alpha ('paper': the paper's value for the robot)", default=0.0001
    )
    gamma: float = _help("discount factor", default=0.99)
    eps_spread: float = _help(
        "each table's envs explore at floors spread evenly from --eps-min down to "
        "(1 - S) * --eps-min (0: every env at --eps-min; docs/learning.md)",
        default=0.0,
    )
    eps_decay_steps: int = _help(
        "transitions (all tables) over which epsilon decays 1 -> eps-min", default=800_000
    )
    alpha_decay_steps: int = _help(
        "transitions (all tables) over which alpha decays 1 -> alpha-min", default=1_600_000
    )
    schedule: str = _help(f"decay shape: {', '.join(SCHEDULES)}", default="exponential")
    batch_update: str = _help(
        "duplicate (s, a) hits in one batched step: sequential (1-(1-alpha)^n) or mean",
        default="sequential",
    )
    count_alpha: bool = _help(
        "per-cell rate never below the sample average's n/(visits+1+n), so rare cells "
        "keep learning after alpha decays (off in --preset paper; docs/learning.md)",
        default=True,
    )
    td_operator: str = _help(
        f"TD target: {', '.join(TD_OPERATORS)} (max = paper eq. 5; others: docs/learning.md)",
        default="max",
    )
    n_step: int = _help(
        "TD target over this many steps (1 = paper eq. 5; see docs/learning.md)", default=10
    )
    al_beta: float = _help(
        "advantage-learning beta (only with --td-operator advantage)", default=0.9
    )
    q_init: float | None = _help(
        "initial value of every Q-table entry (default: 1/(1-gamma), the largest return: "
        "optimistic)",
        default=None,
    )
    bins: tuple[int, ...] = _help(
        "bins per observation dimension x,v,c,w (docs/learning.md)", default=(8, 6, 16, 16)
    )
    obs_range: tuple[float, ...] = _help(
        "half-width of the binned range per dimension, SI units (m, m/s, rad, rad/s)",
        default=(0.042, 0.12, 0.02, 0.267),
    )
    average_chunks: int = _help(
        "the run's policy is an exponential average of the Q-tables, weight 1/N per chunk "
        "(about the last N chunks): it damps the sudden collapses of single tables "
        "(0 = the last table; docs/learning.md)",
        default=40,
    )
    mirror: bool = _help(
        "the policy reads each cell as the mean of its own values and its mirror cell's, "
        "(x, v, c, w) -> (-x, -v, -c, -w) with the action swapped: the task is symmetric "
        "fore and aft, so what one side learned serves the other (off in the presets; "
        "docs/learning.md, 'Mirror symmetry')",
        default=True,
    )
    mirror_updates: bool = _help(
        "every transition also updates its mirror cell with the other action (the task "
        "is symmetric fore and aft, as --mirror reads it): twice the updates per step; "
        "measured, not better than --mirror alone (docs/learning.md, 'Mirror symmetry')",
        default=False,
    )
    fill_visits: int = _help(
        "the policy reads a cell visited fewer than N times in training (all tables, both "
        "actions) as its better-visited neighbours vote, not by its own noisy values "
        "(0 = off; docs/robustness.md, Filling rare cells)",
        default=0,
    )
    select_every: int = _help(
        "every this many chunks, run the policy table on fresh episodes and keep the best "
        "one as the run's policy: the averaged table can hold a minute at 2M transitions "
        "and lose it by 3M (0 = the last table; docs/learning.md, 'Selection by default')",
        default=40,
    )
    select_episodes: int = _help(
        "fresh episodes per selection evaluation (a divisor of the final test's 100, with "
        "--select-seconds equal to --balance-seconds: the final test reuses its program)",
        default=20,
    )
    select_seconds: float = _help(
        "length of each selection episode [s] (0 = the paper's episode, --criterion-steps)",
        default=60.0,
    )
    select_start_steps: int = _help(
        "selection scores tables only from this many env steps on (earlier ones still "
        "explore); the last table is always scored",
        default=2_000_000,
    )
    solved_window: int = _help("episodes in the solved criterion's window", default=50)
    solved_return: float = _help("mean return over the window that counts as solved", default=400.0)
    criterion_steps: int = _help(
        "the criterion counts each episode's return up to this many steps (the paper's "
        "500-step episode), however long training episodes are",
        default=PAPER_EPISODE_STEPS,
    )
    balance_seconds: float = _help(
        "after training, the run's policy plays 100 fresh episodes this long [s] "
        "(summary.json balance_success_rate; 0 skips it)",
        default=60.0,
    )
    stop_when_solved: bool = _help("stop training once the criterion holds", default=False)
    ckpt_dir: str = _help("checkpoint directory", default="ckpt/")
    keep_checkpoints: int = _help("checkpoints kept on disk", default=3)
    resume: bool = _help("continue from the newest good checkpoint in --ckpt-dir", default=False)

    @property
    def robot(self) -> str:
        """Robot name (from the env config)."""
        return self.env.robot

    @property
    def eps_final(self) -> float:
        """Minimum epsilon after resolving the per-robot paper default."""
        return PAPER_EPS_MIN[self.robot] if self.eps_min is None else self.eps_min

    @property
    def alpha_final(self) -> float:
        """Minimum alpha after resolving the per-robot paper default."""
        return PAPER_ALPHA_MIN[self.robot] if self.alpha_min is None else self.alpha_min

    @property
    def q_start(self) -> float:
        """Initial Q value after resolving the 1/(1-gamma) default."""
        return 1.0 / (1.0 - self.gamma) if self.q_init is None else self.q_init

    @property
    def n_states(self) -> int:
        """Number of cells of one Q-table (the product of the bins)."""
        return math.prod(self.bins)

    @property
    def table_rows(self) -> int:
        """Rows of the Q array: the ``tables`` tables stacked, table ``k`` from row k * S."""
        return self.tables * self.n_states

    @property
    def table_bytes(self) -> int:
        """Memory of the Q-tables plus their visit counts."""
        return self.table_rows * 2 * (4 + 4)

    @property
    def num_chunks(self) -> int:
        """Chunks needed to cover ``total_steps`` transitions."""
        return max(1, math.ceil(self.total_steps / (self.num_envs * self.chunk_iters)))


def validate(config: TrainConfig) -> TrainConfig:
    """Raise ``ConfigError`` naming the first out-of-range value; return the config."""
    e = config.env
    checks: list[tuple[bool, str]] = [
        (e.robot in ROBOTS, f"unknown robot {e.robot!r}; valid robots: {', '.join(ROBOTS)}"),
        (
            0 < config.num_envs <= MAX_NUM_ENVS,
            f"--num-envs must be in 1..{MAX_NUM_ENVS}, got {config.num_envs}",
        ),
        (config.total_steps > 0, f"--total-steps must be positive, got {config.total_steps}"),
        (config.chunk_iters > 0, f"--chunk-iters must be positive, got {config.chunk_iters}"),
        (config.tables > 0, f"--tables must be positive, got {config.tables}"),
        (
            config.tables > 0 and config.num_envs % config.tables == 0,
            f"--num-envs {config.num_envs} must be a multiple of --tables {config.tables}",
        ),
        (config.devices >= 0, f"--devices must be 0 (automatic) or more, got {config.devices}"),
        (
            config.devices == 0 or config.tables % config.devices == 0,
            f"--devices {config.devices} must divide --tables {config.tables} (each device "
            "holds whole tables)",
        ),
        (
            config.devices == 0 or config.num_envs % config.devices == 0,
            f"--num-envs {config.num_envs} must be a multiple of --devices {config.devices}",
        ),
        (config.ckpt_every > 0, f"--ckpt-every must be positive, got {config.ckpt_every}"),
        (config.keep_checkpoints > 0, "--keep-checkpoints must be positive"),
        (0.0 <= config.gamma < 1.0, f"--gamma must be in [0, 1), got {config.gamma}"),
        (config.eps_decay_steps > 0, "--eps-decay-steps must be positive"),
        (
            0.0 <= config.eps_spread <= 1.0,
            f"--eps-spread must be in [0, 1], got {config.eps_spread}",
        ),
        (config.alpha_decay_steps > 0, "--alpha-decay-steps must be positive"),
        (
            config.batch_update in BATCH_UPDATES,
            f"--batch-update must be one of {', '.join(BATCH_UPDATES)}",
        ),
        (
            config.td_operator in TD_OPERATORS,
            f"--td-operator must be one of {', '.join(TD_OPERATORS)}",
        ),
        (
            0 < config.n_step <= MAX_N_STEP,
            f"--n-step must be in 1..{MAX_N_STEP}, got {config.n_step}",
        ),
        (
            config.n_step == 1 or config.td_operator != "consistent",
            "--td-operator consistent needs --n-step 1",
        ),
        (0.0 <= config.al_beta < 1.0, f"--al-beta must be in [0, 1), got {config.al_beta}"),
        (config.schedule in SCHEDULES, f"--schedule must be one of {', '.join(SCHEDULES)}"),
        (len(config.bins) == 4, f"--bins needs 4 values (x,v,c,w), got {len(config.bins)}"),
        (all(b > 0 for b in config.bins), f"--bins must all be positive, got {config.bins}"),
        (len(config.obs_range) == 4, "--obs-range needs 4 values (x,v,c,w)"),
        (all(r > 0 for r in config.obs_range), "--obs-range values must be positive"),
        (config.solved_window > 0, "--solved-window must be positive"),
        (config.criterion_steps > 0, "--criterion-steps must be positive"),
        (
            0.0 <= config.balance_seconds <= MAX_BALANCE_SECONDS,
            f"--balance-seconds must be in [0, {MAX_BALANCE_SECONDS:.0f}], "
            f"got {config.balance_seconds}",
        ),
        (config.select_every >= 0, f"--select-every must be >= 0, got {config.select_every}"),
        (
            config.average_chunks >= 0,
            f"--average-chunks must be >= 0, got {config.average_chunks}",
        ),
        (config.fill_visits >= 0, f"--fill-visits must be >= 0, got {config.fill_visits}"),
        (config.select_episodes > 0, "--select-episodes must be positive"),
        (
            0.0 <= config.select_seconds <= MAX_BALANCE_SECONDS,
            f"--select-seconds must be in [0, {MAX_BALANCE_SECONDS:.0f}], "
            f"got {config.select_seconds}",
        ),
        (config.select_start_steps >= 0, "--select-start-steps must be >= 0"),
        (e.substeps > 0, f"--substeps must be positive, got {e.substeps}"),
        (e.delta_mm > 0, f"--delta-mm must be positive, got {e.delta_mm}"),
        (e.max_steps > 0, f"--max-steps must be positive, got {e.max_steps}"),
        (
            e.cut_steps == 0 or e.cut_steps >= 1,
            f"--cut-steps must be 0 (off) or >= 1, got {e.cut_steps}",
        ),
        (e.init_angle_deg >= 0 and e.init_rate_deg >= 0, "start ranges must be >= 0"),
        (
            0 <= e.init_x_cm < e.x_limit_cm,
            f"--init-x-cm must be in [0, --x-limit-cm {e.x_limit_cm:g}), got {e.init_x_cm}",
        ),
        (e.angle_limit_deg > 0 and e.x_limit_cm > 0, "limits must be positive"),
    ]
    checks.append((0 <= config.seed <= MAX_SEED, f"--seed must be in 0..{MAX_SEED}"))
    checks += check_spec(e.range_spec(), MAX_DELAY_STEPS)
    # NaN and inf pass the range checks above on some fields; none of them means anything.
    for name, value in (
        ("obs-range", config.obs_range),
        ("solved-return", (config.solved_return,)),
        ("q-init", () if config.q_init is None else (config.q_init,)),
        ("delta-mm", (e.delta_mm,)),
        ("init-angle-deg", (e.init_angle_deg,)),
        ("init-rate-deg", (e.init_rate_deg,)),
        ("init-x-cm", (e.init_x_cm,)),
        ("angle-limit-deg", (e.angle_limit_deg,)),
        ("x-limit-cm", (e.x_limit_cm,)),
        ("settle-s", (e.settle_s,)),
        ("cut-steps", (e.cut_steps,)),
    ):
        checks.append((all(math.isfinite(v) for v in value), f"--{name} must be finite"))
    for name in ("eps_min", "alpha_min"):
        v = getattr(config, name)
        flag = "--" + name.replace("_", "-")
        checks.append((v is None or 0.0 <= v <= 1.0, f"{flag} must be in [0, 1], got {v}"))
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)
    if config.table_bytes > MAX_TABLE_BYTES:
        raise ConfigError(
            f"--bins {','.join(map(str, config.bins))} gives {config.n_states:,} states: "
            f"{config.tables} Q-table(s) and counts would take "
            f"{config.table_bytes / 2**30:.1f} GiB "
            f"(limit {MAX_TABLE_BYTES / 2**30:.0f} GiB)"
        )
    return config


PRESETS: tuple[str, ...] = ("default", "paper", "randomized")
# The layout the paper preset's README numbers were measured with (the default until the
# x bins went from 6 to 8); the paper's own coarse bins never learn here (docs/learning.md).
PAPER_PRESET_BINS: tuple[int, ...] = (6, 6, 16, 16)


# --preset randomized: the best model-error recipe measured (docs/robustness.md).
RANDOMIZED_ALPHA_MIN = 0.001
RANDOMIZED_TOTAL_STEPS = 8_000_000
RANDOMIZED_GAMMA = 0.995
RANDOMIZED_FILL_VISITS = 1000


def preset_config(name: str) -> TrainConfig:
    """The base config a ``--preset`` names (flags given beside it override its fields).

    ``default`` is ``TrainConfig()``. ``paper`` is the paper's setup: Table 2's
    per-robot eps/alpha minimums, the one-step TD target of eq. 5 with one alpha for
    every cell, 500-step training episodes, one table (its last state is the policy, no
    selection), and a stop once the criterion holds (the eps/alpha decays of one table:
    every transition updates it), the table read as learned (no ``--mirror``).
    ``randomized`` trains under ``--randomize`` with the best model-error recipe
    measured: alpha floor 0.001, 8M transitions, gamma 0.995, ``--fill-visits 1000``,
    no selection and no ``--mirror``.
    """
    if name == "default":
        return TrainConfig()
    if name == "paper":
        return TrainConfig(
            env=EnvConfig(max_steps=PAPER_EPISODE_STEPS),
            eps_min=None,
            alpha_min=None,
            n_step=1,
            count_alpha=False,
            tables=1,
            average_chunks=0,
            bins=PAPER_PRESET_BINS,
            eps_decay_steps=200_000,
            alpha_decay_steps=400_000,
            stop_when_solved=True,
            select_every=0,
            mirror=False,
        )
    if name == "randomized":
        # Not the nominal default's alpha floor: at 0.0003 a randomized table held far
        # fewer perturbations (docs/robustness.md, "The alpha floor and randomized physics").
        return TrainConfig(
            env=EnvConfig(randomize=True),
            alpha_min=RANDOMIZED_ALPHA_MIN,
            total_steps=RANDOMIZED_TOTAL_STEPS,
            gamma=RANDOMIZED_GAMMA,
            fill_visits=RANDOMIZED_FILL_VISITS,
            select_every=0,  # the recipe as measured: its last (averaged) table
            # As measured, too: each episode's sensor bias breaks the mirror symmetry.
            mirror=False,
        )
    raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """JSON-ready dict of a config (tuples become lists)."""
    return dataclasses.asdict(config)


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """Check a JSON value against a field type; reject anything ill-typed."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        return _coerce(value, next(a for a in args if a is not type(None)), name)
    if origin is tuple:
        (item, _) = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"config field {name!r} must be a list, got {value!r}")
        return tuple(_coerce(v, item, name) for v in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config field {name!r} must be a bool, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config field {name!r} must be an int, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"config field {name!r} must be a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"config field {name!r} must be a string, got {value!r}")
        return value
    raise ConfigError(f"config field {name!r} has unsupported type {hint!r}")


def _from_dict(cls: type, data: Any, prefix: str = "") -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"config section {prefix or 'root'!r} must be an object")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown config field(s): {', '.join(prefix + u for u in unknown)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _from_dict(hint, value, prefix=f"{name}.")
        else:
            kwargs[name] = _coerce(value, hint, prefix + name)
    return cls(**kwargs)


def config_from_dict(data: Any) -> TrainConfig:
    """Rebuild and validate a config from its JSON form; unknown/ill-typed fields fail.

    A field of ``STORED_BEFORE`` the JSON lacks takes its value there, not the default.
    """
    if isinstance(data, dict):
        data = {**{k: v for k, v in STORED_BEFORE.items() if k not in data}, **data}
    try:
        return validate(_from_dict(TrainConfig, data))
    except (TypeError, ValueError) as err:
        raise ConfigError(str(err)) from None


def config_diff(
    a: TrainConfig, b: TrainConfig, ignore: frozenset[str] = RESUMABLE_FIELDS
) -> list[str]:
    """Dotted names of fields that differ between two configs (``ignore`` skipped)."""
    da, db = config_to_dict(a), config_to_dict(b)
    out = []
    for key in da:
        if key in ignore:
            continue
        if isinstance(da[key], dict):
            out += [f"{key}.{k}" for k in da[key] if da[key][k] != db[key][k]]
        elif da[key] != db[key]:
            out.append(key)
    return out
