"""The one chunk loop: every trainer of the project advances chunk by chunk through it.

``run_chunks`` calls a compiled chunk, waits for it, and hands the finished chunk to
its callbacks in turn (the shape of brax's ``train(..., progress_fn)``): ``train.py``'s
run passes signals, selection, metrics, progress and checkpoints (``run.py``); a sweep,
the sharded command line, the experiments and the native benchmark peer pass what they
need. A callback may replace the state (selection keeps a best table) or ask the loop
to stop after this chunk.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
from tqdm import tqdm


@dataclasses.dataclass
class Chunk:
    """One finished chunk, as each callback sees it; callbacks may edit it in order."""

    index: int  # the chunk's number in the run (counting from the run's first chunk)
    state: Any  # the state after it; a callback may replace it
    log: Any  # what the chunk returned beside its state (per-step outputs)
    seconds: float  # its wall time, waiting for the result included
    final: bool  # the run's last chunk: the budget is spent, or ``is_final`` said so
    record: dict[str, Any] = dataclasses.field(default_factory=dict)  # callbacks' figures
    stop: bool = False  # set by a callback: stop after this chunk


ChunkFn = Callable[[Any, Any], tuple[Any, Any]]  # (state, hyper) -> (state, log)
Callback = Callable[[Chunk], None]


def run_chunks(
    chunk_fn: ChunkFn,
    state: Any,
    hyper: Any,
    chunks: range,
    callbacks: Sequence[Callback] = (),
    is_final: Callable[[Any], bool] | None = None,
) -> Any:
    """Run ``chunk_fn`` for each chunk of ``chunks``, the callbacks after each; the state.

    The loop ends after the last chunk of ``chunks``, after a chunk whose state
    ``is_final`` accepts (e.g. solved, for a run that stops when solved), or after a
    chunk on which a callback set ``stop``.
    """
    for index in chunks:
        t0 = time.perf_counter()
        state, log = chunk_fn(state, hyper)
        state = jax.block_until_ready(state)
        seconds = time.perf_counter() - t0
        final = index == chunks[-1] or (is_final is not None and bool(is_final(state)))
        chunk = Chunk(index=index, state=state, log=log, seconds=seconds, final=final)
        for callback in callbacks:
            callback(chunk)
        state = chunk.state
        if chunk.stop or chunk.final:
            break
    return state


class ProgressBar:
    """A tqdm bar on stderr advanced by ``step`` per chunk, its postfix from ``postfix``."""

    def __init__(
        self,
        total: int,
        initial: int,
        step: int,
        postfix: Callable[[Chunk], dict[str, Any]],
        unit: str = "step",
        enabled: bool = True,
    ) -> None:
        self.step, self.postfix = step, postfix
        self.bar = tqdm(
            total=total,
            initial=initial,
            unit=unit,
            unit_scale=True,
            disable=not enabled,
            file=sys.stderr,
            dynamic_ncols=True,
        )

    def __call__(self, chunk: Chunk) -> None:
        """Advance the bar by one chunk."""
        self.bar.update(self.step)
        self.bar.set_postfix(**self.postfix(chunk))

    def close(self) -> None:
        """Close the bar (idempotent)."""
        self.bar.close()
