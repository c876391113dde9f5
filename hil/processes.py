"""Stopping what the harness started: each child runs in its own process group
(``start_new_session=True``), so whatever it forked goes with it."""
from __future__ import annotations

import os
import signal
import subprocess
from typing import Optional


def stop_process_group(proc: subprocess.Popen, grace_s: float = 5.0) -> Optional[int]:
    """SIGTERM the group (the program's own shutdown: safe commands, logs closed), wait up to
    ``grace_s``, then SIGKILL whatever is left in the group. Returns the process's exit status
    (its own, from before the SIGKILL, when it ended in time)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            pass
    code = proc.poll()
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        pass
    return code


__all__ = ["stop_process_group"]
