"""eval.py: results and figures of a tiny checkpoint, one-line errors, the LQR baseline."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import EVAL_SHAPE, MJX_TIMEOUT_S

from mjxpend import checkpoint, evalcli, perturb, plots, randomize, video
from mjxpend.config import TrainConfig
from mjxpend.env import EnvConfig, make_params
from mjxpend.policy import RunArrays, run_policy
from mjxpend.robot import load_model, read_geometry

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(MJX_TIMEOUT_S)
EVAL_PY = ROOT / "eval.py"
FIELDS = (
    "robot",
    "episodes",
    "mean_length",
    "min_length",
    "success_rate",
    "mean_abs_angle_deg",
    "max_abs_angle_deg",
    "max_abs_x_cm",
    "controller",
    "checkpoint_step",
)


def eval_main(args: list[str]) -> int:
    """Run eval in-process (shares compiled code across tests); return the exit code."""
    try:
        return evalcli.main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


def eval_subprocess(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """Run ``eval.py`` as users do, under a timeout."""
    return subprocess.run(
        ["timeout", "120", sys.executable, str(EVAL_PY), *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        check=False,
    )


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory, tiny_run) -> Path:
    """The shared tiny run (800 steps), copied with its last checkpoint (100) only."""
    out = tmp_path_factory.mktemp("ckpt") / "run"
    shutil.copytree(tiny_run.dir, out, ignore=shutil.ignore_patterns("50"))
    assert [p.name for p in (out / "checkpoints").iterdir()] == ["100"]
    return out


@pytest.fixture(scope="module")
def evaluated(ckpt: Path) -> tuple[Path, dict]:
    """eval.py on the tiny checkpoint with its default outputs."""
    assert eval_main([str(ckpt), *EVAL_SHAPE, "--seed", "3"]) == 0
    return ckpt / "eval", json.loads((ckpt / "eval" / "eval.json").read_text())


def test_eval_json_fields(evaluated: tuple[Path, dict]) -> None:
    """eval.json holds every required field, with values consistent with the limits."""
    _, result = evaluated
    assert set(FIELDS) <= set(result)
    assert result["robot"] == "model1"
    assert result["controller"] == "qlearning"
    assert result["episodes"] == 4 and result["max_steps"] == 200  # EVAL_SHAPE
    assert result["checkpoint_step"] == 100  # 800 steps / 8 envs
    # The run's policy: the chunk average (no selection ran; test_eval_table_choice).
    assert result["policy"].startswith("average of the tables")
    assert 1 <= result["min_length"] <= result["mean_length"] <= 200
    assert 0.0 <= result["success_rate"] <= 1.0
    assert 0.0 < result["mean_abs_angle_deg"] <= result["max_abs_angle_deg"]
    # An episode ends on the first step past a limit, so maxima stay near the limits.
    assert result["max_abs_angle_deg"] < 4.1 + 3.0
    assert 0.0 <= result["max_abs_x_cm"] < 4.2 + 2.0


def test_eval_figures(evaluated: tuple[Path, dict]) -> None:
    """The three figures are real, non-trivial PNGs listed in eval.json."""
    out, result = evaluated
    for name in ("trajectory.png", "learning_curve.png", "policy.png"):
        path = out / name
        assert path.stat().st_size > 10_000, name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert str(path) in result["figures"]


def test_eval_json_elsewhere_and_same_numbers(
    ckpt: Path, evaluated: tuple[Path, dict], tmp_path: Path
) -> None:
    """--json moves the results; the same seed gives the same numbers."""
    target = tmp_path / "sub" / "e.json"
    args = [str(ckpt), *EVAL_SHAPE, "--seed", "3", "--no-plots", "--json", str(target)]
    assert eval_main(args) == 0
    again = json.loads(target.read_text())
    # Greedy policy, same seed: the evaluation is deterministic.
    for key in ("mean_length", "min_length", "success_rate", "max_abs_x_cm"):
        assert again[key] == evaluated[1][key]
    assert again["figures"] == []


def test_eval_table_choice(ckpt: Path, tmp_path: Path) -> None:
    """--table last evaluates the last table; runs without selection only have that one."""
    target = tmp_path / "last.json"
    args = [str(ckpt), *EVAL_SHAPE, "--no-plots", "--json", str(target)]
    assert eval_main([*args, "--table", "last"]) == 0
    assert json.loads(target.read_text())["policy"] == "last table, mirror-averaged"
    # Read as learned (no --mirror): the chosen arrays are the checkpoint's own.
    off = TrainConfig(env=EnvConfig(robot="model1"), select_every=0, mirror=False)
    on = dataclasses.replace(off, select_every=5)
    q, best = np.zeros((off.n_states, 2)), np.ones((off.n_states, 2))
    flat = {"q": q, "best_q": best, "best_score": np.float32(0.5), "best_env_step": 8}
    assert run_policy(off, RunArrays.of(flat), "selected").description == "last table"
    chosen = run_policy(on, RunArrays.of(flat), "selected")
    np.testing.assert_array_equal(chosen.params, best)
    assert "0.50" in chosen.description
    np.testing.assert_array_equal(run_policy(on, RunArrays.of(flat), "last").params, q)
    unscored = {**flat, "best_score": np.float32(-1.0)}
    np.testing.assert_array_equal(run_policy(on, RunArrays.of(unscored), "selected").params, q)


def test_eval_mirror_flag(
    ckpt: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    """--no-mirror reads a mirrored run's table as learned; a selected table, stored
    mirror-averaged, refuses it in one line."""
    target = tmp_path / "m.json"
    args = [str(ckpt), *EVAL_SHAPE, "--no-plots", "--json", str(target), "--table", "last"]
    assert eval_main([*args, "--no-mirror"]) == 0
    assert json.loads(target.read_text())["policy"] == "last table"
    real_load = checkpoint.load

    def selected_load(*a, **kw):  # the tiny run, as if selection had kept a table
        config, flat, step, warnings = real_load(*a, **kw)
        flat = {**flat, "best_score": np.float32(0.9)}
        return dataclasses.replace(config, select_every=5), flat, step, warnings

    monkeypatch.setattr(checkpoint, "load", selected_load)
    capsys.readouterr()
    assert eval_main([str(ckpt), *EVAL_SHAPE, "--no-plots", "--no-mirror"]) == 2
    err = capsys.readouterr().err
    assert "--no-mirror reads only" in err and "Traceback" not in err


def test_eval_fill_visits_reads_rare_cells_from_their_neighbours(
    ckpt: Path, tmp_path: Path
) -> None:
    """--fill-visits N rewrites the rare cells of the table read, and says so."""
    config = TrainConfig(env=EnvConfig(robot="model1"), tables=1, fill_visits=10, mirror=False)
    n = config.n_states
    q = np.zeros((n, 2), np.float32)
    q[:, 1] = 1.0  # forward everywhere ...
    q[0] = [1.0, 0.0]  # ... but in cell 0, which training barely visited
    visits = np.full((n, 2), 100.0)
    visits[0] = 1.0
    chosen = run_policy(config, RunArrays.of({"q": q, "visits": visits}), "last")
    assert np.argmax(chosen.params[0]) == 1 and np.array_equal(chosen.params[1:], q[1:])
    assert "under 10 visits filled" in chosen.description
    off = dataclasses.replace(config, fill_visits=0)
    plain = run_policy(off, RunArrays.of({"q": q, "visits": visits}), "last").params
    np.testing.assert_array_equal(plain, q)
    target = tmp_path / "filled.json"
    args = [str(ckpt), *EVAL_SHAPE, "--no-plots", "--json", str(target), "--fill-visits", "5"]
    assert eval_main(args) == 0
    assert "under 5 visits filled" in json.loads(target.read_text())["policy"]


def _corrupt(ckpt: Path, tmp_path: Path, kind: str) -> Path:
    bad = tmp_path / kind
    shutil.copytree(ckpt, bad, ignore=shutil.ignore_patterns("eval"))
    step_dir = next((bad / "checkpoints").iterdir())
    if kind == "truncated":
        for f in (step_dir / "state" / "d").iterdir():
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    elif kind == "garbage-config":
        (step_dir / "config" / "metadata").write_text("{not json")
    elif kind == "incompatible":
        meta = step_dir / "config" / "metadata"
        data = json.loads(meta.read_text())
        data["bins"] = [6, 4, 10, 12]
        meta.write_text(json.dumps(data))
    elif kind == "unknown-field":
        meta = step_dir / "config" / "metadata"
        data = json.loads(meta.read_text())
        data["env"]["legs"] = 6
        meta.write_text(json.dumps(data))
    elif kind == "empty":
        shutil.rmtree(step_dir)
    return bad


def _bad_args(ckpt: Path, tmp_path: Path, kind: str) -> list[str]:
    if kind == "missing":
        return [str(tmp_path / "nowhere"), "--no-plots"]
    if kind == "bad-step":
        return [str(ckpt), "--step", "7", "--no-plots"]
    return [str(_corrupt(ckpt, tmp_path, kind)), "--no-plots"]


def test_bad_input_subprocess(ckpt: Path, tmp_path: Path) -> None:
    """eval.py itself: exit 2 and exactly one 'error:' line on stderr, no traceback.

    One process (each costs an interpreter and JAX start): the truncated checkpoint,
    whose unread arrays once added asyncio tracebacks at exit; the other damaged inputs
    run in-process below.
    """
    expect = "corrupt or truncated"
    proc = eval_subprocess(_bad_args(ckpt, tmp_path, "truncated"), cwd=tmp_path)
    lines = [ln for ln in proc.stderr.splitlines() if "warp" not in ln]
    assert proc.returncode == 2, proc.stderr
    # A truncated checkpoint used to add one asyncio traceback per unread array.
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and expect in lines[0]
    assert "Traceback" not in proc.stdout + proc.stderr


def test_failed_restore_drops_only_orphaned_read_reports(caplog, monkeypatch) -> None:
    """After a failed restore, asyncio's report of a read task whose failure nobody
    awaited (collected at random, after the one-line error) is dropped; its other
    reports still pass."""
    import asyncio
    import gc
    import logging

    async def failing_read() -> None:
        raise ValueError("OUT_OF_RANGE: a byte range past the truncated file")

    def orphan_a_failed_task() -> None:
        loop = asyncio.new_event_loop()
        task = loop.create_task(failing_read())
        loop.run_until_complete(asyncio.wait([task]))  # done, its exception never read
        loop.close()
        del task
        gc.collect()

    log = logging.getLogger("asyncio")
    # A failed restore earlier in this worker installed the filter: start without it.
    kept = [f for f in log.filters if not isinstance(f, checkpoint._OrphanedReads)]
    monkeypatch.setattr(log, "filters", kept)
    caplog.set_level(logging.ERROR, logger="asyncio")
    orphan_a_failed_task()
    assert any("never retrieved" in r.getMessage() for r in caplog.records)  # the noise
    caplog.clear()
    checkpoint.quiet_orphaned_reads()
    orphan_a_failed_task()
    log.error("another asyncio report")
    assert [r.getMessage() for r in caplog.records] == ["another asyncio report"]


@pytest.mark.parametrize(
    ("kind", "expect"),
    [
        ("missing", "no such directory"),
        ("incompatible", "incompatible config"),
        ("empty", "no checkpoint in"),
        ("garbage-config", "corrupt or truncated"),
        ("unknown-field", "incompatible config: unknown config field(s): env.legs"),
        ("bad-step", "no checkpoint step 7"),
    ],
)
def test_bad_input_in_process(
    ckpt: Path, tmp_path: Path, kind: str, expect: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """More damaged inputs, in-process: exit 2 with one 'error:' line naming the problem."""
    assert eval_main(_bad_args(ckpt, tmp_path, kind)) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0]


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        ([], "DIR is required"),
        (["--controller", "lqr"], "needs --robot"),
        (["--controller", "lqr", "--robot", "model9"], "invalid choice"),
        (["--controller", "lqr", "--robot", "model1", "--episodes", "0"], "must be positive"),
    ],
)
def test_usage_errors(args: list[str], expect: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Flag errors are one-line usage errors with exit 2."""
    assert eval_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0] and expect in err[0]


def test_robot_mismatch_is_an_error(ckpt: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--robot must agree with the checkpoint's robot."""
    assert eval_main([str(ckpt), "--robot", "model2", "--no-plots"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --robot model2 does not match the checkpoint's robot model1"]


@pytest.mark.slow  # end to end: eval with figures on the second robot (its own compiles)
def test_lqr_baseline_balances_model2(tmp_path: Path) -> None:
    """The LQR-sign baseline survives nearly every model2 episode."""
    out = tmp_path / "lqr.json"
    args = ["--controller", "lqr", "--robot", "model2", "--episodes", "16", "--json", str(out)]
    assert eval_main([*args, "--out-dir", str(tmp_path / "figs")]) == 0
    result = json.loads(out.read_text())
    assert result["controller"] == "lqr" and result["checkpoint_step"] is None
    assert result["robot"] == "model2" and result["episodes"] == 16
    assert result["success_rate"] >= 0.9
    assert (tmp_path / "figs" / "trajectory.png").stat().st_size > 10_000


def test_running_mean_matches_naive() -> None:
    """The learning curve's running mean equals the windowed mean."""
    values = np.arange(1.0, 11.0)
    got = plots.running_mean(values, 3)
    want = [np.mean(values[max(0, i - 2) : i + 1]) for i in range(len(values))]
    np.testing.assert_allclose(got, want)


def test_perturbation_scales_the_right_fields() -> None:
    """One factor per cell; an episode's params draw exactly its physics (randomize.py)."""
    params = make_params(EnvConfig(robot="model1"))
    geom = read_geometry(load_model("model1"))
    ids = perturb.bodies(geom, params)
    table = perturb.factors(1.0)
    perts = perturb.grid(jax.random.key(0), params, table, episodes=2)
    unique, _ = perturb.cells(table)
    assert perts.push.shape == (2 * len(unique),)
    # Each cell perturbs at most one factor; the others stay nominal.
    nominal = perturb.nominal(params)
    changed = np.zeros(perts.push.shape, int)
    for name in ("pole_mass", "pole_length", "torso_mass", "friction"):
        changed += ~np.isclose(np.asarray(getattr(perts.physics, name)), nominal[name])
    changed += ~np.isclose(np.asarray(perts.init_angle), nominal["init_angle"])
    changed += ~np.isclose(np.abs(np.asarray(perts.push)), nominal["push"])
    # The shared nominal cell (first) and the start tilt at its nominal value change nothing.
    assert changed.max() == 1 and changed[:2].sum() == 0
    assert changed.sum() == 2 * (len(unique) - 2)

    one = jax.tree.map(lambda a: a[0], perts)
    one = one.replace(physics=one.physics.replace(pole_mass=jnp.float32(2.0)))
    p = perturb.apply(params, one, ids)
    assert float(p.randomize.lo.pole_mass) == float(p.randomize.hi.pole_mass) == 2.0
    m1 = randomize.apply_model(params.model, one.physics, ids)
    pole = geom.pole_body
    assert float(m1.body_mass[pole]) == pytest.approx(2.0 * float(params.model.body_mass[pole]))
    assert float(m1.body_mass[geom.torso_body]) == float(params.model.body_mass[geom.torso_body])


def test_renderer_failure_skips_video(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Without a GL backend the video is skipped with the one documented line."""

    def no_gl(*args: object, **kwargs: object) -> None:
        raise RuntimeError("no GL")

    monkeypatch.setattr(video.mujoco, "Renderer", no_gl)
    model = load_model("model1")
    qpos = np.tile(model.qpos0, (3, 1))
    assert video.record(qpos, model, 0.02, tmp_path / "v.mp4") == video.NO_GL
    assert not (tmp_path / "v.mp4").exists()


def test_video_writes_mp4(tmp_path: Path) -> None:
    """With osmesa a few poses become a playable MP4."""
    # A subprocess: MuJoCo fixes its GL backend at first import, which may predate this file.
    path = tmp_path / "v.mp4"
    code = (
        "import sys, numpy as np; from mjxpend import video; from mjxpend.robot import load_model; "
        "m = load_model('model1'); q = np.tile(m.qpos0, (5, 1)); "
        f"print(video.record(q, m, 0.02, __import__('pathlib').Path({str(path)!r}), 160, 120))"
    )
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    proc = subprocess.run(
        ["timeout", "60", sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    last = proc.stdout.strip().splitlines()[-1]  # earlier lines: import notices
    if last == video.NO_GL:
        pytest.skip("no OpenGL backend on this machine")
    assert last == "None"
    assert path.stat().st_size > 1_000
