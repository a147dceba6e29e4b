"""Ctrl-C in a command that keeps nothing half-done: one line on stderr, exit status 130."""

from __future__ import annotations

import atexit
import signal
import sys
import threading
from collections.abc import Callable

INTERRUPTED = 130  # 128 + SIGINT, what a shell reports for a process Ctrl-C stopped


def stops_on_interrupt(prog: str, work: Callable[[], int], nothing_kept: str) -> int:
    """``work()``; Ctrl-C (SIGINT) ends it in one line, ``PROG: interrupted; NOTHING_KEPT``
    on stderr, and returns :data:`INTERRUPTED`.

    The first SIGINT raises ``KeyboardInterrupt`` inside `work`, as Python's own handler
    does; any further one, while the command unwinds, prints and returns, is ignored, so
    a second Ctrl-C cannot leave a traceback. The previous handler is back when this
    returns; after an interrupt the process also ignores SIGINT at its exit (``atexit``),
    where JAX's clean-up would otherwise print a traceback for a last Ctrl-C.

    Args:
      prog: the command, e.g. ``"pgjax variance"``.
      work: the command's work, returning its exit status.
      nothing_kept: what the interrupt leaves, e.g. ``"nothing was written"``.
    """
    interrupted = False

    def on_sigint(signum, frame):
        nonlocal interrupted
        if interrupted:
            return
        interrupted = True
        raise KeyboardInterrupt

    # signal handlers belong to the main thread; elsewhere Python's own behaviour stays
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if in_main_thread else None
    try:
        return work()
    except KeyboardInterrupt:
        interrupted = True  # a KeyboardInterrupt raised by other means counts too
        print(f"{prog}: interrupted; {nothing_kept}", file=sys.stderr, flush=True)
        atexit.register(signal.signal, signal.SIGINT, signal.SIG_IGN)
        return INTERRUPTED
    finally:
        if in_main_thread:
            signal.signal(signal.SIGINT, previous)
