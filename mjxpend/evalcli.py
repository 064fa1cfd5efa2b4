"""``eval.py``: evaluate a trained Q-table (or the LQR baseline) on fresh episodes.

Stages: load the checkpoint, roll out the greedy policy, print a table and write
``eval.json``, draw the figures, and optionally render a video (``--video``) and run
the robustness study (``--perturb``). User errors print one ``error: ...`` line and
exit 2.
"""

from __future__ import annotations

import os

# MuJoCo picks its GL backend when first imported; osmesa renders without a display.
os.environ.setdefault("MUJOCO_GL", "osmesa")

import dataclasses
import functools
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjxpend import checkpoint, metrics, perturb, plots, video
from mjxpend import env as envlib
from mjxpend.checkpoint import CheckpointError
from mjxpend.cli import Parser, fail
from mjxpend.config import ConfigError, TrainConfig
from mjxpend.evaluate import Rollout, rollout
from mjxpend.lqr import lqr_action, lqr_gain
from mjxpend.qlearning import greedy_policy
from mjxpend.robot import ROBOTS, load_model, read_geometry

CONTROLLERS: tuple[str, ...] = ("qlearning", "lqr")
TABLES: tuple[str, ...] = ("selected", "last")
EVAL_SUBDIR = "eval"
PERTURB_SEED_OFFSET = 7_919  # robustness starts never share keys with the main evaluation


@struct.dataclass
class PolicyParams:
    """Traced inputs of the policy: one compiled rollout serves both controllers."""

    q: jax.Array  # (S, 2) Q-table (zeros for the LQR baseline)
    gain: jax.Array  # (4,) LQR gain
    use_lqr: jax.Array  # () bool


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
    q: np.ndarray | None = None  # (S, 2) the evaluated table, if any
    table: str | None = None  # which table of the checkpoint that is, in words


def build_parser() -> Parser:
    """Command line of ``eval.py``."""
    p = Parser(
        prog="eval.py",
        description="Evaluate a trained Q-table (or the LQR baseline) on fresh episodes.",
    )
    p.add_argument("dir", nargs="?", type=Path, help="training directory (its --ckpt-dir)")
    p.add_argument("--step", type=int, help="checkpoint step to load (default: the latest)")
    p.add_argument("--episodes", type=int, default=100, help="fresh episodes (default: 100)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the starts (default: 0)")
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="qlearning",
        help="greedy Q-table of DIR, or the LQR baseline (default: qlearning)",
    )
    p.add_argument(
        "--table",
        choices=TABLES,
        default="selected",
        help="Q-table of DIR: the one the run selected by greedy evaluation, or the last "
        "one trained (default: selected; runs without selection have only the last)",
    )
    p.add_argument("--robot", choices=ROBOTS, help="robot for --controller lqr without DIR")
    p.add_argument("--json", type=Path, help="write eval.json here instead of the output dir")
    p.add_argument(
        "--out-dir",
        type=Path,
        help="figures and results (default: DIR/eval, or eval_lqr_ROBOT for the baseline)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--video", action="store_true", help="render one greedy episode to MP4")
    p.add_argument(
        "--perturb", action="store_true", help="robustness study (success vs perturbations)"
    )
    p.add_argument(
        "--perturb-episodes",
        type=int,
        default=32,
        help="episodes per perturbation value (default: 32)",
    )
    return p


def stage(message: str) -> None:
    """One progress line on stdout (stderr is kept for warnings and the one error line)."""
    print(f"[eval] {message}", flush=True)


def _one_line(err: BaseException) -> str:
    """Message of ``err`` on one line (orbax errors can span many)."""
    text = " ".join(str(err).split())
    return text if len(text) <= 400 else text[:397] + "..."


def resolve(ns: Any, parser: Parser) -> Target:
    """Check the flags and load the checkpoint; CheckpointError/ConfigError on bad input."""
    if ns.episodes <= 0:
        parser.error(f"--episodes must be positive, got {ns.episodes}")
    if ns.perturb_episodes <= 0:
        parser.error(f"--perturb-episodes must be positive, got {ns.perturb_episodes}")
    if ns.controller == "qlearning" and ns.dir is None:
        parser.error("DIR is required (or pass --controller lqr --robot NAME)")
    if ns.controller == "lqr" and ns.dir is None and ns.robot is None:
        parser.error("--controller lqr needs --robot NAME or a training DIR")
    step = flat = q = table = None
    if ns.dir is not None:
        stage(f"loading checkpoint from {ns.dir}")
        config, flat, step, warnings = checkpoint.load(ns.dir, ns.step)
        for w in warnings:
            print(f"warning: {w}", file=sys.stderr)
        _check_arrays(config, flat, step)
        q, table = choose_table(config, flat, ns.table)
        if ns.robot is not None and ns.robot != config.robot:
            raise ConfigError(
                f"--robot {ns.robot} does not match the checkpoint's robot {config.robot}"
            )
        out_dir = ns.out_dir or Path(ns.dir) / EVAL_SUBDIR
    else:
        config = TrainConfig(env=envlib.EnvConfig(robot=ns.robot))
        out_dir = ns.out_dir or Path(f"eval_lqr_{ns.robot}")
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
        q=q,
        table=table,
    )


def _check_arrays(config: TrainConfig, flat: dict[str, np.ndarray], step: int) -> None:
    """The Q-table and visit counts must match the config that claims to have made them."""
    expected = (config.n_states, 2)
    # best_q is absent from checkpoints written before selection existed.
    for name in ("q", "visits", *(("best_q",) if "best_q" in flat else ())):
        if name not in flat:
            raise CheckpointError(f"checkpoint step {step} lacks array {name!r}")
        if flat[name].shape != expected:
            raise CheckpointError(
                f"checkpoint step {step} was written by an incompatible config: {name!r} "
                f"has shape {list(flat[name].shape)}, config bins give {list(expected)}"
            )
    if not all(np.all(np.isfinite(flat[n])) for n in ("q", "best_q") if n in flat):
        raise CheckpointError(f"checkpoint step {step} holds non-finite Q values")


def choose_table(
    config: TrainConfig, flat: dict[str, np.ndarray], which: str
) -> tuple[np.ndarray, str]:
    """(table (S, 2), description): the run's selected table, or its last one."""
    selected = config.select_every > 0 and "best_q" in flat and float(flat["best_score"]) >= 0
    if which == "selected" and selected:
        desc = (
            f"selected table (selection score {float(flat['best_score']):.2f} at env step "
            f"{int(flat['best_env_step']):,})"
        )
        return flat["best_q"], desc
    return flat["q"], "last table"


@dataclasses.dataclass(frozen=True)
class MixedPolicy:
    """``(PolicyParams, obs) -> action``: greedy Q-table or LQR-sign, per a traced flag.

    Hashable by value, so jitted functions taking it as a static argument compile once
    per table layout and serve both controllers and every checkpoint of that layout.
    """

    bins: tuple[int, ...]
    obs_range: tuple[float, ...]

    def __call__(self, pp: PolicyParams, obs: jax.Array) -> jax.Array:
        """Action (int32) for one observation (4,)."""
        ranges = jnp.asarray(self.obs_range, dtype=jnp.float32)
        greedy = greedy_policy(pp.q, self.bins, ranges)(obs)
        return jnp.where(pp.use_lqr, lqr_action(obs, pp.gain), greedy).astype(jnp.int32)


def mixed_policy(config: TrainConfig) -> MixedPolicy:
    """The policy for ``config``'s table layout."""
    return MixedPolicy(tuple(config.bins), tuple(float(r) for r in config.obs_range))


@functools.partial(jax.jit, static_argnames=("policy", "episodes"))
def evaluate_batch(
    policy: MixedPolicy,
    pp: PolicyParams,
    params: envlib.EnvParams,
    key: jax.Array,
    episodes: int,
) -> tuple[Rollout, jax.Array]:
    """Rollout of ``episodes`` fresh episodes and their first observations (E, 4)."""
    res = rollout(lambda obs: policy(pp, obs), params, key, episodes)
    # The same keys as rollout's resets, so these are its episodes' first observations.
    starts = jax.vmap(envlib.reset, in_axes=(0, None))(jax.random.split(key, episodes), params)
    return res, starts.obs


def policy_params(target: Target, gain: jax.Array, controller: str | None = None) -> PolicyParams:
    """Inputs that select ``controller`` (default: the evaluated one)."""
    controller = controller or target.controller
    if target.q is not None:
        q = jnp.asarray(target.q, dtype=jnp.float32)
    else:
        q = jnp.zeros((target.config.n_states, 2), jnp.float32)
    return PolicyParams(q=q, gain=gain, use_lqr=jnp.array(controller == "lqr"))


def summarize(res: Rollout, max_steps: int) -> dict[str, Any]:
    """Episode statistics of a rollout (angles in degrees, displacement in cm)."""
    length = np.asarray(res.length)
    return {
        "episodes": int(length.size),
        "mean_length": float(np.mean(length)),
        "min_length": int(np.min(length)),
        "max_length": int(np.max(length)),
        "success_rate": float(np.mean(length >= max_steps)),
        "mean_abs_angle_deg": float(np.rad2deg(np.mean(np.asarray(res.mean_abs_angle)))),
        "max_abs_angle_deg": float(np.rad2deg(np.max(np.asarray(res.max_abs_angle)))),
        "max_abs_x_cm": float(100.0 * np.max(np.asarray(res.max_abs_x))),
        "physics_faults": int(np.sum(np.asarray(res.physics_fault))),
    }


def print_table(result: dict[str, Any]) -> None:
    """The headline numbers as a two-column table on stdout."""
    step = result["checkpoint_step"]
    source = "LQR baseline" if step is None else f"{result['table']}, checkpoint step {step}"
    rows = [
        ("controller", f"{result['controller']} ({source})"),
        ("robot", result["robot"]),
        ("episodes", f"{result['episodes']}"),
        ("mean length", f"{result['mean_length']:.1f} / {result['max_steps']}"),
        ("min length", f"{result['min_length']}"),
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


def _episode_obs(res: Rollout, init_obs: jax.Array, index: int) -> np.ndarray:
    """Observations (L + 1, 4) of one episode from its start to its last alive step."""
    n = int(res.length[index])
    obs = np.asarray(res.obs[:n, index])
    return np.concatenate([np.asarray(init_obs[index])[None], obs])


def make_figures(
    target: Target, params: envlib.EnvParams, res: Rollout, init_obs: jax.Array
) -> list[str]:
    """Draw the figures for this target; return their paths."""
    cfg, env = target.config, target.config.env
    out = target.out_dir
    label = "Q-learning" if target.controller == "qlearning" else "LQR baseline"
    length = int(res.length[0])
    written = [
        plots.trajectory(
            _episode_obs(res, init_obs, 0),
            float(params.control_dt),
            env.angle_limit_deg,
            env.x_limit_cm,
            f"{label}, {cfg.robot}: evaluation episode 0 ({length} of {env.max_steps} steps)",
            out / "trajectory.png",
        )
    ]
    if target.source is not None:
        records = metrics.read(target.source / "metrics.jsonl")
        if records:
            written.append(
                plots.learning_curve(
                    records,
                    cfg.solved_window,
                    cfg.solved_return,
                    f"Q-learning, {cfg.robot}: reward per episode during training",
                    out / "learning_curve.png",
                )
            )
        else:
            stage("no metrics.jsonl records: learning curve skipped")
        assert target.flat is not None and target.q is not None
        written.append(
            plots.policy_maps(
                target.q,
                target.flat["visits"],
                tuple(cfg.bins),
                tuple(cfg.obs_range),
                f"{target.table} of {cfg.robot}, checkpoint step {target.step}",
                out / "policy.png",
            )
        )
    return [str(p) for p in written]


def make_video(
    target: Target,
    params: envlib.EnvParams,
    policy: MixedPolicy,
    pp: PolicyParams,
    key: jax.Array,
) -> str | None:
    """Render the first evaluation episode to MP4; return its path (None if skipped)."""
    model = load_model(target.config.robot)
    probe = video.open_renderer(model, 64, 48)
    if probe is None:  # before compiling the episode, which would be wasted
        print(video.NO_GL, file=sys.stderr)
        return None
    probe.close()
    stage("video: compiling and running one MJX episode")
    qpos, length = video.collect_qpos(policy, pp, params, key)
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
    policy: MixedPolicy,
    gain: jax.Array,
    episodes: int,
    seed: int,
) -> dict[str, Any]:
    """Success rate per perturbation factor for the Q-table (if any) and the LQR baseline."""
    model = load_model(target.config.robot)
    ids = perturb.bodies(read_geometry(model), params)
    table = perturb.factors(target.config.env.init_angle_deg)
    key = jax.random.key(seed + PERTURB_SEED_OFFSET)
    k_grid, k_run = jax.random.split(key)
    perts = perturb.grid(k_grid, params, table, episodes)
    n = int(perts.push.shape[0])
    controllers = ["lqr"] if target.flat is None else ["qlearning", "lqr"]
    results: dict[str, Any] = {}
    for name in controllers:
        stage(f"perturb: {name} on {n} episodes ({len(table)} factors)")
        t0 = time.perf_counter()
        # Same starts and pushes for both controllers: a paired comparison.
        pp = policy_params(target, gain, name)
        lengths, survived = perturb.study(policy, pp, params, perts, k_run, ids)
        results[name] = perturb.summarize(
            table, episodes, np.asarray(lengths), np.asarray(survived)
        )
        stage(f"perturb: {name} done in {time.perf_counter() - t0:.1f}s")
    out = target.out_dir
    report = {
        "robot": target.config.robot,
        "checkpoint_step": target.step,
        "episodes_per_value": episodes,
        "seed": seed,
        "push_window_steps": list(perturb.PUSH_WINDOW),
        "approximations": list(perturb.NOTES),
        "factors": {
            f.name: {
                "label": f.label,
                "unit": f.unit,
                "nominal": f.nominal,
                "values": list(f.values),
                **{c: results[c][f.name] for c in controllers},
            }
            for f in table
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    checkpoint.write_json_atomic(out / "robustness.json", report)
    plots.robustness(
        table,
        results,
        episodes,
        f"Robustness, {target.config.robot}",
        out / "robustness.png",
    )
    return report


def evaluate(target: Target, ns: Any) -> dict[str, Any]:
    """Run every requested stage for ``target``; return the eval.json contents."""
    t_start = time.perf_counter()
    cfg = target.config
    stage(f"building the {cfg.robot} environment")
    params = envlib.make_params(cfg.env)
    geom = read_geometry(load_model(cfg.robot))
    gain = lqr_gain(geom.pole_length, float(params.control_dt))
    policy = mixed_policy(cfg)
    pp = policy_params(target, gain)
    episodes = ns.episodes
    key = jax.random.key(ns.seed)
    stage(f"compiling and running {episodes} {target.controller} episodes")
    t0 = time.perf_counter()
    res, init_obs = evaluate_batch(policy, pp, params, key, episodes)
    jax.block_until_ready(res.length)
    rollout_s = time.perf_counter() - t0
    result: dict[str, Any] = {
        "robot": cfg.robot,
        "controller": target.controller,
        "checkpoint_step": target.step,
        "checkpoint_dir": None if target.source is None else str(target.source),
        "table": target.table,
        "seed": ns.seed,
        "max_steps": cfg.env.max_steps,
        **summarize(res, cfg.env.max_steps),
        "env": dataclasses.asdict(cfg.env),
        "rollout_s": rollout_s,
    }
    print_table(result)
    if target.controller == "lqr":
        result["lqr_gain"] = [float(g) for g in np.asarray(gain)]
    figures: list[str] = []
    if not ns.no_plots:
        stage("drawing figures")
        figures = make_figures(target, params, res, init_obs)
    result["figures"] = figures
    if ns.video:
        # Episode 0 of the evaluation: the video shows the trajectory figure's episode.
        first_key = jax.random.split(key, episodes)[0]
        result["video"] = make_video(target, params, policy, pp, first_key)
    if ns.perturb:
        report = robustness(target, params, policy, gain, ns.perturb_episodes, ns.seed)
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


def main(argv: list[str] | None = None) -> int:
    """Parse flags and evaluate; bad input exits 2 with one ``error:`` line."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    try:
        target = resolve(ns, parser)
        evaluate(target, ns)
    except (CheckpointError, ConfigError) as err:
        fail(_one_line(err))
    except OSError as err:  # e.g. an output directory that cannot be written
        fail(_one_line(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
