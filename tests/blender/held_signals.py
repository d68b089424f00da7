"""A SIGINT sent to this process that has reached its Python handler before the call returns.

The kernel hands a process-directed signal to any thread that does not block it, often one of
Blender's native worker threads (TBB), which under load may run its C handler late: after the
block a test means to interrupt. Python runs the handler itself in the main thread, so waiting
there for it to have run puts the signal where the test sent it.
"""

import os
import signal
import threading
import time


def interrupt_now(timeout: float = 30.0) -> None:
    """os.kill(SIGINT) to this process; returns once the SIGINT handler in place has run (AssertionError past
    ``timeout`` seconds). A handler that raises (Python's default KeyboardInterrupt) raises from here."""
    assert threading.current_thread() is threading.main_thread(), "Python runs signal handlers in the main thread"
    handler = signal.getsignal(signal.SIGINT)
    ran = threading.Event()

    def noting(signum, frame):
        ran.set()
        if callable(handler):
            handler(signum, frame)

    signal.signal(signal.SIGINT, noting)
    try:
        os.kill(os.getpid(), signal.SIGINT)
        deadline = time.monotonic() + timeout
        while not ran.is_set() and time.monotonic() < deadline:
            time.sleep(0.001)
    finally:
        signal.signal(signal.SIGINT, handler)
    assert ran.is_set(), f"the SIGINT did not reach its handler within {timeout} s"


def ctrl_c_raises_until_the_end_of(request) -> None:
    """Python's own SIGINT handler (KeyboardInterrupt) until the test ends: a run started in the background
    (a shell's "&") inherits SIGINT ignored, and a signal let go by signals_held was then ignored too."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    request.addfinalizer(lambda: signal.signal(signal.SIGINT, previous))
