"""Steps per second of the gymnax and Gymnasium interfaces beside the raw env they wrap.

Measured side by side, at ``--num-envs`` (256) of ``--robot`` (model2), one device:

1. ``raw_scan``: ``train.py``'s own stepping, ``trainer.env_step`` (``vmap(env.step)``)
   in a jitted ``lax.scan`` of ``--steps`` control steps, actions given;
2. ``raw_loop``: the same ``trainer.env_step`` jitted and called once per step from
   Python on device arrays (what the Gymnasium interface adds to this is numpy);
3. ``vector``: ``MjxpendVectorEnv.step`` from Python, numpy actions in, numpy out
   (SAME_STEP autoreset, ``info["final_obs"]`` built when an episode ends);
4. ``gymnax_scan``: ``vmap(MjxpendGymnax.step)`` in a jitted ``lax.scan``, as rejax runs it;
5. one env: ``MjxpendEnv.step`` against native MuJoCo (``mj_step`` and the numpy port of
   the controller, ``mjxpend.native.NativeEnvs``, one env in this thread).

Paired rounds: each round times one call of ``--steps`` steps of every engine in turn,
and each ratio is the median of its per-round ratios, so the host's drifting speed is
the same on both sides of a ratio. Actions are uniform random (episodes end, so the
auto-resets are in the timing).

python benchmarks/gym_sps.py --json benchmarks/results/gym_sps.json \\
    --md benchmarks/results/gym_sps.md
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import common  # also applies the project's XLA flags before JAX starts
import jax
import jax.numpy as jnp
import numpy as np

from mjxpend import env as envlib
from mjxpend.choices import ROBOTS
from mjxpend.envs import MjxpendEnv, MjxpendGymnax, MjxpendVectorEnv
from mjxpend.native import NativeConsts, NativeEnvs
from mjxpend.robot import load_model
from mjxpend.task import EnvConfig
from mjxpend.trainer import env_step

ENGINES = ("raw_scan", "raw_loop", "vector", "gymnax_scan", "single", "native_single")
GOAL_OVERHEAD = 0.10  # the goal: the vector env at most 10 % slower than the raw env


def random_actions(seed: int, steps: int, n: int) -> np.ndarray:
    """(steps, n) int32 uniform actions."""
    return np.random.default_rng(seed).integers(0, 2, (steps, n)).astype(np.int32)


def raw_scan(params: envlib.EnvParams, n: int, actions: np.ndarray) -> Callable[[], None]:
    """One timed call: ``len(actions)`` steps of ``trainer.env_step`` in a jitted scan."""

    @jax.jit
    def run(state: envlib.State, acts: jax.Array) -> envlib.State:
        return jax.lax.scan(lambda s, a: (env_step(s, a, params), None), state, acts)[0]

    keys = jax.random.split(jax.random.key(0), n)
    holder = [jax.vmap(envlib.reset, in_axes=(0, None))(keys, params)]
    acts = jnp.asarray(actions)  # (T, n)

    def call() -> None:
        holder[0] = jax.block_until_ready(run(holder[0], acts))

    return call


def raw_loop(params: envlib.EnvParams, n: int, actions: np.ndarray) -> Callable[[], None]:
    """One timed call: ``len(actions)`` jitted ``trainer.env_step`` calls from Python."""
    step = jax.jit(env_step, donate_argnums=0)
    keys = jax.random.split(jax.random.key(0), n)
    holder = [jax.vmap(envlib.reset, in_axes=(0, None))(keys, params)]
    acts = [jnp.asarray(a) for a in actions]  # on device beforehand: (n,) each

    def call() -> None:
        s = holder[0]
        for a in acts:
            s = step(s, a, params)
        holder[0] = jax.block_until_ready(s)

    return call


def vector(robot: str, n: int, actions: np.ndarray) -> Callable[[], None]:
    """One timed call: ``len(actions)`` ``MjxpendVectorEnv.step`` calls."""
    env = MjxpendVectorEnv(n, robot)
    env.reset(seed=0)

    def call() -> None:
        for a in actions:
            env.step(a)

    return call


def gymnax_scan(robot: str, n: int, actions: np.ndarray) -> Callable[[], None]:
    """One timed call: ``len(actions)`` steps of ``vmap(MjxpendGymnax.step)`` in a jitted scan."""
    env = MjxpendGymnax(robot)
    params = env.default_params
    step = jax.vmap(env.step, in_axes=(None, 0, 0, None))

    @jax.jit
    def run(state: Any, acts: jax.Array) -> Any:
        return jax.lax.scan(lambda s, a: (step(None, s, a, params)[1], None), state, acts)[0]

    keys = jax.random.split(jax.random.key(0), n)
    holder = [jax.vmap(env.reset, in_axes=(0, None))(keys, params)[1]]
    acts = jnp.asarray(actions)

    def call() -> None:
        holder[0] = jax.block_until_ready(run(holder[0], acts))

    return call


def single(robot: str, actions: np.ndarray) -> Callable[[], None]:
    """One timed call: ``len(actions)`` ``MjxpendEnv.step`` calls (reset when an episode ends)."""
    env = MjxpendEnv(robot)
    env.reset(seed=0)
    acts = [int(a) for a in actions]

    def call() -> None:
        for a in acts:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    return call


def native_single(robot: str, actions: np.ndarray) -> Callable[[], None]:
    """One timed call: ``len(actions)`` native control steps of one env (``mj_step``)."""
    model = load_model(robot)
    envs = NativeEnvs(
        model, NativeConsts.from_model(model, EnvConfig(robot=robot)), 1, np.random.default_rng(0),
        physics="data",
    )  # fmt: skip
    acts = [a[None] for a in actions]  # (1,) each

    def call() -> None:
        for a in acts:
            envs.step(a)

    return call


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """Build every engine, warm each once, then time ``--rounds`` paired rounds."""
    machine = common.machine_info()  # its loadavg is the load at the start
    params = envlib.make_params(EnvConfig(robot=args.robot))
    batch = random_actions(1, args.steps, args.num_envs)  # (T, N)
    one = random_actions(2, args.single_steps, 1)[:, 0]  # (T1,)
    calls: dict[str, Callable[[], None]] = {}
    compile_s: dict[str, float] = {}
    builders: dict[str, Callable[[], Callable[[], None]]] = {
        "raw_scan": lambda: raw_scan(params, args.num_envs, batch),
        "raw_loop": lambda: raw_loop(params, args.num_envs, batch),
        "vector": lambda: vector(args.robot, args.num_envs, batch),
        "gymnax_scan": lambda: gymnax_scan(args.robot, args.num_envs, batch),
        "single": lambda: single(args.robot, one),
        "native_single": lambda: native_single(args.robot, one),
    }
    for name, build in builders.items():
        t0 = time.perf_counter()
        calls[name] = build()
        calls[name]()  # compile and warm up
        calls[name]()  # a carry whose types settle after one call compiles again here
        compile_s[name] = time.perf_counter() - t0
        print(f"[gym_sps] {name}: built and warmed in {compile_s[name]:.1f} s", file=sys.stderr)
    # Warmed above: a carry whose types settle after one call compiles again on the second.
    times, _ = common.paired_rounds({n: calls[n] for n in ENGINES}, args.rounds, warm=False)
    steps = {name: args.steps * args.num_envs for name in ENGINES[:4]}
    steps.update(single=args.single_steps, native_single=args.single_steps)
    sps = {name: [steps[name] / t for t in times[name]] for name in ENGINES}

    def paired(a: str, b: str) -> dict[str, float]:
        r = [x / y for x, y in zip(sps[a], sps[b], strict=True)]
        return {"median": common.median(r), "min": min(r), "max": max(r)}

    ratios = {
        "vector_vs_raw_scan": paired("vector", "raw_scan"),
        "vector_vs_raw_loop": paired("vector", "raw_loop"),
        "gymnax_scan_vs_raw_scan": paired("gymnax_scan", "raw_scan"),
        "raw_loop_vs_raw_scan": paired("raw_loop", "raw_scan"),
        "single_vs_native_single": paired("single", "native_single"),
    }
    return {
        "machine": machine,
        "robot": args.robot,
        "num_envs": args.num_envs,
        "steps_per_call": args.steps,
        "single_steps_per_call": args.single_steps,
        "rounds": args.rounds,
        "build_and_first_call_s": compile_s,
        "env_steps_per_s": {name: common.median(v) for name, v in sps.items()},
        "env_steps_per_s_rounds": sps,
        "paired_ratios": ratios,
        "overhead_goal": GOAL_OVERHEAD,
        "vector_overhead_met": ratios["vector_vs_raw_scan"]["median"] >= 1 - GOAL_OVERHEAD,
        "loadavg_end": list(os.getloadavg()),
    }


def to_markdown(r: dict[str, Any]) -> str:
    """The result as a markdown report."""
    label = {
        "raw_scan": "raw env, `train.py`'s stepping (`trainer.env_step` in a jitted scan)",
        "raw_loop": "raw env, jitted `trainer.env_step` called once per step",
        "vector": "`MjxpendVectorEnv.step` (Gymnasium, numpy in and out)",
        "gymnax_scan": "`vmap(MjxpendGymnax.step)` in a jitted scan (gymnax)",
        "single": "`MjxpendEnv.step`, one env (Gymnasium)",
        "native_single": "native MuJoCo, one env (`mj_step` + numpy controller)",
    }
    sps = r["env_steps_per_s"]
    rows = [
        [label[k], str(r["num_envs"] if k in ENGINES[:4] else 1), common.fmt(sps[k])]
        for k in ENGINES
    ]
    ratio_rows = [
        [k, f"{v['median']:.3f}", f"{v['min']:.3f}", f"{v['max']:.3f}"]
        for k, v in r["paired_ratios"].items()
    ]
    met = "met" if r["vector_overhead_met"] else "NOT met"
    return "\n".join(
        [
            f"# Gymnasium and gymnax interfaces against the raw env ({r['robot']})",
            "",
            common.machine_md(r["machine"]),
            "",
            f"{r['steps_per_call']} control steps per timed call ({r['single_steps_per_call']} "
            f"for one env), {r['rounds']} paired rounds; env steps/s are medians.",
            "",
            common.md_table(["engine", "envs", "env steps/s"], rows),
            "",
            common.md_table(
                ["paired ratio", "median", "lowest round", "highest round"], ratio_rows
            ),
            "",
            f"Goal, the vector env at most {r['overhead_goal']:.0%} slower than the raw env "
            f"(`vector_vs_raw_scan` >= {1 - r['overhead_goal']:.2f}): **{met}**.",
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; write JSON and markdown when asked."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot", default="model2", choices=ROBOTS)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=50, help="control steps per timed call")
    p.add_argument("--single-steps", type=int, default=500, help="one-env steps per timed call")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--json", help="write the result here")
    p.add_argument("--md", help="write a markdown report here")
    args = p.parse_args(argv)
    if min(args.num_envs, args.steps, args.single_steps, args.rounds) < 1:
        p.error("--num-envs, --steps, --single-steps and --rounds must be positive")
    result = measure(args)
    if args.json:
        common.write_json(args.json, result)
    md = to_markdown(result)
    if args.md:
        Path(args.md).write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
