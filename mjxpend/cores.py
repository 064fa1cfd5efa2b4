"""Every core in one process: the training batch sharded over host CPU devices.

XLA:CPU runs one program on one core at this batch size (an op is split across threads
only when it is far larger), so ``train.py`` asks JAX for several host CPU devices and
shards the environments over them (``distributed.make_sharded``): each device steps its
envs and holds the Q-tables they learn into (``trainer.tables_per_shard``), so no TD
sum crosses devices and the result is bit-identical to one device.

Twice as many host devices are created as the mesh uses: MJX's constraint solver calls
jaxlib's batched Cholesky, which splits a large batch (> 64 envs) over the thread pool
the devices share and waits for the pieces; with every pool thread busy running one
device's program that wait never ends (a gdb stack of the hang is in
``benchmarks/README.md``). Spare devices keep spare threads.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh

from mjxpend.config import ConfigError
from mjxpend.distributed import AXIS, DEVICES_PER_SHARD
from mjxpend.ppoconfig import RunConfig

# Shards per core the automatic choice may use (measured, see shards_for).
SHARDS_PER_CORE = 2


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def shards_for(config: RunConfig, cores: int) -> int:
    """Shards ``config`` asks for: ``--devices``, or with 0 the most up to 2 per core.

    A shard steps a whole share of the envs, so the automatic choice divides
    ``--num-envs``; where it also divides ``--tables`` each shard holds its own tables,
    else every shard holds them all and learns the gathered batch (a network likewise
    sits on every shard). More shards than cores pay: on 2 cores, 256 envs of model2
    trained at 44.6k transitions/s on one device, 59.6k on 2 shards of 128 and 81.6k on
    4 of 64 (``benchmarks/README.md``, "Every core").
    """
    if config.devices:
        return config.devices
    fits = [d for d in range(1, SHARDS_PER_CORE * cores + 1) if config.num_envs % d == 0]
    return max(fits)


def request_host_devices(config: RunConfig) -> bool:
    """Ask JAX for the host devices ``config``'s shards need; False once JAX has started.

    Must run before the first JAX computation of the process (``train.py`` calls it
    right after parsing its flags); later, the device count is fixed and the run uses
    what there is.
    """
    shards = shards_for(config, usable_cores())
    if shards <= 1:
        return True
    try:
        jax.config.update("jax_num_cpu_devices", DEVICES_PER_SHARD * shards)
    except RuntimeError:  # the backend is up: too late to change the device count
        return False
    return True


def training_mesh(config: RunConfig) -> Mesh | None:
    """The 1-D mesh the run shards over, or None for one device (GPU, or one shard).

    An explicit ``--devices`` the process cannot provide is a ``ConfigError``; the
    automatic choice settles for the devices there are.
    """
    if jax.default_backend() != "cpu":
        return None  # one accelerator already runs the whole batch in parallel
    shards = shards_for(config, usable_cores())
    available = len(jax.devices("cpu"))
    if config.devices and available < shards:
        raise ConfigError(
            f"--devices {config.devices} needs {DEVICES_PER_SHARD * shards} host CPU devices "
            f"and this process has {available}: set it before JAX starts (train.py does), "
            "or pass --devices 1"
        )
    if not config.devices:
        shards = max(d for d in range(1, shards + 1) if shards % d == 0 and d <= available)
    if shards <= 1:
        return None
    return Mesh(np.array(jax.devices("cpu")[:shards]), (AXIS,))
