"""``eval.py``'s work once its flags are checked: load, roll out, report.

``evalcli`` parses and checks the flags without JAX; this module loads the checkpoint
or an exported policy file (``resolve``), plays the policy through
``evaluate.rollout_jit`` or natively (``--backend native``, ``nativeeval``) and writes
``eval.json``, the figures, the video and the robustness study (``evaluate``), or
writes the policy as plain data (``export_policy``, ``mjxpend.export``).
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
from mjxpend import checkpoint, export, nativeeval
from mjxpend import env as envlib
from mjxpend.config import (
    PAPER_EPISODE_STEPS,
    ConfigError,
    TrainConfig,
    validate,
    validate_env,
)
from mjxpend.evalout import Target, make_figures, make_video, print_table, robustness, stage
from mjxpend.evaluate import horizon_steps, rollout_jit, summarize
from mjxpend.lqr import lqr_gain
from mjxpend.policy import (
    Policy,
    RunArrays,
    has_selected,
    lqr_policy,
    run_policy,
)
from mjxpend.ppoconfig import RunConfig, is_network
from mjxpend.robot import load_model, read_geometry

EVAL_SUBDIR = "eval"
# Steps x episodes whose trajectories (16 bytes a step) the evaluation keeps: 320 MB.
MAX_EVAL_TRANSITIONS = 20_000_000


def resolve(ns: Any) -> Target:
    """Load the checkpoint of checked flags; CheckpointError/ConfigError on bad input.

    Only complete checkpoints are read (orbax renames a step's temporary directory when
    it is final) and the training lock is not taken: a running ``train.py`` is no bar.
    """
    step = flat = policy = None
    exported = None if ns.policy is None else export.read(ns.policy)
    robot = ns.robot or (None if exported is None else exported.header["robot"])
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
        config = read_choices(config, flat, ns)
        policy = run_policy(config, flat, ns.table)  # a table's or a network's
        out_dir = ns.out_dir or Path(ns.dir) / EVAL_SUBDIR
    else:
        config = TrainConfig(env=envlib.EnvConfig(robot=robot))
        out_dir = ns.out_dir or Path(f"eval_lqr_{robot}")
    # A checkpoint's learner names its controller: "network" for a train.py --algo ppo run.
    learned = ns.dir is not None and ns.controller == "qlearning" and is_network(config)
    controller = "network" if learned else ns.controller
    if exported is not None:
        config, policy, controller = export.played_task(exported, config, ns.policy, ns.dir)
        out_dir = ns.out_dir or (
            out_dir if ns.dir else ns.policy.with_name(f"{ns.policy.stem}_eval")
        )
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
    for folder in folders if ns.export is None else []:  # an export writes only its file
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"cannot create {folder}: {err.strerror}") from None
    return Target(
        controller=controller,
        config=config,
        out_dir=out_dir,
        json_path=json_path,
        source=None if ns.dir is None else Path(ns.dir),
        step=step,
        flat=flat,
        policy=policy,
        played_file=ns.policy,
    )


def played(target: Target, gain: jax.Array) -> Policy:
    """The policy eval plays: the run's, an exported file's, or the LQR with ``gain``."""
    if target.controller in ("qlearning", "network") or target.played_file is not None:
        assert target.policy is not None
        return target.policy
    return lqr_policy(gain)


def export_policy(target: Target, path: Path) -> export.Exported:
    """Write the policy ``target`` plays to ``path`` as plain data (``mjxpend.export``)."""
    dt = export.control_period(target.config.env)
    gain = lqr_gain(read_geometry(load_model(target.config.robot)).pole_length, dt)
    source = {"dir": None if target.source is None else str(target.source), "step": target.step}
    exported = export.pack(played(target, gain), target.config, dt, source)
    export.write(exported, path)
    stage(f"wrote {path}: {exported.header['kind']} policy of {target.config.robot}")
    return exported


def read_choices(config: RunConfig, flat: dict[str, np.ndarray], ns: Any) -> RunConfig:
    """``config`` with eval's read-time choices (``--fill-visits``, ``--mirror``), checked.

    The trained arrays are the same either way; a selected table stored mirror-averaged
    cannot be read without the mirror. A network has no such choices.
    """
    if is_network(config):
        read = {"--fill-visits": ns.fill_visits, "--mirror": ns.mirror}
        given = [flag for flag, value in read.items() if value is not None]
        if given:
            raise ConfigError(f"{given[0]} reads a Q-table; {ns.dir} holds a network (--algo ppo)")
        return config
    arrays = RunArrays.of(flat)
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


def evaluate(target: Target, ns: Any) -> dict[str, Any]:
    """Run every requested stage for ``target``; return the eval.json contents."""
    t_start = time.perf_counter()
    cfg = target.config
    stage(f"building the {cfg.robot} environment")
    params = envlib.make_params(cfg.env)
    geom = read_geometry(load_model(cfg.robot))
    gain = lqr_gain(geom.pole_length, float(params.control_dt))
    policy = played(target, gain)
    episodes = ns.episodes
    key = jax.random.key(ns.seed)
    t0 = time.perf_counter()
    native = None
    if ns.backend == "native":
        native = nativeeval.evaluate_native(
            policy, cfg, params, key, episodes, ns.solver, ns.video, stage
        )
        res = native.rollout
    else:
        stage(f"compiling and running {episodes} {target.controller} episodes")
        res = rollout_jit(policy.apply, policy.params, params, key, episodes, trajectory=True)
        jax.block_until_ready(res.length)
    rollout_s = time.perf_counter() - t0
    result: dict[str, Any] = {
        "backend": ns.backend,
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
    if native is not None:
        result["native"] = native.settings
    print_table(result)
    if target.controller == "lqr":
        result["lqr_gain"] = [float(g) for g in np.asarray(policy.params)]
    figures: list[str] = []
    if not ns.no_plots:
        stage("drawing figures")
        figures = make_figures(target, params, res)
    result["figures"] = figures
    if ns.video:
        # Episode 0 of the evaluation: the video shows the trajectory figure's episode.
        first_key = jax.random.split(key, episodes)[0]
        poses = None if native is None else native.poses
        result["video"] = make_video(target, params, policy, first_key, poses)
    if ns.perturb:
        report = robustness(target, params, geom, gain, ns.perturb_episodes, ns.seed)
        result["robustness"] = str(target.out_dir / "robustness.json")
        push = report["factors"]["push"]
        nominal = push["values"].index(push["nominal"])
        result["robustness_nominal_success"] = {
            c: push[c]["success_rate"][nominal] for c in (target.controller, "lqr") if c in push
        }
    result["wall_s"] = time.perf_counter() - t_start
    target.json_path.parent.mkdir(parents=True, exist_ok=True)
    checkpoint.write_json_atomic(target.json_path, result)
    stage(f"wrote {target.json_path}" + (f" and figures in {target.out_dir}" if figures else ""))
    return result
