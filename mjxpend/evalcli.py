"""``eval.py``: evaluate a trained Q-table (or the LQR baseline) on fresh episodes.

Stages: load the checkpoint (or an exported policy, ``--policy``), roll out the greedy
policy on MJX or natively (``--backend native``), print a table and write ``eval.json``,
draw the figures, and optionally render a video (``--video``) and run the robustness
study (``--perturb``); or write the policy as plain data (``--export``) and stop. The
work is ``evalrun``'s. This module parses and checks the flags before JAX loads, so
``--help`` and a usage error answer at once. User errors print one ``error: ...`` line
and exit 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from mjxpend.choices import BACKENDS, CONTROLLERS, ROBOTS, SOLVERS, TABLES
from mjxpend.cli import Parser, fail
from mjxpend.config import PAPER_EPISODE_STEPS, ConfigError

MAX_EVAL_SECONDS = 600.0


def build_parser() -> Parser:
    """Command line of ``eval.py``."""
    p = Parser(
        prog="eval.py",
        description="Evaluate a trained Q-table or network (or the LQR baseline) on fresh "
        "episodes.",
    )
    p.add_argument("dir", nargs="?", type=Path, help="training directory (its --ckpt-dir)")
    p.add_argument("--step", type=int, help="checkpoint step to load (default: the latest)")
    p.add_argument("--episodes", type=int, default=100, help="fresh episodes (default: 100)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the starts (default: 0)")
    p.add_argument(
        "--seconds",
        type=float,
        help="episode length [s] (steps = seconds / control period; default: the paper's "
        f"{PAPER_EPISODE_STEPS}-step episode; at most {MAX_EVAL_SECONDS:.0f})",
    )
    p.add_argument(
        "--init-angle-deg",
        type=float,
        help="start tilt drawn from U(-a, a) [deg] (default: the training run's)",
    )
    p.add_argument(
        "--init-rate-deg",
        type=float,
        help="start pole rate drawn from U(-r, r) [deg/s] (default: the training run's)",
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="qlearning",
        help="the greedy policy of DIR (its Q-table, or its network for a train.py --algo ppo "
        "run, picked from the checkpoint), or the LQR baseline (default: qlearning)",
    )
    p.add_argument(
        "--table",
        choices=TABLES,
        default="selected",
        help="Q-table of DIR: the run's policy (selected: the table selection kept, else "
        "the chunk average, else the last), the chunk average, or the last one trained "
        "(default: selected)",
    )
    p.add_argument(
        "--fill-visits",
        type=int,
        help="read cells visited fewer than N times as their neighbours vote (train.py's "
        "--fill-visits; default: the run's own, 0 turns it off)",
    )
    p.add_argument(
        "--mirror",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="read the table mirror-averaged (train.py's --mirror; default: the run's own)",
    )
    p.add_argument("--robot", choices=ROBOTS, help="robot for --controller lqr without DIR")
    p.add_argument("--json", type=Path, help="write eval.json here instead of the output dir")
    p.add_argument(
        "--out-dir",
        type=Path,
        help="figures and results (default: DIR/eval, or eval_lqr_ROBOT for the baseline)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--video", action="store_true", help="render one greedy episode to MP4")
    p.add_argument(
        "--perturb", action="store_true", help="robustness study (success vs perturbations)"
    )
    p.add_argument(
        "--perturb-episodes",
        type=int,
        default=32,
        help="episodes per perturbation value (default: 32)",
    )
    add_backend_flags(p)
    return p


def add_backend_flags(p: Parser) -> None:
    """Where the policy is played (``--backend``, ``--solver``), or written (``--export``)."""
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="mjx",
        help="physics of the evaluation: MJX, or native MuJoCo (the mujoco package) with "
        "the same controller and starts (default: mjx)",
    )
    p.add_argument(
        "--solver",
        choices=SOLVERS,
        help="--backend native: the MJCF's Newton solver converged (100 iterations, 50 line "
        "searches, tolerance 1e-10) or as MJX runs it (1 iteration, 1 line search) "
        "(default: converged)",
    )
    p.add_argument(
        "--export",
        type=Path,
        metavar="FILE",
        help="write the policy played (the run's, or the LQR's) to FILE as plain data "
        "(.npz with a JSON header; README) and evaluate nothing",
    )
    p.add_argument(
        "--policy",
        type=Path,
        metavar="FILE",
        help="play an exported policy FILE (on DIR's task when DIR is given, which must be "
        "the file's robot and layout)",
    )


def check_args(ns: Any, parser: Parser) -> None:
    """eval.py's own flags (nothing loaded or compiled); a bad one exits 2 via ``parser``.

    The task's flags (the starts, ``--fill-visits``) are checked where the checkpoint's
    config is known, by the checks ``train.py`` uses (``config.validate``).
    """
    if ns.episodes <= 0:
        parser.error(f"--episodes must be positive, got {ns.episodes}")
    if ns.perturb_episodes <= 0:
        parser.error(f"--perturb-episodes must be positive, got {ns.perturb_episodes}")
    if ns.seconds is not None and not 0 < ns.seconds <= MAX_EVAL_SECONDS:
        parser.error(f"--seconds must be in (0, {MAX_EVAL_SECONDS:.0f}], got {ns.seconds}")
    if ns.controller == "qlearning" and ns.dir is None and ns.policy is None:
        parser.error("DIR is required (or pass --controller lqr --robot NAME, or --policy FILE)")
    read = {"--fill-visits": ns.fill_visits, "--mirror": ns.mirror, "--step": ns.step}
    given = [flag for flag, value in read.items() if value is not None]
    if ns.dir is None and given:
        parser.error(f"{given[0]} reads the table of a training DIR; none was given")
    if ns.controller == "lqr" and ns.dir is None and ns.robot is None and ns.policy is None:
        parser.error("--controller lqr needs --robot NAME or a training DIR")
    check_backend(ns, parser)


def check_backend(ns: Any, parser: Parser) -> None:
    """``--backend``, ``--solver``, ``--export`` and ``--policy`` (nothing loaded yet)."""
    if ns.solver is not None and ns.backend != "native":
        parser.error(
            f"--solver {ns.solver} sets the native backend's physics; add --backend native"
        )
    if ns.backend == "native":
        ns.solver = ns.solver or "converged"
        if ns.perturb:
            parser.error("--backend native does not model --perturb (the study runs on MJX)")
    if ns.policy is not None:
        # The file is the policy: flags that choose or read another one have no meaning.
        chosen = {
            "--export": ns.export is not None,
            "--controller": ns.controller != "qlearning",
            "--table": ns.table != "selected",
            "--fill-visits": ns.fill_visits is not None,
            "--mirror": ns.mirror is not None,
            "--step": ns.step is not None,
        }
        given = [flag for flag, on in chosen.items() if on]
        if given:
            parser.error(f"--policy FILE plays the file's policy; it takes no {given[0]}")
    if ns.export is not None:
        evaluating = {
            "--backend": ns.backend != "mjx",
            "--video": ns.video,
            "--perturb": ns.perturb,
            "--json": ns.json is not None,
        }
        given = [flag for flag, on in evaluating.items() if on]
        if given:
            parser.error(f"--export FILE writes the policy and evaluates nothing; drop {given[0]}")


def main(argv: list[str] | None = None) -> int:
    """Parse flags and evaluate; bad input exits 2 with one ``error:`` line."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    check_args(ns, parser)
    # JAX, MuJoCo and orbax load for seconds: only once the flags are known good.
    from mjxpend import evalrun
    from mjxpend.checkpoint import CheckpointError

    try:
        target = evalrun.resolve(ns)
        if ns.export is not None:
            evalrun.export_policy(target, ns.export)
            return 0
        evalrun.evaluate(target, ns)
    except (CheckpointError, ConfigError) as err:
        fail(str(err))
    except OSError as err:  # e.g. an output directory that cannot be written
        fail(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
