"""Signal handling for long-running loops: the one helper, :func:`handling_signals`.

A loop that must end cleanly on Ctrl-C or SIGTERM (the servo sends HOLD and closes its
recording, the fake robot prints its summary, a trial keeps its rows) installs a
handler for the duration of the loop and gets the previous handlers back afterwards.
Outside the main thread, where Python cannot install handlers, nothing is installed.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

__all__ = ["STOP_SIGNALS", "handling_signals", "stop_on_signals"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

Handler = Callable[[int, Any], Any] | int | signal.Handlers


@contextmanager
def handling_signals(
    handler: Handler, signals: Sequence[signal.Signals] = STOP_SIGNALS
) -> Iterator[bool]:
    """Install ``handler`` (a function, ``signal.SIG_IGN``) for ``signals``; restore after.

    Yields
    ------
    bool
        Whether the handler was installed (False outside the main thread).
    """
    if threading.current_thread() is not threading.main_thread():
        yield False
        return
    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield True
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


@contextmanager
def stop_on_signals() -> Iterator[Callable[[], bool]]:
    """SIGINT/SIGTERM set a flag; yield ``stopped()``. The loop checks it every iteration."""
    event = threading.Event()
    with handling_signals(lambda *_: event.set()):
        yield event.is_set
