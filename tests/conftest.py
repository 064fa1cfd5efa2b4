"""Shared fixtures: compiled functions are built once per session (MJX jit is slow).

Every MJX test uses one tiny shape (``SMALL`` environments of model1, the
``helpers.tiny_config`` trainer), so each function compiles once per run; the
persistent compilation cache serves the identical programs that ``run()`` and the
subprocesses compile again (``tiny_trainer``'s chunk is ``run()``'s own program).

Before JAX starts, this file points that cache at a fresh directory of this test run
(``JAX_COMPILATION_CACHE_DIR``, inherited by subprocesses, removed at the end): every
run starts from an empty cache. It also asks XLA for its cheap backend settings
(``TEST_XLA_FLAGS``): MJX programs compile in about a third of the time, and the
suite runs them only briefly. A ``JAX_COMPILATION_CACHE_DIR`` or one of those flags already
in the environment is kept.
"""

from __future__ import annotations

import os
import tempfile

# Before anything imports jax: jax reads both variables when it starts.
TEST_XLA_FLAGS = (
    "--xla_backend_optimization_level=0",
    "--xla_llvm_disable_expensive_passes=true",
    # XLA:CPU's older elemental emitters: the tiny chunk compiled in 5.1 s instead of
    # 10.9 s with the two flags above. Not a default of train.py: they round differently,
    # and a default run learned a different table with them (docs/physics.md); the test
    # of bit-identity across device counts runs without (helpers.train_codegen_env).
    "--xla_cpu_use_fusion_emitters=false",
)
_flags = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join(
    [_flags, *(f for f in TEST_XLA_FLAGS if f.split("=")[0] not in _flags)]
).strip()
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = tempfile.mkdtemp(prefix="mjxpend-test-jax-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE

import json  # noqa: E402
import shutil  # noqa: E402
from pathlib import Path  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402
from helpers import SMALL, selects_slow, tiny_config  # noqa: E402

import mjxpend  # noqa: F401, E402  (XLA flags before JAX starts)
from mjxpend import env as envlib  # noqa: E402
from mjxpend.cores import usable_cores  # noqa: E402
from mjxpend.env import EnvConfig  # noqa: E402


@pytest.fixture(scope="session")
def params1() -> envlib.EnvParams:
    """Env params of model 1 with the default task settings."""
    return envlib.make_params(EnvConfig(robot="model1"))


@pytest.fixture(scope="session")
def step_jit():
    """Jitted single-env step (with auto-reset), shared by every test."""
    return jax.jit(envlib.step)


@pytest.fixture(scope="session")
def reset_jit():
    """Jitted single-env reset."""
    return jax.jit(envlib.reset)


@pytest.fixture(scope="session")
def batch_step_jit():
    """Jitted step of a batch (``SMALL`` environments)."""
    return jax.jit(jax.vmap(envlib.step, in_axes=(0, 0, None)))


@pytest.fixture(scope="session")
def tiny_trainer(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """The ``tiny_config`` trainer with its jitted init and chunk, compiled once."""
    from mjxpend.trainer import hyper_from_config, make_train

    config = tiny_config(tmp_path_factory.mktemp("tiny_trainer"))
    assert config.num_envs == SMALL
    trainer = make_train(config)
    # run()'s own program (it donates the state): one compile serves both.
    donated = jax.jit(trainer.chunk, donate_argnums=0)

    def chunk(ts, hyper):
        """One chunk from a copy of ``ts``: the caller's state stays valid."""
        return donated(jax.tree.map(jnp.copy, ts), hyper)

    return SimpleNamespace(
        config=config,
        trainer=trainer,
        init=jax.jit(trainer.init),
        chunk=chunk,
        hyper=hyper_from_config(config),
    )


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """One finished ``run()`` of ``tiny_config`` (4 chunks, checkpoints at 50 and 100).

    Read-only: a test that changes a run copies it first (``copy_run``).
    """
    from mjxpend.run import run

    out = tmp_path_factory.mktemp("tiny_run") / "run"
    summary = run(tiny_config(out), progress=False, final_eval=0)
    assert summary == json.loads((out / "summary.json").read_text())
    return SimpleNamespace(dir=out, summary=summary)


@pytest.fixture
def copy_run(tiny_run: SimpleNamespace, tmp_path: Path):
    """``copy_run(dest)`` copies the shared tiny run to ``dest`` and returns ``dest``."""

    def copy(dest: Path | None = None) -> Path:
        dest = tmp_path / "run" if dest is None else dest
        shutil.copytree(tiny_run.dir, dest)
        return dest

    return copy


# Workers ``-n auto`` may start (addopts): each compiles the shared programs again, so
# more workers than cores only duplicate work; 2 on 2 cores halved the fast suite.
MAX_TEST_WORKERS = 4


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto``: one worker per core (at most ``MAX_TEST_WORKERS``) for the fast suite.

    A run that selects slow tests stays in one process (0 workers): those tests start
    several processes each, time them and send them signals, and sharing the cores with
    a second test would make their timeouts flaky.
    """
    if selects_slow(config.getoption("markexpr", "") or ""):
        return 0
    return min(usable_cores(), MAX_TEST_WORKERS)


def pytest_unconfigure(config: pytest.Config) -> None:
    """Remove this run's compilation cache (only one this file made)."""
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)
