"""The harness's children end with it, however it ends (``hil.processes.die_with_parent``)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from safetaxi.paths import program_env

# a "harness" that starts a long-lived child the way the harness starts a companion, prints the
# child's pid, and is then killed with SIGKILL (no finally, no clean-up of its own)
PARENT = """
import subprocess, sys, time
from hil.processes import die_with_parent
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], start_new_session=True,
                         preexec_fn=die_with_parent)
print(child.pid, flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie (ended, not yet reaped by init) is not alive
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_a_killed_harness_takes_its_children_with_it():
    parent = subprocess.Popen([sys.executable, "-c", PARENT], env=program_env(), stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=30)
    for _ in range(200):  # the kernel signals the child at once; it takes a moment to exit
        if not _alive(child):
            break
        time.sleep(0.05)
    assert not _alive(child)
