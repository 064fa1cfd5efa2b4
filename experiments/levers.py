"""Physics levers on MJX: speed and trajectory error measured together.

Each lever is one change to the project's physics or compilation settings, compiled
as its own ``jit`` and run on ``--num-envs`` identical envs for ``--seconds`` of the
same open-loop control (a sinusoidal body shift through ``controller.body_targets``,
pole free). Its trajectory is compared, at every control boundary, with a native
MuJoCo reference in float64: the default Newton solver with 100 iterations (50 line
search), 1 ms timestep, otherwise the same MJCF.

A physics-accuracy study, not a speed benchmark (those are in ``benchmarks/``); its
saved run is ``experiments/results/levers.*``:

python experiments/levers.py --json experiments/results/levers.json \
    --md experiments/results/levers.md
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

# The study borrows the benchmarks' helpers (timing, tables) as the package
# ``benchmarks``: a path entry of the benchmarks folder would shadow
# ``experiments/common.py`` with its own ``common``. A script's path entry is its own
# folder, so the repository root goes first (and this checkout's ``mjxpend`` with it).
REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks import common  # noqa: E402  (also applies the project's XLA flags before JAX)

# isort: split
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from mjxpend.choices import ROBOTS  # noqa: E402
from mjxpend.env import EnvConfig  # noqa: E402
from mjxpend.native import NativeConsts, body_targets_np, observe_np  # noqa: E402
from mjxpend.robot import load_model  # noqa: E402

REF_ITERATIONS = 100
REF_LS_ITERATIONS = 50  # MuJoCo's default
REF_TIMESTEP = 0.001
SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
OBS_UNITS = (("x_mm", 1e3), ("v_mm_s", 1e3), ("c_deg", 180 / math.pi), ("w_deg_s", 180 / math.pi))

# (group, label, overrides of the baseline settings). The baseline-equal entries of a
# group reuse the baseline measurement instead of compiling the same program again.
LEVERS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("solver iterations/ls_iterations", "1/1", {"iterations": 1, "ls_iterations": 1}),
    ("solver iterations/ls_iterations", "2/4", {"iterations": 2, "ls_iterations": 4}),
    ("solver iterations/ls_iterations", "4/8", {"iterations": 4, "ls_iterations": 8}),
    ("solver", "Newton", {"solver": "newton"}),
    ("solver", "CG", {"solver": "cg"}),
    ("cone", "pyramidal", {"cone": "pyramidal"}),
    ("cone", "elliptic", {"cone": "elliptic"}),
    ("scan unroll (substeps)", "1", {"unroll": 1}),
    ("scan unroll (substeps)", "2", {"unroll": 2}),
    ("scan unroll (substeps)", "4", {"unroll": 4}),
    ("buffer donation", "on", {"donate": True}),
    ("buffer donation", "off", {"donate": False}),
)


def baseline_settings(mj_model: mujoco.MjModel, env_config: EnvConfig) -> dict[str, Any]:
    """The project's settings as the MJCF and ``EnvConfig`` define them."""
    return {
        "iterations": int(mj_model.opt.iterations),
        "ls_iterations": int(mj_model.opt.ls_iterations),
        "timestep": float(mj_model.opt.timestep),
        "substeps": env_config.substeps,
        "cone": mujoco.mjtCone(mj_model.opt.cone).name.removeprefix("mjCONE_").lower(),
        "solver": mujoco.mjtSolver(mj_model.opt.solver).name.removeprefix("mjSOL_").lower(),
        "unroll": 1,
        "donate": True,
    }


def body_shift(t: np.ndarray, amp_m: float, freq_hz: float) -> np.ndarray:
    """The open-loop body displacement [m] at times ``t``."""
    return amp_m * np.sin(2 * np.pi * freq_hz * t)


def control_sequence(
    consts: NativeConsts, dt: float, n_steps: int, amp_m: float, freq_hz: float
) -> np.ndarray:
    """Leg joint targets (n_steps, 12) at the end time of each physics step."""
    t = dt * np.arange(1, n_steps + 1)
    return np.stack([body_targets_np(b, consts) for b in body_shift(t, amp_m, freq_hz)])


def native_obs(
    robot: str,
    consts: NativeConsts,
    settings: dict[str, Any],
    seconds: float,
    control_dt: float,
    amp_m: float,
    freq_hz: float,
) -> np.ndarray:
    """Native float64 observations (n_ctrl, 4) at every control boundary under ``settings``."""
    m = load_model(robot)
    m.opt.iterations = settings["iterations"]
    m.opt.ls_iterations = settings["ls_iterations"]
    m.opt.timestep = settings["timestep"]
    m.opt.cone = CONES[settings["cone"]]
    m.opt.solver = SOLVERS[settings["solver"]]
    per_ctrl = round(control_dt / settings["timestep"])
    n_ctrl = round(seconds / control_dt)
    ctrl_seq = control_sequence(consts, settings["timestep"], n_ctrl * per_ctrl, amp_m, freq_hz)
    d = mujoco.MjData(m)
    d.qpos[:] = consts.init_qpos
    d.qvel[:] = consts.init_qvel
    d.ctrl[consts.leg_ctrl] = consts.q_stand
    obs = np.empty((n_ctrl, 4))
    for i in range(n_ctrl * per_ctrl):
        d.ctrl[consts.leg_ctrl] = ctrl_seq[i]
        mujoco.mj_step(m, d)
        if (i + 1) % per_ctrl == 0:
            obs[(i + 1) // per_ctrl - 1] = observe_np(d.qpos, d.qvel, consts)
    return obs


def trajectory_error(obs: np.ndarray, ref: np.ndarray) -> dict[str, Any]:
    """Max absolute error per observation dimension over the trajectory, in display units."""
    finite = bool(np.all(np.isfinite(obs)))
    err = np.max(np.abs(obs - ref), axis=0)  # (4,)
    out: dict[str, Any] = {"finite": finite}
    for (name, scale), e in zip(OBS_UNITS, err, strict=True):
        out[f"max_abs_err_{name}"] = float(e * scale) if finite else None
    return out


def measure(
    robot: str,
    settings: dict[str, Any],
    consts: NativeConsts,
    n_envs: int,
    seconds: float,
    repeats: int,
    amp_m: float,
    freq_hz: float,
) -> tuple[dict[str, Any], np.ndarray]:
    """Compile and time one lever; return its figures and env 0's observations (n_ctrl, 4)."""
    m = load_model(robot)
    m.opt.iterations = settings["iterations"]
    m.opt.ls_iterations = settings["ls_iterations"]
    m.opt.timestep = settings["timestep"]
    m.opt.cone = CONES[settings["cone"]]
    m.opt.solver = SOLVERS[settings["solver"]]
    mx = mjx.put_model(m)
    substeps, dt = settings["substeps"], settings["timestep"]
    n_ctrl = round(seconds / (dt * substeps))
    ctrl = control_sequence(consts, dt, n_ctrl * substeps, amp_m, freq_hz)
    ctrl = jnp.asarray(ctrl.reshape(n_ctrl, substeps, -1), jnp.float32)
    leg = jnp.asarray(consts.leg_ctrl)
    stand = np.zeros(m.nu)
    stand[consts.leg_ctrl] = consts.q_stand
    start = mjx.make_data(mx).replace(
        qpos=jnp.asarray(consts.init_qpos, jnp.float32),
        qvel=jnp.asarray(consts.init_qvel, jnp.float32),
        ctrl=jnp.asarray(stand, jnp.float32),
    )
    batched_step = jax.vmap(mjx.step, in_axes=(None, 0))

    def run(data: mjx.Data, ctrl: jax.Array) -> tuple[mjx.Data, jax.Array, jax.Array]:
        def control_step(d: mjx.Data, q_sub: jax.Array) -> tuple[mjx.Data, tuple]:
            def physics(d: mjx.Data, q: jax.Array) -> tuple[mjx.Data, None]:
                d = d.replace(ctrl=d.ctrl.at[:, leg].set(q))
                return batched_step(mx, d), None

            d, _ = jax.lax.scan(physics, d, q_sub, unroll=settings["unroll"])
            return d, (d.qpos, d.qvel)

        data, (qpos, qvel) = jax.lax.scan(control_step, data, ctrl)
        return data, qpos, qvel

    def fresh() -> mjx.Data:
        # A new batch each call: a donated input cannot be reused.
        return jax.tree.map(lambda x: jnp.tile(x[None], (n_envs,) + (1,) * x.ndim), start)

    jitted = jax.jit(run, donate_argnums=(0,) if settings["donate"] else ())
    t0 = time.perf_counter()
    lowered = jitted.lower(fresh(), ctrl)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    times: list[float] = []
    for i in range(repeats + 1):
        data = jax.block_until_ready(fresh())
        t_call = time.perf_counter()
        _, qpos, qvel = jax.block_until_ready(compiled(data, ctrl))
        if i > 0:  # the first call is the warm-up
            times.append(time.perf_counter() - t_call)
    t = common.median(times)
    qpos0 = np.asarray(qpos[:, 0], np.float64)
    qvel0 = np.asarray(qvel[:, 0], np.float64)
    obs = np.stack([observe_np(p, v, consts) for p, v in zip(qpos0, qvel0, strict=True)])
    figures = {
        "settings": settings,
        "lower_s": t1 - t0,
        "compile_s": t2 - t1,
        "times_s": times,
        "physics_steps_per_s": n_envs * n_ctrl * substeps / t,
        "control_steps_per_s": n_envs * n_ctrl / t,
        "sim_seconds_per_s": n_envs * n_ctrl * substeps * dt / t,
    }
    return figures, obs


def _err_md(err: dict[str, Any]) -> str:
    return ", ".join(
        f"{name.replace('_', ' ')} {common.fmt(err[f'max_abs_err_{name}'], 3)}"
        for name, _ in OBS_UNITS
    )


def to_markdown(result: dict[str, Any]) -> str:
    """Levers as a markdown table."""
    s = result["settings"]
    header = [
        "lever",
        "value",
        "control steps/s",
        "speed vs baseline",
        "compile s",
        "max err x mm",
        "max err c deg",
        "max err w deg/s",
    ]
    rows = [
        [
            lever["group"],
            lever["value"] + (" (baseline)" if lever["is_baseline"] else ""),
            common.fmt(lever["control_steps_per_s"]),
            common.fmt(lever["speed_vs_baseline"], 2),
            common.fmt(lever["compile_s"], 1),
            common.fmt(lever["error"]["max_abs_err_x_mm"], 3),
            common.fmt(lever["error"]["max_abs_err_c_deg"], 3),
            common.fmt(lever["error"]["max_abs_err_w_deg_s"], 2),
        ]
        for lever in result["levers"]
    ]
    return (
        "\n".join(
            [
                f"# MJX physics levers ({s['robot']}, {s['num_envs']} envs)",
                "",
                common.machine_md(result["machine"]),
                "",
                f"{s['seconds']} s of open-loop body shift ({s['amp_mm']} mm, {s['freq_hz']} Hz); "
                f"median of {s['repeats']} repeats after a warm-up call. Errors: max over the "
                "control boundaries of |MJX env 0 - native reference| "
                f"(Newton, {REF_ITERATIONS} iterations, {REF_TIMESTEP * 1e3:g} ms, float64).",
                "",
                common.md_table(header, rows),
                "",
                "Baseline error split: native float64 with the project settings vs reference "
                f"{_err_md(result['native_baseline_error'])}; MJX vs native with the same "
                f"settings {_err_md(result['mjx_vs_native_same_settings'])}.",
            ]
        )
        + "\n"
    )


def main(argv: list[str] | None = None) -> int:
    """Measure every selected lever and write JSON / markdown."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--robot", default="model2", choices=ROBOTS)
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per call")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--amp-mm", type=float, default=10.0, help="body shift amplitude")
    p.add_argument("--freq-hz", type=float, default=1.0, help="body shift frequency")
    p.add_argument(
        "--groups",
        default=None,
        help="comma-separated substrings of lever groups to run (default: all)",
    )
    p.add_argument("--json", default=None)
    p.add_argument("--md", default=None)
    args = p.parse_args(argv)

    common.set_persistent_cache(None)
    env_config = EnvConfig(robot=args.robot)
    mj_model = load_model(args.robot)
    consts = NativeConsts.from_model(mj_model, env_config)
    base = baseline_settings(mj_model, env_config)
    control_dt = base["timestep"] * base["substeps"]
    amp_m = args.amp_mm * 1e-3
    t_total = time.perf_counter()
    # The MJCF leaves the solver at MuJoCo's default (Newton), which the reference keeps.
    ref_settings = base | {
        "iterations": REF_ITERATIONS,
        "ls_iterations": REF_LS_ITERATIONS,
        "timestep": REF_TIMESTEP,
    }
    shape = (args.robot, consts)
    timing = (args.seconds, control_dt, amp_m, args.freq_hz)
    ref = native_obs(*shape, ref_settings, *timing)
    native_base = native_obs(*shape, base, *timing)
    wanted = [g.strip() for g in args.groups.split(",")] if args.groups else None
    # Timestep levers keep the control period: the same period in half-size steps.
    dt, n = base["timestep"], base["substeps"]
    timestep_levers = tuple(
        ("timestep x substeps", f"{d * 1e3:g} ms x {k}", {"timestep": d, "substeps": k})
        for d, k in ((dt, n), (dt / 2, 2 * n))
    )
    levers = [
        lv
        for lv in (*LEVERS, *timestep_levers)
        if wanted is None or any(w in lv[0] for w in wanted)
    ]

    measured: dict[tuple, tuple[dict[str, Any], np.ndarray]] = {}
    rows = []
    for group, label, overrides in [("baseline", "project default", {}), *levers]:
        settings = base | overrides
        if not math.isclose(settings["timestep"] * settings["substeps"], control_dt):
            raise ValueError(f"{group} {label}: control period must stay {control_dt} s")
        key = tuple(sorted(settings.items()))
        if key not in measured:
            print(
                f"[{time.perf_counter() - t_total:7.1f}s] {group}: {label}",
                file=sys.stderr,
                flush=True,
            )
            measured[key] = measure(
                args.robot,
                settings,
                consts,
                args.num_envs,
                args.seconds,
                args.repeats,
                amp_m,
                args.freq_hz,
            )
        figures, obs = measured[key]
        rows.append(
            {
                "group": group,
                "value": label,
                "is_baseline": settings == base,
                **figures,
                "error": trajectory_error(obs, ref),
            }
        )
    base_cps = rows[0]["control_steps_per_s"]
    mjx_base_obs = measured[tuple(sorted(base.items()))][1]
    for row in rows:
        row["speed_vs_baseline"] = row["control_steps_per_s"] / base_cps

    result = {
        "machine": common.machine_info(),
        "settings": {
            "robot": args.robot,
            "num_envs": args.num_envs,
            "seconds": args.seconds,
            "repeats": args.repeats,
            "amp_mm": args.amp_mm,
            "freq_hz": args.freq_hz,
            "baseline": base,
            "reference": {
                "solver": mujoco.mjtSolver(mj_model.opt.solver).name,
                "iterations": REF_ITERATIONS,
                "ls_iterations": REF_LS_ITERATIONS,
                "timestep": REF_TIMESTEP,
                "engine": f"mujoco {mujoco.__version__} native, float64",
            },
        },
        "reference_obs": ref.tolist(),
        # Splits the baseline error into settings (native, same settings, float64) and
        # engine (MJX float32 versus native float64 under the same settings).
        "native_baseline_error": trajectory_error(native_base, ref),
        "mjx_vs_native_same_settings": trajectory_error(mjx_base_obs, native_base),
        "levers": rows,
        "total_wall_s": time.perf_counter() - t_total,
    }
    if args.json:
        common.write_json(args.json, result)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(to_markdown(result))
    print(to_markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
