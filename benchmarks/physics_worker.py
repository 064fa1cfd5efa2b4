"""One core's share of the multi-process MJX physics figure (run by ``sps.py``).

Pins itself to ``--core`` before JAX starts, compiles the same ``mjx.step`` program
as ``sps.py``'s single-process figure for ``--num-envs`` envs, runs one warm-up call,
prints ``ready`` and waits for ``go`` on stdin so that every worker times the same
wall-clock window (at least ``--repeats`` calls and ``--min-seconds``). Then prints
one JSON line: steps done and the window's start/end.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    """Compile, report ready, wait for go, time ``--repeats`` calls, print JSON."""
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--robot", default="model2")
    p.add_argument("--num-envs", type=int, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--repeats", type=int, required=True)
    p.add_argument("--core", type=int, required=True)
    p.add_argument("--min-seconds", type=float, default=2.0, help="keep calling until then")
    args = p.parse_args(argv)
    allowed = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {allowed[args.core % len(allowed)]})  # before XLA starts

    import jax
    import sps

    from mjxpend.env import EnvConfig, make_params

    params = make_params(EnvConfig(robot=args.robot))
    compiled, data, _, compile_s = sps.physics_program(params, args.num_envs, args.steps)
    data = jax.block_until_ready(compiled(data))  # warm-up
    print("ready", flush=True)
    if sys.stdin.readline().strip() != "go":
        return 1
    start = time.time()
    t0 = time.perf_counter()
    calls = 0
    # A window of seconds, not a few calls, so the workers' start skew does not matter.
    while calls < args.repeats or time.perf_counter() - t0 < args.min_seconds:
        data = jax.block_until_ready(compiled(data))
        calls += 1
    elapsed = time.perf_counter() - t0
    end = time.time()
    steps = calls * args.num_envs * args.steps * params.substeps
    report = {
        "core": args.core,
        "physics_steps": steps,
        "physics_steps_per_control": params.substeps,
        "physics_steps_per_s": steps / elapsed,
        "start": start,
        "end": end,
        "compile_s": compile_s,
    }
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
