"""``train.py``: train one run (or a vmapped sweep) and print its summary.

Every ``TrainConfig`` field is a flag (``cli.build_parser``); ``--sweep`` and
``--seeds`` train a grid as one program (``sweep.py``). ``--algo ppo`` trains the neural
policy instead (``ppo.py``): its flags are ``ppoconfig.PPOConfig``'s fields, generated the
same way, and the run goes through the same driver (``run.py``), exit codes included.

Exit codes, each failure one ``error: ...`` line on stderr and never a traceback:

* 0: trained, or ``--resume`` of a run with nothing left (budget spent, or solved and
  ``--stop-when-solved``): one line says which flag would continue it; nothing written.
* 2 (``EXIT_USAGE``): bad flags or config, a checkpoint that does not fit, or
  ``--ckpt-dir`` in use by another live process (its pid in ``--ckpt-dir/.lock``).
* 74 (``EXIT_IOERR``, sysexits' EX_IOERR): a file of the run could not be written
  mid-run (disk full, read-only, quota); the message names it; the checkpoints before
  it are intact and ``--resume`` continues from the newest.
* 130 (``EXIT_INTERRUPTED``): SIGINT/SIGTERM. The first signal during training
  finishes the chunk (its selection included), saves it and writes ``summary.json``;
  a second one stops at once without saving that chunk, but never in the middle of a
  save, which it waits for. A signal before the first chunk (while compiling) stops
  without a new checkpoint; one during the final evaluation skips the evaluation.
  ``--resume`` continues from the newest checkpoint exactly as an uninterrupted run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, NamedTuple

# Only JAX-free modules at the top: flags are parsed and checked (``--help``, a usage
# error) before JAX, MuJoCo and orbax load, which takes seconds (``train``).
from mjxpend.cli import EXIT_USAGE, Parser, build_parser, config_from_args, fail
from mjxpend.config import ConfigError, TrainConfig, validate
from mjxpend.ppoconfig import (
    ALGOS,
    PPO_PRESETS,
    PPOConfig,
    RunConfig,
    is_network,
    ppo_preset,
    validate_ppo,
)

# The balance the project aims for: 95 % of fresh 60 s episodes (docs/learning.md, "Balance").
BALANCE_TARGET = 0.95
_DEFAULT = TrainConfig()
# The default's selection on a minute, for a run that turned it off (docs/learning.md).
SELECT_REMEDY = (
    f"--select-every {_DEFAULT.select_every} --select-episodes {_DEFAULT.select_episodes} "
    f"--select-seconds {_DEFAULT.select_seconds:g} "
    f"--select-start-steps {_DEFAULT.select_start_steps}"
)
# EnvConfig fields only a network reads: the table's command line leaves them out.
TABLE_SKIP = frozenset({"obs_history"})
EXIT_INTERRUPTED = 130
EXIT_IOERR = 74
ALGO_HELP = (
    "the learner: qlearning (Q-tables, the paper's) or ppo (a neural policy; "
    "train.py --algo ppo --help lists its flags; docs/neural.md) (default: qlearning)"
)
PPO_PRESET_HELP = (
    "base settings the other flags override: default (a network that balances; "
    "docs/neural.md) or randomized (--randomize, the model-error study's network; "
    "docs/robustness.md) (default: default)"
)


class TrainRequest(NamedTuple):
    """What ``train.py``'s flags ask for: one run, or a sweep grid (``seeds`` per setting)."""

    config: RunConfig
    grid: dict[str, list[float]] | None
    seeds: int | None


def print_sweep(config: RunConfig) -> None:
    """The sweep's markdown table and the files it wrote."""
    out = Path(config.ckpt_dir)
    print((out / "sweep.md").read_text(), end="")
    print(f"wrote {out / 'sweep.json'}, sweep.md, sweep.png")


def balance_remedy(config: RunConfig) -> str:
    """What to try when a run's policy holds the minute from too few starts."""
    if is_network(config):
        return "try another --seed (docs/neural.md, 'The balance bar')"
    remedy = "try another --seed"
    if not config.select_every:
        remedy += f", or select on a minute as the default does ({SELECT_REMEDY})"
    return (
        f"{remedy} (docs/learning.md, Balance: a larger --total-steps or --tables did not "
        "lift the worst seeds)"
    )


def print_summary(config: RunConfig, summary: dict[str, Any]) -> None:
    """The run's headline numbers, its greedy success and where it was written."""
    keys = ("robot", "seed", "solved", "solved_at_episode", "episodes", "env_steps")
    print(" ".join(f"{k}={summary[k]}" for k in keys))
    print(
        f"wall {summary['wall_s']:.1f}s (compile {summary['compile_s']:.1f}s, "
        f"train {summary['train_s']:.1f}s, {summary['sps']:,.0f} steps/s)"
    )
    if "greedy_success_rate" in summary:
        line = (
            f"greedy success {summary['greedy_success_rate']:.2f} over "
            f"{summary['greedy_episodes']} fresh episodes"
        )
        if "selection_score" in summary:
            kind = "network" if is_network(config) else "table"
            line += (
                f": the selected {kind} (env step {summary['selected_env_step']:,}, selection "
                f"score {summary['selection_score']:.2f})"
            )
            last = summary.get("selection_score_last_table")
            if last is not None:
                line += f"; the last {kind}'s selection score {last:.2f}"
        print(line)
    if "balance_success_rate" in summary:
        print(
            f"balance: {summary['balance_success_rate']:.2f} of {summary['greedy_episodes']} "
            f"fresh {summary['balance_seconds']:g} s episodes held the pole (median survival "
            f"{summary['balance_median_s']:.1f} s)"
        )
        if summary["balance_success_rate"] < BALANCE_TARGET:
            print(f"balance below {BALANCE_TARGET:.2f}: {balance_remedy(config)}")
    print(f"wrote {config.ckpt_dir}")


def add_algo(parser: argparse.ArgumentParser) -> None:
    """``--algo``: which learner's flags the command line takes."""
    parser.add_argument("--algo", choices=ALGOS, default="qlearning", help=ALGO_HELP)


def requested_algo(argv: list[str] | None) -> str:
    """The ``--algo`` of a command line (read first: it picks the flags); bad ones exit 2."""
    pre = Parser(prog="train.py", add_help=False)
    add_algo(pre)
    known, _ = pre.parse_known_args(argv)
    return known.algo


def make_parser(algo: str = "qlearning") -> Parser:
    """The command line of ``train.py``: every config field of ``algo``'s learner, with
    ``--sweep`` and ``--seeds`` for the table's."""
    if algo == "ppo":
        parser = build_parser(
            "train.py",
            "PPO: a neural policy on a quadruped balancing a pole (train.py --help: the table).",
            cls=PPOConfig,
            presets=PPO_PRESETS,
            preset_help=PPO_PRESET_HELP,
        )
        add_algo(parser)
        return parser
    parser = build_parser(
        "train.py", "Tabular Q-learning on a quadruped balancing a pole.", skip=TABLE_SKIP
    )
    add_algo(parser)
    parser.add_argument(
        "--sweep",
        nargs="+",
        metavar="NAME=V1,V2",
        help="train a grid over eps_min/alpha_min/gamma as one vmapped program",
    )
    parser.add_argument("--seeds", type=int, help="seeds per sweep setting, from --seed on")
    return parser


def parse_config(argv: list[str] | None) -> TrainRequest:
    """Flags -> a validated request, without compiling; ``ConfigError`` or ``SystemExit(2)``."""
    algo = requested_algo(argv)
    ns = make_parser(algo).parse_args(argv)
    ns.__dict__.pop("algo")
    if algo == "ppo":
        return TrainRequest(validate_ppo(config_from_args(ns, presets=ppo_preset)), None, None)
    sweep_items, seeds = ns.__dict__.pop("sweep", None), ns.__dict__.pop("seeds", None)
    config = validate(config_from_args(ns))
    if sweep_items is None and seeds is None:
        return TrainRequest(config, None, None)
    seeds = 1 if seeds is None else seeds
    from mjxpend.sweep import expand, parse_grid  # a sweep loads JAX anyway

    grid = parse_grid(sweep_items or [])
    expand(config, grid, seeds)  # every run of the grid valid, before anything compiles
    return TrainRequest(config, grid, seeds)


def main(argv: list[str] | None = None) -> int:
    """Parse flags, train, print the summary; the exit codes are in the module docstring."""
    try:
        request = parse_config(argv)
    except ConfigError as err:
        fail(str(err), EXIT_USAGE)
    return train(request)


def train(request: TrainRequest) -> int:
    """Train a parsed request (one run or a sweep) and print its summary; an exit code."""
    from mjxpend import cores
    from mjxpend.checkpoint import CheckpointError
    from mjxpend.resume import NothingToTrainError
    from mjxpend.run import run
    from mjxpend.signals import StoppedBySignalError
    from mjxpend.sweep import plot, run_sweep

    config, grid, seeds = request
    try:
        if grid is not None:
            results = run_sweep(config, grid, seeds or 1)
            plot(results, Path(config.ckpt_dir) / "sweep.png")
            print_sweep(config)
            return 0
        # Before anything starts JAX: the host devices of every core (cores.py).
        cores.request_host_devices(config)
        summary = run(config)
    except (ConfigError, CheckpointError) as err:
        fail(str(err), EXIT_USAGE)
    except NothingToTrainError as err:
        print(err)
        return 0
    except StoppedBySignalError as err:
        print(f"{err}: stopped; --resume continues from the newest checkpoint", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:  # a sweep has no chunk to finish: it stops where it is
        print("SIGINT: sweep stopped, nothing saved", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as err:  # checkpoint.WriteError included
        text = f"cannot write {err.filename}: {err.strerror}" if err.filename else err.strerror
        fail(str(text or err), EXIT_IOERR)
    print_summary(config, summary)
    return EXIT_INTERRUPTED if summary["interrupted"] else 0


if __name__ == "__main__":
    sys.exit(main())
