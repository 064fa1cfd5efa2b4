"""Evaluation speed: ``eval.py --backend native`` beside the MJX evaluation it checks.

Both play the same policy (the LQR of ``--robot``, which holds every start, so every
episode lives the whole horizon) from the same ``--episodes`` starts for ``--steps``
control steps, keeping the trajectory as ``eval.py`` does:

1. MJX: ``evaluate.rollout_jit`` (the evaluation's program), compiled once, then timed;
2. native: ``nativeeval.play`` on ``mujoco.rollout`` (``mjxpend.native``) with each
   solver (``--solver mjx``: Newton 1/1; ``converged``: 100/50, tolerance 1e-10) on one
   thread and on every core.

Paired rounds: after one untimed call of each, every round times one call of every
engine in turn, so the host's drifting speed (it is shared) is the same on both sides of
each ratio to MJX, the median of its per-round ratios. Speed is episode control steps per
second (episodes x steps / s), the median over the rounds.

python benchmarks/native_eval.py --json benchmarks/results/native_eval.json \\
    --md benchmarks/results/native_eval.md
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import common  # also applies the project's XLA flags before JAX starts
import jax
import numpy as np

from mjxpend import nativeeval
from mjxpend.choices import ROBOTS, SOLVERS
from mjxpend.cores import usable_cores
from mjxpend.env import EnvConfig, make_params
from mjxpend.evaluate import rollout_jit
from mjxpend.lqr import lqr_gain
from mjxpend.numpypolicy import lqr_act
from mjxpend.policy import lqr_policy
from mjxpend.robot import load_model, read_geometry


def mjx_call(env: EnvConfig, episodes: int, steps: int) -> tuple[Callable[[], bool], float]:
    """(one timed call of the MJX evaluation's rollout: all held?, its compile seconds)."""
    params = make_params(env)
    gain = lqr_gain(read_geometry(load_model(env.robot)).pole_length, float(params.control_dt))
    policy = lqr_policy(gain)
    key = jax.random.key(0)

    def call() -> bool:
        res = rollout_jit(policy.apply, policy.params, params, key, episodes, steps, True)
        return bool(np.all(np.asarray(jax.block_until_ready(res.length)) == steps))

    t0 = time.perf_counter()
    call()  # compiles
    return call, time.perf_counter() - t0


def native_call(
    env: EnvConfig, solver: str, threads: int, episodes: int, steps: int
) -> Callable[[], bool]:
    """One timed call of ``nativeeval.play`` from the MJX starts: all held?"""
    params = make_params(env)
    dt = float(params.control_dt)
    act = lqr_act(np.asarray(lqr_gain(read_geometry(load_model(env.robot)).pole_length, dt)))
    starts = nativeeval.mjx_starts(params, jax.random.key(0), episodes)
    envs = nativeeval.make_envs(env, solver, episodes, steps, threads)

    def call() -> bool:
        envs.reset(np.arange(episodes), starts)
        res, _ = nativeeval.play(act, envs, steps, trajectory=True)
        return bool(np.all(res.length == steps))

    return call


Engine = tuple[str, str | None, int | None]  # (engine, solver, threads)


def to_markdown(result: dict[str, Any]) -> str:
    """The measurements as a markdown table."""
    s = result["settings"]
    rows = [
        [
            "MJX (`rollout_jit`)" if r["engine"] == "mjx" else f"native, `--solver {r['solver']}`",
            "-" if r["threads"] is None else str(r["threads"]),
            common.fmt(r["episode_steps_per_s"]),
            common.fmt(r["vs_mjx"], 2),
            common.fmt(r.get("compile_s"), 1),
            "yes" if r["all_held"] else "no",
        ]
        for r in result["runs"]
    ]
    header = ["engine", "threads", "episode steps/s", "vs MJX (paired)", "compile s", "all held"]
    return "\n".join(
        [
            f"# Evaluation speed, MJX and native MuJoCo ({s['robot']})",
            "",
            common.machine_md(result["machine"]),
            "",
            f"{s['episodes']} episodes x {s['steps']} control steps of the LQR from the MJX "
            f"evaluation's starts, trajectory kept; {s['repeats']} paired rounds after an "
            "untimed one (one call of every engine per round): speed is the median call, "
            "vs MJX the median of the per-round ratios.",
            "",
            common.md_table(header, rows),
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    """Measure the MJX evaluation and the native one; print and write the results."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot", choices=ROBOTS, default="model2")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--steps", type=int, default=2000, help="control steps per episode")
    p.add_argument("--repeats", type=int, default=3, help="paired rounds")
    p.add_argument("--json", default=None)
    p.add_argument("--md", default=None)
    args = p.parse_args(argv)
    env, n, steps = EnvConfig(robot=args.robot, max_steps=args.steps), args.episodes, args.steps
    mjx, compile_s = mjx_call(env, n, steps)
    calls: dict[Engine, Callable[[], bool]] = {("mjx", None, None): mjx}
    for threads in sorted({1, usable_cores()}):
        for solver in SOLVERS:
            calls[("native", solver, threads)] = native_call(env, solver, threads, n, steps)
    times, values = common.paired_rounds(calls, args.repeats)
    held = {name: all(v) for name, v in values.items()}  # every call's episodes held
    runs = []
    for name, t in times.items():
        ratios = [m / x for m, x in zip(times[("mjx", None, None)], t, strict=True)]
        run = dict(zip(("engine", "solver", "threads"), name, strict=True))
        run |= {"times_s": t, "episode_steps_per_s": n * steps / common.median(t)}
        runs.append(run | {"all_held": held[name], "vs_mjx": common.median(ratios)})
        print(runs[-1], file=sys.stderr, flush=True)
    runs[0]["compile_s"] = compile_s
    settings = {k: getattr(args, k) for k in ("robot", "episodes", "steps", "repeats")}
    result = {"machine": common.machine_info(), "settings": settings, "runs": runs}
    md = to_markdown(result)
    if args.json:
        common.write_json(args.json, result)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
