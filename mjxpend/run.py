"""The training driver behind ``train.py``: restore or init, the chunk loop, the summary.

The loop is ``loop.run_chunks``; this module gives it the run's callbacks, in order:
signals (a second one stops without saving the chunk), timing, selection
(``selection.py``), the metrics line, the progress bar and checkpoints. The scoring
programs of selection and the final test compile beside the chunk (``scoring.py``).
"""

from __future__ import annotations

import dataclasses
import functools
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import orbax.checkpoint as ocp

from mjxpend import checkpoint, cores, metrics
from mjxpend.checkpoint import prepare_dir
from mjxpend.evaluate import FINAL_EVAL_EPISODES, Scorer
from mjxpend.learners import Learner, learner_of
from mjxpend.loop import Chunk, ProgressBar, run_chunks
from mjxpend.policy import run_policy
from mjxpend.ppoconfig import RunConfig, validate_any
from mjxpend.programs import make_programs
from mjxpend.resume import check_not_done, restore_or_init
from mjxpend.scoring import (
    CompiledAside,
    final_batch,
    final_evaluation,
    final_horizon,
    make_scorer,
    selection_steps,
)
from mjxpend.selection import select_best, selection_due
from mjxpend.signals import StopFlag, StoppedBySignalError
from mjxpend.stored import config_to_dict


def chunk_record(
    ts: Any, log: Any, chunk: int, sps: float, wall: float, figures: dict[str, float]
) -> dict[str, Any]:
    """The metrics line of one chunk (``metrics.jsonl``); ``figures``: the learner's own."""
    done = np.asarray(log.done)  # (T, B)
    returns = np.asarray(log.returns)[done]  # completion order: time-major, env order
    return {
        "chunk": chunk,
        "iteration": int(ts.iteration),
        "env_steps": int(ts.env_steps),
        "episodes": int(ts.episodes),
        "returns": [int(r) for r in returns],
        "mean_return_window": float(np.mean(np.asarray(ts.recent))),
        **figures,  # the table's epsilon and alpha, a network's update figures
        "sps": sps,
        "wall_s": wall,
        "physics_faults": int(ts.physics_faults),
        "solved": bool(ts.solved),
        "solved_at_episode": int(ts.solved_at_episode),
    }


def postfix(chunk: Chunk, learner: Learner) -> dict[str, Any]:
    """The progress bar's figures of a chunk, from its metrics line."""
    record = chunk.record
    out = {
        "ep": record["episodes"],
        "mean50": f"{record['mean_return_window']:.0f}",
        **{name: format(record[key], spec) for name, key, spec in learner.bar},
        "sps": f"{record['sps']:,.0f}",
        "solved": f"@{record['solved_at_episode']}" if record["solved"] else "no",
    }
    if "best" in record:
        out["best"] = f"{record['best']:.2f}"
    return out


@dataclasses.dataclass
class Driver:
    """train.py's callbacks of the chunk loop, and what they measured for the summary."""

    config: RunConfig
    out: Path
    mngr: ocp.CheckpointManager
    stop: StopFlag
    score: Scorer | None  # selection's program (None without --select-every)
    select_steps: int
    t_start: float
    start_chunk: int
    last_saved: int  # the iteration of the newest checkpoint (at 0: none is needed)
    train_s: float = 0.0
    select_s: float = 0.0
    solved_wall: float | None = None
    last_score: float | None = None  # the newest scored table's (at the end: the last one)
    interrupted: int | None = None  # the signal that stopped the run

    def signals(self, chunk: Chunk) -> None:
        """A second signal mid-chunk: stop without saving this chunk."""
        self.stop.check()

    def timing(self, chunk: Chunk) -> None:
        """The chunk's speed and the metrics line (before selection, which adds to it)."""
        config, ts = self.config, chunk.state
        self.train_s += chunk.seconds
        sps = config.chunk_iters * config.num_envs / chunk.seconds
        if bool(ts.solved) and self.solved_wall is None:
            self.solved_wall = time.perf_counter() - self.t_start
        wall = time.perf_counter() - self.t_start
        figures = learner_of(config).record(chunk.log)
        chunk.record.update(chunk_record(ts, chunk.log, chunk.index, sps, wall, figures))

    def select(self, chunk: Chunk) -> None:
        """Score the run's candidate table when selection is due (``--select-every``)."""
        if not selection_due(self.config, chunk.index, int(chunk.state.env_steps), chunk.final):
            return
        assert self.score is not None  # built whenever --select-every is on
        t0 = time.perf_counter()
        chunk.state, self.last_score = select_best(
            self.config, chunk.state, self.score, chunk.index, self.select_steps
        )
        self.select_s += time.perf_counter() - t0
        chunk.record["selection_score"] = self.last_score

    def metrics(self, chunk: Chunk) -> None:
        """Append the chunk's metrics line."""
        metrics.append(self.out / "metrics.jsonl", chunk.record)
        if self.config.select_every:
            chunk.record["best"] = float(chunk.state.best_score)  # for the bar, not the file

    def save(self, chunk: Chunk) -> None:
        """A checkpoint every ``--ckpt-every`` chunks; then stop if a signal came."""
        if (chunk.index + 1) % self.config.ckpt_every == 0:
            self.write(chunk.state)
        if self.stop.signal is not None:
            self.interrupted = self.stop.signal
            chunk.stop = True

    def write(self, ts: Any) -> None:
        """Save ``ts`` unless it is saved already; a signal waits for the save."""
        if self.last_saved == int(ts.iteration):
            return
        with self.stop.critical():
            checkpoint.save(self.mngr, int(ts.iteration), ts, self.config)
        self.last_saved = int(ts.iteration)


def train_chunks(driver: Driver, ts: Any, chunk_fn: Any, hyper: Any, progress: bool) -> Any:
    """Run the remaining chunks through the loop; the last state is saved."""
    config = driver.config
    bar = ProgressBar(
        total=config.num_chunks * config.chunk_iters * config.num_envs,
        initial=int(ts.env_steps),
        step=config.chunk_iters * config.num_envs,
        postfix=functools.partial(postfix, learner=learner_of(config)),
        enabled=progress,
    )
    callbacks = (driver.signals, driver.timing, driver.select, driver.metrics, bar, driver.save)
    driver.stop.check()  # a signal while compiling: stop before the first chunk, nothing saved
    driver.stop.defer = True
    try:
        ts = run_chunks(
            chunk_fn,
            ts,
            hyper,
            range(driver.start_chunk, config.num_chunks),
            callbacks,
            is_final=lambda s: config.stop_when_solved and bool(s.solved),
        )
        bar.close()
        driver.write(ts)
    finally:
        driver.stop.defer = False
        bar.close()
    return ts


def summarize_run(config: RunConfig, ts: Any, driver: Driver) -> dict[str, Any]:
    """The summary of a finished (or interrupted) run, before its final evaluation."""
    steps_here = int(ts.env_steps) - driver.start_chunk * config.chunk_iters * config.num_envs
    summary: dict[str, Any] = {
        "robot": config.robot,
        "seed": config.seed,
        "num_envs": config.num_envs,
        "solved": bool(ts.solved),
        "solved_at_episode": int(ts.solved_at_episode) if bool(ts.solved) else None,
        "solved_at_env_step": int(ts.solved_at_step) if bool(ts.solved) else None,
        "solved_wall_s": driver.solved_wall,
        "episodes": int(ts.episodes),
        "env_steps": int(ts.env_steps),
        "physics_faults": int(ts.physics_faults),
        "train_s": driver.train_s,
        "select_s": driver.select_s,
        "sps": steps_here / max(driver.train_s, 1e-9),
        "interrupted": signal.Signals(driver.interrupted).name if driver.interrupted else None,
        "checkpoint_step": int(ts.iteration),
    }
    if config.select_every:
        summary["selection_score"] = float(ts.best_score)
        summary["selected_env_step"] = int(ts.best_env_step)
        summary["selection_score_last_table"] = driver.last_score
    return summary


def run(config: RunConfig, progress: bool = True, final_eval: int = FINAL_EVAL_EPISODES) -> dict:
    """Train per ``config`` in ``config.ckpt_dir``; return the summary (also written).

    Raises ``resume.NothingToTrainError`` for a resumed run with nothing left,
    ``StoppedBySignalError`` for a signal before the first chunk or a second one
    mid-chunk (nothing more saved), ``checkpoint.LockError`` while another process
    trains in the directory and ``checkpoint.WriteError`` when a file of the run cannot
    be written.
    """
    validate_any(config)
    out = prepare_dir(config.ckpt_dir)
    with StopFlag() as stop, checkpoint.dir_lock(out):
        check_not_done(config, out)
        return _run_locked(config, out, stop, progress, final_eval)


def _run_locked(
    config: RunConfig, out: Path, stop: StopFlag, progress: bool, final_eval: int
) -> dict:
    t_start = time.perf_counter()
    programs = make_programs(config, cores.training_mesh(config))
    ts, mngr = restore_or_init(config, out, programs)
    checkpoint.write_json_atomic(out / "config.json", config_to_dict(config))
    control_dt = float(programs.params.control_dt)

    @functools.cache
    def scorer(episodes: int, steps: int) -> CompiledAside:
        # One program per shape: selection's serves the final test too (final_batch).
        fn = make_scorer(config, programs.params, episodes, steps, programs.mesh)
        return CompiledAside(fn, config)

    select_steps = selection_steps(config, control_dt)
    final_shape = (final_batch(config, control_dt, final_eval), final_horizon(config, control_dt))
    where = f" over {programs.shards} CPU devices" if programs.shards > 1 else ""
    aside = ", and the greedy evaluation beside it" if config.select_every or final_eval else ""
    print(f"compiling the training chunk{where}{aside}", file=sys.stderr, flush=True)
    t_compile = time.perf_counter()
    # Tracing holds the GIL and XLA's compile does not: the chunk is traced before the
    # scoring program starts tracing on its thread, so the two tracings never take turns.
    lowered = programs.chunk.lower(ts, programs.hyper)
    # The first scoring program the run plays compiles beside the chunk, not after it.
    select_score = scorer(config.select_episodes, select_steps) if config.select_every else None
    if select_score is None and final_eval:
        scorer(*final_shape)
    chunk_fn = lowered.compile()
    compile_s = time.perf_counter() - t_compile
    driver = Driver(
        config, out, mngr, stop, select_score, select_steps, t_start,
        start_chunk=int(ts.iteration) // config.chunk_iters, last_saved=int(ts.iteration),
    )  # fmt: skip
    ts = train_chunks(driver, ts, chunk_fn, programs.hyper, progress)
    summary = summarize_run(config, ts, driver)
    summary.update(wall_s=time.perf_counter() - t_start, setup_s=t_compile - t_start)
    summary.update(compile_s=compile_s, devices=programs.shards)
    if final_eval and driver.interrupted is None:
        try:
            score = scorer(*final_shape)
            summary.update(
                _final_scores(config, control_dt, ts, score, final_eval // final_shape[0])
            )
        except StoppedBySignalError as err:  # the checkpoint is saved: skip only the evaluation
            summary["interrupted"] = signal.Signals(err.signum).name
            print(f"\n{err}: final evaluation skipped", file=sys.stderr, flush=True)
        summary["wall_s"] = time.perf_counter() - t_start
    checkpoint.write_json_atomic(out / "summary.json", summary)
    return summary


def _final_scores(config: RunConfig, control_dt: float, ts: Any, score: Scorer, calls: int) -> dict:
    """The run's policy (with selection: the selected table) on the final episodes.

    The last table is not played again: its selection score (``selection_score_last_table``)
    is in the summary, and ``eval.py DIR --table last`` plays it on any episodes.
    """
    t_eval = time.perf_counter()
    policy = run_policy(config, ts, "selected")
    out = final_evaluation(config, control_dt, policy, score, calls)
    out["final_eval_s"] = time.perf_counter() - t_eval
    return out
