"""SIGINT and SIGTERM during training: held while state is in flight, raised between chunks."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any


class Interrupted(KeyboardInterrupt):
    """Training was stopped by a signal (SIGINT: Ctrl-C, or SIGTERM) and saved where it was."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Signals:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread, except inside
    :meth:`deferred` (a checkpoint being written, a chunk being handed its state): there
    they are held and raised when the block ends, so no write is cut and no state lost."""

    def __init__(self) -> None:
        self._previous: dict[int, Any] = {}
        self._holding = False
        self._pending: int | None = None

    def __enter__(self) -> Signals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def take(self) -> int | None:
        """The signal held (and no longer held), or ``None``."""
        signum, self._pending = self._pending, None
        return signum

    def _handle(self, signum: int, frame: Any) -> None:
        if self._holding:
            self._pending = signum
        else:
            raise Interrupted(signum)

    @contextlib.contextmanager
    def deferred(self, reraise: bool = True) -> Iterator[None]:
        """Holds signals during the block; raises a held one after it (with ``reraise``)."""
        holding, self._holding = self._holding, True
        try:
            yield
        finally:
            self._holding = holding
        if reraise and not holding and self._pending is not None:
            signum, self._pending = self._pending, None
            raise Interrupted(signum)
