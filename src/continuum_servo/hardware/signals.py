"""Stop long-running loops (fake robot, servo) cleanly on SIGINT and SIGTERM.

A loop checks the returned flag each iteration, so its ``finally`` blocks run: the
servo sends HOLD and closes its recording, the fake robot prints its summary.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["stop_on_signals"]


@contextmanager
def stop_on_signals() -> Iterator[Callable[[], bool]]:
    """Install SIGINT/SIGTERM handlers that set a flag; yield ``stopped()``; restore them.

    Outside the main thread (where handlers cannot be installed) the flag never sets.
    """
    event = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield event.is_set
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, lambda *_: event.set())
    try:
        yield event.is_set
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
