"""eval.py --export: the policy a run plays as plain data, played back by the README's numpy."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MJX_TIMEOUT_S, ROOT

from mjxpend import checkpoint, evalcli, export
from mjxpend.config import TrainConfig
from mjxpend.export import control_period
from mjxpend.lqr import lqr_action, lqr_gain
from mjxpend.network import NetworkApply
from mjxpend.policy import Policy, RunArrays, TableApply, run_policy
from mjxpend.qlearning import cell_centres
from mjxpend.robot import load_model, read_geometry
from mjxpend.task import OBS_DIM, PAST_STEP_DIM, EnvConfig

pytestmark = pytest.mark.timeout(MJX_TIMEOUT_S)
SNIPPET_FILE = "policy.npz"  # the file name the README's snippet loads


def eval_main(args: list[str]) -> int:
    """Run eval in-process; return the exit code."""
    try:
        return evalcli.main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


def readme_snippet() -> str:
    """The README's numpy snippet: the python block that loads ``policy.npz``."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    found = [b for b in blocks if f'np.load("{SNIPPET_FILE}")' in b]
    assert len(found) == 1, "README.md has no (or several) export snippet(s)"
    return found[0]


def snippet_policy(path: Path):
    """The README snippet's ``policy``, loading ``path``."""
    scope: dict = {}
    exec(readme_snippet().replace(SNIPPET_FILE, str(path)), scope)
    return scope["policy"]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory, tiny_run) -> tuple[Path, Path]:
    """(training dir, its export file): ``eval.py DIR --export FILE`` on the tiny run."""
    root = tmp_path_factory.mktemp("export")
    run = root / "run"
    shutil.copytree(tiny_run.dir, run)
    path = root / "tiny.npz"
    assert eval_main([str(run), "--export", str(path)]) == 0
    assert not (run / "eval").exists()  # an export evaluates (and writes) nothing else
    return run, path


def test_export_holds_the_voted_action_of_every_cell(exported: tuple[Path, Path]) -> None:
    """The file's per-cell action is ``run_policy``'s greedy action (vote, mirror, fill)
    on every cell, with the bins, ranges, robot, control period and increment."""
    run, path = exported
    config, flat, step, _ = checkpoint.load(run)
    policy = run_policy(config, RunArrays.of(flat))
    assert isinstance(policy.apply, TableApply) and config.tables > 1 and config.mirror
    data = export.read(path)
    h = data.header
    assert (h["kind"], h["robot"], h["bins"]) == ("table", "model1", list(config.bins))
    assert h["obs_range"] == list(config.obs_range) and h["source"]["step"] == step
    assert h["control_dt_s"] == pytest.approx(0.005) and h["delta_m"] == pytest.approx(5e-4)
    centres = jnp.asarray(cell_centres(tuple(config.bins), tuple(config.obs_range)), jnp.float32)
    played = np.asarray(jax.jit(jax.vmap(policy))(centres))  # (S,) in discretize's order
    np.testing.assert_array_equal(data.arrays["action"], played)
    assert 0 < played.mean() < 1  # both actions occur: the check is not trivial


def test_readme_snippet_plays_the_export_as_mjx_does(exported: tuple[Path, Path]) -> None:
    """The README's numpy lines (no jax, no mjxpend) act as the MJX policy on random
    observations, in and beyond the binned ranges, one at a time or in a batch."""
    run, path = exported
    code = readme_snippet()
    assert "jax" not in code and "mjxpend" not in code
    assert len([ln for ln in code.splitlines() if ln.strip()]) <= 12
    config, flat, _, _ = checkpoint.load(run)
    policy = run_policy(config, RunArrays.of(flat))
    ranges = np.asarray(config.obs_range, np.float32)  # (4,)
    obs = np.random.default_rng(0).uniform(-1.5, 1.5, (4000, 4)).astype(np.float32) * ranges
    want = np.asarray(jax.jit(jax.vmap(policy))(jnp.asarray(obs)))  # (N,)
    play = snippet_policy(path)
    np.testing.assert_array_equal(play(obs), want)
    np.testing.assert_array_equal(export.read(path).act()(obs), want)
    assert [int(play(o)) for o in obs[:20]] == want[:20].tolist()


def test_export_of_the_lqr_is_its_gain(tmp_path: Path) -> None:
    """--controller lqr --export: the gain, played by numpy as lqr_action plays it."""
    path = tmp_path / "lqr.npz"
    assert eval_main(["--controller", "lqr", "--robot", "model2", "--export", str(path)]) == 0
    data = export.read(path)
    gain = lqr_gain(read_geometry(load_model("model2")).pole_length, 0.005)
    assert data.header["kind"] == "lqr" and data.header["robot"] == "model2"
    np.testing.assert_array_equal(data.arrays["gain"], np.asarray(gain))
    obs = np.random.default_rng(1).normal(0.0, [0.01, 0.05, 0.01, 0.1], (500, 4))
    want = np.asarray(jax.vmap(lambda o: lqr_action(o, gain))(jnp.asarray(obs, jnp.float32)))
    np.testing.assert_array_equal(data.act()(obs), want)


def test_policy_file_plays_as_the_run(exported: tuple[Path, Path], tmp_path: Path) -> None:
    """eval.py DIR --policy FILE plays exactly what eval.py DIR plays (natively here)."""
    run, path = exported
    base = [str(run), "--episodes", "4", "--seconds", "0.5", "--no-plots"]
    native = ["--backend", "native", "--solver", "mjx"]
    results = {}
    for name, extra in (("run", []), ("file", ["--policy", str(path)])):
        out = tmp_path / f"{name}.json"
        assert eval_main([*base, *native, *extra, "--json", str(out)]) == 0
        results[name] = json.loads(out.read_text())
    for key in ("mean_length", "min_length", "max_abs_angle_deg", "max_abs_x_cm"):
        assert results["file"][key] == results["run"][key], key
    assert results["file"]["policy"].endswith(f"from {path}")


def _rewritten(path: Path, dest: Path, **header) -> Path:
    """A copy of the export at ``path`` with header fields replaced (arrays resized)."""
    data = export.read(path)
    arrays = dict(data.arrays)
    if "bins" in header:
        arrays["action"] = np.zeros(int(np.prod(header["bins"])), np.uint8)
    export.write(export.Exported(data.header | header, arrays), dest)
    return dest


@pytest.mark.parametrize(
    ("case", "expect"),
    [
        ("other-robot", "written for robot model2, but the run in"),
        ("other-layout", "written for bins [6, 6, 16, 16], but the run in"),
        ("other-delta", "written for delta_m 0.001"),
        ("truncated", "corrupt or truncated"),
        ("not-npz", "corrupt or truncated"),
        ("missing", "no such export file"),
        ("short-action", "action must be uint8[12288]"),
        ("newer-format", "format version 2"),
        ("robot-flag", "written for robot model1, but --robot has model2"),
    ],
)
def test_bad_export_files_are_one_line_exit_2(
    exported: tuple[Path, Path], tmp_path: Path, case: str, expect: str, capsys
) -> None:
    """An export from another robot or layout, a truncated or foreign file: one line, 2."""
    run, path = exported
    bad = tmp_path / "bad.npz"
    args = [str(run)]
    if case == "other-robot":
        _rewritten(path, bad, robot="model2")
    elif case == "other-layout":
        _rewritten(path, bad, bins=[6, 6, 16, 16])
    elif case == "other-delta":
        _rewritten(path, bad, delta_m=0.001)
    elif case == "truncated":
        bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif case == "not-npz":
        bad.write_text("x, v, c, w\n")
    elif case == "short-action":
        data = export.read(path)
        export.write(export.Exported(data.header, {"action": data.arrays["action"][:99]}), bad)
    elif case == "newer-format":
        _rewritten(path, bad, version=2)
    elif case == "robot-flag":
        shutil.copy(path, bad)
        args = ["--robot", "model2"]
    args += ["--policy", str(tmp_path / "nowhere.npz" if case == "missing" else bad)]
    assert eval_main([*args, "--episodes", "1", "--seconds", "0.1", "--no-plots"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expect in lines[0], lines


def test_truncated_export_subprocess(exported: tuple[Path, Path], tmp_path: Path) -> None:
    """eval.py itself on a truncated export: exit 2, one error line, no traceback."""
    _, path = exported
    bad = tmp_path / "cut.npz"
    bad.write_bytes(path.read_bytes()[:1000])
    proc = subprocess.run(
        ["timeout", "120", sys.executable, str(ROOT / "eval.py"), "--policy", str(bad)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        check=False,
    )
    lines = [ln for ln in proc.stderr.splitlines() if "warp" not in ln]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "corrupt or truncated" in lines[0], proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["--policy", "p.npz", "--table", "last"], "it takes no --table"),
        (["--policy", "p.npz", "--controller", "lqr"], "it takes no --controller"),
        (["--policy", "p.npz", "--export", "q.npz"], "it takes no --export"),
        (["--controller", "lqr", "--export", "q.npz", "--video"], "nothing; drop --video"),
    ],
)
def test_policy_and_export_flag_conflicts(args: list[str], expect: str, capsys) -> None:
    """Flags that choose another policy than the file's, or evaluate an export: exit 2."""
    assert eval_main(["--robot", "model1", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0] and expect in err[0]


def delayed_lqr_network(history: int, robot: str) -> Policy:
    """A history network that plays the LQR on the newest past step's observation.

    One tanh unit reads only that step (the observation one control step old), so the
    policy holds the pole exactly when its past steps arrive as on MJX; with an empty
    past the unit reads 0 and the tie always moves backward.
    """
    geom = read_geometry(load_model(robot))
    config = TrainConfig(env=EnvConfig(robot=robot))
    gain = np.asarray(lqr_gain(geom.pole_length, control_period(config.env)), np.float32)
    scale = np.asarray(config.obs_range, np.float32)  # (4,) the network's input scales
    inputs = OBS_DIM + PAST_STEP_DIM * history
    kernel = np.zeros((inputs, 1), np.float32)  # (F, 1)
    newest = OBS_DIM + PAST_STEP_DIM * (history - 1)  # the newest past step's observation
    kernel[newest : newest + OBS_DIM, 0] = -gain * scale  # unscaled: -gain @ obs
    dense = {
        "Dense_0": {"kernel": kernel, "bias": np.zeros(1, np.float32)},
        "Dense_1": {"kernel": np.array([[0.0, 1.0]], np.float32), "bias": np.zeros(2, np.float32)},
    }
    obs_scale = tuple(float(v) for v in scale) + (*map(float, scale), 1.0) * history
    return Policy(NetworkApply((1,), obs_scale), {"params": dense}, "delayed LQR")


def test_history_network_exports_and_plays_natively_as_on_mjx(tmp_path: Path) -> None:
    """A network reading ``--obs-history 2`` exports its width and past, numpy reads its
    inputs as JAX, and the file plays on MJX and natively with the past steps delivered."""
    robot = "model1"
    policy = delayed_lqr_network(2, robot)
    config = TrainConfig(env=EnvConfig(robot=robot))
    path = tmp_path / "history.npz"
    export.write(export.pack(policy, config, control_period(config.env)), path)
    exported = export.read(path)
    assert exported.history == 2 and len(exported.header["obs_range"]) == 14
    assert exported.header["past_step"][-1].startswith("action")
    inputs = np.random.default_rng(1).normal(0, 0.02, (512, 14)).astype(np.float32)
    ours = np.asarray(jax.vmap(policy.apply, in_axes=(None, 0))(policy.params, inputs))
    np.testing.assert_array_equal(exported.act()(inputs), ours)
    assert not exported.act()(np.zeros((3, 14), np.float32)).any()  # no past: backward
    rates = {}
    for backend in ("mjx", "native"):
        out = tmp_path / f"{backend}.json"
        argv = ["--policy", str(path), "--episodes", "4", "--seconds", "2", "--no-plots"]
        argv += ["--json", str(out), "--backend", backend]
        assert eval_main(argv + (["--solver", "mjx"] if backend == "native" else [])) == 0
        result = json.loads(out.read_text())
        assert result["env"]["obs_history"] == 2
        rates[backend] = result["success_rate"]
    assert rates == {"mjx": 1.0, "native": 1.0}, rates
    # The file's widths must agree with its past: a kernel for another history is refused.
    header = dict(exported.header, obs_history=3)
    bad = tmp_path / "bad.npz"
    export.write(export.Exported(header, exported.arrays), bad)
    with pytest.raises(export.ExportError, match="obs_range must be 19 numbers"):
        export.read(bad)
