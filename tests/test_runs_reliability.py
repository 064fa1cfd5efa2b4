"""Reliability II: re-running, interrupting and sharing a run never ends in a traceback."""

from __future__ import annotations

import contextlib
import errno
import gc
import io
import json
import os
import re
import shutil
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np
import orbax.checkpoint as ocp
import pytest
from helpers import Watched, run_script, tiny_config, tiny_flags
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mjxpend import checkpoint, distributed, evalcli, evalrun, metrics, traincli
from mjxpend.checkpoint import LockError
from mjxpend.config import ConfigError, TrainConfig, validate
from mjxpend.resume import NothingToTrainError
from mjxpend.run import run
from mjxpend.signals import StopFlag, StoppedBySignalError

CHUNK = 8 * 25  # env steps per chunk of the tiny config


def _snapshot(out: Path) -> dict[str, tuple[int, bytes]]:
    """(mtime_ns, bytes) of every file under ``out``: proof that nothing was rewritten."""
    return {
        str(p.relative_to(out)): (p.stat().st_mtime_ns, p.read_bytes())
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.name != checkpoint.LOCK_NAME
    }


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    return lines[0]


def _fake_checkpoint(out: Path, step: int, **kw) -> TrainConfig:
    """A checkpoint of the tiny config's shapes at ``step``, written without training."""
    config = tiny_config(out, **kw)
    rows = (config.table_rows, 2)
    flat = {
        "q": np.full(rows, 1.5, np.float32),
        "visits": np.zeros(rows, np.int32),
        "iteration": np.asarray(step, np.int32),
        "env_steps": np.asarray(step * config.num_envs, np.int32),
        "solved": np.asarray(False),
        "solved_at_episode": np.asarray(0, np.int32),
    }
    checkpoint.save(checkpoint.manager(out), step, flat, config)
    return config


# Target 1: --resume of a finished run --------------------------------------------------


def test_resume_of_a_finished_run_says_so_and_writes_nothing(tmp_path, capsys) -> None:
    """Budget spent, or solved with stop-when-solved: one line, exit 0, files untouched.

    The checkpoint is written directly (no training): the check reads it before anything
    compiles. ``train.py`` then ``train.py --resume`` crashed with StepAlreadyExistsError.
    """
    out = tmp_path / "done"
    _fake_checkpoint(out, 100, total_steps=4 * CHUNK)
    checkpoint.write_json_atomic(out / "summary.json", {"env_steps": 4 * CHUNK})
    (out / "metrics.jsonl").write_text('{"iteration":100}\n')
    before = _snapshot(out)
    assert traincli.main([*tiny_flags(out, 4 * CHUNK), "--resume"]) == 0
    said = capsys.readouterr().out.strip()
    assert len(said.splitlines()) == 1 and "larger --total-steps" in said, said
    assert _snapshot(out) == before
    with pytest.raises(NothingToTrainError):
        run(tiny_config(out, total_steps=3 * CHUNK, resume=True), progress=False)

    # A solved run: the same checkpoint with the criterion met, then a larger budget.
    solved = tmp_path / "solved"
    shutil.copytree(out, solved)
    shutil.rmtree(solved / "checkpoints")
    config, flat, step, _ = checkpoint.load(out)
    flat = {**flat, "solved": np.asarray(True), "solved_at_episode": np.asarray(7, np.int32)}
    checkpoint.save(checkpoint.manager(solved), step, flat, config)
    before = _snapshot(solved)
    flags = [*tiny_flags(solved, 8 * CHUNK), "--resume", "--stop-when-solved"]
    assert traincli.main(flags) == 0
    said = capsys.readouterr().out.strip()
    assert len(said.splitlines()) == 1 and "--no-stop-when-solved" in said, said
    assert _snapshot(solved) == before


# Target 2: signals at every stage, as real signals to a train.py process -----------------


@pytest.mark.slow
def test_signal_while_compiling_exits_130_without_a_checkpoint(tmp_path) -> None:
    """SIGINT before the first chunk: exit 130, one line, no checkpoint; a rerun starts."""
    out = tmp_path / "c"
    # An empty compilation cache: the compile lasts seconds, so the signal lands in it.
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jaxcache")}
    child = Watched(["train.py", *tiny_flags(out, 40 * CHUNK)], env=env)
    assert child.wait_for("compiling the training chunk", 240), "".join(child.lines)
    child.proc.send_signal(signal.SIGINT)
    code, err = child.finish(240)
    assert code == 130, err[-3000:]
    assert "Traceback" not in err and "stopped; --resume continues" in err
    assert not checkpoint.has_checkpoints(out)
    assert not (out / "summary.json").exists()


def test_a_signal_inside_a_gc_callback_is_silent_and_stops_at_the_next_check(
    monkeypatch,
) -> None:
    """CI saw SIGINT land in jax's gc callback: an ignored traceback, then a run went on.

    The stop must not reach the unraisable hook, and ``check()`` must raise it again; any
    other exception swallowed in a callback still reaches the hook as before.
    """
    seen: list[BaseException] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(u.exc_value))

    def kill_in_callback(phase: str, info: dict) -> None:
        if phase == "start":
            os.kill(os.getpid(), signal.SIGINT)  # Python runs the handler here, in the callback

    def fail_in_callback(phase: str, info: dict) -> None:
        if phase == "start":
            raise ValueError("an unrelated failure")

    with StopFlag() as stop:
        stop.check()  # no signal yet: nothing to raise
        for callback in (kill_in_callback, fail_in_callback):
            gc.callbacks.append(callback)
            try:
                gc.collect()
            finally:
                gc.callbacks.remove(callback)
        assert stop.signal == signal.SIGINT
        with pytest.raises(StoppedBySignalError):
            stop.check()
    assert [type(e) for e in seen] == [ValueError], seen
    assert sys.unraisablehook is not stop._unraisable  # restored on exit


# train.py whose selections announce themselves and last seconds: a signal sent on the
# announcement lands inside one.
SLOW_SELECT = """
import sys, time
from mjxpend import run, traincli
real = run.select_best
def slow(*args, **kwargs):
    print("SELECTING", file=sys.stderr, flush=True)
    time.sleep(2)
    return real(*args, **kwargs)
run.select_best = slow
sys.exit(traincli.main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_signal_during_selection_saves_the_chunk_and_resume_is_exact(tmp_path) -> None:
    """SIGTERM while the first selection evaluates: that chunk is scored, saved; resume exact."""
    out = tmp_path / "sel"
    select = ["--select-every", "1", "--select-episodes", "4"]
    child = Watched(["-c", SLOW_SELECT, *tiny_flags(out, 40 * CHUNK), *select])
    assert child.wait_for("SELECTING", 300), "".join(child.lines)
    child.proc.send_signal(signal.SIGTERM)
    code, err = child.finish(240)
    assert code == 130 and "Traceback" not in err, err[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    stopped = summary["env_steps"]
    assert summary["interrupted"] == "SIGTERM" and 0 < stopped < 40 * CHUNK
    assert int(checkpoint.load(out)[1]["env_steps"]) == stopped
    assert all("selection_score" in r for r in metrics.read(out / "metrics.jsonl"))

    target = stopped + 2 * CHUNK
    kw = dict(total_steps=target, select_every=1, select_episodes=4)
    run(tiny_config(out, resume=True, **kw), progress=False, final_eval=0)
    run(tiny_config(tmp_path / "clean", **kw), progress=False, final_eval=0)
    mine, clean = checkpoint.load(out)[1], checkpoint.load(tmp_path / "clean")[1]
    for name in ("q", "best_q", "best_score", "env_steps"):
        np.testing.assert_array_equal(mine[name], clean[name])
    fields = ("env_steps", "selection_score", "returns")
    assert [[r[f] for f in fields] for r in metrics.read(out / "metrics.jsonl")] == [
        [r[f] for f in fields] for r in metrics.read(tmp_path / "clean" / "metrics.jsonl")
    ]


SLOW_SAVE = """
import sys, time
from mjxpend import checkpoint, traincli
real = checkpoint.save
def slow(mngr, step, state, config):
    print(f"SAVING {step}", file=sys.stderr, flush=True)
    time.sleep(4)
    real(mngr, step, state, config)
checkpoint.save = slow
sys.exit(traincli.main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_two_signals_during_a_save_wait_for_it(tmp_path) -> None:
    """SIGINT then SIGTERM while a checkpoint is written: the save completes, exit 130."""
    out = tmp_path / "s"
    child = Watched(["-c", SLOW_SAVE, *tiny_flags(out, 40 * CHUNK)])
    assert child.wait_for("SAVING", 300), "".join(child.lines)
    child.proc.send_signal(signal.SIGINT)
    time.sleep(0.5)
    child.proc.send_signal(signal.SIGTERM)
    code, err = child.finish(240)
    assert code == 130 and "Traceback" not in err, err[-3000:]
    assert "waiting for the checkpoint being written" in err
    step = int(re.search(r"SAVING (\d+)", err).group(1))  # tqdm's \r shares the line
    _, flat, loaded, warnings = checkpoint.load(out)
    assert loaded == step and warnings == [] and int(flat["iteration"]) == step
    assert not [p for p in (out / "checkpoints").iterdir() if not p.name.isdigit()]
    # Resuming continues from the saved step (the exactness of resume: the test above).
    summary = run(tiny_config(out, total_steps=6 * CHUNK, resume=True), progress=False,
                  final_eval=0)  # fmt: skip
    assert summary["env_steps"] == 6 * CHUNK


# Target 3: one trainer per directory; eval reads beside it -------------------------------

HOLD_LOCK = """
import sys, time
from mjxpend import checkpoint
with checkpoint.dir_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(120)
"""


def test_second_trainer_is_refused_naming_the_first(tmp_path, capsys) -> None:
    """A live holder of D/.lock makes train.py refuse at once; a dead one's is taken over."""
    out = tmp_path / "d"
    out.mkdir()
    holder = Watched(["-c", HOLD_LOCK, str(out)])
    try:
        assert holder.proc.stdout is not None and holder.proc.stdout.readline() == "locked\n"
        t0 = time.perf_counter()
        with pytest.raises(SystemExit) as exc:
            traincli.main(tiny_flags(out))
        assert exc.value.code == 2 and time.perf_counter() - t0 < 10
        line = _one_error_line(capsys.readouterr().err)
        assert f"in use by pid {holder.proc.pid}" in line and ".lock" in line
        with pytest.raises(LockError), checkpoint.dir_lock(out):
            pass
    finally:
        holder.proc.kill()
        holder.proc.wait(30)
    # The holder died holding it: its pid stays in the file, the kernel lock does not.
    assert (out / ".lock").read_text().strip() == str(holder.proc.pid)
    with checkpoint.dir_lock(out) as lock:
        assert lock.read_text().strip() == str(os.getpid())
    assert f"took over {out / '.lock'} from pid {holder.proc.pid}" in capsys.readouterr().err


def test_eval_reads_the_newest_complete_checkpoint_while_training_writes(tmp_path) -> None:
    """Orbax's temporary step directory is ignored, kept, and the lock is no bar to eval."""
    out = tmp_path / "w"
    _fake_checkpoint(out, 100)
    partial = out / "checkpoints" / "150.orbax-checkpoint-tmp-1234567"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "half").write_bytes(b"\x00" * 100)
    parser = evalcli.build_parser()
    ns = parser.parse_args([str(out), "--no-plots", "--out-dir", str(tmp_path / "e")])
    with checkpoint.dir_lock(out):  # as a running train.py holds it
        target = evalrun.resolve(ns)
    assert target.step == 100 and target.policy is not None
    assert float(target.policy.params[0, 0]) == 1.5
    assert (partial / "state" / "half").exists()  # eval cleans up nothing of the writer's


# Target 4: a write that fails mid-run -----------------------------------------------------


def test_metrics_append_is_all_or_nothing(tmp_path, monkeypatch) -> None:
    """A short write then ENOSPC: the file is cut back, the error names it."""
    path = tmp_path / "metrics.jsonl"
    metrics.append(path, {"iteration": 1})
    before = path.read_bytes()
    real = os.write
    calls = []

    def full_disk(fd: int, data: bytes) -> int:
        calls.append(len(data))
        if len(calls) == 1:
            return real(fd, data[: len(data) // 2])  # the disk took half of it
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(metrics.os, "write", full_disk)
    with pytest.raises(OSError) as exc:
        metrics.append(path, {"iteration": 2, "returns": list(range(50))})
    monkeypatch.undo()
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(path)
    assert len(calls) == 2 and path.read_bytes() == before
    assert [r["iteration"] for r in metrics.read(path)] == [1]


@pytest.mark.slow
@pytest.mark.parametrize("what", ["checkpoint", "metrics"])
def test_write_failure_mid_run_is_one_line_exit_74(tmp_path, capsys, monkeypatch, what) -> None:
    """Fault injection (tests run as root: chmod stops nothing): ENOSPC on the 2nd write.

    The run exits 74 with one line naming the path; the checkpoint before it loads; every
    metrics line parses; ``--resume`` then continues.
    """
    out = tmp_path / what
    if what == "checkpoint":
        real_save = ocp.CheckpointManager.save
        saves = []

        def full_disk(self, step, *a, **kw):
            saves.append(step)
            if len(saves) < 2:
                return real_save(self, step, *a, **kw)
            partial = Path(self.directory) / f"{step}.orbax-checkpoint-tmp-99"
            partial.mkdir()
            (partial / "junk").write_bytes(b"\x00" * 10)  # what a write cut short leaves
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(ocp.CheckpointManager, "save", full_disk)
        named = "checkpoints/100"
    else:
        real_write = os.write
        appends = []

        def full_disk(fd: int, data: bytes) -> int:
            if os.readlink(f"/proc/self/fd/{fd}").endswith("metrics.jsonl"):
                appends.append(fd)
                if len(appends) >= 3:
                    real_write(fd, data[:7])
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real_write(fd, data)

        monkeypatch.setattr(metrics.os, "write", full_disk)
        named = "metrics.jsonl"
    with pytest.raises(SystemExit) as exc:
        traincli.main(tiny_flags(out, 8 * CHUNK))
    monkeypatch.undo()
    assert exc.value.code == traincli.EXIT_IOERR == 74
    err = capsys.readouterr().err  # the progress bar shares stderr (no terminal here)
    errors = [line for line in err.splitlines() if "error:" in line]
    assert "Traceback" not in err and len(errors) == 1, err[-3000:]
    assert err.rstrip().endswith(errors[0])
    assert named in errors[0] and "No space left on device" in errors[0], errors[0]
    _, flat, step, warnings = checkpoint.load(out)
    assert step == 50 and warnings == [] and int(flat["iteration"]) == 50
    raw = (out / "metrics.jsonl").read_bytes()
    assert raw.endswith(b"\n") and all(json.loads(x) for x in raw.splitlines())
    summary = run(tiny_config(out, total_steps=4 * CHUNK, resume=True), progress=False,
                  final_eval=0)  # fmt: skip
    assert summary["env_steps"] == 4 * CHUNK


# Targets 5 and 6: bad input, searched ---------------------------------------------------

VALUES = st.one_of(
    st.integers(-(10**12), 10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(
        [
            "",
            "nan",
            "inf",
            "-inf",
            "-0",
            "1e400",
            "0",
            "1",
            "-1",
            "a,b",
            "1,2,3,4",
            "6,0,10,10",
            "0.1,0.1,0.1,0.1",
            "paper",
            "none",
            "0x10",
            "model1",
            "model3",
            "max",
            "mean",
            "eps_min=",
            "eps_min=0.1,0.2",
            "gamma=1.5",
            "bogus=1",
            "alpha_min=nan",
            "=",
            "--",
        ]
    ),
    st.text(max_size=8),
)


def _argv(options: list[str]) -> st.SearchStrategy[list[str]]:
    option = st.one_of(st.sampled_from(options), st.sampled_from(["--bogus", "-x", "--num"]))
    pair = st.tuples(option, st.lists(VALUES, max_size=2))
    return st.lists(pair, max_size=5).map(lambda ps: [t for o, vs in ps for t in (o, *vs)])


def _flags(parser) -> list[str]:
    return [o for a in parser._actions for o in a.option_strings if o not in ("-h", "--help")]


def _outcome(call) -> tuple[str, object]:
    """('ok', value) or ('exit', code) / ('config', message), with stderr checked."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            return "ok", call()
    except SystemExit as exc:
        assert exc.code == 2, exc.code
        _one_error_line(err.getvalue())
        return "exit", exc.code
    except ConfigError as exc:
        assert str(exc) and len(str(exc).splitlines()) == 1, str(exc)
        return "config", str(exc)


SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))


@SETTINGS
@given(argv=_argv(_flags(traincli.make_parser())))
def test_train_flags_give_a_config_or_one_line_exit_2(argv: list[str]) -> None:
    """Random train.py flags (sweep included): a valid config, or one line and exit 2."""
    kind, value = _outcome(lambda: traincli.parse_config(argv))
    if kind == "ok":
        config = value.config
        assert validate(config) is config
        floats = [*config.obs_range, config.env.delta_mm, config.env.init_angle_deg]
        assert all(np.isfinite(floats)) and 0 <= config.seed <= 2**30
        assert (value.grid is None) == (value.seeds is None)


@SETTINGS
@given(argv=_argv(_flags(evalcli.build_parser())), positional=st.lists(VALUES, max_size=2))
def test_eval_flags_pass_or_exit_2_with_one_line(argv: list[str], positional: list[str]) -> None:
    """Random eval.py flags: the argument checks pass, or one line and exit 2."""
    parser = evalcli.build_parser()

    def check() -> None:
        ns = parser.parse_args([*positional, *argv])
        evalcli.check_args(ns, parser)
        assert ns.episodes > 0 and ns.perturb_episodes > 0

    _outcome(check)


@pytest.mark.parametrize(
    ("sweep", "message"),
    [
        (["--sweep", "eps_min="], "--sweep eps_min has no values"),
        (["--sweep", "bogus=1"], "NAME in eps_min, alpha_min, gamma"),
        (["--sweep", "gamma"], "NAME=V1,V2"),
        (["--sweep", "gamma=1.5"], "--gamma must be in [0, 1)"),
        (["--sweep", "eps_min=x"], "values must be numbers"),
        (["--sweep", "alpha_min=nan"], "--alpha-min must be in [0, 1]"),
        (["--seeds", "0"], "--seeds must be positive"),
        (["--sweep"], "expected at least one argument"),
    ],
)
def test_bad_sweeps_are_one_line_exit_2(tmp_path, capsys, sweep, message) -> None:
    """Sweep grids are checked in full before anything is built or written."""
    with pytest.raises(SystemExit) as exc:
        traincli.main([*tiny_flags(tmp_path / "sw"), *sweep])
    assert exc.value.code == 2
    assert message in _one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "sw").exists()


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--num-processes", "2", "--process-id", "2"], "--process-id must be in 0..1"),
        (["--num-processes", "0"], "--num-processes must be positive"),
        (["--num-processes", "2"], "needs --coordinator"),
        (["--init-timeout-s", "-1"], "--init-timeout-s must be positive"),
        (["--num-envs", "0"], "--num-envs must be in"),
    ],
)
def test_bad_distributed_flags_are_one_line_exit_2(capsys, flags, message) -> None:
    """The multi-process flags are checked before JAX joins anything."""
    with pytest.raises(SystemExit) as exc:
        distributed.main(["--robot", "model1", *flags])
    assert exc.value.code == 2
    assert message in _one_error_line(capsys.readouterr().err)


def test_silent_coordinator_is_a_timeout_error_not_a_hang(tmp_path) -> None:
    """Nothing listens at --coordinator: one line, exit 1, after --init-timeout-s."""
    with socket.socket() as s:  # a port that was free a moment ago
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    res = run_script(
        ["-m", "mjxpend.distributed", "--coordinator", f"127.0.0.1:{port}",
         "--num-processes", "2", "--process-id", "1", "--init-timeout-s", "2",
         "--robot", "model1", "--num-envs", "8"],
        timeout=120,
    )  # fmt: skip
    assert res.returncode == distributed.EXIT_UNREACHABLE == 1, res.stderr[-3000:]
    line = _one_error_line(res.stderr)
    assert f"no coordinator answered at 127.0.0.1:{port} within 2 s" in line
    assert time.perf_counter() - t0 < 100
