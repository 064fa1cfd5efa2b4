"""eval.py --backend native: MuJoCo C plays the policy as MJX does, on the same starts."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import EVAL_SHAPE, MJX_TIMEOUT_S, ROOT

from mjxpend import checkpoint, evalcli, export, nativeeval
from mjxpend import env as envlib
from mjxpend.env import EnvConfig, make_params
from mjxpend.evaluate import rollout_jit, survived
from mjxpend.native import CONVERGED, NativeConsts, native_model
from mjxpend.policy import RunArrays, run_policy
from mjxpend.robot import load_model

pytestmark = pytest.mark.timeout(MJX_TIMEOUT_S)
# Largest |MJX - native| over the first 50 control steps with MJX's solver settings:
# MJX runs float32, MuJoCo float64 (measured on model1: x 3e-6 m, v 2e-4 m/s, c 9e-6 rad,
# w 2.4e-4 rad/s), so each bound leaves 10-15x; the trajectories move by millimetres.
AGREE_ATOL = np.array([5e-5, 2e-3, 1e-4, 3e-3])  # x [m], v [m/s], c [rad], w [rad/s]
AGREE_STEPS = 50


def eval_main(args: list[str]) -> int:
    """Run eval in-process (shares compiled code across tests); return the exit code."""
    try:
        return evalcli.main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory, tiny_run) -> Path:
    """The shared tiny run (model1, 800 steps), copied: eval writes into DIR/eval."""
    out = tmp_path_factory.mktemp("native_ckpt") / "run"
    shutil.copytree(tiny_run.dir, out)
    return out


def test_native_mjx_solver_agrees_with_mjx_step_for_step(ckpt: Path) -> None:
    """One episode of the tiny run's table, 50 control steps: native MuJoCo with MJX's
    solver settings follows MJX within float32's tolerance and takes the same actions."""
    config, flat, _, _ = checkpoint.load(ckpt)
    policy = run_policy(config, RunArrays.of(flat))
    # eval.py's own program for EVAL_SHAPE (4 episodes of 200 steps): compiled once a file.
    env = dataclasses.replace(config.env, max_steps=200)
    params = make_params(env)
    key = jax.random.key(3)
    res = rollout_jit(policy.apply, policy.params, params, key, 4, trajectory=True)
    mjx_obs = np.asarray(res.trajectory)[0, : AGREE_STEPS + 1]  # (51, 4) episode 0
    short = dataclasses.replace(config, env=dataclasses.replace(env, max_steps=AGREE_STEPS))
    run = nativeeval.evaluate_native(policy, short, params, key, 1, "mjx")
    assert run.settings["options"]["iterations"] == 1 == run.settings["options"]["ls_iterations"]
    native_obs = run.rollout.trajectory[0]  # (51, 4)
    # The same start; x's origin, the settled x, is float32 in MJX (2e-11 m apart).
    np.testing.assert_allclose(native_obs[0], mjx_obs[0], rtol=0, atol=1e-9)
    err = np.abs(native_obs - mjx_obs).max(axis=0)  # (4,)
    assert np.all(err <= AGREE_ATOL), f"max |native - MJX| {err} over {AGREE_STEPS} steps"
    act = export.pack(policy, config, float(params.control_dt)).act()
    np.testing.assert_array_equal(act(native_obs[:-1]), act(mjx_obs[:-1]))
    survived_mjx = min(int(survived(res)[0]), AGREE_STEPS)
    assert int(survived(run.rollout)[0]) == survived_mjx
    assert np.abs(mjx_obs[:, 0]).max() > 1e-4  # the body moved: the comparison is not idle


def test_converged_solver_is_the_mjcf_with_tight_settings() -> None:
    """--solver converged: the MJCF's Newton solver, MuJoCo's default iteration counts and
    a tolerance below its default; --solver mjx: the MJCF untouched."""
    mjcf = load_model("model2")
    mjx = native_model("model2", "mjx")
    converged = native_model("model2", "converged")
    assert (mjx.opt.iterations, mjx.opt.ls_iterations) == (mjcf.opt.iterations, 1) == (1, 1)
    assert converged.opt.solver == mjcf.opt.solver  # Newton
    assert converged.opt.iterations >= 100 and converged.opt.ls_iterations >= 50
    assert converged.opt.tolerance <= 1e-8 and CONVERGED["tolerance"] == converged.opt.tolerance
    assert converged.opt.timestep == mjcf.opt.timestep and converged.opt.cone == mjcf.opt.cone


def test_native_backend_writes_the_mjx_evaluation_outputs(ckpt: Path, tmp_path: Path) -> None:
    """eval.py DIR --backend native: the eval.json fields and figures of the MJX
    evaluation, the solver it ran with, and (MJX's settings, 1 s) MJX's episode lengths."""
    mjx_json, native_json = tmp_path / "mjx.json", tmp_path / "native.json"
    base = [str(ckpt), *EVAL_SHAPE, "--seed", "3"]
    assert eval_main([*base, "--no-plots", "--json", str(mjx_json)]) == 0
    out = tmp_path / "figs"
    args = [*base, "--backend", "native", "--solver", "mjx", "--out-dir", str(out)]
    assert eval_main([*args, "--json", str(native_json)]) == 0
    mjx, native = json.loads(mjx_json.read_text()), json.loads(native_json.read_text())
    assert mjx["backend"] == "mjx" and native["backend"] == "native"
    assert set(native) == set(mjx) | {"native"}
    assert native["native"]["solver"] == "mjx" and native["native"]["threads"] >= 1
    assert native["native"]["options"]["iterations"] == 1
    for name in ("trajectory.png", "learning_curve.png", "policy.png"):
        assert (out / name).stat().st_size > 10_000 and str(out / name) in native["figures"]
    for key in ("episodes", "max_steps", "policy", "init_angle_deg", "checkpoint_step"):
        assert native[key] == mjx[key], key
    # Apart only by float32 against float64: 1 s is too short for the actions to part.
    for key in ("mean_length", "min_length", "success_rate"):
        assert native[key] == mjx[key], key
    assert native["max_abs_angle_deg"] == pytest.approx(mjx["max_abs_angle_deg"], abs=0.05)


def test_native_backend_holds_the_lqr(tmp_path: Path) -> None:
    """The LQR on model2, native MuJoCo with the converged solver (the default), 10 s."""
    out = tmp_path / "lqr.json"
    args = ["--controller", "lqr", "--robot", "model2", "--backend", "native"]
    assert eval_main([*args, "--episodes", "8", "--seconds", "10", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["native"]["solver"] == "converged"
    assert result["native"]["options"]["tolerance"] == CONVERGED["tolerance"]
    assert result["success_rate"] == 1.0 and result["max_steps"] == 2000
    assert result["native"]["episode_steps_per_s"] > 0


def test_native_starts_are_the_mjx_starts(params1: envlib.EnvParams, reset_jit) -> None:
    """The native episodes start from the MJX resets of split(key, E): the same tilts."""
    key = jax.random.key(7)
    qpos, qvel = nativeeval.mjx_starts(params1, key, 5)
    k = NativeConsts.from_model(load_model("model1"), EnvConfig(robot="model1"))
    keys = jax.random.split(key, 5)
    for i in (0, 4):
        # One reset alone and a vmapped one may round the drawn rate apart by 1 ulp.
        state = reset_jit(keys[i], params1)
        np.testing.assert_allclose(qpos[i], state.data.qpos, rtol=2e-7, atol=1e-9)
        np.testing.assert_allclose(qvel[i], state.data.qvel, rtol=2e-7, atol=1e-9)
    tilt = qpos[:, k.pole_qpos]  # (5,) hinge angles: each start draws its own
    assert len(np.unique(tilt)) == 5 and np.all(np.abs(qvel[:, k.pole_dof]) <= k.init_rate)


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["--backend", "native", "--perturb"], "does not model --perturb"),
        (["--solver", "converged"], "add --backend native"),
        (["--solver", "mjx", "--backend", "mjx"], "add --backend native"),
        (["--backend", "native", "--export", "x.npz"], "drop --backend"),
    ],
)
def test_native_backend_bad_options(
    args: list[str], expect: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """What the native backend does not model is one line and exit 2, before JAX loads."""
    assert eval_main(["--controller", "lqr", "--robot", "model1", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0] and expect in err[0]


@pytest.mark.slow  # the benchmark end to end: its own MJX compile
@pytest.mark.timeout(660)  # the subprocess's own limit is 600 s
def test_native_eval_benchmark_smoke(tmp_path: Path) -> None:
    """benchmarks/native_eval.py on a tiny shape: every engine, positive speeds, all held."""
    out, md = tmp_path / "ne.json", tmp_path / "ne.md"
    script = ROOT / "benchmarks" / "native_eval.py"
    args = ["--robot=model1", "--episodes=2", "--steps=10", "--repeats=1", f"--json={out}"]
    proc = subprocess.run(
        ["timeout", "600", sys.executable, str(script), *args, f"--md={md}"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=os.environ | {"PYTHONPATH": str(ROOT)},
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = json.loads(out.read_text())["runs"]
    assert runs[0]["engine"] == "mjx" and runs[0]["compile_s"] > 0
    native = [(r["solver"], r["threads"]) for r in runs[1:]]
    assert {s for s, _ in native} == {"mjx", "converged"} and min(t for _, t in native) == 1
    assert all(r["episode_steps_per_s"] > 0 and r["all_held"] for r in runs)
    assert "| native, `--solver converged` | 1 |" in md.read_text()
