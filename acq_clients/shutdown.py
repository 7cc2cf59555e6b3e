"""A client's end: bounded, whatever the network does.

The files are closed first (their footers written), then the Zenoh session: its close waits
for its links, and a silent one (a cable cut further along) held it for 10 s and raised.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

log = logging.getLogger("handle.client")

# A shutdown ends within 2 s of the signal whatever the network does: the reading and writing
# threads get THREAD_JOIN_S (the clock and status threads, maybe blocked on a silent link, are
# left behind: daemons), the files are closed, and the Zenoh session then gets
# SESSION_CLOSE_WAIT_S (its close waits for its links: 10 s on a silent one); a process whose
# session did not close in time then exits at once (:func:`exit_now`), not through an
# interpreter shutdown that would wait for Zenoh's threads.
THREAD_JOIN_S = 0.5
SESSION_CLOSE_WAIT_S = 0.5


def release_session(session, entities: list[Any], wait_s: float) -> bool:
    """Undeclare ``entities`` and close ``session`` (None: one not ours, left open), waiting
    ``wait_s`` at most; True if done in time. The rest goes on in a daemon thread."""
    def release() -> None:
        for ent in entities:
            try:
                ent.undeclare()
            except Exception:
                pass
        if session is not None:
            try:
                session.close()
            except Exception as exc:  # zenoh.ZError: close operation timed out (a silent link)
                log.warning("Zenoh session not closed cleanly: %s", exc)
    t = threading.Thread(target=release, name="zenoh-close", daemon=True)
    t.start()
    t.join(wait_s)
    if t.is_alive():
        log.warning("the Zenoh session's close did not finish within %.1f s (a silent link); leaving it", wait_s)
    return not t.is_alive()


def exit_now(code: int) -> None:
    """End the process now with ``code`` (logs and standard streams flushed first)."""
    import os
    import sys

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
