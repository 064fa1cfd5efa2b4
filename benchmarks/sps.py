"""CPU steps-per-second benchmark: MJX versus the native MuJoCo a user would write instead.

Measured side by side in one run, on the same robot MJCF and physics options:

1. MJX physics: ``jit`` of a ``lax.scan`` over batched ``mjx.step`` (raw physics), and
   over batched ``mjxpend.env.step`` (control steps, with controller and auto-reset);
2. the training step of ``train.py`` (act + physics + scatter update), ``Trainer.chunk``,
   on every core as ``train.py`` runs it (``mjxpend.cores``) and held to one core;
3. the native peers: ``mujoco.mj_step`` from a Python loop, one env, numpy Q-learner;
   and the batched native trainer at the ratio batch size (``mujoco.rollout`` or an
   ``MjData`` per env over a thread pool, vectorised numpy controller and Q-update);
4. the CPU limit: ``mujoco.rollout`` with several threads, open loop, physics only;
5. compile time of the training step and time-to-first-step with and without the
   JAX persistent compilation cache (fresh subprocesses), optionally time-to-solve;
6. the headline ratios, paired: at the ratio batch size the trainer on every core, the
   trainer on one core and the batched native peer are timed one call each in turn,
   round after round, and each ratio is the median of its per-round ratios, so the
   host's speed, which drifts by tens of percent within a minute, is the same on both
   sides of every ratio.

python benchmarks/sps.py --json out.json --md out.md --plot out.png

This file measures; ``sps_report.py`` renders the markdown and the plot, also of a saved
JSON (``python benchmarks/sps_report.py out.json --md out.md --plot out.png``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import select
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import common  # also applies the project's XLA flags before JAX starts
import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np
import sps_report
from mujoco import mjx
from native_peer import NativePeer, NativeTrainer
from sps_report import by_n

from mjxpend import cores
from mjxpend import env as envlib
from mjxpend.choices import ROBOTS
from mjxpend.config import TrainConfig
from mjxpend.env import EnvConfig, EnvParams
from mjxpend.native import PHYSICS, NativeConsts, torso_pitch_np
from mjxpend.programs import make_programs
from mjxpend.robot import load_model

HERE = Path(__file__).resolve().parent


def _timed_loop(compiled: Any, carry: Any, repeats: int) -> tuple[list[float], Any]:
    """Time ``repeats`` calls of a donated ``carry -> carry`` function after one warm-up."""
    holder = [carry]

    def call() -> None:
        holder[0] = jax.block_until_ready(compiled(holder[0]))

    return common.time_calls(call, repeats), holder[0]


def _compile(fn: Any, *args: Any) -> tuple[Any, float, float]:
    """(compiled, lower seconds, compile seconds) of ``jax.jit``-wrapped ``fn``."""
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return compiled, t1 - t0, time.perf_counter() - t1


def physics_program(params: EnvParams, n: int, steps: int) -> tuple[Any, Any, float, float]:
    """(compiled, start data, lower s, compile s) of ``steps`` control periods of ``mjx.step``."""
    n_phys = steps * params.substeps
    batched = jax.vmap(mjx.step, in_axes=(None, 0))

    def run(data: mjx.Data) -> mjx.Data:
        return jax.lax.scan(lambda d, _: (batched(params.model, d), None), data, None, n_phys)[0]

    keys = jax.random.split(jax.random.key(0), n)
    data = jax.vmap(envlib.reset, in_axes=(0, None))(keys, params).data
    compiled, lower_s, compile_s = _compile(jax.jit(run, donate_argnums=0), data)
    return compiled, data, lower_s, compile_s


def bench_mjx_physics(params: EnvParams, n: int, steps: int, repeats: int) -> dict[str, Any]:
    """Raw ``mjx.step`` over ``steps`` control periods for ``n`` envs (fixed stand ctrl)."""
    n_phys = steps * params.substeps
    compiled, data, lower_s, compile_s = physics_program(params, n, steps)
    times, _ = _timed_loop(compiled, data, repeats)
    t = common.median(times)
    return {
        "num_envs": n,
        "physics_steps_per_s": n * n_phys / t,
        "control_steps_per_s": n * steps / t,
        "times_s": times,
        "lower_s": lower_s,
        "compile_s": compile_s,
    }


def bench_mjx_processes(
    robot: str, n: int, steps: int, repeats: int, procs: int, timeout: float
) -> dict[str, Any] | None:
    """``mjx.step`` on ``n`` envs split over ``procs`` processes, one pinned per core.

    XLA runs this program on one core, and two executions in one process (threads or
    forced host devices) deadlocked here, so the second core is only reachable from a
    second process. Each worker compiles its share, reports ready, and all start their
    timed calls together; throughput is all their steps over the union of their timed
    windows. None if ``n`` does not split evenly.
    """
    if procs < 2 or n % procs:
        return None
    cmd = [sys.executable, str(HERE / "physics_worker.py"), f"--robot={robot}"]
    cmd += [f"--num-envs={n // procs}", f"--steps={steps}", f"--repeats={repeats}"]
    workers = [
        subprocess.Popen(
            [*cmd, f"--core={i}"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=HERE,
        )
        for i in range(procs)
    ]
    try:
        for w in workers:  # each prints "ready" after compile + warm-up
            line = _readline(w, timeout)
            if line.strip() != "ready":
                raise RuntimeError(f"physics worker did not get ready: {line!r}")
        for w in workers:
            w.stdin.write("go\n")
            w.stdin.flush()
        reports = [json.loads(_readline(w, timeout)) for w in workers]
    finally:
        for w in workers:
            if w.poll() is None:
                w.kill()
            w.wait()
    window = max(r["end"] for r in reports) - min(r["start"] for r in reports)
    total = sum(r["physics_steps"] for r in reports)
    return {
        "num_envs": n,
        "processes": procs,
        "physics_steps_per_s": total / window,
        "control_steps_per_s": total / window / (reports[0]["physics_steps_per_control"]),
        "window_s": window,
        "per_process_physics_steps_per_s": [r["physics_steps_per_s"] for r in reports],
        "compile_s": [r["compile_s"] for r in reports],
    }


def _readline(proc: subprocess.Popen, timeout: float) -> str:
    """One stdout line of ``proc`` within ``timeout`` seconds (an MJX hang must not stall)."""
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    if not ready:
        raise TimeoutError(f"physics worker silent for {timeout:.0f} s")
    return proc.stdout.readline()


def bench_mjx_control(params: EnvParams, n: int, steps: int, repeats: int) -> dict[str, Any]:
    """Batched ``env.step`` (controller, substeps, auto-reset) with alternating actions."""
    vstep = jax.vmap(envlib.step, in_axes=(0, 0, None))

    def run(state: envlib.State) -> envlib.State:
        def body(s: envlib.State, i: jax.Array) -> tuple[envlib.State, None]:
            # Alternate per env and per step: episodes end and auto-reset, as in training.
            return vstep(s, (i + jnp.arange(n)) % 2, params), None

        return jax.lax.scan(body, state, jnp.arange(steps))[0]

    keys = jax.random.split(jax.random.key(0), n)
    state = jax.vmap(envlib.reset, in_axes=(0, None))(keys, params)
    compiled, lower_s, compile_s = _compile(jax.jit(run, donate_argnums=0), state)
    times, _ = _timed_loop(compiled, state, repeats)
    t = common.median(times)
    return {
        "num_envs": n,
        "control_steps_per_s": n * steps / t,
        "physics_steps_per_s": n * steps * params.substeps / t,
        "times_s": times,
        "lower_s": lower_s,
        "compile_s": compile_s,
    }


def train_config(env_config: EnvConfig, n: int, steps: int, devices: int) -> TrainConfig:
    """``train.py``'s default config at ``n`` envs; ``devices`` 1 holds it to one core."""
    # Tiny smoke batches cannot split into the default 4 tables.
    tables = TrainConfig.tables if n % TrainConfig.tables == 0 else 1
    return TrainConfig(
        env=env_config, num_envs=n, chunk_iters=steps, tables=tables, devices=devices
    )


@dataclasses.dataclass
class TrainProgram:
    """``train.py``'s compiled chunk for one batch, ready to be timed call by call."""

    call: Callable[[], None]  # one chunk, blocking; the state carries over
    devices: int
    lower_s: float
    compile_s: float
    physics_faults: Callable[[], int]  # so far, over every call


def train_program(env_config: EnvConfig, n: int, steps: int, devices: int = 0) -> TrainProgram:
    """The jitted training chunk of ``train.py`` (``chunk_iters=steps``) for ``n`` envs.

    ``devices`` 0 is ``train.py``'s default (every core, ``mjxpend.cores``); 1 is the
    same trainer held to one device, so one core.
    """
    config = train_config(env_config, n, steps, devices)
    mesh = cores.training_mesh(config)
    # train.py's own programs (donation included, so memory traffic matches).
    programs = make_programs(config, mesh)
    hyper, chunk = programs.hyper, programs.chunk
    ts = jax.block_until_ready(programs.init())
    compiled, lower_s, compile_s = _compile(chunk, ts, hyper)
    holder = [ts]

    def call() -> None:
        new_ts, _ = compiled(holder[0], hyper)
        holder[0] = jax.block_until_ready(new_ts)

    return TrainProgram(
        call=call,
        devices=1 if mesh is None else mesh.devices.size,
        lower_s=lower_s,
        compile_s=compile_s,
        physics_faults=lambda: int(holder[0].physics_faults),
    )


def bench_train(
    params: EnvParams, env_config: EnvConfig, n: int, steps: int, repeats: int, devices: int = 0
) -> tuple[dict[str, Any], TrainProgram]:
    """``train_program`` timed ``repeats`` calls, and the program (``bench_paired`` reuses it).

    ``params`` gives the physics-step count.
    """
    program = train_program(env_config, n, steps, devices)
    times = common.time_calls(program.call, repeats)
    t = common.median(times)
    row = {
        "num_envs": n,
        "chunk_iters": steps,
        "devices": program.devices,
        "control_steps_per_s": n * steps / t,
        "physics_steps_per_s": n * steps * params.substeps / t,
        "times_s": times,
        "lower_s": program.lower_s,
        "compile_s": program.compile_s,
        "physics_faults": program.physics_faults(),
    }
    return row, program


def bench_native_peer(env_config: EnvConfig, steps: int, repeats: int) -> dict[str, Any]:
    """The Python-loop native MuJoCo Q-learner: control (and physics) steps per second."""
    peer = NativePeer(TrainConfig(env=env_config))
    times = common.time_calls(lambda: peer.run(steps), repeats)
    t = common.median(times)
    return {
        "num_envs": 1,
        "steps_per_call": steps,
        "control_steps_per_s": steps / t,
        "physics_steps_per_s": steps * env_config.substeps / t,
        "times_s": times,
        "episodes": peer.episodes,
        "physics_faults": peer.physics_faults,
    }


def batched_peer(
    env_config: EnvConfig, n: int, steps: int, physics: str, threads: int
) -> NativeTrainer:
    """The batched native trainer (``NativeTrainer``) on ``n`` envs with ``train[]``'s config."""
    config = TrainConfig(env=env_config, num_envs=n, chunk_iters=steps)
    if n % config.tables:
        # Tiny smoke batches (2 envs) cannot split into 4 tables; the peer validates.
        config = dataclasses.replace(config, tables=1)
    return NativeTrainer(config, physics=physics, threads=threads)


def bench_native_batched_peer(
    env_config: EnvConfig, n: int, steps: int, repeats: int, physics: str, threads: int
) -> dict[str, Any]:
    """``batched_peer`` timed ``repeats`` calls of ``steps`` batched steps."""
    trainer = batched_peer(env_config, n, steps, physics, threads)
    config = trainer.config
    times = common.time_calls(lambda: trainer.run(steps), repeats)
    t = common.median(times)
    return {
        "num_envs": n,
        "physics": physics,
        "threads": threads,
        "tables": config.tables,
        "n_step": config.n_step,
        "steps_per_call": steps,
        "control_steps_per_s": n * steps / t,
        "physics_steps_per_s": n * steps * env_config.substeps / t,
        "times_s": times,
        "episodes": trainer.episodes,
        "physics_faults": trainer.physics_faults,
    }


def bench_paired(calls: dict[str, Callable[[], None]], rounds: int) -> dict[str, list[float]]:
    """Wall seconds of each engine's calls, one call of every engine per round, in turn.

    One untimed round first. Every call does the same transitions (the ratio batch, one
    chunk), so a ratio of two engines' seconds within one round is their speed ratio
    under the same host conditions (``common.paired_rounds``).
    """
    return common.paired_rounds(calls, rounds)[0]


def paired_ratios(times: dict[str, list[float]]) -> dict[str, Any]:
    """The two headline ratios as medians of their per-round ratios (``bench_paired``)."""
    vs_peer = [p / t for p, t in zip(times["native_batched_peer"], times["train"], strict=True)]
    vs_one = [o / t for o, t in zip(times["train_one_core"], times["train"], strict=True)]
    return {
        "ratio_train_vs_native_batched_peer": common.median(vs_peer),
        "ratio_train_all_cores_vs_one": common.median(vs_one),
        "rounds_train_vs_native_batched_peer": vs_peer,
        "rounds_train_all_cores_vs_one": vs_one,
    }


def bench_rollout(
    mj_model: mujoco.MjModel,
    consts: NativeConsts,
    n: int,
    steps: int,
    threads: int,
    repeats: int,
) -> dict[str, Any]:
    """``mujoco.rollout`` of ``n`` open-loop trajectories (stand ctrl) on ``threads`` threads."""
    n_phys = steps * consts.substeps
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(mj_model, spec)
    rng = np.random.default_rng(0)
    d = mujoco.MjData(mj_model)
    pitch = torso_pitch_np(consts.init_qpos[consts.root_qpos + 3 : consts.root_qpos + 7])
    initial = np.empty((n, nstate))
    for i in range(n):
        # The env's start distribution: settled pose, pole at a random tilt and rate.
        mujoco.mj_resetData(mj_model, d)
        d.qpos[:] = consts.init_qpos
        d.qvel[:] = consts.init_qvel
        d.qpos[consts.pole_qpos] = rng.uniform(-consts.init_angle, consts.init_angle) - pitch
        d.qvel[consts.pole_dof] = rng.uniform(-consts.init_rate, consts.init_rate)
        mujoco.mj_getState(mj_model, d, initial[i], spec)
    ctrl = np.zeros(mj_model.nu)
    ctrl[consts.leg_ctrl] = consts.q_stand
    # Inputs and outputs allocated once, so the timed calls only step physics.
    control = np.broadcast_to(ctrl, (n, n_phys, mj_model.nu)).copy()
    state_out = np.empty((n, n_phys, nstate))
    sensor_out = np.empty((n, n_phys, mj_model.nsensordata))
    datas = [mujoco.MjData(mj_model) for _ in range(threads)]

    def call() -> None:
        mujoco.rollout.rollout(
            mj_model,
            datas,
            initial,
            control,
            nstep=n_phys,
            state=state_out,
            sensordata=sensor_out,
            persistent_pool=True,
        )

    times = common.time_calls(call, repeats)
    t = common.median(times)
    if not np.all(np.isfinite(state_out)):
        raise RuntimeError("mujoco.rollout produced non-finite states")
    return {
        "num_envs": n,
        "threads": threads,
        "physics_steps_per_s": n * n_phys / t,
        "control_steps_per_s": n * steps / t,
        "times_s": times,
    }


def first_step(
    robot: str, n: int, steps: int, cache_dir: str | None, timeout: float
) -> dict[str, Any]:
    """Run ``first_step.py`` in a fresh interpreter; its phase timings plus outer wall time."""
    cmd = [
        sys.executable,
        str(HERE / "first_step.py"),
        f"--robot={robot}",
        f"--num-envs={n}",
        f"--chunk-iters={steps}",
    ]
    if cache_dir:
        cmd.append(f"--cache-dir={cache_dir}")
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"first_step.py failed ({proc.returncode}): {proc.stderr[-2000:]}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["process_wall_s"] = wall
    return result


def bench_first_step(robot: str, n: int, steps: int, timeout: float) -> dict[str, Any]:
    """Time-to-first-step without cache, with an empty cache and with a warm cache."""
    out: dict[str, Any] = {"num_envs": n, "chunk_iters": steps}
    out["no_cache"] = first_step(robot, n, steps, None, timeout)
    with tempfile.TemporaryDirectory(prefix="mjxpend-jax-cache-") as cache:
        out["cache_cold"] = first_step(robot, n, steps, cache, timeout)
        out["cache_warm"] = first_step(robot, n, steps, cache, timeout)
    return out


def bench_time_to_solve(num_envs: int, extra: list[str], timeout: float) -> dict[str, Any]:
    """Run ``train.py`` for every robot and read its ``summary.json``."""
    keys = ("solved", "solved_wall_s", "compile_s", "wall_s", "solved_at_episode", "env_steps")
    out: dict[str, Any] = {"num_envs": num_envs, "extra_args": extra}
    for robot in ROBOTS:
        with tempfile.TemporaryDirectory(prefix=f"mjxpend-tts-{robot}-") as tmp:
            cmd = [
                sys.executable,
                str(common.REPO / "train.py"),
                f"--robot={robot}",
                f"--num-envs={num_envs}",
                f"--ckpt-dir={tmp}/ckpt",
                *extra,
            ]
            t0 = time.perf_counter()
            proc = subprocess.run(
                cmd, capture_output=True, text=True, timeout=timeout, check=False, cwd=common.REPO
            )
            wall = time.perf_counter() - t0
            summary_path = Path(tmp) / "ckpt" / "summary.json"
            if proc.returncode != 0 or not summary_path.exists():
                raise RuntimeError(f"train.py {robot} failed ({proc.returncode}): {proc.stderr}")
            summary = json.loads(summary_path.read_text())
        out[robot] = {k: summary.get(k) for k in keys} | {"process_wall_s": wall}
    return out


def ratios(result: dict[str, Any], ref_n: int) -> dict[str, Any]:
    """Per-batch-size ratios to the native peer / rollout, and the two headline ratios."""
    native = result["native_peer"]["control_steps_per_s"]
    per_n = []
    for n in result["settings"]["num_envs"]:
        train = by_n(result["train"], n)
        one_core = by_n(result.get("train_one_core", []), n)
        phys = by_n(result["mjx_physics"], n)
        ctrl = by_n(result["mjx_control"], n)
        roll = by_n(result["rollout"], n)
        procs = by_n(result.get("mjx_physics_procs", []), n)
        per_n.append(
            {
                "num_envs": n,
                "train_vs_native_peer": train["control_steps_per_s"] / native,
                "train_all_cores_vs_one": None
                if one_core is None
                else train["control_steps_per_s"] / one_core["control_steps_per_s"],
                "mjx_control_vs_native_peer": ctrl["control_steps_per_s"] / native,
                "mjx_vs_rollout": phys["physics_steps_per_s"] / roll["physics_steps_per_s"],
                "mjx_procs_vs_rollout": None
                if procs is None
                else procs["physics_steps_per_s"] / roll["physics_steps_per_s"],
            }
        )
    ref = by_n(per_n, ref_n)
    batched = result["native_batched_peer"]["control_steps_per_s"]
    return {
        "per_num_envs": per_n,
        "ratio_num_envs": ref_n,
        "ratio_train_vs_native_peer": ref["train_vs_native_peer"],
        "ratio_train_all_cores_vs_one": ref["train_all_cores_vs_one"],
        "ratio_train_vs_native_batched_peer": by_n(result["train"], ref_n)["control_steps_per_s"]
        / batched,
        "ratio_mjx_vs_rollout": ref["mjx_vs_rollout"],
        "ratio_mjx_procs_vs_rollout": ref["mjx_procs_vs_rollout"],
    }


def build_parser() -> argparse.ArgumentParser:
    """Command line of the benchmark."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--robot", default="model2", choices=ROBOTS)
    p.add_argument("--num-envs", type=common.parse_ints, default=[1, 16, 64, 256, 1024])
    p.add_argument(
        "--steps",
        type=int,
        default=50,
        help="control steps per timed call, also the training chunk_iters (default %(default)s)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=10,
        help="timed calls per figure (median; 3 let the ratios swing by 0.3 on this machine)",
    )
    p.add_argument("--native-steps", type=int, default=10_000, help="control steps per native call")
    p.add_argument("--rollout-threads", type=int, default=2)
    p.add_argument(
        "--native-batched-physics",
        default=",".join(PHYSICS),
        help="physics backends of the batched native peer, comma-separated; the fastest "
        "is reported (default %(default)s)",
    )
    p.add_argument(
        "--native-batched-threads",
        type=int,
        default=None,
        help="threads of the batched native peer (default: --rollout-threads)",
    )
    p.add_argument(
        "--procs",
        type=int,
        default=len(os.sched_getaffinity(0)),
        help="processes (one per core) of the multi-process MJX figure; < 2 skips it",
    )
    p.add_argument("--worker-timeout", type=float, default=600.0)
    p.add_argument(
        "--ratio-num-envs",
        type=int,
        default=256,
        help="batch size of the headline ratios (largest measured if not in --num-envs)",
    )
    p.add_argument(
        "--first-step-num-envs",
        type=int,
        default=None,
        help="batch size of the time-to-first-step runs (default: the ratio batch size)",
    )
    p.add_argument("--no-first-step", action="store_true", help="skip time-to-first-step")
    p.add_argument("--first-step-timeout", type=float, default=1800.0)
    p.add_argument("--time-to-solve", action="store_true", help="also run train.py per robot")
    p.add_argument("--time-to-solve-num-envs", type=int, default=256)
    p.add_argument("--time-to-solve-args", default="", help="extra train.py flags (one string)")
    p.add_argument("--time-to-solve-timeout", type=float, default=4 * 3600.0)
    p.add_argument("--json", default=None, help="write the results JSON here")
    p.add_argument("--md", default=None, help="write a markdown table here")
    p.add_argument("--plot", default=None, help="write a PNG plot here")
    return p


@dataclasses.dataclass
class Run:
    """One benchmark run: its command line resolved, the model, and the log's clock."""

    args: argparse.Namespace
    num_envs: list[int]  # the batch sizes, sorted
    ref_n: int  # the batch size of the headline ratios
    batched_physics: list[str]  # the batched peer's backends, the fastest reported
    batched_threads: int
    env_config: EnvConfig
    mj_model: mujoco.MjModel
    params: EnvParams
    consts: NativeConsts
    t0: float

    def log(self, msg: str) -> None:
        """One progress line on stderr, stamped with the seconds since the start."""
        print(f"[{time.perf_counter() - self.t0:7.1f}s] {msg}", file=sys.stderr, flush=True)


def start_run(args: argparse.Namespace) -> Run:
    """Check the command line, keep JAX's caches off, ask for the cores, load the robot."""
    if args.steps <= 0 or args.repeats <= 0 or args.native_steps <= 0:
        raise SystemExit("--steps, --repeats and --native-steps must be positive")
    batched_physics = [p for p in args.native_batched_physics.split(",") if p]
    if not batched_physics or any(p not in PHYSICS for p in batched_physics):
        raise SystemExit(f"--native-batched-physics takes some of {','.join(PHYSICS)}")
    ns = sorted(set(args.num_envs))
    ref_n = args.ratio_num_envs if args.ratio_num_envs in ns else max(ns)
    if ref_n != args.ratio_num_envs:
        print(f"note: ratios at {ref_n} envs ({args.ratio_num_envs} not measured)", file=sys.stderr)
    # In-process compile times must be real compiles, never persistent-cache hits.
    common.set_persistent_cache(None)
    # The host devices train.py's default uses, before anything starts JAX.
    env_config = EnvConfig(robot=args.robot)
    cores.request_host_devices(train_config(env_config, ref_n, 1, devices=0))
    mj_model = load_model(args.robot)
    t0 = time.perf_counter()
    return Run(
        args=args,
        num_envs=ns,
        ref_n=ref_n,
        batched_physics=batched_physics,
        batched_threads=args.native_batched_threads or args.rollout_threads,
        env_config=env_config,
        mj_model=mj_model,
        params=envlib.make_params(env_config, mj_model),
        consts=NativeConsts.from_model(mj_model, env_config),
        t0=t0,
    )


def run_settings(run: Run) -> dict[str, Any]:
    """What the run measured with: its flags and the physics options of the MJCF."""
    args, opt = run.args, run.mj_model.opt
    return {
        "robot": args.robot,
        "num_envs": run.num_envs,
        "steps": args.steps,
        "repeats": args.repeats,
        "native_steps": args.native_steps,
        "rollout_threads": args.rollout_threads,
        "native_batched_physics": run.batched_physics,
        "native_batched_threads": run.batched_threads,
        "procs": args.procs,
        "substeps": run.env_config.substeps,
        "timestep_s": float(opt.timestep),
        "solver": mujoco.mjtSolver(opt.solver).name,
        "iterations": int(opt.iterations),
        "ls_iterations": int(opt.ls_iterations),
        "cone": mujoco.mjtCone(opt.cone).name,
        "integrator": mujoco.mjtIntegrator(opt.integrator).name,
    }


def measure_batched_peers(run: Run) -> list[dict[str, Any]]:
    """One block of ``bench_native_batched_peer`` per backend, at the ratio batch size."""
    out = []
    for physics in run.batched_physics:
        run.log(f"native batched peer ({physics}, {run.ref_n} envs)")
        out.append(
            bench_native_batched_peer(
                run.env_config,
                run.ref_n,
                run.args.steps,
                run.args.repeats,
                physics,
                run.batched_threads,
            )
        )
    return out


SWEPT = ("mjx_physics", "mjx_physics_procs", "mjx_control", "train", "train_one_core", "rollout")


def measure_sweep(run: Run, result: dict[str, Any]) -> dict[str, Callable[[], None]]:
    """Every MJX engine and ``rollout`` at every batch size, into ``result[SWEPT key]``.

    Returns the two trainers at the ratio batch size, compiled, for the paired rounds.
    """
    args, params = run.args, run.params
    steps, repeats = args.steps, args.repeats
    for key in SWEPT:
        result[key] = []
    paired: dict[str, Callable[[], None]] = {}
    for n in run.num_envs:
        run.log(f"{n} envs: rollout")
        row = bench_rollout(run.mj_model, run.consts, n, steps, args.rollout_threads, repeats)
        result["rollout"].append(row)
        run.log(f"{n} envs: MJX physics")
        result["mjx_physics"].append(bench_mjx_physics(params, n, steps, repeats))
        if args.procs >= 2 and n % args.procs == 0:
            run.log(f"{n} envs: MJX physics, {args.procs} processes")
            result["mjx_physics_procs"].append(
                bench_mjx_processes(args.robot, n, steps, repeats, args.procs, args.worker_timeout)
            )
        run.log(f"{n} envs: MJX control")
        result["mjx_control"].append(bench_mjx_control(params, n, steps, repeats))
        run.log(f"{n} envs: training step (every core, as train.py)")
        row, every_core = bench_train(params, run.env_config, n, steps, repeats)
        result["train"].append(row)
        run.log(f"{n} envs: training step held to one core (--devices 1)")
        row, one_core = bench_train(params, run.env_config, n, steps, repeats, devices=1)
        result["train_one_core"].append(row)
        if n == run.ref_n:
            paired = {"train": every_core.call, "train_one_core": one_core.call}
    return paired


def measure_paired(
    run: Run, programs: dict[str, Callable[[], None]], peer_physics: str
) -> dict[str, Any]:
    """The paired rounds of the two trainers and the batched peer on ``peer_physics``."""
    rounds = 2 * run.args.repeats
    run.log(
        f"paired rounds at {run.ref_n} envs: every core, one core, native peer ({peer_physics})"
    )
    steps = run.args.steps
    peer = batched_peer(run.env_config, run.ref_n, steps, peer_physics, run.batched_threads)
    times = bench_paired({**programs, "native_batched_peer": lambda: peer.run(steps)}, rounds)
    return {
        "num_envs": run.ref_n,
        "steps_per_call": steps,
        "rounds": rounds,
        "native_batched_peer_physics": peer_physics,
        "native_batched_peer_threads": run.batched_threads,
        "times_s": times,
        **paired_ratios(times),
    }


def measure_startup(run: Run, result: dict[str, Any]) -> None:
    """The compile time at the ratio batch size, and the fresh-process runs asked for."""
    args = run.args
    ref_train = by_n(result["train"], run.ref_n)
    result["compile"] = {
        "num_envs": run.ref_n,
        "train_lower_s": ref_train["lower_s"],
        "train_compile_s": ref_train["compile_s"],
    }
    if not args.no_first_step:
        fs_n = args.first_step_num_envs or run.ref_n
        run.log(f"time to first step ({fs_n} envs, 3 subprocesses)")
        result["first_step"] = bench_first_step(
            args.robot, fs_n, args.steps, args.first_step_timeout
        )
    if args.time_to_solve:
        run.log("time to solve (train.py per robot)")
        result["time_to_solve"] = bench_time_to_solve(
            args.time_to_solve_num_envs,
            shlex.split(args.time_to_solve_args),
            args.time_to_solve_timeout,
        )


def add_ratios(result: dict[str, Any], ref_n: int) -> None:
    """The ratios into ``result``: the headline ones paired, the blocks' ones beside them."""
    r = ratios(result, ref_n)
    result["ratios"] = {"per_num_envs": r["per_num_envs"]}
    result["ratio_num_envs"] = r["ratio_num_envs"]
    result["ratio_train_vs_native_peer"] = r["ratio_train_vs_native_peer"]
    # The headline ratios are the paired ones; the ratios of the separate blocks of calls
    # stay beside them (``*_blocks``), as measured before the paired rounds existed.
    for key in ("ratio_train_all_cores_vs_one", "ratio_train_vs_native_batched_peer"):
        result[key] = result["paired"][key]
        result[key + "_blocks"] = r[key]
    paired = result["ratio_train_vs_native_batched_peer"]
    result["ratios"]["ratio_train_vs_native_batched_peer"] = paired
    peer_rate = result["native_batched_peer"]["control_steps_per_s"]
    result["native_batched_peer_control_steps_per_s"] = peer_rate
    result["ratio_mjx_vs_rollout"] = r["ratio_mjx_vs_rollout"]
    result["ratio_mjx_procs_vs_rollout"] = r["ratio_mjx_procs_vs_rollout"]


def headline(result: dict[str, Any]) -> str:
    """The headline ratios on one line, for the log."""
    return (
        f"ratio_train_vs_native_peer={result['ratio_train_vs_native_peer']:.2f} "
        f"ratio_train_all_cores_vs_one={common.fmt(result['ratio_train_all_cores_vs_one'], 2)} "
        f"ratio_train_vs_native_batched_peer={result['ratio_train_vs_native_batched_peer']:.2f} "
        f"ratio_mjx_vs_rollout={result['ratio_mjx_vs_rollout']:.2f} "
        f"ratio_mjx_procs_vs_rollout={common.fmt(result['ratio_mjx_procs_vs_rollout'], 2)} "
        f"({result['ratio_num_envs']} envs)"
    )


def main(argv: list[str] | None = None) -> int:
    """Run every engine at every batch size and write JSON / markdown / plot."""
    run = start_run(build_parser().parse_args(argv))
    args = run.args
    result: dict[str, Any] = {"machine": common.machine_info(), "settings": run_settings(run)}
    run.log("native peer")
    native_runs = [bench_native_peer(run.env_config, args.native_steps, args.repeats)]
    batched_runs = measure_batched_peers(run)
    programs = measure_sweep(run, result)
    # The peers again after the MJX figures; the fastest run of each is the peer, so
    # machine noise can only make MJX look worse.
    run.log("native peer again")
    native_runs.append(bench_native_peer(run.env_config, args.native_steps, args.repeats))
    batched_runs += measure_batched_peers(run)
    best_batched = max(batched_runs, key=lambda r: r["control_steps_per_s"])
    result["paired"] = measure_paired(run, programs, best_batched["physics"])
    result["native_batched_peer"] = best_batched | {"runs": batched_runs}
    result["native_peer"] = max(native_runs, key=lambda r: r["control_steps_per_s"]) | {
        "runs_control_steps_per_s": [r["control_steps_per_s"] for r in native_runs]
    }
    measure_startup(run, result)
    add_ratios(result, run.ref_n)
    result["machine"]["loadavg_end"] = list(os.getloadavg())
    result["total_wall_s"] = time.perf_counter() - run.t0
    if args.json:
        common.write_json(args.json, result)
    sps_report.write(result, args.md, args.plot)
    run.log(headline(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
