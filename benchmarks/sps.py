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
from mujoco import mjx
from native_peer import PHYSICS, NativePeer, NativeTrainer, PeerConsts, torso_pitch_np

from mjxpend import cores
from mjxpend import env as envlib
from mjxpend.choices import ROBOTS
from mjxpend.config import TrainConfig
from mjxpend.env import EnvConfig, EnvParams
from mjxpend.robot import load_model
from mjxpend.run import make_programs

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


def batched_peer(env_config: EnvConfig, n: int, steps: int, physics: str, threads: int) -> Any:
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
    under the same host conditions.
    """
    for call in calls.values():
        call()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - t0)
    return times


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
    consts: PeerConsts,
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


def first_step(robot: str, n: int, steps: int, cache_dir: str | None, timeout: float) -> dict:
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


def _by_n(rows: list[dict[str, Any]], n: int) -> dict[str, Any] | None:
    return next((r for r in rows if r["num_envs"] == n), None)


def ratios(result: dict[str, Any], ref_n: int) -> dict[str, Any]:
    """Per-batch-size ratios to the native peer / rollout, and the two headline ratios."""
    native = result["native_peer"]["control_steps_per_s"]
    per_n = []
    for n in result["settings"]["num_envs"]:
        train = _by_n(result["train"], n)
        one_core = _by_n(result.get("train_one_core", []), n)
        phys = _by_n(result["mjx_physics"], n)
        ctrl = _by_n(result["mjx_control"], n)
        roll = _by_n(result["rollout"], n)
        procs = _by_n(result.get("mjx_physics_procs", []), n)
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
    ref = _by_n(per_n, ref_n)
    batched = result["native_batched_peer"]["control_steps_per_s"]
    return {
        "per_num_envs": per_n,
        "ratio_num_envs": ref_n,
        "ratio_train_vs_native_peer": ref["train_vs_native_peer"],
        "ratio_train_all_cores_vs_one": ref["train_all_cores_vs_one"],
        "ratio_train_vs_native_batched_peer": _by_n(result["train"], ref_n)["control_steps_per_s"]
        / batched,
        "ratio_mjx_vs_rollout": ref["mjx_vs_rollout"],
        "ratio_mjx_procs_vs_rollout": ref["mjx_procs_vs_rollout"],
    }


def _group_physics(runs: list[dict[str, Any]]) -> list[tuple[str, list[dict[str, Any]]]]:
    """The batched peer's runs grouped by physics backend, in first-seen order."""
    kinds = list(dict.fromkeys(r["physics"] for r in runs))
    return [(k, [r for r in runs if r["physics"] == k]) for k in kinds]


def _rate(rows: list[dict[str, Any]], n: int) -> float | None:
    """Control steps per second of the row for ``n`` envs, if measured."""
    row = _by_n(rows, n)
    return None if row is None else row["control_steps_per_s"]


def to_markdown(result: dict[str, Any]) -> str:
    """The benchmark as markdown tables."""
    s = result["settings"]
    rows = []
    for n in s["num_envs"]:
        phys, ctrl = _by_n(result["mjx_physics"], n), _by_n(result["mjx_control"], n)
        train, roll = _by_n(result["train"], n), _by_n(result["rollout"], n)
        ratio = _by_n(result["ratios"]["per_num_envs"], n)
        procs = _by_n(result.get("mjx_physics_procs", []), n)
        rows.append(
            [
                str(n),
                common.fmt(phys["physics_steps_per_s"]),
                common.fmt(None if procs is None else procs["physics_steps_per_s"]),
                common.fmt(roll["physics_steps_per_s"]),
                common.fmt(ctrl["control_steps_per_s"]),
                common.fmt(train["control_steps_per_s"]),
                common.fmt(_rate(result.get("train_one_core", []), n)),
                common.fmt(ratio["train_all_cores_vs_one"], 2),
                common.fmt(ratio["train_vs_native_peer"], 2),
                common.fmt(ratio["mjx_vs_rollout"], 2),
                common.fmt(ratio["mjx_procs_vs_rollout"], 2),
                common.fmt(train["compile_s"], 1),
            ]
        )
    header = [
        "num envs",
        "MJX physics steps/s",
        f"MJX physics, {s['procs']} processes",
        f"rollout ({s['rollout_threads']} thr) physics steps/s",
        "MJX env control steps/s",
        "train control steps/s (every core)",
        "train, one core",
        "every core / one",
        "train / native peer",
        "MJX / rollout",
        f"MJX {s['procs']} proc / rollout",
        "train compile s",
    ]
    native = result["native_peer"]
    fs = result.get("first_step")
    parts = [
        f"# mjxpend CPU benchmark ({s['robot']})",
        "",
        common.machine_md(result["machine"]),
        "",
        f"Control step = {s['substeps']} physics steps of {s['timestep_s'] * 1e3:g} ms; "
        f"{s['steps']} control steps per timed call; median of {s['repeats']} repeats "
        "after one warm-up call.",
        "",
        common.md_table(header, rows),
        "",
        f"Native peer (mj_step + numpy Q-learning, 1 env): "
        f"{common.fmt(native['control_steps_per_s'])} control steps/s "
        f"({common.fmt(native['physics_steps_per_s'])} physics steps/s).",
        "",
        "Native batched peer (NativeTrainer, numpy Q-learning, the training step's config), "
        f"{result['native_batched_peer']['num_envs']} envs:",
        "",
        common.md_table(
            ["physics", "threads", "control steps/s (each run)", "best"],
            [
                [
                    physics,
                    str(runs[0]["threads"]),
                    ", ".join(common.fmt(r["control_steps_per_s"]) for r in runs),
                    common.fmt(max(r["control_steps_per_s"] for r in runs)),
                ]
                for physics, runs in _group_physics(result["native_batched_peer"]["runs"])
            ],
        ),
        "",
        f"**ratio_train_vs_native_peer** ({result['ratio_num_envs']} envs): "
        f"{result['ratio_train_vs_native_peer']:.2f}  ",
        f"**ratio_train_vs_native_batched_peer** ({result['ratio_num_envs']} envs, paired): "
        f"{result['ratio_train_vs_native_batched_peer']:.2f} (separate blocks: "
        f"{result['ratio_train_vs_native_batched_peer_blocks']:.2f})  ",
        f"**ratio_train_all_cores_vs_one** ({result['ratio_num_envs']} envs, paired): "
        f"{common.fmt(result.get('ratio_train_all_cores_vs_one'), 2)} (separate blocks: "
        f"{common.fmt(result.get('ratio_train_all_cores_vs_one_blocks'), 2)})  ",
        f"**ratio_mjx_vs_rollout** ({result['ratio_num_envs']} envs): "
        f"{result['ratio_mjx_vs_rollout']:.2f}  ",
        f"**ratio_mjx_procs_vs_rollout** ({result['ratio_num_envs']} envs, "
        f"{s['procs']} processes): {common.fmt(result['ratio_mjx_procs_vs_rollout'], 2)}",
    ]
    paired = result["paired"]
    parts += [
        "",
        f"Paired rounds ({paired['rounds']} rounds at {paired['num_envs']} envs, one call of "
        f"{paired['steps_per_call']} steps of each engine per round, in turn; the native "
        f"peer on `{paired['native_batched_peer_physics']}`): each headline ratio is the "
        "median of its per-round ratios.",
        "",
        common.md_table(
            ["ratio", "median", "lowest round", "highest round"],
            [
                [name, f"{paired[name]:.2f}", f"{min(rounds):.2f}", f"{max(rounds):.2f}"]
                for name, rounds in (
                    (key, paired["rounds_" + key.removeprefix("ratio_")])
                    for key in (
                        "ratio_train_vs_native_batched_peer",
                        "ratio_train_all_cores_vs_one",
                    )
                )
            ],
        ),
    ]
    if fs:
        fs_rows = [
            [
                mode,
                common.fmt(fs[mode]["import_s"], 1),
                common.fmt(fs[mode]["lower_s"], 1),
                common.fmt(fs[mode]["compile_s"], 1),
                common.fmt(fs[mode]["to_first_step_s"], 1),
                common.fmt(fs[mode]["process_wall_s"], 1),
            ]
            for mode in ("no_cache", "cache_cold", "cache_warm")
        ]
        parts += [
            "",
            f"## Time to first training step ({fs['num_envs']} envs, fresh process)",
            "",
            common.md_table(
                ["cache", "import s", "lower s", "compile s", "to first step s", "process s"],
                fs_rows,
            ),
        ]
    tts = result.get("time_to_solve")
    if tts:
        tts_rows = [
            [
                robot,
                str(tts[robot]["solved"]),
                common.fmt(tts[robot]["solved_wall_s"], 1),
                common.fmt(tts[robot]["compile_s"], 1),
                common.fmt(tts[robot]["wall_s"], 1),
            ]
            for robot in ROBOTS
        ]
        parts += [
            "",
            f"## Time to solve (train.py, {tts['num_envs']} envs)",
            "",
            common.md_table(["robot", "solved", "solved wall s", "compile s", "wall s"], tts_rows),
        ]
    return "\n".join(parts) + "\n"


def plot(result: dict[str, Any], path: str) -> None:
    """PNG: physics and control steps/s versus number of envs, one line per engine."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = result["settings"]["num_envs"]
    fig, (ax_p, ax_c) = plt.subplots(1, 2, figsize=(11, 4.2))
    thr = result["settings"]["rollout_threads"]
    # (label, rows, marker style, colour); one colour per engine across both panels.
    series_p = [
        ("MJX mjx.step", result["mjx_physics"], "o-", "C0"),
        (
            f"MJX mjx.step, {result['settings']['procs']} processes",
            result.get("mjx_physics_procs", []),
            "o--",
            "C4",
        ),
        ("MJX env.step", result["mjx_control"], "s-", "C1"),
        (f"mujoco.rollout ({thr} thr)", result["rollout"], "^-", "C2"),
    ]
    series_c = [
        ("MJX env.step", result["mjx_control"], "s-", "C1"),
        ("training step (every core)", result["train"], "D-", "C3"),
        ("training step, one core", result.get("train_one_core", []), "d--", "C3"),
    ]
    for ax, series, unit in ((ax_p, series_p, "physics"), (ax_c, series_c, "control")):
        for label, rows, style, colour in series:
            pts = [(n, _by_n(rows, n)) for n in ns]
            pts = [(n, row[f"{unit}_steps_per_s"]) for n, row in pts if row is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), style, color=colour, label=label)
    native = result["native_peer"]
    ax_p.axhline(native["physics_steps_per_s"], ls="--", c="k", label="native peer (1 env)")
    ax_c.axhline(native["control_steps_per_s"], ls="--", c="k", label="native peer (1 env)")
    nb = result["native_batched_peer"]
    label = f"native batched peer ({nb['physics']}, {nb['threads']} thr)"
    for ax, unit in ((ax_p, "physics"), (ax_c, "control")):
        ax.plot([nb["num_envs"]], [nb[f"{unit}_steps_per_s"]], "kP", ms=9, label=label)
    for ax, title in ((ax_p, "physics steps/s"), (ax_c, "control steps/s")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("num envs")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"mjxpend CPU benchmark, {result['settings']['robot']}, {common.cpu_model()}")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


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


def main(argv: list[str] | None = None) -> int:
    """Run every engine at every batch size and write JSON / markdown / plot."""
    args = build_parser().parse_args(argv)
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
    default = train_config(env_config, ref_n, 1, devices=0)
    cores.request_host_devices(default)
    mj_model = load_model(args.robot)
    opt = mj_model.opt
    result: dict[str, Any] = {
        "machine": common.machine_info(),
        "settings": {
            "robot": args.robot,
            "num_envs": ns,
            "steps": args.steps,
            "repeats": args.repeats,
            "native_steps": args.native_steps,
            "rollout_threads": args.rollout_threads,
            "native_batched_physics": batched_physics,
            "native_batched_threads": args.native_batched_threads or args.rollout_threads,
            "procs": args.procs,
            "substeps": env_config.substeps,
            "timestep_s": float(opt.timestep),
            "solver": mujoco.mjtSolver(opt.solver).name,
            "iterations": int(opt.iterations),
            "ls_iterations": int(opt.ls_iterations),
            "cone": mujoco.mjtCone(opt.cone).name,
            "integrator": mujoco.mjtIntegrator(opt.integrator).name,
        },
    }
    t_total = time.perf_counter()
    params = envlib.make_params(env_config, mj_model)
    consts = PeerConsts.from_model(mj_model, env_config)

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_total:7.1f}s] {msg}", file=sys.stderr, flush=True)

    log("native peer")
    native_runs = [bench_native_peer(env_config, args.native_steps, args.repeats)]
    batched_threads = args.native_batched_threads or args.rollout_threads

    def batched_round() -> list[dict[str, Any]]:
        out = []
        for physics in batched_physics:
            log(f"native batched peer ({physics}, {ref_n} envs)")
            out.append(
                bench_native_batched_peer(
                    env_config, ref_n, args.steps, args.repeats, physics, batched_threads
                )
            )
        return out

    batched_runs = batched_round()
    paired_programs: dict[str, Callable[[], None]] = {}  # the trainers at ref_n
    keys = ("mjx_physics", "mjx_physics_procs", "mjx_control", "train", "train_one_core", "rollout")
    for key in keys:
        result[key] = []
    for n in ns:
        log(f"{n} envs: rollout")
        result["rollout"].append(
            bench_rollout(mj_model, consts, n, args.steps, args.rollout_threads, args.repeats)
        )
        log(f"{n} envs: MJX physics")
        result["mjx_physics"].append(bench_mjx_physics(params, n, args.steps, args.repeats))
        if args.procs >= 2 and n % args.procs == 0:
            log(f"{n} envs: MJX physics, {args.procs} processes")
            result["mjx_physics_procs"].append(
                bench_mjx_processes(
                    args.robot, n, args.steps, args.repeats, args.procs, args.worker_timeout
                )
            )
        log(f"{n} envs: MJX control")
        result["mjx_control"].append(bench_mjx_control(params, n, args.steps, args.repeats))
        log(f"{n} envs: training step (every core, as train.py)")
        row, every_core = bench_train(params, env_config, n, args.steps, args.repeats)
        result["train"].append(row)
        log(f"{n} envs: training step held to one core (--devices 1)")
        row, one_core = bench_train(params, env_config, n, args.steps, args.repeats, devices=1)
        result["train_one_core"].append(row)
        if n == ref_n:
            paired_programs = {"train": every_core.call, "train_one_core": one_core.call}
    log("native peer again")
    native_runs.append(bench_native_peer(env_config, args.native_steps, args.repeats))
    batched_runs += batched_round()
    # As for the 1-env peer: the fastest backend and run is the peer, favouring it.
    best_batched = max(batched_runs, key=lambda r: r["control_steps_per_s"])
    peer_physics = best_batched["physics"]
    rounds = 2 * args.repeats
    log(f"paired rounds at {ref_n} envs: every core, one core, native peer ({peer_physics})")
    peer = batched_peer(env_config, ref_n, args.steps, peer_physics, batched_threads)
    paired_calls = {**paired_programs, "native_batched_peer": lambda: peer.run(args.steps)}
    paired_times = bench_paired(paired_calls, rounds)
    result["paired"] = {
        "num_envs": ref_n,
        "steps_per_call": args.steps,
        "rounds": rounds,
        "native_batched_peer_physics": peer_physics,
        "native_batched_peer_threads": batched_threads,
        "times_s": paired_times,
        **paired_ratios(paired_times),
    }
    result["native_batched_peer"] = best_batched | {"runs": batched_runs}
    # Measured before and after the MJX figures; the ratios use the faster peer, so
    # machine noise can only make MJX look worse.
    result["native_peer"] = max(native_runs, key=lambda r: r["control_steps_per_s"]) | {
        "runs_control_steps_per_s": [r["control_steps_per_s"] for r in native_runs]
    }
    ref_train = _by_n(result["train"], ref_n)
    result["compile"] = {
        "num_envs": ref_n,
        "train_lower_s": ref_train["lower_s"],
        "train_compile_s": ref_train["compile_s"],
    }
    if not args.no_first_step:
        fs_n = args.first_step_num_envs or ref_n
        log(f"time to first step ({fs_n} envs, 3 subprocesses)")
        result["first_step"] = bench_first_step(
            args.robot, fs_n, args.steps, args.first_step_timeout
        )
    if args.time_to_solve:
        log("time to solve (train.py per robot)")
        result["time_to_solve"] = bench_time_to_solve(
            args.time_to_solve_num_envs,
            shlex.split(args.time_to_solve_args),
            args.time_to_solve_timeout,
        )
    r = ratios(result, ref_n)
    result["ratios"] = {"per_num_envs": r["per_num_envs"]}
    result["ratio_num_envs"] = r["ratio_num_envs"]
    result["ratio_train_vs_native_peer"] = r["ratio_train_vs_native_peer"]
    # The headline ratios are the paired ones; the ratios of the separate blocks of calls
    # above stay beside them (``*_blocks``), as measured before the paired rounds existed.
    for key in ("ratio_train_all_cores_vs_one", "ratio_train_vs_native_batched_peer"):
        result[key] = result["paired"][key]
        result[key + "_blocks"] = r[key]
    result["ratios"]["ratio_train_vs_native_batched_peer"] = result[
        "ratio_train_vs_native_batched_peer"
    ]
    result["native_batched_peer_control_steps_per_s"] = result["native_batched_peer"][
        "control_steps_per_s"
    ]
    result["ratio_mjx_vs_rollout"] = r["ratio_mjx_vs_rollout"]
    result["ratio_mjx_procs_vs_rollout"] = r["ratio_mjx_procs_vs_rollout"]
    result["machine"]["loadavg_end"] = list(os.getloadavg())
    result["total_wall_s"] = time.perf_counter() - t_total

    if args.json:
        common.write_json(args.json, result)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(to_markdown(result))
    if args.plot:
        plot(result, args.plot)
    log(
        f"ratio_train_vs_native_peer={result['ratio_train_vs_native_peer']:.2f} "
        f"ratio_train_all_cores_vs_one={common.fmt(result['ratio_train_all_cores_vs_one'], 2)} "
        f"ratio_train_vs_native_batched_peer={result['ratio_train_vs_native_batched_peer']:.2f} "
        f"ratio_mjx_vs_rollout={result['ratio_mjx_vs_rollout']:.2f} "
        f"ratio_mjx_procs_vs_rollout={common.fmt(result['ratio_mjx_procs_vs_rollout'], 2)} "
        f"({ref_n} envs)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
