"""SIGINT/SIGTERM during a run: finish the chunk, save, stop; never a traceback."""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Callable, Iterator
from typing import Any


class StoppedBySignalError(BaseException):
    """A signal stopped the run at a point where nothing (more) is saved.

    A ``BaseException``, like ``KeyboardInterrupt``: raised from a signal handler it can
    surface inside library code, whose ``except Exception`` must not swallow it.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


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
