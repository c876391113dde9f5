"""A `safetaxi hil run` process a test drives: the console address it prints, and its end."""
from __future__ import annotations

import os
import re
import select
import signal
import subprocess
import time


def console_url(proc: subprocess.Popen, timeout_s: float) -> str:
    """Read the harness's stderr until it prints the console's address."""
    end, buf = time.monotonic() + timeout_s, b""
    while time.monotonic() < end:
        r, _, _ = select.select([proc.stderr], [], [], 1.0)
        if r:
            chunk = os.read(proc.stderr.fileno(), 4096)
            if not chunk:
                break
            buf += chunk
            m = re.search(rb"SOC console: (\S+)", buf)
            if m:
                return m.group(1).decode()
        elif proc.poll() is not None:
            break
    raise AssertionError(f"no console address from the harness: {buf.decode(errors='replace')[-2000:]}")


def interrupt(proc: subprocess.Popen) -> None:
    """Ctrl-C, if it still runs: the harness stops every process it started (each in a session
    of its own, so a kill of this one would leave them running); a kill only if it hangs."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate(timeout=30)
