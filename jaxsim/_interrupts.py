"""Ctrl-C that is never lost: re-raise a KeyboardInterrupt that Python swallowed.

Python runs a SIGINT handler at the next bytecode boundary of the main thread, wherever
that is. When it falls inside a garbage-collector callback, a ``__del__`` or a weakref
callback (JAX registers a gc callback; a sweep allocates enough to trigger collections
all the time), the KeyboardInterrupt raised there cannot propagate: Python prints
"Exception ignored in ..." and carries on, and a long run the user asked to stop goes on
to the end. ``keep_interrupts`` catches such a swallowed KeyboardInterrupt through
``sys.unraisablehook`` and delivers it again to the main thread with
``_thread.interrupt_main`` (honouring the SIGINT handler in place: nothing if it is
ignored), where it surfaces at the next ordinary bytecode boundary.
"""

from __future__ import annotations

import _thread
import contextlib
import sys
import time


def _interrupt_soon():
    time.sleep(0.002)  # let the hook return first
    _thread.interrupt_main()


@contextlib.contextmanager
def keep_interrupts():
    """While the block runs, a KeyboardInterrupt swallowed by Python is raised again in the main thread."""
    previous = sys.unraisablehook

    def hook(unraisable):
        exc_type = getattr(unraisable, "exc_type", None)
        if exc_type is not None and issubclass(exc_type, KeyboardInterrupt):
            # From another thread, once this hook has returned: tripped here, the handler
            # would run inside the hook, where a KeyboardInterrupt is swallowed again. If it
            # lands in another finaliser after all, this hook sees it and tries again.
            _thread.start_new_thread(_interrupt_soon, ())  # (threading.Thread.start would wait here)
            return
        previous(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous


__all__ = ["keep_interrupts"]
