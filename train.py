"""Train tabular Q-learning on batched MJX environments.

python train.py --robot model2 --num-envs 256
"""

from __future__ import annotations

import sys

import mjxpend  # noqa: F401  (XLA flags before JAX starts)
from mjxpend.checkpoint import CheckpointError
from mjxpend.cli import build_parser, config_from_args, fail
from mjxpend.config import ConfigError, validate
from mjxpend.run import run


def main(argv: list[str] | None = None) -> int:
    """Parse flags, train, print the summary; user errors exit 2 without a traceback."""
    parser = build_parser("train.py", "Tabular Q-learning on a quadruped balancing a pole.")
    ns = parser.parse_args(argv)
    try:
        config = validate(config_from_args(ns))
        summary = run(config)
    except (ConfigError, CheckpointError) as err:
        fail(str(err))
    keys = ("robot", "seed", "solved", "solved_at_episode", "episodes", "env_steps")
    print(" ".join(f"{k}={summary[k]}" for k in keys))
    print(
        f"wall {summary['wall_s']:.1f}s (compile {summary['compile_s']:.1f}s, "
        f"train {summary['train_s']:.1f}s, {summary['sps']:,.0f} steps/s)"
    )
    if "greedy_success_rate" in summary:
        print(f"greedy success {summary['greedy_success_rate']:.2f} over 100 fresh episodes")
    print(f"wrote {config.ckpt_dir}")
    return 130 if summary["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
