"""Graceful stop of a training run: Ctrl-C or SIGTERM end it at an update boundary.

A run killed mid-update (SIGKILL, a crash) resumes from its last periodic checkpoint and
redoes the updates since. A run asked to stop (SIGINT from Ctrl-C, SIGTERM from ``kill``,
a batch scheduler or a container shutdown) instead finishes the update in progress,
writes a checkpoint of exactly that point and returns, so ``--resume`` loses nothing. A
second Ctrl-C aborts at once (``KeyboardInterrupt``); the last checkpoint is kept.
"""

from __future__ import annotations

import logging
import signal
import threading
from types import FrameType

log = logging.getLogger(__name__)

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_status(signal_name: str) -> int:
    """The shell's convention for a process ended by a signal: 128 + its number."""
    return 128 + signal.Signals[signal_name].value


class TrainingStopped(Exception):  # noqa: N818 (a stop, like StopIteration, not an error)
    """A multi-run job (``turret demo``) ends early because one of its runs was stopped.

    Attributes:
        signal_name: ``"SIGINT"`` or ``"SIGTERM"``.
    """

    def __init__(self, signal_name: str):
        super().__init__(f"stopped by {signal_name}")
        self.signal_name = signal_name

    @property
    def exit_code(self) -> int:
        """``exit_status`` of the signal."""
        return exit_status(self.signal_name)


class StopRequests:
    """Context manager that turns SIGINT / SIGTERM into a flag for the training loop.

    Handlers are installed only in the main thread (Python delivers signals there) and the
    previous handlers are restored on exit. Elsewhere, or outside the ``with`` block,
    signals behave as usual.

    Attributes:
        signal: The signal that asked to stop (``signal.Signals``), or None.
    """

    def __init__(self) -> None:
        self.signal: signal.Signals | None = None
        self._previous: dict[int, object] = {}

    @property
    def requested(self) -> bool:
        return self.signal is not None

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # second Ctrl-C: abort now
        self.signal = signal.Signals(signum)
        log.warning(
            "%s received: stopping after this update with a checkpoint "
            "(press Ctrl-C again to abort at once)",
            self.signal.name,
        )

    def install(self) -> None:
        """Takes over SIGINT / SIGTERM (main thread only)."""
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        """Puts the previous handlers back."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def __enter__(self) -> StopRequests:
        self.install()
        return self

    def __exit__(self, *exc: object) -> None:
        self.restore()
