"""Low friction: why the nominal Q-table falls where the LQR holds, and a native check.

1. MJX, friction x ``--friction`` (every geom, as the study): the nominal Q-table and the
   nominal LQR play the same ``--episodes`` 60 s starts; the trajectory of the body
   (x, its command b, the feet's slide) and the pole (c, w) of one start the Q-table
   loses and the LQR holds is drawn to ``OUT/friction_ROBOT.png``.
2. Native MuJoCo (``mjxpend.native``: the env and controller of ``eval.py --backend
   native``, the policies in their exported numpy form, ``mjxpend.export``) at friction x
   ``--native`` values, with the solver MJX runs (Newton, 1 iteration, 1 line search) and
   the converged one (``mjxpend.native.CONVERGED``), from MJX starts of their own key:
   success (``evaluate.survived``) over ``--native-seconds`` and the feet's largest slide.

Writes ``OUT/friction_ROBOT.json``.

python experiments/friction.py --robot model2 --nominal runs/nominal_model2 --out docs/robustness
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import mjxpend  # noqa: F401  (XLA flags and the compilation cache before JAX starts)

# isort: split
import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import mujoco
import numpy as np

from mjxpend import checkpoint, evaluate, export, nativeeval, perturb, randomize
from mjxpend import env as envlib
from mjxpend.choices import ROBOTS
from mjxpend.lqr import lqr_gain
from mjxpend.native import CONVERGED, NativeConsts, NativeEnvs, native_model
from mjxpend.numpypolicy import NumpyPolicy
from mjxpend.policy import Policy, RunArrays, lqr_policy, mixed_policy, policy_params, run_policy
from mjxpend.robot import LEGS, load_model, read_geometry

NATIVE_SEED_OFFSET = 20_011  # the native starts' key, apart from the MJX study's


def foot_ids(model: mujoco.MjModel) -> list[int]:
    """Geom ids of the four feet."""
    return [model.geom(f"{leg}_foot").id for leg in LEGS]


def mjx_episodes(
    cfg: Any, q: np.ndarray, friction: float, episodes: int, seed: int
) -> dict[str, np.ndarray]:
    """Per controller: trajectories (E, T + 1, 6) of (x, v, c, w, b_cmd, feet slide) and lengths."""
    params = envlib.make_params(cfg.env)
    model = load_model(cfg.robot)
    geom = read_geometry(model)
    ids = perturb.bodies(geom, params)
    feet = jnp.asarray(foot_ids(model))
    gain = lqr_gain(geom.pole_length, float(params.control_dt))
    physics = randomize.nominal().replace(friction=jnp.float32(friction))
    pert = perturb.Perturbation(
        physics=physics, init_angle=params.init_angle, push=jnp.float32(0), push_step=jnp.int32(0)
    )
    p = perturb.apply(params, pert, ids)

    def record(state: envlib.State) -> jax.Array:
        foot_x = jnp.mean(state.data.geom_xpos[feet, 0])
        return jnp.concatenate([state.obs, state.b_cmd[None], foot_x[None]])  # (6,)

    policy = mixed_policy(cfg)

    @jax.jit
    def run(pp: Any, key: jax.Array) -> evaluate.Rollout:
        keys = jax.random.split(key, episodes)
        act = lambda obs: policy(pp, obs)  # noqa: E731
        return jax.vmap(lambda k: evaluate.episode(act, p, k, p.max_steps, record))(keys)

    out: dict[str, np.ndarray] = {}
    key = jax.random.key(seed + perturb.PERTURB_SEED_OFFSET)
    for name, controller in (("qlearning", "qlearning"), ("lqr", "lqr")):
        res = run(policy_params(cfg, q if name == "qlearning" else None, gain, controller), key)
        traj = np.array(res.trajectory)  # (E, T + 1, 6), writable
        traj[:, :, 5] -= traj[:, :1, 5]  # the feet's slide from where they stood
        out[name] = traj
        out[f"{name}_length"] = np.asarray(res.length)
        out[f"{name}_survived"] = np.asarray(evaluate.survived(res))
    return out


def native_episodes(
    model: mujoco.MjModel,
    k: NativeConsts,
    act: NumpyPolicy,
    starts: tuple[np.ndarray, np.ndarray],
    steps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """(steps survived (E,), largest feet slide (E,) [m]) of native closed-loop episodes."""
    qpos, qvel = starts  # (E, nq), (E, nv)
    n = len(qpos)
    envs = NativeEnvs(model, k, n, np.random.default_rng(0), physics="data", threads=2)
    envs.reset(np.arange(n), (qpos, qvel))
    datas, feet = envs.physics.datas, foot_ids(model)

    def feet_x() -> np.ndarray:
        return np.array([np.mean(d.geom_xpos[feet, 0]) for d in datas])  # (E,) [m]

    for d in datas:  # positions of the start, before any step
        mujoco.mj_forward(model, d)
    feet0, slide = feet_x(), np.zeros(n)
    alive, length, terminated = np.ones(n, bool), np.zeros(n, np.int64), np.zeros(n, bool)
    for _ in range(steps):
        tr = envs.advance(np.asarray(act(envs.obs)))
        slide = np.where(alive, np.maximum(slide, np.abs(feet_x() - feet0)), slide)
        length += alive
        terminated |= alive & tr.terminated
        alive &= ~tr.terminated
        if not alive.any():
            break
    return length - terminated, slide


def native_study(
    cfg: Any, policy: Policy, frictions: list[float], episodes: int, seconds: float, seed: int
) -> list[dict[str, Any]]:
    """Success and slide of both controllers natively, MJX's and the converged solver."""
    params = envlib.make_params(cfg.env)
    control_dt = float(params.control_dt)
    gain = lqr_gain(read_geometry(load_model(cfg.robot)).pole_length, control_dt)
    acts = {
        name: export.pack(p, cfg, control_dt).act()
        for name, p in (("qlearning", policy), ("lqr", lqr_policy(gain)))
    }
    starts = nativeeval.mjx_starts(params, jax.random.key(seed + NATIVE_SEED_OFFSET), episodes)
    # Settled on the nominal model, as every MJX episode starts from the nominal pose.
    k = NativeConsts.from_model(load_model(cfg.robot), cfg.env)
    steps = round(seconds / k.control_dt)
    out = []
    for friction in frictions:
        for solver in ("mjx", "converged"):
            model = native_model(cfg.robot, solver)
            model.geom_friction[:, 0] *= friction
            for name, act in acts.items():
                t0 = time.perf_counter()
                survived, slide = native_episodes(model, k, act, starts, steps)
                rec = {
                    "friction": friction,
                    "solver": solver,
                    "controller": name,
                    "episodes": episodes,
                    "seconds": seconds,
                    "success_rate": float(evaluate.success_rate(survived, steps)),
                    "median_survival_s": float(np.median(survived) * k.control_dt),
                    "max_feet_slide_mm": float(1e3 * np.max(slide)),
                    "median_feet_slide_mm": float(1e3 * np.median(slide)),
                    "wall_s": time.perf_counter() - t0,
                }
                out.append(rec)
                print(json.dumps(rec), flush=True)
    return out


def figure(traj: dict[str, np.ndarray], index: int, dt: float, title: str, path: Path) -> Path:
    """Trajectory of one start, both controllers: c, x and b, the feet's slide."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    colors = {"qlearning": "#2c6fbb", "lqr": "#e67e22"}
    labels = {"qlearning": "Q-table (nominal training)", "lqr": "LQR (nominal model)"}
    for name in ("qlearning", "lqr"):
        n = int(traj[f"{name}_length"][index])
        tr = traj[name][index, : n + 1]
        t = np.arange(tr.shape[0]) * dt
        c = colors[name]
        axes[0].plot(t, np.rad2deg(tr[:, 2]), color=c, lw=1.0, label=labels[name])
        axes[1].plot(t, 100 * tr[:, 0], color=c, lw=1.0, label=f"{labels[name]}: body x")
        axes[1].plot(t, 100 * tr[:, 4], color=c, lw=0.8, ls=":", label=f"{labels[name]}: command b")
        axes[2].plot(t, 1000 * tr[:, 5], color=c, lw=1.0, label=labels[name])
    axes[0].axhline(4.1, color="0.5", ls="--", lw=0.8)
    axes[0].axhline(-4.1, color="0.5", ls="--", lw=0.8)
    axes[1].axhline(4.2, color="0.5", ls="--", lw=0.8)
    axes[1].axhline(-4.2, color="0.5", ls="--", lw=0.8)
    axes[0].set_ylabel("pole tilt c [deg]")
    axes[1].set_ylabel("body x, command b [cm]")
    axes[2].set_ylabel("feet slide [mm]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """MJX trajectories at low friction, then the native check; write JSON and figure."""
    p = argparse.ArgumentParser(prog="friction.py", description=__doc__.splitlines()[0])
    p.add_argument("--robot", choices=ROBOTS, required=True)
    p.add_argument("--nominal", type=Path, required=True, help="training dir of the Q-table")
    p.add_argument("--friction", type=float, default=0.1)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--native", default="0.1,1.0,2.0", help="native friction factors")
    p.add_argument("--native-episodes", type=int, default=4)
    p.add_argument("--native-seconds", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("docs/robustness"))
    ns = p.parse_args(argv)
    config, flat, _, _ = checkpoint.load(ns.nominal, None)
    policy = run_policy(config, RunArrays.of(flat), "selected")
    q = policy.params
    steps = round(ns.seconds / (0.005 * config.env.substeps))
    cfg = dataclasses.replace(config, env=dataclasses.replace(config.env, max_steps=steps))
    dt = 0.005 * cfg.env.substeps
    ns.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    traj = mjx_episodes(cfg, q, ns.friction, ns.episodes, ns.seed)
    ql, lq = traj["qlearning_length"], traj["lqr_length"]
    lost = [i for i in range(ns.episodes) if ql[i] < steps <= lq[i]]
    index = lost[0] if lost else int(np.argmin(ql))
    summary: dict[str, Any] = {
        "robot": cfg.robot,
        "friction": ns.friction,
        "episodes": ns.episodes,
        "seconds": ns.seconds,
        "mjx": {
            name: {
                "success_rate": float(evaluate.success_rate(traj[f"{name}_survived"], steps)),
                "median_survival_s": float(np.median(traj[f"{name}_length"]) * dt),
                "max_feet_slide_mm": float(1e3 * np.max(np.abs(traj[name][:, :, 5]))),
                "median_abs_x_minus_b_mm": float(
                    1e3 * np.median(np.abs(traj[name][:, :, 0] - traj[name][:, :, 4]))
                ),
            }
            for name in ("qlearning", "lqr")
        },
        "figure_episode": index,
        "mjx_wall_s": time.perf_counter() - t0,
    }
    # Where the feet slide when the body reverses: slide per control step of both controllers.
    for name in ("qlearning", "lqr"):
        n = int(traj[f"{name}_length"][index])
        tr = traj[name][index, : n + 1]
        summary["mjx"][name]["figure_episode_survival_s"] = n * dt
        summary["mjx"][name]["figure_episode_reversals_per_s"] = float(
            np.sum(np.abs(np.diff(np.sign(np.diff(tr[:, 4])))) > 0) / max(n * dt, dt)
        )
        summary["mjx"][name]["figure_episode_max_slide_mm"] = float(1e3 * np.max(np.abs(tr[:, 5])))
    fig = figure(
        traj,
        index,
        dt,
        f"{cfg.robot}, friction x{ns.friction:g}: the same start (episode {index}); "
        f"dashed: the termination limits",
        ns.out / f"friction_{cfg.robot}.png",
    )
    summary["figure"] = str(fig)
    print(json.dumps(summary["mjx"]), flush=True)
    frictions = [float(v) for v in ns.native.split(",") if v]
    summary["native"] = native_study(
        cfg, policy, frictions, ns.native_episodes, ns.native_seconds, ns.seed
    )
    summary["native_solver_converged"] = CONVERGED
    checkpoint.write_json_atomic(ns.out / f"friction_{cfg.robot}.json", summary)
    print(f"wrote {ns.out / f'friction_{cfg.robot}.json'} and {fig}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
