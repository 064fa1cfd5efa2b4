"""Shared fixtures: compiled functions are built once per session (MJX jit is slow)."""

from __future__ import annotations

import os

import jax
import pytest

import mjxpend  # noqa: F401  (XLA flags and compilation cache before JAX starts)
from mjxpend import env as envlib
from mjxpend.env import EnvConfig

SMALL = 8  # environments in batched tests: 2 cores


@pytest.fixture(scope="session")
def params1() -> envlib.EnvParams:
    """Env params of model 1 with the default task settings."""
    return envlib.make_params(EnvConfig(robot="model1"))


@pytest.fixture(scope="session")
def step_jit():
    """Jitted single-env step (with auto-reset), shared by every test."""
    return jax.jit(envlib.step)


@pytest.fixture(scope="session")
def physics_step_jit():
    """Jitted single-env step without auto-reset."""
    return jax.jit(envlib.physics_step)


@pytest.fixture(scope="session")
def reset_jit():
    """Jitted single-env reset."""
    return jax.jit(envlib.reset)


def pytest_configure(config: pytest.Config) -> None:
    """Keep subprocesses of the suite on the same compilation cache."""
    os.environ.setdefault("MJXPEND_TEST", "1")
