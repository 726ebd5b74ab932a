"""Child processes that never outlive their parent.

``die_with_parent()`` is called first thing in every process mdnex starts (pool workers,
plugin sandboxes). On Linux it asks the kernel for SIGKILL when the parent dies
(``prctl(PR_SET_PDEATHSIG)``); everywhere, a daemon thread also polls the parent's pid and
ends the process when the parent is gone, so a ``kill -9`` of the driver never leaves
workers writing into an output folder.

The kernel signal fires when the *thread* that started the child ends, so start children
from a long-lived thread (the main thread, as mdnex's pools and sandboxes do).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PARENT_POLL_S = 0.5
"""How often [s] the fallback thread checks that the parent is alive."""
_PR_SET_PDEATHSIG = 1


def _kernel_death_signal() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _poll_parent(parent_pid: int) -> None:
    while True:
        time.sleep(PARENT_POLL_S)
        if os.getppid() != parent_pid:
            os._exit(1)  # the parent is gone (we were re-parented): stop writing at once


def die_with_parent(parent_pid: int | None = None) -> None:
    """Make the calling process end when its parent (``parent_pid``, default the current parent) ends."""
    parent_pid = os.getppid() if parent_pid is None else int(parent_pid)
    _kernel_death_signal()
    if os.getppid() != parent_pid:  # the parent died before the death signal was armed
        os._exit(1)
    threading.Thread(target=_poll_parent, args=(parent_pid,), daemon=True, name="mdnex-parent-watch").start()
