"""Packaging: MJCF as package data, console scripts, and an import without side effects."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import mujoco
import numpy as np
import pytest
from helpers import run_script, selects_slow

from mjxpend import _xla, choices, evalcli, robot, traincli

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
# Printed by the child after `import mjxpend`: what the import left in the environment.
REPORT = (
    "import json, os, mjxpend, jax, mujoco; "
    "keys = ('JAX_PLATFORMS', 'XLA_FLAGS', 'MUJOCO_GL', 'PYOPENGL_PLATFORM'); "
    "print(json.dumps({**{k: os.environ.get(k) for k in keys}, "
    "'jax_platforms': jax.config.jax_platforms, "
    "'gl_backend': mujoco.GLContext.__module__}))"
)
USER_FLAGS = "--xla_cpu_use_xnnpack=true --xla_cpu_enable_fast_math=false"


def environ_after_import(env: dict[str, str | None], cwd: Path) -> dict[str, str | None]:
    """``os.environ`` (a few keys) after ``import mjxpend`` in a child with ``env``."""
    child = dict(os.environ)
    for k, v in env.items():
        if v is None:
            child.pop(k, None)
        else:
            child[k] = v
    # The child imports this checkout's mjxpend, whatever the current directory.
    child["PYTHONPATH"] = os.pathsep.join([str(ROOT), child.get("PYTHONPATH", "")]).strip(
        os.pathsep
    )
    proc = subprocess.run(
        ["timeout", "120", sys.executable, "-c", REPORT],
        capture_output=True,
        text=True,
        env=child,
        cwd=cwd,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_import_leaves_the_platform_to_jax(tmp_path: Path) -> None:
    """Without JAX_PLATFORMS, import mjxpend sets none: JAX picks the GPU where there is one."""
    unset = {"JAX_PLATFORMS": None, "XLA_FLAGS": None, "MUJOCO_GL": None, "DISPLAY": None}
    got = environ_after_import({**unset, "PYOPENGL_PLATFORM": None}, tmp_path)
    assert got["JAX_PLATFORMS"] is None
    assert not got["jax_platforms"]
    # Only the XLA:CPU flags are added, and all of them.
    assert got["XLA_FLAGS"] == " ".join(_xla.HANG_FLAGS)
    # Nor a GL backend: only the evaluation entry point defaults it (mjxpend/_gl.py).
    assert got["MUJOCO_GL"] is None


def test_import_keeps_the_users_settings(tmp_path: Path) -> None:
    """A user's JAX_PLATFORMS, XLA_FLAGS and MUJOCO_GL survive the import unchanged."""
    env = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": USER_FLAGS, "MUJOCO_GL": "glfw", "DISPLAY": None}
    got = environ_after_import(env, tmp_path)
    assert got["JAX_PLATFORMS"] == "cpu" and got["jax_platforms"] == "cpu"
    assert got["MUJOCO_GL"] == "glfw" and got["gl_backend"] == "mujoco.glfw"
    flags = got["XLA_FLAGS"].split()
    # The user's flags come first and win: xnnpack stays on, as the user asked.
    assert flags[:2] == USER_FLAGS.split()
    assert "--xla_cpu_use_xnnpack=false" not in flags
    assert flags[2:] == [f for f in _xla.HANG_FLAGS if not f.startswith("--xla_cpu_use_xnnpack")]


def test_no_xla_flags_opt_out(tmp_path: Path) -> None:
    """MJXPEND_NO_XLA_FLAGS=1 leaves XLA_FLAGS exactly as the user set it."""
    env = {"MJXPEND_NO_XLA_FLAGS": "1", "XLA_FLAGS": USER_FLAGS, "JAX_PLATFORMS": None}
    got = environ_after_import(env, tmp_path)
    assert got["XLA_FLAGS"] == USER_FLAGS
    assert got["JAX_PLATFORMS"] is None


def test_mjcf_is_package_data() -> None:
    """Every robot's MJCF lives inside the package and is declared as package data."""
    assets = Path(str(robot.ASSETS))
    assert assets == ROOT / "mjxpend" / "assets"
    assert "mjxpend.assets" in PYPROJECT["tool"]["setuptools"]["packages"]
    globs = PYPROJECT["tool"]["setuptools"]["package-data"]["mjxpend.assets"]
    shipped = {p.name for g in globs for p in assets.glob(g)}
    assert shipped == {p.name for p in assets.iterdir() if p.suffix == ".xml"}
    assert {f"{r}.xml" for r in choices.ROBOTS} | {"common.xml"} <= shipped
    # The top-level assets/ users look for is the same directory, not a copy.
    assert (ROOT / "assets").resolve() == assets.resolve()


@pytest.mark.parametrize("name", choices.ROBOTS)
def test_load_model_matches_the_file(name: str) -> None:
    """Compiling from package data (include resolved) gives the model of the file on disk."""
    got = robot.load_model(name)
    want = mujoco.MjModel.from_xml_path(str(robot.model_path(name)))
    assert (got.nq, got.nv, got.nu, got.nbody, got.ngeom) == (
        want.nq,
        want.nv,
        want.nu,
        want.nbody,
        want.ngeom,
    )
    for field in ("body_mass", "body_pos", "geom_size", "geom_friction", "actuator_gainprm"):
        np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)
    # From common.xml: the include was resolved, not silently skipped.
    assert got.opt.timestep == want.opt.timestep == 0.005
    assert got.opt.iterations == 1


def test_console_scripts(capsys: pytest.CaptureFixture[str]) -> None:
    """pyproject declares both console scripts; mjxpend-eval's target runs (--help)."""
    scripts = PYPROJECT["project"]["scripts"]
    assert scripts == {
        "mjxpend-train": "mjxpend.traincli:main",
        "mjxpend-eval": "mjxpend.evalcli:main",
    }
    for module, flag in ((evalcli, "--controller"), (traincli, "--preset")):
        name = "mjxpend-eval" if module is evalcli else "mjxpend-train"
        assert scripts[name] == f"{module.__name__}:{module.main.__name__}"
        with pytest.raises(SystemExit) as exc:
            module.main(["--help"])
        assert exc.value.code == 0
        assert flag in capsys.readouterr().out


@pytest.mark.parametrize(
    "script, argv",
    [
        ("train.py", ["--help"]),
        ("train.py", ["--robot", "model9"]),  # a usage error: exit 2, one line
        ("train.py", ["--bins", "8,6,16"]),  # one caught by config.validate
        ("train.py", ["--algo", "ppo", "--help"]),
        ("train.py", ["--algo", "ppo", "--gae-lambda", "2"]),  # ppoconfig.validate_ppo
        ("eval.py", ["--help"]),
        ("eval.py", ["--episodes", "0"]),
    ],
)
def test_flags_are_checked_before_jax_or_mujoco_loads(script: str, argv: list[str]) -> None:
    """``--help`` and usage errors answer without importing JAX, MuJoCo or orbax."""
    code = (
        "import runpy, sys\n"
        f"sys.argv = [{script!r}, *{argv!r}]\n"
        "try:\n"
        f"    runpy.run_path({script!r}, run_name='__main__')\n"
        "except SystemExit as exc:\n"
        "    heavy = sorted({'jax', 'mujoco', 'orbax'} & {m.split('.')[0] for m in sys.modules})\n"
        "    print('exit', exc.code, 'loaded', heavy)\n"
    )
    proc = run_script(["-c", code], timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    code_expected = 0 if "--help" in argv else 2
    assert proc.stdout.strip().splitlines()[-1] == f"exit {code_expected} loaded []", proc.stdout
    if code_expected:
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.parametrize(
    "markexpr, slow",
    [("not slow", False), ("slow", True), ("slow or not slow", True), ("", True),
     ("not slow and not video", False)],
)  # fmt: skip
def test_only_a_run_without_slow_tests_gets_several_workers(markexpr: str, slow: bool) -> None:
    """conftest's -n auto hook: a -m that lets slow tests through stays in one process."""
    assert selects_slow(markexpr) is slow
