"""Ctrl-C and SIGTERM, the same in every command: a stop raised where the program is.

SIGINT raises Python's own :class:`KeyboardInterrupt`; SIGTERM (what ``kill``, SLURM
and Kubernetes send) raises :class:`Terminated`, a kind of it, so every ``except
KeyboardInterrupt`` that ends a command cleanly ends it cleanly on either signal. The
exit status of a command stopped so is 128 + the signal's number (130, 143), as a shell
reports a process the signal killed.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
Handler = Callable[[int, FrameType | None], object]


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived."""


def raise_stop(signum: int, frame: FrameType | None = None) -> None:
    """A signal handler: :class:`KeyboardInterrupt` for SIGINT, :class:`Terminated` else."""
    raise KeyboardInterrupt if signum == signal.SIGINT else Terminated


def signum_of(stop: KeyboardInterrupt) -> int:
    """The signal that raised `stop`."""
    return signal.SIGTERM if isinstance(stop, Terminated) else signal.SIGINT


def describe(signum: int) -> str:
    """What a stop by signal `signum` did, as a command's one line says it."""
    return "terminated" if signum == signal.SIGTERM else "interrupted"


def exit_status(stop: KeyboardInterrupt) -> int:
    """128 + the signal's number, as a shell reports a process that signal ended."""
    return 128 + signum_of(stop)


def name(stop: KeyboardInterrupt) -> str:
    return describe(signum_of(stop))


@contextlib.contextmanager
def handled_by(handler: Handler | int) -> Iterator[None]:
    """SIGINT and SIGTERM go to `handler` (or ``signal.SIG_IGN``) inside the block.

    Signals are only handled by a process's main thread, so elsewhere (``pgjax.cli.main``
    called from a thread) this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.signal(signum, handler) for signum in STOP_SIGNALS}
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


def ignored() -> contextlib.AbstractContextManager[None]:
    """A block that a further Ctrl-C or SIGTERM cannot cut (the last lines a stopped
    command writes: its status, its one line)."""
    return handled_by(signal.SIG_IGN)
