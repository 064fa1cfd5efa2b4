"""Scale-out: the environment batch sharded over devices and processes.

The trainer's per-shard functions (``make_train(..., axis_name="envs")``) run under
``shard_map`` over a 1-D mesh of every device of every process: each shard steps its
slice of the environments and the completed episodes are ``all_gather``-ed once per
chunk. When the shards split the ``--tables`` evenly (``trainer.tables_per_shard``)
each shard holds only the tables its own envs learn into and no TD sum crosses
devices; otherwise every shard holds every table and each step's transitions are
``all_gather``-ed, so every shard makes the whole batch's update. Either way the update
is the one an unsharded batch of the same global size makes, bit for bit on one host
(``tests/test_distributed.py``). The network's gradients are ``psum``-ed
(``mjxpend.ppo``).

Several processes (one CPU device each) join with ``jax.distributed`` over gloo::

    python -m mjxpend.distributed --coordinator 127.0.0.1:12355 --num-processes 2 \\
        --process-id 0 --robot model2 --num-envs 512 --total-steps 200000

Its command line trains ``--total-steps`` and prints (and with ``--out`` writes) the
last tables: selection, the final test and checkpoints are ``train.py``'s, and their
flags, accepted because every config field is a flag, change nothing here.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mjxpend.cli import build_parser, config_from_args, fail
from mjxpend.config import ConfigError, TrainConfig, validate
from mjxpend.env import make_params
from mjxpend.loop import run_chunks
from mjxpend.trainer import (
    Hyper,
    StepLog,
    TrainState,
    hyper_from_config,
    tables_per_shard,
)

AXIS = "envs"
# Host devices per shard in one process: one runs the shard, one keeps a pool thread free.
DEVICES_PER_SHARD = 2


def specs(template: TrainState, config: TrainConfig, shards: int) -> TrainState:
    """Partition specs: per-env state (and history) split over the axis, and the tables
    too when every shard holds whole tables of its own; the rest replicated."""
    specs_ = jax.tree.map(lambda _: P(), template)
    per_env = jax.tree.map(lambda _: P(AXIS), template.env_state)
    specs_ = specs_.replace(env_state=per_env)
    if template.history is not None:  # (n, B) windows: envs on the second axis
        specs_ = specs_.replace(history=jax.tree.map(lambda _: P(None, AXIS), template.history))
    if tables_per_shard(config, shards):
        rows = P(AXIS)
        specs_ = specs_.replace(q=rows, visits=rows, avg_q=rows, best_q=rows)
    return specs_


def log_specs() -> StepLog:
    """Partition specs of a chunk's per-step log: envs on the second axis."""
    per_env = P(None, AXIS)
    return StepLog(done=per_env, returns=per_env, fault=per_env, epsilon=P(), alpha=P())


class Sharded(NamedTuple):
    """A trainer's programs jitted over a mesh, with the state's layout."""

    init: Callable[[jax.Array], TrainState]  # int32 seed -> fresh state
    chunk: Callable[[TrainState, Hyper], tuple[TrainState, StepLog]]  # donates its state
    params: Any  # host (numpy) env params the programs close over
    template: TrainState  # global shapes of a state
    spec: TrainState  # its partition specs


def make_sharded(config: Any, mesh: Mesh, learner: Any = None) -> Sharded:
    """The init and chunk of ``config``'s trainer, jitted over ``mesh``.

    ``learner`` (``learners.Learner``) gives the trainer, its hyperparameters and the
    state's and log's specs; by default the one ``config`` belongs to.
    """
    if learner is None:
        from mjxpend.learners import learner_of  # it imports this module

        learner = learner_of(config)
    shards = mesh.devices.size
    # Host (numpy) constants: a closed-over device array would be committed to one
    # process's device, which multi-process jit refuses.
    here = jax.local_devices()[0]
    with jax.default_device(here):
        params = jax.tree.map(np.asarray, make_params(config.env, device=here))
    trainer = learner.make_train(config, params=params, axis_name=AXIS, num_shards=shards)
    # Axis primitives need the mesh, so take the state's structure from an unsharded twin.
    twin = learner.make_train(config, params=trainer.params)
    template = jax.eval_shape(twin.init, jax.random.key(0))
    ts_spec = learner.specs(template, config, shards)

    def init(seed: jax.Array) -> TrainState:
        return trainer.init(jax.random.key(seed))

    # MJX's internal conds mix per-shard and replicated values; skip the vma type check.
    init_fn = jax.jit(
        jax.shard_map(init, mesh=mesh, in_specs=P(), out_specs=ts_spec, check_vma=False)
    )
    chunk_fn = jax.jit(
        jax.shard_map(
            trainer.chunk,
            mesh=mesh,
            in_specs=(ts_spec, jax.tree.map(lambda _: P(), learner.hyper(config))),
            out_specs=(ts_spec, learner.log_specs()),
            check_vma=False,
        ),
        donate_argnums=0,
    )
    return Sharded(init_fn, chunk_fn, trainer.params, template, ts_spec)


def place(mesh: Mesh, tree: Any, spec: Any) -> Any:
    """Host (or single-device) arrays laid out over ``mesh`` as ``spec`` says."""
    return jax.device_put(tree, jax.tree.map(lambda p: NamedSharding(mesh, p), spec))


def laid_out_like(reference: Any, tree: Any) -> Any:
    """``tree``'s values with ``reference``'s layout (a fresh state of the same program).

    The layout the sharded init gives MJX's empty ``(B, 0)`` fields is not always the
    one their partition spec names, and the chunk's compiled program keeps whatever it
    was first called with; an empty array holds no values, so the reference's own is
    taken.
    """
    return jax.tree.map(
        lambda ref, x: ref if x.size == 0 else jax.device_put(x, ref.sharding), reference, tree
    )


def replicated(mesh: Mesh, value: np.ndarray) -> jax.Array:
    """A global array holding the same host value on every device of the mesh."""
    value = np.asarray(value)
    sharding = NamedSharding(mesh, P())
    return jax.make_array_from_callback(value.shape, sharding, lambda _: value)


def host(x: jax.Array) -> np.ndarray:
    """This process's copy of a replicated global array."""
    return np.asarray(x.addressable_data(0))


def train_sharded(config: TrainConfig, mesh: Mesh) -> dict:
    """Run ``config.num_chunks`` chunks sharded over ``mesh``; return final figures."""
    init_fn, chunk_fn = make_sharded(config, mesh)[:2]
    hyper = jax.tree.map(lambda x: replicated(mesh, np.asarray(x)), hyper_from_config(config))
    seed = replicated(mesh, np.int32(config.seed))
    # Compile everything before the first collective and meet at a barrier: gloo gives
    # up when one process reaches a collective 30 s before the other (seen under load).
    init_c = init_fn.lower(seed).compile()
    chunk_c = chunk_fn.lower(init_c.out_info, hyper).compile()
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices("mjxpend compiled")
    ts = init_c(seed)
    t0 = time.perf_counter()
    ts = run_chunks(chunk_c, ts, hyper, range(config.num_chunks))
    wall = time.perf_counter() - t0
    # Each process holds only its shards' tables when they split (tables_per_shard).
    sharded = tables_per_shard(config, mesh.devices.size)
    q = multihost_utils.process_allgather(ts.q, tiled=True) if sharded else host(ts.q)
    return {
        "q": np.asarray(q),  # (K * S, 2) every table
        "episodes": int(host(ts.episodes)),
        "env_steps": int(host(ts.env_steps)),
        "solved": bool(host(ts.solved)),
        "wall_s": wall,
    }


EXIT_UNREACHABLE = 1


def check_processes(ns: argparse.Namespace) -> None:
    """The multi-process flags must name a coordinator and a process id in range."""
    if ns.num_processes < 1:
        raise ConfigError(f"--num-processes must be positive, got {ns.num_processes}")
    if not 0 <= ns.process_id < ns.num_processes:
        raise ConfigError(f"--process-id must be in 0..{ns.num_processes - 1}, got {ns.process_id}")
    if not (0 < ns.init_timeout_s < float("inf")):
        raise ConfigError(f"--init-timeout-s must be positive, got {ns.init_timeout_s}")
    if ns.num_processes > 1 and not ns.coordinator:
        raise ConfigError("--num-processes > 1 needs --coordinator HOST:PORT")


def wait_for_coordinator(address: str, timeout_s: float) -> float:
    """Block until ``host:port`` accepts a TCP connection; return the seconds left.

    ``jax.distributed.initialize`` aborts the whole process (a C++ check failure, with
    a native stack trace) when its deadline passes, so a coordinator that never answers
    is detected here first, as a ``ConfigError``.
    """
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ConfigError(f"--coordinator must be HOST:PORT, got {address!r}")
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=max(left, 0.1)):
                return max(deadline - time.monotonic(), 1.0)
        except OSError:
            if left <= 0:
                raise ConfigError(
                    f"no coordinator answered at {address} within {timeout_s:g} s "
                    "(--init-timeout-s): start process 0 first, or check the address"
                ) from None
            time.sleep(min(0.5, max(left, 0.0)))


def main(argv: list[str] | None = None) -> int:
    """Join a multi-process run (or run alone) and train one shared table."""
    parser = build_parser("python -m mjxpend.distributed", "Sharded training, one shared table.")
    parser.add_argument("--coordinator", default=None, help="host:port of process 0")
    parser.add_argument("--num-processes", type=int, default=1)
    parser.add_argument("--process-id", type=int, default=0)
    parser.add_argument(
        "--init-timeout-s",
        type=float,
        default=120.0,
        help="seconds to wait for the coordinator and the other processes (default: 120)",
    )
    parser.add_argument("--out", type=Path, default=None, help="process 0 writes q (.npz)")
    ns = parser.parse_args(argv)
    names = ("coordinator", "num_processes", "process_id", "init_timeout_s", "out")
    ns_extra = argparse.Namespace(**{k: ns.__dict__.pop(k) for k in names})
    try:
        config = validate(config_from_args(ns))
        check_processes(ns_extra)
    except ConfigError as err:
        fail(str(err))
    if ns_extra.num_processes > 1:
        timeout = ns_extra.init_timeout_s
        if ns_extra.process_id > 0:
            try:
                timeout = wait_for_coordinator(ns_extra.coordinator, timeout)
            except ConfigError as err:
                fail(str(err), EXIT_UNREACHABLE)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(
            coordinator_address=ns_extra.coordinator,
            num_processes=ns_extra.num_processes,
            process_id=ns_extra.process_id,
            initialization_timeout=max(1, round(timeout)),
        )
    devices = jax.devices()
    if jax.process_count() == 1 and devices[0].platform == "cpu":
        # Host devices of one process share a thread pool: leave half of them idle, or
        # MJX's batched Cholesky can wait forever for a thread (mjxpend/cores.py).
        devices = devices[: max(1, len(devices) // DEVICES_PER_SHARD)]
    if config.num_envs % len(devices):
        fail(f"--num-envs {config.num_envs} must be divisible by {len(devices)} devices")
    mesh = Mesh(np.array(devices), (AXIS,))
    if jax.process_index() == 0 and config.select_every:
        print(
            "mjxpend.distributed: no selection or final test (train.py's); "
            "training the last table only",
            file=sys.stderr,
        )
    result = train_sharded(config, mesh)
    if jax.process_index() == 0:
        summary = {k: v for k, v in result.items() if k != "q"}
        summary["devices"] = len(devices)
        print(json.dumps(summary))
        if ns_extra.out is not None:
            np.savez(ns_extra.out, q=result["q"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
