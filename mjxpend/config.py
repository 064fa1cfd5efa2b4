"""Training configuration: one frozen dataclass, the single home of every default.

The command line of ``train.py`` is generated from these fields (see ``cli.py``);
checkpoints store the config as JSON and ``stored.config_from_dict`` validates it back.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from mjxpend.task import EnvConfig, check_env, check_spec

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
# The paper's criterion: the mean return of this many consecutive episodes reaches this.
SOLVED_WINDOW = 50
SOLVED_RETURN = 400.0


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
    eps_decay_steps: int = _help(
        "transitions (all tables) over which epsilon decays 1 -> eps-min (exponentially)",
        default=800_000,
    )
    alpha_decay_steps: int = _help(
        "transitions (all tables) over which alpha decays 1 -> alpha-min (exponentially)",
        default=1_600_000,
    )
    count_alpha: bool = _help(
        "per-cell rate never below the sample average's n/(visits+1+n), so rare cells "
        "keep learning after alpha decays (off in --preset paper; docs/learning.md)",
        default=True,
    )
    n_step: int = _help(
        "TD target over this many steps (1 = paper eq. 5; see docs/learning.md)", default=10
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
    mirror_acting: bool = _help(
        "training acts (greedy and exploring) on each cell mirror-averaged too, so what "
        "one side learned steers the other side's episodes at once (docs/learning.md, "
        "'One environment')",
        default=False,
    )
    fill_visits: int = _help(
        "the policy reads a cell visited fewer than N times in training (all tables, both "
        "actions) as its better-visited neighbours vote, not by its own noisy values "
        "(0 = off; --preset randomized; docs/robustness.md, Filling rare cells)",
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
        "length of each selection episode [s] (0 = the paper's 500-step episode)",
        default=60.0,
    )
    select_start_steps: int = _help(
        "selection scores tables only from this many env steps on (earlier ones still "
        "explore); the last table is always scored",
        default=2_000_000,
    )
    balance_seconds: float = _help(
        "after training, the run's policy plays 100 fresh episodes this long [s] "
        "(summary.json balance_success_rate; 0 skips it)",
        default=60.0,
    )
    stop_when_solved: bool = _help(
        "stop training once the paper's criterion holds (mean return 400 over 50 episodes)",
        default=False,
    )
    ckpt_dir: str = _help("checkpoint directory", default="ckpt/")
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
        """Initial Q value: 1 / (1 - gamma), the return of never failing (optimistic)."""
        return 1.0 / (1.0 - self.gamma)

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


def _run_checks(config: TrainConfig) -> list[tuple[bool, str]]:
    """(ok, message) checks of the batch, the budget, the devices and the checkpoints."""
    return [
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
            config.devices == 0 or config.num_envs % config.devices == 0,
            f"--num-envs {config.num_envs} must be a multiple of --devices {config.devices}",
        ),
        (config.ckpt_every > 0, f"--ckpt-every must be positive, got {config.ckpt_every}"),
        (0 <= config.seed <= MAX_SEED, f"--seed must be in 0..{MAX_SEED}"),
    ]


def _learner_checks(config: TrainConfig) -> list[tuple[bool, str]]:
    """(ok, message) checks of the Q-learner's rates, target and table layout."""
    checks = [
        (0.0 <= config.gamma < 1.0, f"--gamma must be in [0, 1), got {config.gamma}"),
        (config.eps_decay_steps > 0, "--eps-decay-steps must be positive"),
        (config.alpha_decay_steps > 0, "--alpha-decay-steps must be positive"),
        (
            0 < config.n_step <= MAX_N_STEP,
            f"--n-step must be in 1..{MAX_N_STEP}, got {config.n_step}",
        ),
        (len(config.bins) == 4, f"--bins needs 4 values (x,v,c,w), got {len(config.bins)}"),
        (all(b > 0 for b in config.bins), f"--bins must all be positive, got {config.bins}"),
        (len(config.obs_range) == 4, "--obs-range needs 4 values (x,v,c,w)"),
        (
            all(math.isfinite(r) and r > 0 for r in config.obs_range),
            "--obs-range values must be positive and finite",
        ),
        (
            config.average_chunks >= 0,
            f"--average-chunks must be >= 0, got {config.average_chunks}",
        ),
        (config.fill_visits >= 0, f"--fill-visits must be >= 0, got {config.fill_visits}"),
        (
            config.env.obs_history == 0,
            f"--obs-history {config.env.obs_history} is for --algo ppo: a table's cells "
            "are the observation (x, v, c, w) alone",
        ),
    ]
    for name in ("eps_min", "alpha_min"):
        v = getattr(config, name)
        flag = "--" + name.replace("_", "-")
        checks.append((v is None or 0.0 <= v <= 1.0, f"{flag} must be in [0, 1], got {v}"))
    return checks


def _scoring_checks(config: TrainConfig) -> list[tuple[bool, str]]:
    """(ok, message) checks of selection and the final balance test."""
    return [
        (
            0.0 <= config.balance_seconds <= MAX_BALANCE_SECONDS,
            f"--balance-seconds must be in [0, {MAX_BALANCE_SECONDS:.0f}], "
            f"got {config.balance_seconds}",
        ),
        (config.select_every >= 0, f"--select-every must be >= 0, got {config.select_every}"),
        (config.select_episodes > 0, "--select-episodes must be positive"),
        (
            0.0 <= config.select_seconds <= MAX_BALANCE_SECONDS,
            f"--select-seconds must be in [0, {MAX_BALANCE_SECONDS:.0f}], "
            f"got {config.select_seconds}",
        ),
        (config.select_start_steps >= 0, "--select-start-steps must be >= 0"),
    ]


def validate_env(env: EnvConfig) -> EnvConfig:
    """Raise ``ConfigError`` naming the first bad task field (train.py's and eval.py's)."""
    for ok, message in [*check_env(env), *check_spec(env.range_spec(), MAX_DELAY_STEPS)]:
        if not ok:
            raise ConfigError(message)
    return env


def validate(config: TrainConfig) -> TrainConfig:
    """Raise ``ConfigError`` naming the first out-of-range value; return the config."""
    validate_env(config.env)
    for ok, message in [*_run_checks(config), *_learner_checks(config), *_scoring_checks(config)]:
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


PRESETS: tuple[str, ...] = ("default", "paper", "randomized", "one-env")
# The layout the paper preset's README numbers were measured with (the default until the
# x bins went from 6 to 8); the paper's own coarse bins never learn here (docs/learning.md).
PAPER_PRESET_BINS: tuple[int, ...] = (6, 6, 16, 16)


# --preset randomized: the best model-error recipe measured (docs/robustness.md).
RANDOMIZED_ALPHA_MIN = 0.001
RANDOMIZED_TOTAL_STEPS = 8_000_000
RANDOMIZED_GAMMA = 0.995
RANDOMIZED_FILL_VISITS = 1000


# --preset one-env: the paper's criterion from one environment in fewer episodes than the
# paper's (docs/learning.md, "One environment").
ONE_ENV_BINS: tuple[int, ...] = (4, 4, 8, 8)
ONE_ENV_TOTAL_STEPS = 400_000


def preset_config(name: str) -> TrainConfig:
    """The base config a ``--preset`` names (flags given beside it override its fields).

    ``default`` is ``TrainConfig()``. ``paper`` is the paper's setup: Table 2's
    per-robot eps/alpha minimums, the one-step TD target of eq. 5 with one alpha for
    every cell, 500-step training episodes, one table (its last state is the policy, no
    selection), and a stop once the criterion holds (the eps/alpha decays of one table:
    every transition updates it), the table read as learned (no ``--mirror``).
    ``randomized`` trains under ``--randomize`` with the best model-error recipe
    measured: alpha floor 0.001, 8M transitions, gamma 0.995, ``--fill-visits 1000``,
    no selection and no ``--mirror``. ``one-env`` learns from one environment, as the
    paper did: one table over coarser bins, ε decaying to 0.001 over 100k transitions and
    α over 60k, acting on the mirror-averaged table, stopping once the criterion holds.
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
    if name == "one-env":
        return TrainConfig(
            num_envs=1,
            tables=1,
            bins=ONE_ENV_BINS,
            eps_min=0.001,
            eps_decay_steps=100_000,
            alpha_decay_steps=60_000,
            mirror_acting=True,
            stop_when_solved=True,
            total_steps=ONE_ENV_TOTAL_STEPS,
            chunk_iters=500,  # one env: 500 steps per progress update, not 50
            select_every=0,  # the run's last (averaged) table, as measured
        )
    raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
