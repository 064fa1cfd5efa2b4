"""Time from process start to the first finished training chunk (run by ``sps.py``).

Runs in a fresh interpreter so nothing is warm; with ``--cache-dir`` the JAX
persistent compilation cache is enabled there (min compile time 0, so every program
is cached). Prints one JSON line with the phase timings.
"""

from __future__ import annotations

import time

T_START = time.perf_counter()

import argparse  # noqa: E402  (after T_START on purpose: imports are part of the cost)
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Build, compile and run one training chunk; print the phase timings as JSON."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--robot", default="model2")
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--chunk-iters", type=int, default=50)
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument(
        "--devices", type=int, default=0, help="train.py's --devices (0: every core)"
    )
    args = parser.parse_args(argv)

    import common  # applies the project's XLA flags before JAX starts)
    import jax

    common.set_persistent_cache(args.cache_dir)
    from mjxpend import cores
    from mjxpend.config import TrainConfig
    from mjxpend.env import EnvConfig
    from mjxpend.programs import make_programs

    t_import = time.perf_counter()
    config = TrainConfig(
        env=EnvConfig(robot=args.robot),
        num_envs=args.num_envs,
        chunk_iters=args.chunk_iters,
        devices=args.devices,
    )
    # The program train.py runs: on every core (mjxpend.cores), or on one.
    cores.request_host_devices(config)
    programs = make_programs(config, cores.training_mesh(config))
    hyper = programs.hyper
    ts = jax.block_until_ready(programs.init())
    t_setup = time.perf_counter()
    lowered = programs.chunk.lower(ts, hyper)
    t_lower = time.perf_counter()
    compiled = lowered.compile()
    t_compile = time.perf_counter()
    ts, _ = compiled(ts, hyper)
    jax.block_until_ready(ts.q)
    t_first = time.perf_counter()

    cache_files = (
        sum(1 for p in Path(args.cache_dir).rglob("*") if p.is_file()) if args.cache_dir else 0
    )
    print(
        json.dumps(
            {
                "import_s": t_import - T_START,
                "setup_s": t_setup - t_import,
                "lower_s": t_lower - t_setup,
                "compile_s": t_compile - t_lower,
                "first_chunk_s": t_first - t_compile,
                "to_first_step_s": t_first - T_START,
                "cache_files": cache_files,
                "devices": programs.shards,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
