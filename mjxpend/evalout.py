"""``eval.py``'s outputs: what is evaluated (``Target``), the printed table, the figures,
the video and the ``--perturb`` robustness study.

``evalrun`` resolves the target and plays it; this module turns a rollout into what the
user looks at.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

import mjxpend._gl  # noqa: F401  (MUJOCO_GL before the imports below load mujoco)
from mjxpend import checkpoint, metrics, plots, study, video
from mjxpend import env as envlib
from mjxpend.config import SOLVED_RETURN, SOLVED_WINDOW
from mjxpend.evaluate import Rollout, typical_and_worst
from mjxpend.policy import Policy, mixed_policy, policy_params
from mjxpend.ppoconfig import RunConfig, is_network
from mjxpend.robot import RobotGeometry, load_model


@dataclasses.dataclass(frozen=True)
class Target:
    """What is evaluated, on which task, and where the results go."""

    controller: str
    config: RunConfig  # the checkpoint's config, or the default one for the robot
    out_dir: Path
    json_path: Path
    source: Path | None  # training directory, if any
    step: int | None  # checkpoint step, if any
    flat: dict[str, np.ndarray] | None  # checkpoint arrays, if any
    policy: Policy | None = None  # the checkpoint's policy (None: the LQR, built with its gain)
    played_file: Path | None = None  # --policy FILE: ``policy`` is the file's, played as is


def stage(message: str) -> None:
    """One progress line on stdout (stderr is kept for warnings and the one error line)."""
    print(f"[eval] {message}", flush=True)


def print_table(result: dict[str, Any]) -> None:
    """The headline numbers as a two-column table on stdout."""
    step, native = result["checkpoint_step"], result.get("native")
    source = result["policy"] if step is None else f"{result['policy']}, checkpoint step {step}"
    rows = [
        ("controller", f"{result['controller']} ({source})"),
        ("backend", "MJX" if native is None else f"native MuJoCo, {native['solver']} solver"),
        ("robot", result["robot"]),
        ("episodes", f"{result['episodes']}"),
        (
            "starts",
            f"tilt U(±{result['init_angle_deg']:g}) deg, rate U(±{result['init_rate_deg']:g}) "
            "deg/s",
        ),
        ("horizon", f"{result['max_steps']} steps ({result['seconds']:g} s)"),
        ("mean length", f"{result['mean_length']:.1f} / {result['max_steps']}"),
        ("min length", f"{result['min_length']}"),
        ("median survival", f"{result['median_survival_s']:.2f} s"),
        ("success rate", f"{result['success_rate']:.3f}"),
        ("mean |c|", f"{result['mean_abs_angle_deg']:.3f} deg"),
        ("max |c|", f"{result['max_abs_angle_deg']:.3f} deg"),
        ("max |x|", f"{result['max_abs_x_cm']:.3f} cm"),
    ]
    if result["physics_faults"]:
        rows.append(("physics faults", f"{result['physics_faults']}"))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def _episode_obs(res: Rollout, index: int) -> np.ndarray:
    """Observations (L + 1, 4) of one episode from its start to its last alive step."""
    return np.asarray(res.trajectory[index, : int(res.length[index]) + 1])


def make_figures(target: Target, params: envlib.EnvParams, res: Rollout) -> list[str]:
    """Draw the figures for this target; return their paths."""
    cfg, env = target.config, target.config.env
    out = target.out_dir
    learner = "PPO network" if is_network(cfg) else "Q-learning"
    label = {"qlearning": learner, "lqr": "LQR baseline", "network": "PPO network"}.get(
        target.controller, target.controller
    )
    dt = float(params.control_dt)
    length = np.asarray(res.length)
    typical, worst = typical_and_worst(length)
    episodes = [
        (f"{name}: episode {i}, {length[i] * dt:.2f} of {env.max_steps * dt:g} s", i)
        for name, i in (("median", typical), ("worst", worst))
    ]
    written = [
        plots.trajectory(
            [(text, _episode_obs(res, i)) for text, i in episodes],
            dt,
            env.angle_limit_deg,
            env.x_limit_cm,
            f"{label}, {cfg.robot}: the median and the worst of {length.size} episodes",
            out / "trajectory.png",
        )
    ]
    if target.source is not None:
        records = metrics.read(target.source / "metrics.jsonl")
        if records:
            written.append(
                plots.learning_curve(
                    records,
                    SOLVED_WINDOW,
                    SOLVED_RETURN,
                    f"{learner}, {cfg.robot}: reward per episode during training",
                    out / "learning_curve.png",
                )
            )
        else:
            stage("no metrics.jsonl records: learning curve skipped")
        assert target.flat is not None and target.policy is not None
        title = f"{target.policy.description} of {cfg.robot}, checkpoint step {target.step}"
        written.append(
            plots.network_maps(target.policy, res, title, out / "policy.png")
            if is_network(cfg)
            else plots.policy_maps(
                np.asarray(target.policy.params),
                target.flat["visits"],
                tuple(cfg.bins),
                tuple(cfg.obs_range),
                title,
                out / "policy.png",
            )
        )
    return [str(p) for p in written]


def make_video(
    target: Target,
    params: envlib.EnvParams,
    policy: Policy,
    key: jax.Array,
    poses: np.ndarray | None = None,
) -> str | None:
    """Render the first evaluation episode to MP4 (its ``poses`` when played natively)."""
    model = load_model(target.config.robot)
    probe = video.open_renderer(model, 64, 48)
    if probe is None:  # before compiling the episode, which would be wasted
        print(video.NO_GL, file=sys.stderr)
        return None
    probe.close()
    if poses is None:
        stage("video: compiling and running one MJX episode")
        qpos, length = video.collect_qpos(policy.apply, policy.params, params, key)
        qpos = np.asarray(qpos)[: int(length) + 1]
    else:
        qpos = poses
    stage(f"video: rendering {qpos.shape[0]} frames")
    path = target.out_dir / "episode.mp4"
    skipped = video.record(qpos, model, float(params.control_dt), path)
    if skipped:
        print(skipped, file=sys.stderr)
        return None
    return str(path)


def robustness(
    target: Target,
    params: envlib.EnvParams,
    geom: RobotGeometry,
    gain: jax.Array,
    episodes: int,
    seed: int,
) -> dict[str, Any]:
    """Success rate per perturbation factor for the learned policy (if any) and the LQR."""
    cfg = target.config
    names = ["lqr"] if target.policy is None else [target.controller, "lqr"]
    table = None if target.policy is None else target.policy.params
    controllers = {c: policy_params(cfg, table, gain, c) for c in names}
    table, results = study.run_study(
        mixed_policy(cfg), controllers, params, geom, cfg.env.init_angle_deg, episodes, seed, stage
    )
    report = {
        "robot": cfg.robot,
        "checkpoint_step": target.step,
        **study.report(table, results, episodes, seed),
    }
    out = target.out_dir
    out.mkdir(parents=True, exist_ok=True)
    checkpoint.write_json_atomic(out / "robustness.json", report)
    plots.robustness(table, results, episodes, f"Robustness, {cfg.robot}", out / "robustness.png")
    return report
