"""Orbax checkpoints of the full ``TrainState`` plus the config as validated JSON.

Arrays go through orbax (no pickle); the config is JSON checked field by field against
its learner's class (``TrainConfig``, or ``PPOConfig`` for a network run) on load. Orbax
writes each step to a temporary directory and renames it when complete, so a crash
mid-save leaves the previous checkpoints intact.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from mjxpend import network
from mjxpend.cli import one_line
from mjxpend.config import ConfigError
from mjxpend.ppoconfig import PPOConfig, RunConfig, is_network
from mjxpend.stored import config_from_dict, config_to_dict

SUBDIR = "checkpoints"
LOCK_NAME = ".lock"
KEEP_CHECKPOINTS = 3  # the newest steps kept on disk; older ones are deleted by orbax
log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """A checkpoint directory that cannot be used, with the reason."""


class LockError(ConfigError):
    """Another live process trains in this directory (its pid is in the message)."""


class WriteError(OSError):
    """A file of the run could not be written; the message names it and why."""


def _name(path: tuple) -> str:
    return re.sub(r"[^0-9A-Za-z_]+", "_", jax.tree_util.keystr(path)).strip("_")


def flatten_state(tree: Any) -> dict[str, np.ndarray]:
    """Named non-empty arrays of a pytree; PRNG keys become their raw key data."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        if leaf.size == 0:  # orbax cannot store empty arrays; the template recreates them
            continue
        out[_name(path)] = np.asarray(leaf)
    return out


def unflatten_state(flat: dict[str, Any], template: Any) -> Any:
    """Rebuild a pytree shaped like ``template`` from ``flatten_state`` output."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for path, like in paths:
        name = _name(path)
        if like.size == 0:
            leaves.append(jax.numpy.zeros(like.shape, like.dtype))
            continue
        if name not in flat:
            raise CheckpointError(f"checkpoint lacks array {name!r}")
        value = np.asarray(flat[name])
        if jax.dtypes.issubdtype(like.dtype, jax.dtypes.prng_key):
            leaves.append(jax.random.wrap_key_data(jax.numpy.asarray(value)))
            continue
        if value.shape != like.shape or value.dtype != like.dtype:
            raise CheckpointError(
                f"checkpoint array {name!r} is {value.dtype}{list(value.shape)}, "
                f"expected {like.dtype}{list(like.shape)}"
            )
        leaves.append(jax.numpy.asarray(value))
    return jax.tree_util.tree_unflatten(treedef, [x for x in leaves])


def manager(ckpt_dir: str | Path, keep: int = KEEP_CHECKPOINTS) -> ocp.CheckpointManager:
    """Synchronous orbax manager for ``ckpt_dir/checkpoints``."""
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, create=True, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(Path(ckpt_dir).resolve() / SUBDIR, options=options)


def save(mngr: ocp.CheckpointManager, step: int, state: Any, config: RunConfig) -> None:
    """Save ``state`` and ``config`` as checkpoint ``step`` and wait until it is final.

    Any failure (disk full, read-only, quota) becomes ``WriteError`` naming the step's
    directory; orbax wrote into a temporary directory, so older checkpoints are intact.
    """
    args = ocp.args.Composite(
        state=ocp.args.StandardSave(flatten_state(state)),
        config=ocp.args.JsonSave(config_to_dict(config)),
    )
    path = Path(mngr.directory) / str(step)
    try:
        mngr.save(step, args=args, force=True)
        mngr.wait_until_finished()
    except Exception as err:  # orbax wraps OS errors in several types
        reason = err.strerror if isinstance(err, OSError) and err.strerror else err
        code = err.errno if isinstance(err, OSError) and err.errno else errno.EIO
        raise WriteError(code, f"cannot write checkpoint {path}: {one_line(reason)}") from None


def _restore_one(mngr: ocp.CheckpointManager, step: int) -> tuple[RunConfig, dict]:
    try:
        cfg = mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        config_json = cfg["config"]
    except Exception as err:  # orbax raises many types for damaged files
        raise CheckpointError(f"checkpoint step {step} is corrupt or truncated ({err})") from None
    if not isinstance(config_json, dict):
        raise CheckpointError(f"checkpoint step {step} has no config")
    try:
        config = config_from_dict(config_json)
    except ConfigError as err:
        raise CheckpointError(
            f"checkpoint step {step} was written by an incompatible config: {err}"
        ) from None
    try:
        restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
        flat = {k: np.asarray(v) for k, v in restored["state"].items()}
    except Exception as err:
        quiet_orphaned_reads()
        raise CheckpointError(f"checkpoint step {step} is corrupt or truncated ({err})") from None
    return config, flat


class _OrphanedReads(logging.Filter):
    """Drops asyncio's report of a read task whose failure nobody awaited."""

    def filter(self, record: logging.LogRecord) -> bool:
        """False for 'Task exception was never retrieved'; every other record passes."""
        return not record.getMessage().startswith("Task exception was never retrieved")


def quiet_orphaned_reads() -> None:
    """After a failed restore, drop asyncio's reports of the reads it left behind.

    orbax stops at the first array that fails to read; the other arrays' read tasks fail
    too, and when they are collected (at exit, at random) asyncio logs each one with its
    traceback, after the one-line error was printed. Installed only once a restore has
    failed, so no other task's report is hidden in a healthy run.
    """
    log = logging.getLogger("asyncio")
    if not any(isinstance(f, _OrphanedReads) for f in log.filters):
        log.addFilter(_OrphanedReads())


def quiet_closed_loop_errors() -> None:
    """Drop the 'Event loop is closed' noise a failed orbax restore leaves behind.

    When one array of a damaged checkpoint fails to read, orbax closes its asyncio
    loop while tensorstore still completes the other reads; each completion then
    raises inside a callback, after the real error was reported, and Python prints
    a traceback per array. Everything else still reaches the previous hook.
    """
    previous = sys.unraisablehook
    if getattr(previous, "quiets_closed_loop", False):
        return

    def hook(unraisable: Any) -> None:
        err = unraisable.exc_value
        if isinstance(err, RuntimeError) and str(err) == "Event loop is closed":
            return
        previous(unraisable)

    hook.quiets_closed_loop = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def describe_dir(ckpt_dir: str | Path) -> Path:
    """Check that ``ckpt_dir`` exists and holds checkpoints; return its checkpoints path."""
    path = Path(ckpt_dir)
    if not path.exists():
        raise CheckpointError(f"no such directory: {path}")
    if not path.is_dir():
        raise CheckpointError(f"not a directory: {path}")
    sub = path / SUBDIR
    if not sub.is_dir() or not any(p.name.isdigit() for p in sub.iterdir()):
        raise CheckpointError(f"no checkpoint in {path}")
    return sub


def has_checkpoints(ckpt_dir: str | Path) -> bool:
    """Whether ``ckpt_dir`` holds a complete checkpoint step (orbax's temporaries are not)."""
    sub = Path(ckpt_dir) / SUBDIR
    return sub.is_dir() and any(p.name.isdigit() for p in sub.iterdir())


def _lock_fd(fd: int) -> bool:
    """Take an exclusive lock on ``fd`` without waiting; False if another process holds it.

    The kernel drops the lock when its process dies, so a dead run's lock is free.
    """
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


@contextlib.contextmanager
def dir_lock(ckpt_dir: str | Path) -> Iterator[Path]:
    """Hold ``ckpt_dir/.lock`` (with this pid) for the block; ``LockError`` if it is taken.

    The file stays after release (unlinking it would let two processes lock two files);
    a pid left in it by a process that died is reported and taken over.
    """
    path = Path(ckpt_dir) / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        previous = os.pread(fd, 64, 0).decode(errors="replace").strip()
        if not _lock_fd(fd):
            holder = f"pid {previous}" if previous else "another process"
            raise LockError(
                f"{ckpt_dir} is in use by {holder} (lock {path}); wait for it to finish "
                "or choose another --ckpt-dir"
            )
        if previous and previous != str(os.getpid()):
            print(
                f"warning: took over {path} from pid {previous}, which is no longer running",
                file=sys.stderr,
            )
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield path
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing releases the lock


def load(
    ckpt_dir: str | Path, step: int | None = None, fallback: bool = False
) -> tuple[RunConfig, dict[str, np.ndarray], int, list[str]]:
    """Restore (config, flat arrays, step, warnings) from the newest good checkpoint.

    With ``step`` that exact step is loaded. With ``fallback`` a damaged newest
    checkpoint is skipped in favour of the next older one, and a warning says so.
    """
    describe_dir(ckpt_dir)
    quiet_closed_loop_errors()
    mngr = manager(ckpt_dir)
    steps = sorted(mngr.all_steps(), reverse=True)
    if not steps:
        raise CheckpointError(f"no complete checkpoint in {ckpt_dir}")
    if step is not None:
        if step not in steps:
            raise CheckpointError(
                f"no checkpoint step {step} in {ckpt_dir}; available: {sorted(steps)}"
            )
        steps = [step]
    warnings: list[str] = []
    last_error: CheckpointError | None = None
    for s in steps:
        try:
            config, flat = _restore_one(mngr, s)
            return config, flat, s, warnings
        except CheckpointError as err:
            last_error = err
            if not fallback:
                raise
            warnings.append(f"{err}; falling back to an older checkpoint")
    assert last_error is not None
    raise CheckpointError(f"no loadable checkpoint in {ckpt_dir}: {last_error}")


def quarantine_newer(ckpt_dir: str | Path, step: int) -> list[Path]:
    """Move checkpoints newer than ``step`` (found damaged) aside into ``corrupt/``."""
    moved = []
    sub = Path(ckpt_dir) / SUBDIR
    for p in sorted(sub.iterdir()):
        if p.name.isdigit() and int(p.name) > step:
            dest = Path(ckpt_dir) / "corrupt" / p.name
            dest.parent.mkdir(exist_ok=True)
            p.replace(dest)
            moved.append(dest)
    return moved


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON via a temporary file and rename, so readers never see half a file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def prepare_dir(ckpt_dir: str) -> Path:
    """Create ``ckpt_dir`` and prove it is writable, before anything compiles."""
    path = Path(ckpt_dir)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--ckpt-dir {ckpt_dir} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"--ckpt-dir {ckpt_dir} is not writable ({err.strerror})") from None
    return path


def check_arrays(config: RunConfig, flat: dict[str, np.ndarray], step: int) -> None:
    """The Q-table and visit counts (a network's actors) must match the config that claims
    to have made them."""
    if is_network(config):
        check_network_arrays(config, flat, step)
        return
    expected = (config.table_rows, 2)
    # best_q and avg_q are absent from checkpoints written before selection or averaging.
    optional = tuple(n for n in ("best_q", "avg_q") if n in flat)
    for name in ("q", "visits", *optional):
        if name not in flat:
            raise CheckpointError(f"checkpoint step {step} lacks array {name!r}")
        if flat[name].shape != expected:
            raise CheckpointError(
                f"checkpoint step {step} was written by an incompatible config: {name!r} "
                f"has shape {list(flat[name].shape)}, config bins give {list(expected)}"
            )
    if not all(np.all(np.isfinite(flat[n])) for n in ("q", *optional)):
        raise CheckpointError(f"checkpoint step {step} holds non-finite Q values")


def check_network_arrays(config: PPOConfig, flat: dict[str, np.ndarray], step: int) -> None:
    """The actors a network run plays must have the shapes of its ``--hidden`` and be finite."""
    shapes = network.actor_shapes(config.hidden, config.actor_inputs)
    for field in ("actor", "best_actor"):
        for path, like in jax.tree_util.tree_flatten_with_path(shapes)[0]:
            name = f"{field}_{_name(path)}"  # as flatten_state names the state's leaf
            if name not in flat:
                raise CheckpointError(f"checkpoint step {step} lacks array {name!r}")
            if flat[name].shape != like.shape:
                raise CheckpointError(
                    f"checkpoint step {step} was written by an incompatible config: {name!r} "
                    f"has shape {list(flat[name].shape)}, config --hidden gives "
                    f"{list(like.shape)}"
                )
            if not np.all(np.isfinite(flat[name])):
                raise CheckpointError(f"checkpoint step {step} holds non-finite network weights")
