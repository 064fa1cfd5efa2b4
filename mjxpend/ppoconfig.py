"""The neural learner's configuration: ``PPOConfig``, the home of its defaults, and checks.

``train.py --algo ppo`` generates its flags from these fields (``cli.build_parser``), as
``train.py`` does from ``config.TrainConfig``; a checkpoint stores the config as JSON with
``"algo": "ppo"`` beside it (``stored.config_to_dict``), so ``eval.py DIR`` and
``--resume`` know which learner wrote it. JAX-free, like ``config``: flags are parsed and
checked before JAX loads. docs/neural.md gives each default with its evidence.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from mjxpend.config import (
    MAX_NUM_ENVS,
    MAX_SEED,
    ConfigError,
    TrainConfig,
    _help,
    _scoring_checks,
    validate,
    validate_env,
)
from mjxpend.task import OBS_DIM, PAST_STEP_DIM, EnvConfig

# Which learner wrote a stored config (its JSON's "algo"); a config without one is a table's.
ALGOS: tuple[str, ...] = ("qlearning", "ppo")
MAX_HIDDEN = 4096
MAX_LAYERS = 8
PPO_PRESETS: tuple[str, ...] = ("default", "randomized")
# --algo ppo --preset randomized: what the network trains on and reads (docs/neural.md,
# "Observation history"): noise 4x the default's largest, the study's 3-step delay, and
# the past 4 steps that let a memoryless sensor reading be filtered and a delay be seen.
RANDOMIZED_NOISE: tuple[float, ...] = (0.002, 0.02, 0.004, 0.04)
RANDOMIZED_MAX_DELAY = 3
RANDOMIZED_HISTORY = 4


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Everything that defines a PPO run; ``train.py --algo ppo`` is generated from it."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    num_envs: int = _help("environments stepped in parallel", default=256)
    seed: int = _help("PRNG seed", default=0)
    total_steps: int = _help(
        "budget in env transitions, cumulative across --resume (rounded up to whole chunks)",
        default=1_536_000,
    )
    chunk_iters: int = _help(
        "steps of each env per rollout; one PPO update per rollout (the jitted chunk)",
        default=50,
    )
    devices: int = _help(
        "host CPU devices (cores) the envs are sharded over, the gradients averaged "
        "across them; 0: the most up to 2 per core (mjxpend/cores.py)",
        default=0,
    )
    ckpt_every: int = _help("save a checkpoint every this many chunks", default=20)
    hidden: tuple[int, ...] = dataclasses.field(
        default=(64, 64),
        metadata={
            "help": "hidden layer widths of the actor and of the critic (tanh MLPs)",
            "metavar": "W1,W2,...",
        },
    )
    obs_range: tuple[float, ...] = _help(
        "fixed scale of each observation x,v,c,w the networks divide by, SI units (m, m/s, "
        "rad, rad/s): the table's binned half-widths",
        default=(0.042, 0.12, 0.02, 0.267),
    )
    learning_rate: float = _help("Adam step size", default=2e-3)
    anneal_lr: bool = _help(
        "decay the step size linearly to 0 over the run's updates (PureJaxRL's anneal_lr;"
        " docs/neural.md, 'Annealed step size')",
        default=True,
    )
    gamma: float = _help("discount factor", default=0.99)
    gae_lambda: float = _help("GAE lambda", default=0.95)
    clip_eps: float = _help("PPO ratio clip", default=0.2)
    ent_coef: float = _help("entropy bonus weight", default=0.01)
    vf_coef: float = _help("value loss weight", default=0.5)
    max_grad_norm: float = _help("global gradient norm clip", default=0.5)
    privileged_critic: bool = _help(
        "the critic reads the true state and, under --randomize, the episode's drawn "
        "physics, sensing, delay and pending actions; the policy still acts on the sensed "
        "observation alone (docs/neural.md, 'Randomized')",
        default=False,
    )
    update_epochs: int = _help("passes over each rollout per update", default=2)
    num_minibatches: int = _help(
        "minibatches per pass; each holds --chunk-iters / N steps of every env", default=5
    )
    select_every: int = _help(
        "every this many chunks, play the current network on fresh episodes and keep the "
        "best one as the run's policy (0 = the last network)",
        default=20,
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
        "selection scores networks only from this many env steps on; the last is always scored",
        default=1_000_000,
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
    def num_chunks(self) -> int:
        """Chunks needed to cover ``total_steps`` transitions."""
        return max(1, math.ceil(self.total_steps / (self.num_envs * self.chunk_iters)))

    @property
    def actor_inputs(self) -> int:
        """Features the actor reads: the observation (4), and 5 per ``--obs-history`` step."""
        return OBS_DIM + PAST_STEP_DIM * self.env.obs_history

    @property
    def input_scale(self) -> tuple[float, ...]:
        """The actor's fixed input scales (F,): --obs-range, then per past step --obs-range
        again and 1 for its action (-1 / +1)."""
        obs = tuple(float(r) for r in self.obs_range)
        return obs + (*obs, 1.0) * self.env.obs_history

    @property
    def critic_inputs(self) -> int:
        """Features the critic reads: the actor's, or with ``privileged_critic`` under
        ``--randomize`` the true observation (4), 6 log factors, noise (4), bias (4), the
        delay and the ``--rand-max-delay`` pending actions."""
        if self.privileged_critic and self.env.randomize:
            return 4 + 6 + 4 + 4 + 1 + self.env.rand_max_delay
        return self.actor_inputs

    @property
    def minibatch_steps(self) -> int:
        """Steps of each env in one minibatch."""
        return self.chunk_iters // self.num_minibatches


# The config of either learner: what the shared driver, scoring and evaluation take.
RunConfig = TrainConfig | PPOConfig


def algo_of(config: Any) -> str:
    """The learner a config belongs to: ``ppo`` or ``qlearning``."""
    return "ppo" if isinstance(config, PPOConfig) else "qlearning"


def is_network(config: Any) -> bool:
    """Whether ``config`` trains the neural policy (else a table)."""
    return isinstance(config, PPOConfig)


def _run_checks(config: PPOConfig) -> list[tuple[bool, str]]:
    """(ok, message) checks of the batch, the budget, the devices and the checkpoints."""
    return [
        (
            0 < config.num_envs <= MAX_NUM_ENVS,
            f"--num-envs must be in 1..{MAX_NUM_ENVS}, got {config.num_envs}",
        ),
        (config.total_steps > 0, f"--total-steps must be positive, got {config.total_steps}"),
        (config.chunk_iters > 0, f"--chunk-iters must be positive, got {config.chunk_iters}"),
        (config.devices >= 0, f"--devices must be 0 (automatic) or more, got {config.devices}"),
        (
            config.devices == 0 or config.num_envs % config.devices == 0,
            f"--num-envs {config.num_envs} must be a multiple of --devices {config.devices}",
        ),
        (config.ckpt_every > 0, f"--ckpt-every must be positive, got {config.ckpt_every}"),
        (0 <= config.seed <= MAX_SEED, f"--seed must be in 0..{MAX_SEED}"),
    ]


def _learner_checks(config: PPOConfig) -> list[tuple[bool, str]]:
    """(ok, message) checks of the networks and PPO's coefficients."""
    positive = {
        name: getattr(config, name) for name in ("learning_rate", "clip_eps", "max_grad_norm")
    }
    weights = {name: getattr(config, name) for name in ("ent_coef", "vf_coef")}
    return [
        *(
            (math.isfinite(v) and v > 0, f"--{n.replace('_', '-')} must be positive, got {v}")
            for n, v in positive.items()
        ),
        *(
            (math.isfinite(v) and v >= 0, f"--{n.replace('_', '-')} must be >= 0, got {v}")
            for n, v in weights.items()
        ),
        (0.0 <= config.gamma < 1.0, f"--gamma must be in [0, 1), got {config.gamma}"),
        (
            0.0 <= config.gae_lambda <= 1.0,
            f"--gae-lambda must be in [0, 1], got {config.gae_lambda}",
        ),
        (config.update_epochs > 0, f"--update-epochs must be positive, got {config.update_epochs}"),
        (
            config.num_minibatches > 0,
            f"--num-minibatches must be positive, got {config.num_minibatches}",
        ),
        (
            config.num_minibatches > 0 and config.chunk_iters % config.num_minibatches == 0,
            f"--chunk-iters {config.chunk_iters} must be a multiple of --num-minibatches "
            f"{config.num_minibatches} (each minibatch takes whole steps of every env)",
        ),
        (
            0 < len(config.hidden) <= MAX_LAYERS,
            f"--hidden needs 1..{MAX_LAYERS} widths, got {len(config.hidden)}",
        ),
        (
            all(0 < h <= MAX_HIDDEN for h in config.hidden),
            f"--hidden widths must be in 1..{MAX_HIDDEN}, got {config.hidden}",
        ),
        (len(config.obs_range) == 4, "--obs-range needs 4 values (x,v,c,w)"),
        (
            all(math.isfinite(r) and r > 0 for r in config.obs_range),
            "--obs-range values must be positive and finite",
        ),
    ]


def validate_ppo(config: PPOConfig) -> PPOConfig:
    """Raise ``ConfigError`` naming the first out-of-range value; return the config."""
    validate_env(config.env)
    for ok, message in [*_run_checks(config), *_learner_checks(config), *_scoring_checks(config)]:
        if not ok:
            raise ConfigError(message)
    return config


def validate_any(config: TrainConfig | PPOConfig) -> TrainConfig | PPOConfig:
    """``validate`` for a table's config, ``validate_ppo`` for a network's."""
    return validate_ppo(config) if is_network(config) else validate(config)


def ppo_preset(name: str) -> PPOConfig:
    """The base config a ``--preset`` names for ``--algo ppo`` (flags override its fields).

    ``default`` is ``PPOConfig()``; ``randomized`` trains under ``--randomize`` with
    sensor noise up to 4x the default ranges and delays up to 3 steps, the policy reading
    its last 4 steps (``--obs-history``), at a constant step size: the model-error study's
    network (docs/neural.md, "Observation history").
    """
    if name == "default":
        return PPOConfig()
    if name == "randomized":
        env = EnvConfig(
            randomize=True,
            rand_noise=RANDOMIZED_NOISE,
            rand_max_delay=RANDOMIZED_MAX_DELAY,
            obs_history=RANDOMIZED_HISTORY,
        )
        # A constant step size, as the study's network was trained: annealing it moved the
        # study's counts both ways (docs/neural.md, "Levers measured").
        return PPOConfig(env=env, anneal_lr=False)
    raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(PPO_PRESETS)}")
