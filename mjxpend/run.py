"""The training driver behind ``train.py``: restore or init, the chunk loop, the summary."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh
from tqdm import tqdm

from mjxpend import checkpoint, cores, distributed, metrics
from mjxpend.checkpoint import prepare_dir
from mjxpend.config import ConfigError, TrainConfig, config_diff, validate
from mjxpend.evaluate import (
    FINAL_EVAL_EPISODES,
    GreedyEval,
    eval_key,
    greedy_lengths,
    greedy_lengths_sharded,
    greedy_summary,
    horizon_steps,
    success_rate,
)
from mjxpend.policy import read_policy
from mjxpend.trainer import Hyper, TrainState, hyper_from_config, make_train, policy_table

# Selection evaluations draw their own starts: the final evaluation stays independent.
SELECT_SEED_OFFSET = 20_011
# XLA:CPU's elemental emitters for the run's greedy scoring (selection, final test): in
# a 20 x 60 s rollout they compiled ~2 s faster and ran ~10 % faster than the default
# fusion emitters (docs/learning.md, "The 90 s target met"). Training keeps the
# default code generation: under these options a sharded chunk rounds apart from one
# device's (docs/physics.md, "XLA flags"), and scoring learns nothing.
SCORING_CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


class StoppedBySignalError(BaseException):
    """A signal stopped the run at a point where nothing (more) is saved.

    A ``BaseException``, like ``KeyboardInterrupt``: raised from a signal handler it can
    surface inside library code, whose ``except Exception`` must not swallow it.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class NothingToTrainError(Exception):
    """``--resume`` of a run with its budget spent, or solved; says what would continue it."""


class StopFlag:
    """SIGINT/SIGTERM handling for the whole run, never a traceback.

    While ``defer`` is set (the chunk loop) the first signal only sets ``signal``: the
    loop finishes its chunk (selection included), saves and stops. Any other signal
    (the first outside the loop, a second inside it) raises ``StoppedBySignalError``: nothing
    more is saved, and the newest complete checkpoint stays as it was. Inside
    ``critical()`` (a checkpoint being written) that is deferred until the write ends,
    so a signal never leaves a save half done.

    Python runs a handler wherever the main thread is, a garbage-collector callback
    included (jax registers one); an exception raised there is "ignored" with a printed
    traceback and the run would go on. So the unraisable hook drops this one silently
    and ``check()``, called where the loop can stop, raises it again.
    """

    def __init__(self) -> None:
        self.signal: int | None = None
        self.defer = False
        self._critical = 0
        self._pending: int | None = None
        self._raised: int | None = None
        self._old: dict[int, Any] = {}
        self._old_hook: Callable[[Any], Any] = sys.unraisablehook

    def __enter__(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        self._old_hook = sys.unraisablehook
        sys.unraisablehook = self._unraisable
        return self

    def _unraisable(self, unraisable: Any) -> None:
        if not isinstance(unraisable.exc_value, StoppedBySignalError):
            self._old_hook(unraisable)

    def check(self) -> None:
        """Raise a stop again whose first raise library code swallowed (see the class)."""
        if self._raised is not None:
            raise StoppedBySignalError(self._raised)

    def _handle(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        first = self.signal is None
        if first:
            self.signal = signum
        if first and self.defer:
            print(
                f"\n{name}: finishing this chunk, then saving (again: stop without saving it)",
                file=sys.stderr,
                flush=True,
            )
            return
        if self._critical:
            self._pending = signum
            message = f"\n{name}: waiting for the checkpoint being written"
            print(message, file=sys.stderr, flush=True)
            return
        self._raised = signum
        raise StoppedBySignalError(signum)

    @contextlib.contextmanager
    def critical(self) -> Iterator[None]:
        """Hold back a stopping signal until the block (a save) has finished."""
        self._critical += 1
        try:
            yield
        finally:
            self._critical -= 1
        if not self._critical and self._pending is not None:
            raise StoppedBySignalError(self._pending)

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        sys.unraisablehook = self._old_hook


def _chunk_record(ts: TrainState, log: Any, chunk: int, sps: float, wall: float) -> dict[str, Any]:
    done = np.asarray(log.done)  # (T, B)
    returns = np.asarray(log.returns)[done]  # completion order: time-major, env order
    return {
        "chunk": chunk,
        "iteration": int(ts.iteration),
        "env_steps": int(ts.env_steps),
        "episodes": int(ts.episodes),
        "returns": [int(r) for r in returns],
        "mean_return_window": float(np.mean(np.asarray(ts.recent))),
        "epsilon": float(np.asarray(log.epsilon)[-1]),
        "alpha": float(np.asarray(log.alpha)[-1]),
        "sps": sps,
        "wall_s": wall,
        "physics_faults": int(ts.physics_faults),
        "solved": bool(ts.solved),
        "solved_at_episode": int(ts.solved_at_episode),
    }


def make_greedy_eval(
    config: TrainConfig,
    params: Any,
    episodes: int,
    steps: int | None = None,
    mesh: Mesh | None = None,
) -> GreedyEval:
    """Jitted ``(q, key) -> episode lengths (E,)`` of the greedy table; compiles once.

    The horizon is ``steps``, by default the paper's episode (``criterion_steps``). With
    a ``mesh`` whose size divides ``episodes`` the episodes are split over its devices.
    On the CPU it compiles with ``SCORING_CPU_OPTIONS``.
    """
    horizon = config.criterion_steps if steps is None else steps
    options = SCORING_CPU_OPTIONS if jax.default_backend() == "cpu" else None
    if mesh is not None and episodes % mesh.devices.size == 0:
        fn = greedy_lengths_sharded(config, params, episodes, horizon, mesh)
    else:
        fn = greedy_lengths(config, params, episodes, horizon)
    return jax.jit(fn, compiler_options=options)


class CompiledAside:
    """A greedy evaluation compiled on a worker thread; a call waits for the compile.

    The run starts it before it compiles the training chunk: XLA compiles one program
    mostly on one core, so on two cores the two compiles overlap (docs/learning.md,
    "The scoring program compiles beside the chunk"). A compile error is raised by the
    first call; a ``fn`` that is not jitted (no ``lower``) is called as it is.
    """

    def __init__(self, fn: GreedyEval, config: TrainConfig) -> None:
        table = jax.ShapeDtypeStruct((config.table_rows, 2), jnp.float32)  # (K * S, 2)
        self._compiled: Callable[[Any, jax.Array], jax.Array] = fn
        self._error: BaseException | None = None
        lower = getattr(fn, "lower", None)

        def compile_() -> None:
            try:
                self._compiled = lower(table, jax.random.key(0)).compile()
            except Exception as err:  # re-raised on the calling thread
                self._error = err

        self._thread: threading.Thread | None = None
        if lower is not None:
            # Not a daemon: a run stopped meanwhile exits once the compile returns (XLA
            # cannot be interrupted), never with a thread inside XLA at shutdown.
            self._thread = threading.Thread(target=compile_, name="compile-eval")
            self._thread.start()

    def __call__(self, q: Any, key: jax.Array) -> jax.Array:
        """Episode lengths (E,) of the greedy table ``q`` (K * S, 2) from ``key``'s starts."""
        if self._thread is not None:
            self._thread.join()
        if self._error is not None:
            raise self._error
        return self._compiled(np.asarray(q, np.float32), key)


def balance_steps(config: TrainConfig, control_dt: float) -> int:
    """Steps of the final balance test (``--balance-seconds``); 0 skips it."""
    return horizon_steps(config.balance_seconds, control_dt) if config.balance_seconds else 0


def final_horizon(config: TrainConfig, control_dt: float) -> int:
    """Steps of the final test's episodes: the longer of the paper's and the balance test's."""
    return max(config.criterion_steps, balance_steps(config, control_dt))


def selection_steps(config: TrainConfig, control_dt: float) -> int:
    """Steps of a selection episode: ``--select-seconds`` (at least one), or the paper's."""
    if config.select_seconds:
        return horizon_steps(config.select_seconds, control_dt)
    return config.criterion_steps


def selection_due(config: TrainConfig, chunk: int, env_steps: int, last: bool) -> bool:
    """Whether selection scores the table after ``chunk`` (the run's last: always).

    Otherwise every ``--select-every`` chunks, from ``--select-start-steps`` env steps on.
    """
    if not config.select_every:
        return False
    periodic = (chunk + 1) % config.select_every == 0
    return last or (periodic and env_steps >= config.select_start_steps)


def greedy_success(config: TrainConfig, max_steps: int, q: jax.Array, evaluate: GreedyEval) -> dict:
    """Greedy policy on fresh episodes (never those of selection): success and length."""
    return greedy_summary(np.asarray(evaluate(q, eval_key(config.seed))), max_steps)


def final_batch(config: TrainConfig, control_dt: float, episodes: int) -> int:
    """Episodes per call of the final test: selection's own program where its shape fits.

    Selection (20 episodes of a minute by default) and the final test (100 of a minute)
    share one compiled program, called ``episodes // batch`` times: a compile of the
    greedy rollout costs more than the calls it would save.
    """
    fits = (
        config.select_every
        and selection_steps(config, control_dt) == final_horizon(config, control_dt)
        and episodes % config.select_episodes == 0
    )
    return config.select_episodes if fits else episodes


def final_evaluation(
    config: TrainConfig, params: Any, table: jax.Array, evaluate: GreedyEval, calls: int
) -> dict[str, Any]:
    """The policy table on fresh training starts (never selection's): ``calls`` batches.

    ``evaluate`` is one rollout of ``final_horizon`` steps (``make_greedy_eval``); it
    serves the paper's episode and the balance test: a greedy episode has no randomness
    after its start, so surviving the first 500 steps of a longer one is surviving a
    500-step episode. Batch ``i`` starts from ``fold_in(eval_key(seed), i)``.
    """
    control_dt = float(params.control_dt)
    balance = balance_steps(config, control_dt)
    key = eval_key(config.seed)
    length = np.concatenate(
        [np.asarray(evaluate(table, jax.random.fold_in(key, i))) for i in range(calls)]
    )  # (calls * E,) steps survived
    out = greedy_summary(np.minimum(length, config.criterion_steps), config.criterion_steps)
    if balance:
        out.update(
            balance_seconds=config.balance_seconds,
            balance_success_rate=float(success_rate(length, balance)),
            balance_median_s=float(np.median(np.minimum(length, balance)) * control_dt),
        )
    return out


def select_best(
    ts: TrainState,
    evaluate: GreedyEval,
    seed: int,
    chunk: int,
    max_steps: int,
    table: jax.Array | None = None,
) -> tuple[TrainState, float]:
    """Score ``table`` (default: the last one) on fresh starts; keep it if it ties or wins.

    Ties go to the newer table (more training behind the same score). The starts depend
    on (seed, chunk) only, so a run resumed after Ctrl-C scores the same tables on the
    same starts as an uninterrupted one.
    """
    key = jax.random.fold_in(jax.random.key(seed + SELECT_SEED_OFFSET), chunk)
    # On the host: a table sharded over devices (cores.py) evaluates on one like any other.
    # A host copy, never a view: best_q must not share a buffer the chunk donates.
    table = np.array(ts.q if table is None else table)  # (K * S, 2)
    score = float(success_rate(np.asarray(evaluate(table, key)), max_steps))
    # Compared as stored (float32): 0.97 in float64 is below float32(0.97), a lost tie.
    if np.float32(score) >= np.asarray(ts.best_score, np.float32):
        ts = ts.replace(
            best_q=jax.device_put(table, ts.best_q.sharding),
            best_score=jax.device_put(np.float32(score), ts.best_score.sharding),
            best_env_step=jax.device_put(np.int32(int(ts.env_steps)), ts.best_env_step.sharding),
        )
    return ts, score


@dataclasses.dataclass
class Progress:
    """What the chunk loop measured, for the summary."""

    start_chunk: int
    train_s: float = 0.0
    select_s: float = 0.0
    solved_wall: float | None = None
    last_score: float | None = None  # the newest scored table's (at the end: the last one)
    interrupted: int | None = None  # the signal that stopped the run


@dataclasses.dataclass(frozen=True)
class Programs:
    """The run's training functions, on one device or sharded over a mesh (``cores``)."""

    params: Any
    hyper: Hyper  # the config's hyperparameters, laid out where the chunk expects them
    init: Callable[[], TrainState]  # the fresh state of the config's seed
    chunk: Callable[[TrainState, Hyper], tuple[TrainState, Any]]  # jitted, donates its state
    template: Callable[[], TrainState]  # shapes of a state (global when sharded), for restore
    place_state: Callable[[TrainState], TrainState]  # a restored (host) state onto the devices
    mesh: Mesh | None  # the devices it is sharded over; None: one device

    @property
    def shards(self) -> int:
        """Devices the run is split over."""
        return 1 if self.mesh is None else self.mesh.devices.size


def make_programs(config: TrainConfig, mesh: Mesh | None) -> Programs:
    """Init and chunk for ``config``: plain jit on one device, ``shard_map`` over ``mesh``."""
    key = jax.random.key(config.seed)
    if mesh is None:
        trainer = make_train(config)
        return Programs(
            params=trainer.params,
            hyper=hyper_from_config(config),
            init=lambda: jax.jit(trainer.init)(key),
            chunk=jax.jit(trainer.chunk, donate_argnums=0),
            template=lambda: jax.eval_shape(trainer.init, key),
            place_state=lambda ts: ts,
            mesh=None,
        )
    sharded = distributed.make_sharded(config, mesh)
    hyper = hyper_from_config(config)

    def init() -> TrainState:
        return sharded.init(distributed.replicated(mesh, np.int32(config.seed)))

    return Programs(
        params=jax.tree.map(jax.numpy.asarray, sharded.params),  # host constants -> device 0
        hyper=distributed.place(mesh, hyper, jax.tree.map(lambda _: distributed.P(), hyper)),
        init=init,
        chunk=sharded.chunk,
        template=lambda: sharded.template,
        # A restored state takes a fresh one's layout: the one the chunk is compiled for.
        place_state=lambda ts: distributed.laid_out_like(init(), ts),
        mesh=mesh,
    )


def restore_or_init(
    config: TrainConfig, out: Path, programs: Programs
) -> tuple[TrainState, ocp.CheckpointManager]:
    """The state to train from (the newest good checkpoint, or fresh) and its manager.

    Refuses a directory that holds checkpoints without ``--resume`` and a resume whose
    config differs from the checkpoint's; resuming drops metrics past the checkpoint.
    A checkpoint holds global arrays, so a run resumes on any number of devices.
    """
    metrics_path = out / "metrics.jsonl"
    mngr = checkpoint.manager(out, keep=config.keep_checkpoints)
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
        mngr = checkpoint.manager(out, keep=config.keep_checkpoints)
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


def train_chunks(
    config: TrainConfig,
    ts: TrainState,
    chunk_fn: Callable[[TrainState, Any], tuple[TrainState, Any]],
    hyper: Any,
    select_eval: GreedyEval | None,
    select_steps: int,
    mngr: ocp.CheckpointManager,
    out: Path,
    t_start: float,
    progress: bool,
    stop: StopFlag,
) -> tuple[TrainState, Progress]:
    """Run the remaining chunks: select, log and checkpoint; stop on solved or a signal.

    ``select_eval`` scores a table on ``select_steps``-step episodes (``--select-every``;
    None without it).
    """
    start_chunk = int(ts.iteration) // config.chunk_iters
    prog = Progress(start_chunk=start_chunk)
    total = config.num_chunks * config.chunk_iters * config.num_envs
    bar = tqdm(
        total=total,
        initial=int(ts.env_steps),
        unit="step",
        unit_scale=True,
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    # The state came from this step's checkpoint (or, at 0, from init): nothing to save yet.
    last_saved = int(ts.iteration)
    stop.check()  # a signal while compiling: stop before the first chunk, nothing saved
    stop.defer = True
    try:
        for chunk in range(start_chunk, config.num_chunks):
            if config.stop_when_solved and bool(ts.solved):
                break
            t0 = time.perf_counter()
            ts, log = chunk_fn(ts, hyper)
            jax.block_until_ready(ts.q)
            stop.check()  # a second signal mid-chunk: stop without saving this chunk
            dt = time.perf_counter() - t0
            prog.train_s += dt
            sps = config.chunk_iters * config.num_envs / dt
            if ts.solved and prog.solved_wall is None:
                prog.solved_wall = time.perf_counter() - t_start
            record = _chunk_record(ts, log, chunk, sps, time.perf_counter() - t_start)
            # The table a run ends with (budget spent or solved) is always a candidate.
            last = chunk == config.num_chunks - 1 or (config.stop_when_solved and bool(ts.solved))
            if selection_due(config, chunk, int(ts.env_steps), last):
                assert select_eval is not None  # built whenever --select-every is on
                t_select = time.perf_counter()
                ts, prog.last_score = select_best(
                    ts,
                    select_eval,
                    config.seed,
                    chunk,
                    select_steps,
                    table=read_table(config, ts, policy_table(config, ts)),
                )
                prog.select_s += time.perf_counter() - t_select
                record["selection_score"] = prog.last_score
            metrics.append(out / "metrics.jsonl", record)
            bar.update(config.chunk_iters * config.num_envs)
            bar.set_postfix(
                ep=record["episodes"],
                mean50=f"{record['mean_return_window']:.0f}",
                eps=f"{record['epsilon']:.3f}",
                alpha=f"{record['alpha']:.3f}",
                sps=f"{sps:,.0f}",
                solved=f"@{record['solved_at_episode']}" if record["solved"] else "no",
                **({"best": f"{float(ts.best_score):.2f}"} if config.select_every else {}),
            )
            if (chunk + 1) % config.ckpt_every == 0:
                with stop.critical():
                    checkpoint.save(mngr, int(ts.iteration), ts, config)
                last_saved = int(ts.iteration)
            if stop.signal is not None:
                prog.interrupted = stop.signal
                break
        bar.close()
        if last_saved != int(ts.iteration):
            with stop.critical():
                checkpoint.save(mngr, int(ts.iteration), ts, config)
    finally:
        stop.defer = False
        bar.close()
    return ts, prog


def summarize_run(
    config: TrainConfig, ts: TrainState, prog: Progress, timings: dict[str, float]
) -> dict[str, Any]:
    """The summary of a finished (or interrupted) run, before its final evaluation."""
    steps_here = int(ts.env_steps) - prog.start_chunk * config.chunk_iters * config.num_envs
    summary: dict[str, Any] = {
        "robot": config.robot,
        "seed": config.seed,
        "num_envs": config.num_envs,
        "solved": bool(ts.solved),
        "solved_at_episode": int(ts.solved_at_episode) if bool(ts.solved) else None,
        "solved_at_env_step": int(ts.solved_at_step) if bool(ts.solved) else None,
        "solved_wall_s": prog.solved_wall,
        "episodes": int(ts.episodes),
        "env_steps": int(ts.env_steps),
        "physics_faults": int(ts.physics_faults),
        **timings,
        "train_s": prog.train_s,
        "select_s": prog.select_s,
        "sps": steps_here / max(prog.train_s, 1e-9),
        "interrupted": signal.Signals(prog.interrupted).name if prog.interrupted else None,
        "checkpoint_step": int(ts.iteration),
    }
    if config.select_every:
        summary["selection_score"] = float(ts.best_score)
        summary["selected_env_step"] = int(ts.best_env_step)
        summary["selection_score_last_table"] = prog.last_score
    return summary


def check_not_done(config: TrainConfig, out: Path) -> None:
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


def run(config: TrainConfig, progress: bool = True, final_eval: int = FINAL_EVAL_EPISODES) -> dict:
    """Train per ``config`` in ``config.ckpt_dir``; return the summary (also written).

    Raises ``NothingToTrainError`` for a resumed run with nothing left,
    ``StoppedBySignalError`` for a signal before the first chunk or a second one
    mid-chunk (nothing more saved),
    ``checkpoint.LockError`` while another process trains in the directory and
    ``checkpoint.WriteError`` when a file of the run cannot be written.
    """
    validate(config)
    out = prepare_dir(config.ckpt_dir)
    with StopFlag() as stop, checkpoint.dir_lock(out):
        check_not_done(config, out)
        return _run_locked(config, out, stop, progress, final_eval)


def _run_locked(
    config: TrainConfig, out: Path, stop: StopFlag, progress: bool, final_eval: int
) -> dict:
    t_start = time.perf_counter()
    programs = make_programs(config, cores.training_mesh(config))
    hyper = programs.hyper
    ts, mngr = restore_or_init(config, out, programs)
    checkpoint.write_json_atomic(out / "config.json", dataclasses.asdict(config))

    params = programs.params
    control_dt = float(params.control_dt)

    @functools.cache
    def greedy_eval(episodes: int, steps: int) -> CompiledAside:
        # One program per shape: selection's serves the final test too (final_batch).
        fn = make_greedy_eval(config, params, episodes, steps, programs.mesh)
        return CompiledAside(fn, config)

    select_steps = selection_steps(config, control_dt)
    final_shape = (final_batch(config, control_dt, final_eval), final_horizon(config, control_dt))
    where = f" over {programs.shards} CPU devices" if programs.shards > 1 else ""
    scoring = bool(config.select_every) or final_eval > 0
    aside = ", and the greedy evaluation beside it" if scoring else ""
    print(f"compiling the training chunk{where}{aside}", file=sys.stderr, flush=True)
    t_compile = time.perf_counter()
    # Tracing holds the GIL and XLA's compile does not: the chunk is traced before the
    # scoring program starts tracing on its thread, so the two tracings never take turns.
    lowered = programs.chunk.lower(ts, hyper)
    # The first scoring program the run plays compiles beside the chunk, not after it.
    select_eval = greedy_eval(config.select_episodes, select_steps) if config.select_every else None
    if select_eval is None and final_eval:
        greedy_eval(*final_shape)
    chunk_fn = lowered.compile()
    compile_s = time.perf_counter() - t_compile
    ts, prog = train_chunks(
        config, ts, chunk_fn, hyper, select_eval, select_steps, mngr, out, t_start, progress, stop
    )
    timings = {
        "wall_s": time.perf_counter() - t_start,
        "setup_s": t_compile - t_start,
        "compile_s": compile_s,
    }
    summary = summarize_run(config, ts, prog, timings)
    summary["devices"] = programs.shards
    if final_eval and prog.interrupted is None:
        try:
            final = greedy_eval(*final_shape)
            summary.update(_final_scores(config, params, ts, final, final_eval // final_shape[0]))
        except StoppedBySignalError as err:  # the checkpoint is saved: skip only the evaluation
            summary["interrupted"] = signal.Signals(err.signum).name
            print(f"\n{err}: final evaluation skipped", file=sys.stderr, flush=True)
        summary["wall_s"] = time.perf_counter() - t_start
    checkpoint.write_json_atomic(out / "summary.json", summary)
    return summary


def read_table(config: TrainConfig, ts: TrainState, q: jax.Array) -> np.ndarray:
    """(K * S, 2) ``q`` gathered to the host as the policy reads it (``--fill-visits``)."""
    visits = np.asarray(ts.visits) if config.fill_visits else None  # (K * S, 2)
    return read_policy(config, np.asarray(q), visits)


def _final_scores(
    config: TrainConfig, params: Any, ts: TrainState, evaluate: GreedyEval, calls: int
) -> dict:
    """The run's policy table (with selection: the selected one) on the final episodes.

    The last table is not played again: its selection score (``selection_score_last_table``)
    is in the summary, and ``eval.py DIR --table last`` plays it on any episodes.
    """
    t_eval = time.perf_counter()
    if config.select_every:  # the selected table was read (``read_table``) when scored
        table = np.asarray(ts.best_q)
    else:
        table = read_table(config, ts, policy_table(config, ts))
    out = final_evaluation(config, params, table, evaluate, calls)
    out["final_eval_s"] = time.perf_counter() - t_eval
    return out
