"""A supervised child's tie to its supervisor, in a module with no imports to speak of: every
process runs it first thing."""

from __future__ import annotations

import ctypes
import os
import signal

PARENT_ENV = "HTNLIFT_SUPERVISOR_PID"  # set for children: they die with this process


def die_with_supervisor() -> None:
    """In a child the supervisor started: be killed when it dies (PR_SET_PDEATHSIG), and exit
    now if it died already. Set by the child itself at start (no preexec_fn, which is unsafe in
    a process with threads)."""
    parent = os.environ.pop(PARENT_ENV, "")
    if not parent.isdigit():
        return
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # the supervisor died before the call above
        os._exit(1)
