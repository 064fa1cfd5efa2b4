"""Restore or start a run: the newest good checkpoint, the resume checks, fresh metrics."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import orbax.checkpoint as ocp

from mjxpend import checkpoint, metrics
from mjxpend.config import ConfigError
from mjxpend.ppoconfig import RunConfig, algo_of
from mjxpend.programs import Programs
from mjxpend.stored import config_diff


class NothingToTrainError(Exception):
    """``--resume`` of a run with its budget spent, or solved; says what would continue it."""


def restore_or_init(
    config: RunConfig, out: Path, programs: Programs
) -> tuple[Any, ocp.CheckpointManager]:
    """The state to train from (the newest good checkpoint, or fresh) and its manager.

    Refuses a directory that holds checkpoints without ``--resume`` and a resume whose
    config differs from the checkpoint's; resuming drops metrics past the checkpoint.
    A checkpoint holds global arrays, so a run resumes on any number of devices.
    """
    metrics_path = out / "metrics.jsonl"
    mngr = checkpoint.manager(out)
    have_ckpt = bool(mngr.all_steps())
    if have_ckpt and not config.resume:
        raise ConfigError(
            f"{config.ckpt_dir} already holds checkpoints; pass --resume to continue "
            "or choose another --ckpt-dir"
        )
    if not (config.resume and have_ckpt):
        if config.resume:
            print(f"no checkpoint in {config.ckpt_dir}; starting fresh", file=sys.stderr)
        ts = programs.init()
        metrics_path.write_text("")
        return ts, mngr
    saved, flat, step, warnings = checkpoint.load(out, fallback=True)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    if warnings:  # damaged newer steps would block saving over their step numbers
        for moved in checkpoint.quarantine_newer(out, step):
            print(f"warning: moved damaged checkpoint to {moved}", file=sys.stderr)
        mngr = checkpoint.manager(out)
    check_kind(saved, config)
    diff = config_diff(saved, config)
    if diff:
        raise ConfigError(
            "--resume config does not match the checkpoint in "
            f"{config.ckpt_dir}: {', '.join(diff)} differ"
        )
    ts = programs.place_state(checkpoint.unflatten_state(flat, programs.template()))
    metrics.truncate_after(metrics_path, int(ts.iteration))
    print(f"resumed from step {step} ({int(ts.env_steps):,} env steps)", file=sys.stderr)
    return ts, mngr


def check_kind(saved: RunConfig, config: RunConfig) -> None:
    """``ConfigError`` when ``--resume`` names the other learner than the checkpoint's."""
    if algo_of(saved) == algo_of(config):
        return
    raise ConfigError(
        f"--resume with --algo {algo_of(config)}: the checkpoint in {config.ckpt_dir} was "
        f"written by --algo {algo_of(saved)}; resume it with --algo {algo_of(saved)}, or "
        "choose another --ckpt-dir"
    )


def check_not_done(config: RunConfig, out: Path) -> None:
    """``NothingToTrainError`` if ``--resume`` has no chunk left (read, before compiling).

    The newest good checkpoint already covers ``--total-steps``, or it is solved and the
    run stops when solved; training would start and end at once. A config that differs
    from the checkpoint's is left to ``restore_or_init``, which names the fields.
    """
    if not config.resume or not checkpoint.has_checkpoints(out):
        return
    try:
        saved, flat, step, _ = checkpoint.load(out, fallback=True)
    except checkpoint.CheckpointError:
        return  # restore_or_init reports it
    check_kind(saved, config)  # before anything compiles
    if config_diff(saved, config):
        return
    env_steps = int(flat["env_steps"])
    if step >= config.num_chunks * config.chunk_iters:
        raise NothingToTrainError(
            f"{config.ckpt_dir} already holds {env_steps:,} env steps, the whole "
            f"--total-steps {config.total_steps:,}: nothing to train; pass a larger "
            "--total-steps to continue"
        )
    if config.stop_when_solved and bool(flat["solved"]):
        raise NothingToTrainError(
            f"{config.ckpt_dir} was solved at episode {int(flat['solved_at_episode']):,} "
            f"({env_steps:,} env steps) and the run stops when solved: nothing to train; "
            "pass --no-stop-when-solved to continue"
        )
