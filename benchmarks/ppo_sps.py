"""The neural learner against the table: training steps/s, paired, and cold-cache wall time.

1. ``train.py``'s training chunk of each learner at ``--num-envs`` (default 256), both on
   every core as ``train.py`` runs them (``mjxpend.cores``: 4 shards of 64 envs on 2
   cores), compiled in this process, then timed one call each in turn, round after round;
   the ratio is the median of the per-round ratios, so the host's drifting speed is the
   same on both sides of every ratio (``common.paired_rounds``). Optionally PPO held
   to one device too (``--one-core``).
2. ``--wall``: the default command of each learner (``train.py --robot R --num-envs 256``
   and the same with ``--algo ppo``) as fresh processes, one after the other, each from
   an empty ``JAX_COMPILATION_CACHE_DIR``: process wall time, and ``summary.json``'s
   wall, compile, train and final-evaluation seconds, transitions and balance.

python benchmarks/ppo_sps.py --json benchmarks/results/ppo_sps.json \\
    --md benchmarks/results/ppo_sps.md
python benchmarks/ppo_sps.py --wall --robot model2 --json /tmp/wall.json
python benchmarks/ppo_sps.py --preset randomized --json benchmarks/results/ppo_sps_randomized.json

``--preset randomized`` times each learner's ``--preset randomized`` chunk instead: the
table's under ``--randomize``, the network's with sensor noise, delay and ``--obs-history``.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import common  # also applies the project's XLA flags before JAX starts

from mjxpend import cores
from mjxpend.config import preset_config
from mjxpend.ppoconfig import PPO_PRESETS, PPOConfig, ppo_preset

SUMMARY_KEYS = (
    "wall_s", "compile_s", "train_s", "select_s", "final_eval_s", "env_steps", "sps",
    "balance_success_rate", "greedy_success_rate", "solved_at_env_step",
)  # fmt: skip


def configs(robot: str, n: int, steps: int, preset: str = "default") -> dict[str, Any]:
    """The two learners' ``preset`` configs at ``n`` envs, ``steps`` steps per chunk."""
    shape = {"num_envs": n, "chunk_iters": steps}
    out = {}
    for name, base in (("table", preset_config(preset)), ("ppo", ppo_preset(preset))):
        env = dataclasses.replace(base.env, robot=robot)
        out[name] = dataclasses.replace(base, env=env, **shape)
    return out


def program(config: Any) -> tuple[Callable[[], None], dict[str, Any]]:
    """(one blocking chunk call, its facts) of ``train.py``'s programs for ``config``."""
    import jax

    from mjxpend.programs import make_programs

    mesh = cores.training_mesh(config)
    programs = make_programs(config, mesh)
    ts = jax.block_until_ready(programs.init())
    t0 = time.perf_counter()
    compiled = programs.chunk.lower(ts, programs.hyper).compile()
    compile_s = time.perf_counter() - t0
    holder = [ts]

    def call() -> None:
        new_ts, _ = compiled(holder[0], programs.hyper)
        holder[0] = jax.block_until_ready(new_ts)

    return call, {"devices": programs.shards, "compile_s": compile_s}


def variant(base: PPOConfig, text: str) -> tuple[str, PPOConfig]:
    """``NAME:FIELD=VALUE,FIELD=VALUE`` -> (name, ``base`` with those fields); ``--variant``."""
    name, _, spec = text.partition(":")
    fields = {f.name: f for f in dataclasses.fields(PPOConfig)}
    changes: dict[str, Any] = {}
    for item in filter(None, spec.split(";")):
        key, _, value = item.partition("=")
        changes[key] = ast.literal_eval(value)
        if fields[key].type in ("int", "float"):
            changes[key] = {"int": int, "float": float}[fields[key].type](changes[key])
    return name, dataclasses.replace(base, **changes)


def measure_sps(ns: argparse.Namespace) -> dict[str, Any]:
    """Paired steps/s of the two learners' chunks (and PPO on one core with ``--one-core``)."""
    cfgs = configs(ns.robot, ns.num_envs, ns.chunk_iters, ns.preset)
    for text in ns.variant:
        name, cfg = variant(cfgs["ppo"], text)
        cfgs[name] = cfg
    if ns.one_core:
        cfgs["ppo_one_core"] = PPOConfig(
            env=cfgs["ppo"].env, num_envs=ns.num_envs, chunk_iters=ns.chunk_iters, devices=1
        )
    # Before JAX starts: the host devices every core needs (train.py does the same).
    cores.request_host_devices(cfgs["table"])
    calls, facts = {}, {}
    for name, cfg in cfgs.items():
        calls[name], facts[name] = program(cfg)
        print(f"compiled {name}: {facts[name]}", flush=True)
    times, _ = common.paired_rounds(calls, ns.rounds)
    per_call = ns.num_envs * ns.chunk_iters
    rows = {
        name: {
            **facts[name],
            "control_steps_per_s": per_call / common.median(t),
            "times_s": t,
        }
        for name, t in times.items()
    }
    ratio = lambda name: [t / p for t, p in zip(times["table"], times[name], strict=True)]  # noqa: E731
    ratios = ratio("ppo")
    others = [n for n in times if n not in ("table", "ppo")]
    return {
        "ratio_variants_vs_table": {n: common.median(ratio(n)) for n in others},
        "preset": ns.preset,
        "robot": ns.robot,
        "num_envs": ns.num_envs,
        "chunk_iters": ns.chunk_iters,
        "rounds": ns.rounds,
        "programs": rows,
        "ratio_ppo_vs_table": common.median(ratios),
        "rounds_ppo_vs_table": ratios,
    }


def cold_run(flags: list[str], out: Path) -> dict[str, Any]:
    """``train.py FLAGS`` as a fresh process from an empty compilation cache."""
    with tempfile.TemporaryDirectory(prefix="mjxpend-cold-") as cache:
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache}
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "train.py", *flags, "--ckpt-dir", str(out)],
            cwd=common.REPO, env=env, capture_output=True, text=True,
        )  # fmt: skip
        wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"train.py {' '.join(flags)} failed: {proc.stderr[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    return {"flags": flags, "process_wall_s": wall, **{k: summary.get(k) for k in SUMMARY_KEYS}}


def measure_wall(ns: argparse.Namespace) -> dict[str, Any]:
    """The default command of each learner, cold, one after the other (``--wall``)."""
    base = ["--robot", ns.robot, "--num-envs", str(ns.num_envs), "--seed", str(ns.seed)]
    runs: dict[str, list[dict[str, Any]]] = {"table": [], "ppo": []}
    with tempfile.TemporaryDirectory(prefix="mjxpend-wall-") as tmp:
        root = ns.wall_dir or Path(tmp)  # --wall-dir keeps the runs' checkpoints
        for i in range(ns.wall_repeats):
            for name, extra in (("table", []), ("ppo", ["--algo", "ppo"])):
                row = cold_run(base + extra, root / f"{name}{i}")
                runs[name].append(row)
                print(f"{name}: {row}", flush=True)
    ratio = [p["process_wall_s"] / t["process_wall_s"] for t, p in zip(*runs.values(), strict=True)]
    return {"robot": ns.robot, "runs": runs, "ratio_ppo_vs_table_wall": ratio}


def markdown(result: dict[str, Any]) -> str:
    """The paired steps/s as a markdown table."""
    lines = ["| program | devices | steps/s | compile s |", "|---|---|---|---|"]
    for name, row in result["programs"].items():
        lines.append(
            f"| {name} | {row['devices']} | {row['control_steps_per_s']:,.0f} | "
            f"{row['compile_s']:.1f} |"
        )
    lines.append(
        f"\nPPO / table (median of {result['rounds']} paired rounds): "
        f"{result['ratio_ppo_vs_table']:.2f}x"
    )
    for name, ratio in result.get("ratio_variants_vs_table", {}).items():
        lines.append(f"{name} / table: {ratio:.2f}x")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Measure and write JSON (and markdown)."""
    p = argparse.ArgumentParser(prog="ppo_sps.py", description=__doc__.splitlines()[0])
    p.add_argument("--robot", default="model2")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--chunk-iters", type=int, default=50)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--one-core", action="store_true", help="also PPO held to one device")
    p.add_argument(
        "--preset",
        default="default",
        choices=PPO_PRESETS,
        help="time both learners' --preset chunks (steps/s only)",
    )
    p.add_argument(
        "--variant",
        action="append",
        default=[],
        help="another PPO program: NAME:FIELD=VALUE;FIELD=VALUE (e.g. e1:update_epochs=1)",
    )
    p.add_argument("--wall", action="store_true", help="cold-cache default runs, not steps/s")
    p.add_argument("--wall-repeats", type=int, default=1)
    p.add_argument("--wall-dir", type=Path, help="keep the --wall runs' directories here")
    p.add_argument("--json", type=Path)
    p.add_argument("--md", type=Path)
    ns = p.parse_args(argv)
    if ns.wall and ns.preset != "default":
        p.error("--wall times the default commands; --preset is for steps/s")
    result = measure_wall(ns) if ns.wall else measure_sps(ns)
    result["machine"] = common.machine_info()
    if ns.json:
        ns.json.write_text(json.dumps(result, indent=2) + "\n")
    if ns.md and not ns.wall:
        ns.md.write_text(markdown(result))
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=1)[:3000])
    return 0


if __name__ == "__main__":
    sys.exit(main())
