"""Ctrl-C and SIGTERM, the same in every command: a stop raised where the program is.

SIGINT raises Python's own :class:`KeyboardInterrupt`; SIGTERM (what ``kill``, SLURM
and Kubernetes send) raises :class:`Terminated`, a kind of it, so every ``except
KeyboardInterrupt`` that ends a command cleanly ends it cleanly on either signal. The
exit status of a command stopped so is 128 + the signal's number (130, 143), as a shell
reports a process the signal killed.
"""

from __future__ import annotations

import atexit
import contextlib
import signal
import sys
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


def stops_cleanly(prog: str, work: Callable[[], int], nothing_kept: str) -> int:
    """``work()`` for a command that keeps nothing half-done; Ctrl-C or SIGTERM ends it
    in one line, ``PROG: interrupted; NOTHING_KEPT`` (or ``terminated``) on stderr, and
    returns 128 + the signal's number.

    The first signal raises inside `work` (:func:`raise_stop`); any further one, while the
    command unwinds, prints and returns, is ignored, so a second Ctrl-C cannot leave a
    traceback. The previous handlers are back when this returns; after a stop the process
    also ignores both signals at its exit (``atexit``), where JAX's clean-up would
    otherwise print a traceback for a last Ctrl-C.

    Args:
      prog: the command, e.g. ``"pgjax variance"``.
      work: the command's work, returning its exit status.
      nothing_kept: what the stop leaves, e.g. ``"nothing was written"``.
    """
    stopped = False

    def once(signum: int, frame: FrameType | None) -> None:
        nonlocal stopped
        if not stopped:
            stopped = True
            raise_stop(signum, frame)

    with handled_by(once):
        try:
            return work()
        except KeyboardInterrupt as stop:
            stopped = True  # a KeyboardInterrupt raised by other means counts too
            print(f"{prog}: {name(stop)}; {nothing_kept}", file=sys.stderr, flush=True)
            for signum in STOP_SIGNALS:
                atexit.register(signal.signal, signum, signal.SIG_IGN)
            return exit_status(stop)
