"""Learning probe: greedy success of the Q-table every few chunks of training.

Takes every ``train.py`` flag (same generated parser) plus ``--eval-every`` and
``--eval-episodes``. Trains in memory (no checkpoints), and after every
``--eval-every`` chunks runs the greedy table on fresh episodes. Prints one line per
evaluation and, with ``--json``, writes all of them; the numbers in
``docs/learning.md`` ("The 500-step greedy target with one table") come from it, e.g.

python experiments/greedy_probe.py --robot model2 --alpha-min 0.02 --total-steps 1500000 --n-step 1
"""

from __future__ import annotations

import json
import sys

import common  # also applies the project's XLA flags before JAX starts
import numpy as np

from mjxpend.cli import build_parser, config_from_args, fail
from mjxpend.config import ConfigError, validate
from mjxpend.evaluate import horizon_steps
from mjxpend.robot import load_model
from mjxpend.stored import config_to_dict


def main(argv: list[str] | None = None) -> int:
    """Parse train.py flags plus the probe's own and print the greedy curve."""
    parser = build_parser("greedy_probe.py", __doc__.splitlines()[0])
    parser.add_argument("--eval-every", type=int, default=6, help="chunks between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument(
        "--eval-seconds",
        type=float,
        default=None,
        help="evaluation episode length [s] (default: the paper's 500 steps)",
    )
    parser.add_argument("--json", default=None, help="write the records here")
    ns = parser.parse_args(argv)
    every, episodes = ns.__dict__.pop("eval_every"), ns.__dict__.pop("eval_episodes")
    seconds = ns.__dict__.pop("eval_seconds")
    out = ns.__dict__.pop("json")
    if every <= 0 or episodes <= 0:
        fail("--eval-every and --eval-episodes must be positive")
    try:
        config = validate(config_from_args(ns))
    except ConfigError as err:
        fail(str(err))
    if seconds is not None and seconds <= 0:
        fail("--eval-seconds must be positive")
    steps = None
    if seconds is not None:
        control_dt = load_model(config.robot).opt.timestep * config.env.substeps  # s
        steps = horizon_steps(seconds, control_dt)
    records = common.probe(config, every, episodes, steps=steps)
    rates = [r["greedy_success_rate"] for r in records]
    print(f"final greedy {rates[-1]:.2f}, best {max(rates):.2f}, mean {np.mean(rates):.2f}")
    if out:
        with open(out, "w") as fh:
            json.dump({"config": config_to_dict(config), "records": records}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
