"""Opening and closing a Zenoh session the way every tool of the project does.

zenoh-python runs each callback entity's callback on a Python thread of its own
("Thread-N (pyo3-closure)"), which ends once the entity is undeclared. The thread takes its
daemon flag from the thread that declared the entity, so Python may not join it at exit, and one
still inside Zenoh when the interpreter finalises aborts the process ("FATAL: exception not
rethrown", exit status -6). Seen with eclipse-zenoh 1.10.2 on a loaded machine: a CLI stopped
right after its peer disconnected aborted at exit in 19 of 30 runs without the two steps of
:func:`settle_after_close`; with the join alone 0 of 50, with the wait alone 0 of 30.

:func:`open_session` is the one way to open a session in the tools: it closes the session,
joins those threads and settles, whatever happens inside the ``with`` block.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

__all__ = ["open_session", "join_zenoh_callback_threads", "settle_after_close"]


def join_zenoh_callback_threads(timeout: float = 2.0) -> bool:
    """Wait up to ``timeout`` [s] until the Python threads that run Zenoh callbacks have ended.
    Returns True when none is left."""
    me = threading.current_thread()
    deadline = time.monotonic() + timeout
    for t in threading.enumerate():
        if t is not me and "pyo3" in t.name:
            t.join(max(0.0, deadline - time.monotonic()))
    return not any(t is not me and "pyo3" in t.name and t.is_alive()
                   for t in threading.enumerate())


def settle_after_close(seconds: float = 0.3) -> None:
    """After a Zenoh session closed, before the interpreter finalises: join Zenoh's callback
    threads, then wait ``seconds`` [s]."""
    join_zenoh_callback_threads()
    time.sleep(seconds)


@contextmanager
def open_session(config: zenoh.Config, *, settle_s: float = 0.3,
                 opener: Callable[[zenoh.Config], zenoh.Session] | None = None,
                 on_close_error: Callable[[Exception], None] | None = None
                 ) -> Iterator[zenoh.Session]:
    """``with open_session(make_config(...)) as session:`` — a ``zenoh.Session`` that is
    closed, its callback threads joined and settled (``settle_s`` [s]) on the way out.
    ``opener`` replaces ``zenoh.open`` (a CLI's wrapper that turns a failure into its own
    error message). A close that fails raises, unless ``on_close_error`` is given: then it is
    handed the error (a device service shutting down logs it and goes on closing)."""
    if opener is None:
        import zenoh

        opener = zenoh.open
    session = opener(config)
    try:
        yield session
    finally:
        try:
            session.close()
        except Exception as exc:
            if on_close_error is None:
                raise
            on_close_error(exc)
        finally:
            settle_after_close(settle_s)
