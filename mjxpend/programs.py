"""The run's training programs: plain jit on one device, or sharded over every core.

Either learner's (``learners.Learner``): the tabular trainer's or PPO's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from mjxpend import distributed
from mjxpend.learners import learner_of


@dataclasses.dataclass(frozen=True)
class Programs:
    """The run's training functions, on one device or sharded over a mesh (``cores``)."""

    params: Any
    hyper: Any  # the config's hyperparameters, laid out where the chunk expects them
    init: Callable[[], Any]  # the fresh state (a learner's TrainState) of the config's seed
    chunk: Callable[[Any, Any], tuple[Any, Any]]  # jitted, donates its state
    template: Callable[[], Any]  # shapes of a state (global when sharded), for restore
    place_state: Callable[[Any], Any]  # a restored (host) state onto the devices
    mesh: Mesh | None  # the devices it is sharded over; None: one device

    @property
    def shards(self) -> int:
        """Devices the run is split over."""
        return 1 if self.mesh is None else self.mesh.devices.size


def make_programs(config: Any, mesh: Mesh | None) -> Programs:
    """Init and chunk for ``config``: plain jit on one device, ``shard_map`` over ``mesh``."""
    learner = learner_of(config)
    key = jax.random.key(config.seed)
    if mesh is None:
        trainer = learner.make_train(config)
        return Programs(
            params=trainer.params,
            hyper=learner.hyper(config),
            init=lambda: jax.jit(trainer.init)(key),
            chunk=jax.jit(trainer.chunk, donate_argnums=0),
            template=lambda: jax.eval_shape(trainer.init, key),
            place_state=lambda ts: ts,
            mesh=None,
        )
    sharded = distributed.make_sharded(config, mesh, learner)
    hyper = learner.hyper(config)

    def init() -> Any:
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
