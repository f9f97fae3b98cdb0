"""Process lifetime helpers that need neither ROS nor the numerical core.

Used by the nodes (``nodes/common/process.follow_parent``: a node started by a script ends
with the script) and by the sweep's pool workers (``cli/sweep.py``: a worker ends with its
sweep).
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys

__all__ = ["end_with_parent"]

_PR_SET_PDEATHSIG = 1


def end_with_parent(parent_pid: int) -> bool:
    """Have the kernel send this process SIGTERM when its parent dies, even by SIGKILL
    (Linux ``prctl(PR_SET_PDEATHSIG)``). ``parent_pid`` is the parent this process was started
    by: if it is already gone (it died before the prctl took effect, and the process was
    re-parented), the SIGTERM is sent at once. Returns False where the call is not available
    (not Linux, no libc), True otherwise."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if parent_pid and os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)
    return True
