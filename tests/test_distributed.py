"""Scale-out: sharded runs learn exactly like one process with the whole batch."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest
from helpers import MJX_TIMEOUT_S, ROOT, train_codegen_env

FLAGS = ["--robot", "model1", "--chunk-iters", "25", "--total-steps", "8000"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(args: list[str], env: dict | None = None, timeout: float = 300):
    return subprocess.Popen(
        [sys.executable, "-m", "mjxpend.distributed", *FLAGS, *args],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _q(path) -> np.ndarray:
    return np.load(path)["q"]


@pytest.mark.slow  # end to end: three training processes, two of them talking over gloo
def test_two_processes_match_one_process(tmp_path) -> None:
    """2 processes x 8 envs (gloo on 127.0.0.1) give the table of 1 process x 16 envs."""
    port = _free_port()
    multi = [
        _run(["--num-envs", "16", "--coordinator", f"127.0.0.1:{port}", "--num-processes",
              "2", "--process-id", str(i), "--out", str(tmp_path / "multi.npz")])
        for i in range(2)
    ]  # fmt: skip
    try:
        outs = [p.communicate(timeout=300) for p in multi]
    finally:
        for p in multi:
            p.kill()
    assert all(p.returncode == 0 for p in multi), outs[0][1][-2000:] + outs[1][1][-2000:]
    single = _run(["--num-envs", "16", "--out", str(tmp_path / "one.npz")])
    _, err = single.communicate(timeout=300)
    assert single.returncode == 0, err[-2000:]
    one, two = _q(tmp_path / "one.npz"), _q(tmp_path / "multi.npz")
    assert np.sum(one != 100.0) > 0  # the table learned something
    np.testing.assert_allclose(two, one, atol=1e-5)


# One process with 4 host CPU devices (as train.py makes them): the trainer sharded over
# 2 and over 4 of them, against the same trainer on one device. n_step 3 keeps a history
# window, 4 tables let every shard hold its own.
SHARDED_VS_ONE = """
import jax, numpy as np
jax.config.update("jax_num_cpu_devices", 4)
from jax.sharding import Mesh
from mjxpend import checkpoint, distributed
from mjxpend.config import TrainConfig
from mjxpend.env import EnvConfig
from mjxpend.trainer import hyper_from_config, make_train
import sys
tables = int(sys.argv[1])
cfg = TrainConfig(env=EnvConfig(robot="model1"), num_envs=8, tables=tables, n_step=3,
                  chunk_iters=25, average_chunks=4, eps_decay_steps=2000)
hyper = hyper_from_config(cfg)
one = make_train(cfg)
chunk = jax.jit(one.chunk)
ts = jax.jit(one.init)(jax.random.key(0))
for _ in range(3):
    ts, _ = chunk(ts, hyper)
ref = checkpoint.flatten_state(ts)
assert int(ts.episodes) > 0 and np.any(ref["q"] != cfg.q_start)
for d in (2, 4):
    mesh = Mesh(np.array(jax.devices()[:d]), (distributed.AXIS,))
    init_fn, chunk_fn = distributed.make_sharded(cfg, mesh)[:2]
    h = distributed.place(mesh, hyper, jax.tree.map(lambda _: distributed.P(), hyper))
    st = init_fn(distributed.replicated(mesh, np.int32(0)))
    st, _ = chunk_fn(st, h)
    # A checkpoint's global arrays resume on another device count: 1 chunk here, 2 on one.
    saved = checkpoint.flatten_state(st)
    single = checkpoint.unflatten_state(saved, jax.eval_shape(one.init, jax.random.key(0)))
    for _ in range(2):
        single, _ = chunk(single, hyper)
    for _ in range(2):
        st, _ = chunk_fn(st, h)
    # 4 tables: each shard holds its own; 1 table: every shard learns the gathered batch.
    own = distributed.P(distributed.AXIS) if tables % d == 0 else distributed.P()
    assert st.q.sharding.spec == own, st.q.sharding
    for name, got in (("sharded", st), ("resumed on one device", single)):
        flat = checkpoint.flatten_state(got)
        bad = [k for k in ref if not np.array_equal(flat[k], ref[k])]
        assert not bad, (d, name, bad)
    # The evaluation split over the same devices: the same starts, the same episodes.
    from mjxpend.evaluate import eval_key, scorer, scorer_sharded
    from mjxpend.policy import table_apply
    q, apply = np.asarray(st.avg_q), table_apply(cfg)
    split = jax.jit(scorer_sharded(apply, one.params, 4, 60, mesh))(q, eval_key(0))
    whole = jax.jit(scorer(apply, one.params, 4, 60))(q, eval_key(0))
    assert np.array_equal(np.asarray(split), np.asarray(whole)), (split, whole)
print("identical")
"""


@pytest.mark.slow  # three compiles in a 4-device process: minutes under load
@pytest.mark.parametrize("tables", [4, 1])
def test_sharded_trainer_is_bit_identical_to_one_device(tables: int) -> None:
    """The default every-core training (cores.py) learns exactly what one device learns:
    with a table per shard, and with one table every shard learns (the batch gathered).

    Under train.py's code generation: with the tests' elemental emitters the sharded and
    the one-device physics round differently (seen: every ``env_state.data`` field).
    """
    out = subprocess.run(
        [sys.executable, "-c", SHARDED_VS_ONE, str(tables)],
        cwd=ROOT, capture_output=True, text=True, timeout=MJX_TIMEOUT_S * 3,
        env=train_codegen_env(),
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("identical")


def test_shards_follow_envs_and_cores() -> None:
    """The automatic shard count divides --num-envs, at most 2 per core; a shard holds its
    own tables where the shards split them, else every table (the batch gathered)."""
    from mjxpend.config import ConfigError, TrainConfig, validate
    from mjxpend.cores import shards_for
    from mjxpend.trainer import tables_per_shard

    assert shards_for(TrainConfig(num_envs=256, tables=4), cores=2) == 4
    assert shards_for(TrainConfig(num_envs=256, tables=4), cores=1) == 2
    assert shards_for(TrainConfig(num_envs=256, tables=8), cores=2) == 4
    assert shards_for(TrainConfig(num_envs=256, tables=1), cores=16) == 32
    assert shards_for(TrainConfig(num_envs=6, tables=6), cores=2) == 3
    assert shards_for(TrainConfig(num_envs=256, tables=4, devices=1), cores=2) == 1
    assert tables_per_shard(TrainConfig(tables=4), 4) and not tables_per_shard(
        TrainConfig(tables=1), 4
    )
    for bad in (dict(devices=3), dict(devices=-1)):
        with pytest.raises(ConfigError, match="--devices"):
            validate(TrainConfig(num_envs=256, **bad))


@pytest.mark.slow  # three train.py processes, each compiling the sharded programs
def test_train_py_resumes_on_every_core_bit_for_bit(tmp_path) -> None:
    """train.py's default (sharded) run: N steps, then --resume to 2N, equals 2N at once."""
    from helpers import run_script, tiny_flags

    from mjxpend import checkpoint

    for args in (
        tiny_flags(tmp_path / "split", 400),
        [*tiny_flags(tmp_path / "split", 800), "--resume"],
        tiny_flags(tmp_path / "whole", 800),
    ):
        out = run_script(["train.py", *args], timeout=MJX_TIMEOUT_S)
        assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads((tmp_path / "whole" / "summary.json").read_text())
    assert summary["devices"] > 1 or os.cpu_count() == 1  # the sharded path ran
    _, split, _, _ = checkpoint.load(tmp_path / "split")
    _, whole, _, _ = checkpoint.load(tmp_path / "whole")
    assert [k for k in whole if not np.array_equal(split[k], whole[k])] == []
