"""``eval.py``'s work once its flags are checked: load, roll out, report.

``evalcli`` parses and checks the flags without JAX; this module loads the checkpoint
(``resolve``), plays the policy through ``evaluate.rollout_jit`` and writes
``eval.json``, the figures, the video and the robustness study (``evaluate``).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

import mjxpend._gl  # noqa: F401  (MUJOCO_GL before the imports below load mujoco)
from mjxpend import checkpoint, metrics, plots, study, video
from mjxpend import env as envlib
from mjxpend.config import (
    PAPER_EPISODE_STEPS,
    SOLVED_RETURN,
    SOLVED_WINDOW,
    ConfigError,
    TrainConfig,
    validate,
    validate_env,
)
from mjxpend.evaluate import Rollout, horizon_steps, rollout_jit, summarize, typical_and_worst
from mjxpend.lqr import lqr_gain
from mjxpend.policy import (
    Policy,
    RunArrays,
    has_selected,
    lqr_policy,
    mixed_policy,
    policy_params,
    run_policy,
)
from mjxpend.robot import RobotGeometry, load_model, read_geometry

EVAL_SUBDIR = "eval"
# Steps x episodes whose trajectories (16 bytes a step) the evaluation keeps: 320 MB.
MAX_EVAL_TRANSITIONS = 20_000_000


@dataclasses.dataclass(frozen=True)
class Target:
    """What is evaluated, on which task, and where the results go."""

    controller: str
    config: TrainConfig  # the checkpoint's config, or the default one for the robot
    out_dir: Path
    json_path: Path
    source: Path | None  # training directory, if any
    step: int | None  # checkpoint step, if any
    flat: dict[str, np.ndarray] | None  # checkpoint arrays, if any
    policy: Policy | None = None  # the checkpoint's policy (None: the LQR, built with its gain)


def stage(message: str) -> None:
    """One progress line on stdout (stderr is kept for warnings and the one error line)."""
    print(f"[eval] {message}", flush=True)


def resolve(ns: Any) -> Target:
    """Load the checkpoint of checked flags; CheckpointError/ConfigError on bad input.

    Only complete checkpoints are read (orbax renames a step's temporary directory when
    it is final) and the training lock is not taken: a running ``train.py`` is no bar.
    """
    step = flat = policy = None
    if ns.dir is not None:
        stage(f"loading checkpoint from {ns.dir}")
        config, flat, step, warnings = checkpoint.load(ns.dir, ns.step)
        for w in warnings:
            print(f"warning: {w}", file=sys.stderr)
        checkpoint.check_arrays(config, flat, step)
        if ns.robot is not None and ns.robot != config.robot:
            raise ConfigError(
                f"--robot {ns.robot} does not match the checkpoint's robot {config.robot}"
            )
        config = read_choices(config, RunArrays.of(flat), ns)
        policy = run_policy(config, RunArrays.of(flat), ns.table)
        out_dir = ns.out_dir or Path(ns.dir) / EVAL_SUBDIR
    else:
        config = TrainConfig(env=envlib.EnvConfig(robot=ns.robot))
        out_dir = ns.out_dir or Path(f"eval_lqr_{ns.robot}")
    config = dataclasses.replace(config, env=eval_env(config, ns))
    if ns.episodes * config.env.max_steps > MAX_EVAL_TRANSITIONS:
        raise ConfigError(
            f"--episodes {ns.episodes} x {config.env.max_steps:,} steps keeps more trajectory "
            f"than {MAX_EVAL_TRANSITIONS:,} steps allow: use fewer episodes or --seconds"
        )
    json_path = ns.json or out_dir / "eval.json"
    # Fail on an unwritable destination now, not after minutes of compiling.
    folders = [json_path.parent]
    if ns.json is None or not ns.no_plots or ns.video or ns.perturb:
        folders.append(out_dir)
    for folder in folders:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"cannot create {folder}: {err.strerror}") from None
    return Target(
        controller=ns.controller,
        config=config,
        out_dir=out_dir,
        json_path=json_path,
        source=None if ns.dir is None else Path(ns.dir),
        step=step,
        flat=flat,
        policy=policy,
    )


def read_choices(config: TrainConfig, arrays: RunArrays, ns: Any) -> TrainConfig:
    """``config`` with eval's read-time choices (``--fill-visits``, ``--mirror``), checked.

    The trained arrays are the same either way; a selected table stored mirror-averaged
    cannot be read without the mirror.
    """
    if ns.fill_visits is not None:
        config = validate(dataclasses.replace(config, fill_visits=ns.fill_visits))
    if ns.mirror is not None:
        selected = has_selected(config, arrays) and ns.table == "selected"
        if selected and config.mirror and not ns.mirror:
            raise ConfigError(
                "the selected table was stored mirror-averaged; --no-mirror reads only "
                "--table average or --table last"
            )
        config = dataclasses.replace(config, mirror=ns.mirror)
    return config


def eval_env(config: TrainConfig, ns: Any) -> envlib.EnvConfig:
    """The evaluated task: the run's env with the horizon and start distribution asked for.

    The horizon becomes ``max_steps``, so the rollout, the robustness study and the video
    all last it; by default it is the paper's episode, whatever the training length. The
    robot is the nominal one, even for a table trained with ``--randomize``. The starts
    are checked as ``train.py`` checks them (``config.validate_env``).
    """
    env = config.env
    if ns.seconds is None:
        steps = PAPER_EPISODE_STEPS
    else:
        control_dt = load_model(env.robot).opt.timestep * env.substeps
        steps = horizon_steps(ns.seconds, control_dt)
    starts = {
        name: getattr(ns, name)
        for name in ("init_angle_deg", "init_rate_deg")
        if getattr(ns, name) is not None
    }
    return validate_env(dataclasses.replace(env, max_steps=steps, randomize=False, **starts))


def print_table(result: dict[str, Any]) -> None:
    """The headline numbers as a two-column table on stdout."""
    step = result["checkpoint_step"]
    source = result["policy"] if step is None else f"{result['policy']}, checkpoint step {step}"
    rows = [
        ("controller", f"{result['controller']} ({source})"),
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
    label = "Q-learning" if target.controller == "qlearning" else "LQR baseline"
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
                    f"Q-learning, {cfg.robot}: reward per episode during training",
                    out / "learning_curve.png",
                )
            )
        else:
            stage("no metrics.jsonl records: learning curve skipped")
        assert target.flat is not None and target.policy is not None
        written.append(
            plots.policy_maps(
                np.asarray(target.policy.params),
                target.flat["visits"],
                tuple(cfg.bins),
                tuple(cfg.obs_range),
                f"{target.policy.description} of {cfg.robot}, checkpoint step {target.step}",
                out / "policy.png",
            )
        )
    return [str(p) for p in written]


def make_video(
    target: Target, params: envlib.EnvParams, policy: Policy, key: jax.Array
) -> str | None:
    """Render the first evaluation episode to MP4; return its path (None if skipped)."""
    model = load_model(target.config.robot)
    probe = video.open_renderer(model, 64, 48)
    if probe is None:  # before compiling the episode, which would be wasted
        print(video.NO_GL, file=sys.stderr)
        return None
    probe.close()
    stage("video: compiling and running one MJX episode")
    qpos, length = video.collect_qpos(policy.apply, policy.params, params, key)
    qpos = np.asarray(qpos)[: int(length) + 1]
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
    """Success rate per perturbation factor for the Q-table (if any) and the LQR baseline."""
    cfg = target.config
    names = ["lqr"] if target.policy is None else ["qlearning", "lqr"]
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


def evaluate(target: Target, ns: Any) -> dict[str, Any]:
    """Run every requested stage for ``target``; return the eval.json contents."""
    t_start = time.perf_counter()
    cfg = target.config
    stage(f"building the {cfg.robot} environment")
    params = envlib.make_params(cfg.env)
    geom = read_geometry(load_model(cfg.robot))
    gain = lqr_gain(geom.pole_length, float(params.control_dt))
    policy = target.policy if target.controller == "qlearning" else lqr_policy(gain)
    episodes = ns.episodes
    key = jax.random.key(ns.seed)
    stage(f"compiling and running {episodes} {target.controller} episodes")
    t0 = time.perf_counter()
    res = rollout_jit(policy.apply, policy.params, params, key, episodes, trajectory=True)
    jax.block_until_ready(res.length)
    rollout_s = time.perf_counter() - t0
    result: dict[str, Any] = {
        "robot": cfg.robot,
        "controller": target.controller,
        "checkpoint_step": target.step,
        "checkpoint_dir": None if target.source is None else str(target.source),
        "policy": policy.description,
        "seed": ns.seed,
        "max_steps": cfg.env.max_steps,
        "init_angle_deg": cfg.env.init_angle_deg,
        "init_rate_deg": cfg.env.init_rate_deg,
        **summarize(res, float(params.control_dt)),
        "env": dataclasses.asdict(cfg.env),
        "rollout_s": rollout_s,
    }
    print_table(result)
    if target.controller == "lqr":
        result["lqr_gain"] = [float(g) for g in np.asarray(gain)]
    figures: list[str] = []
    if not ns.no_plots:
        stage("drawing figures")
        figures = make_figures(target, params, res)
    result["figures"] = figures
    if ns.video:
        # Episode 0 of the evaluation: the video shows the trajectory figure's episode.
        first_key = jax.random.split(key, episodes)[0]
        result["video"] = make_video(target, params, policy, first_key)
    if ns.perturb:
        report = robustness(target, params, geom, gain, ns.perturb_episodes, ns.seed)
        result["robustness"] = str(target.out_dir / "robustness.json")
        push = report["factors"]["push"]
        nominal = push["values"].index(push["nominal"])
        result["robustness_nominal_success"] = {
            c: push[c]["success_rate"][nominal] for c in ("qlearning", "lqr") if c in push
        }
    result["wall_s"] = time.perf_counter() - t_start
    target.json_path.parent.mkdir(parents=True, exist_ok=True)
    checkpoint.write_json_atomic(target.json_path, result)
    stage(f"wrote {target.json_path}" + (f" and figures in {target.out_dir}" if figures else ""))
    return result
