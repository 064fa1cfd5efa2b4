"""Small shared helpers for the tests (tiny configs, subprocess runner)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
from _pytest.mark.expression import Expression  # how pytest evaluates -m

from mjxpend import evaluate
from mjxpend.config import TrainConfig
from mjxpend.env import EnvConfig

ROOT = Path(__file__).resolve().parent.parent
# Environments in every batched MJX test: one shape, so each function compiles once a run.
SMALL = 8
# pytest-timeout limit of a test that runs MJX in-process (fixture setup included: the
# first user of a shared fixture pays its compile, 10-90 s on a loaded 2-core machine).
MJX_TIMEOUT_S = 420
# Every evaluation of the fast suite (eval.py in-process and in subprocesses): 4 episodes
# of 1 s, so all of them share one compiled rollout (the LQR and Q-table policies too).
EVAL_SHAPE = ["--episodes", "4", "--seconds", "1"]
# The tests' elemental-emitter flag (conftest.TEST_XLA_FLAGS): not train.py's code
# generation, and under it a sharded chunk's physics rounds apart from one device's.
EMITTER_FLAG = "--xla_cpu_use_fusion_emitters"


def selects_slow(markexpr: str) -> bool:
    """Whether a ``-m`` expression lets a test marked ``slow`` (and no other mark) through."""
    if not markexpr.strip():
        return True
    return Expression.compile(markexpr).evaluate(lambda mark: mark == "slow")


def train_codegen_env() -> dict[str, str]:
    """``os.environ`` without ``EMITTER_FLAG``: a subprocess compiles as train.py does."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    kept = [f for f in flags if f.split("=")[0] != EMITTER_FLAG]
    return {**os.environ, "XLA_FLAGS": " ".join(kept)}


def tiny_config(ckpt_dir: Path, **kw) -> TrainConfig:
    """A config small enough for 2 cores; every test that trains shares its shapes."""
    base = dict(
        env=EnvConfig(robot="model1"),
        num_envs=SMALL,
        chunk_iters=25,
        total_steps=8 * 25 * 4,
        ckpt_every=2,
        eps_decay_steps=2_000,
        alpha_decay_steps=4_000,
        select_every=0,  # selection compiles an evaluation; the tests that need it opt in
        # ... and then score every chunk on the paper's 500 steps, not 60 s from 2M on.
        select_episodes=100,
        select_seconds=0.0,
        select_start_steps=0,
        balance_seconds=0.5,  # the final balance test: 100 steps, not a minute
        ckpt_dir=str(ckpt_dir),
    )
    base.update(kw)
    return TrainConfig(**base)


def tiny_flags(ckpt_dir: Path, total_steps: int = 800) -> list[str]:
    """The command-line spelling of ``tiny_config``."""
    return [
        "--robot", "model1", "--num-envs", str(SMALL), "--chunk-iters", "25", "--ckpt-every", "2",
        "--eps-decay-steps", "2000", "--alpha-decay-steps", "4000", "--select-every", "0",
        "--select-episodes", "100", "--select-seconds", "0", "--select-start-steps", "0",
        "--balance-seconds", "0.5", "--total-steps", str(total_steps),
        "--ckpt-dir", str(ckpt_dir),
    ]  # fmt: skip


def run_script(args: list[str], timeout: float = 240, **kw) -> subprocess.CompletedProcess:
    """Run a repo script in a subprocess with a hard timeout (MJX has been seen to hang)."""
    return subprocess.run(
        [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout, **kw
    )


class Watched:
    """A subprocess whose stderr is read line by line in a thread, to wait on a line."""

    def __init__(self, args: list[str], **kw) -> None:
        import threading

        self.proc = subprocess.Popen(
            [sys.executable, "-u", *args], cwd=ROOT, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True, **kw,
        )  # fmt: skip
        self.lines: list[str] = []
        self.out = ""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:  # tqdm's \r updates arrive inside lines: fine
            self.lines.append(line)

    def wait_for(self, text: str, timeout: float) -> bool:
        """True once a stderr line contains ``text`` (False on timeout or exit)."""
        import time

        end = time.time() + timeout
        while time.time() < end:
            if any(text in line for line in self.lines):
                return True
            if self.proc.poll() is not None and not self._reader.is_alive():
                return False
            time.sleep(0.05)
        return False

    def finish(self, timeout: float) -> tuple[int, str]:
        """(exit code, all of stderr) once it exits; killed after ``timeout``."""
        try:
            self.proc.wait(timeout=timeout)  # stderr belongs to the reader thread
        finally:
            self.proc.kill()
        assert self.proc.stdout is not None
        self.out = self.proc.stdout.read()
        self._reader.join(10)
        return self.proc.returncode, "".join(self.lines)


def fake_rollout(act: jax.Array, steps: int) -> evaluate.Rollout:
    """The rollout of an episode without MJX: it lasts ``steps`` if ``act`` is 1, else half."""
    zero = jnp.zeros(())
    return evaluate.Rollout(
        length=jnp.where(act == 1, steps, steps // 2).astype(jnp.int32),
        terminated=act != 1,
        max_abs_angle=zero,
        mean_abs_angle=zero,
        max_abs_x=zero,
        physics_fault=jnp.array(False),
        trajectory=None,
        steps=steps,
    )
