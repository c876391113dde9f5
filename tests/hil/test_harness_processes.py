"""The harness's children end with it, however it ends (``hil.processes.die_with_parent``)."""
from __future__ import annotations

import os
import select
import signal
import subprocess
import sys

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


def test_a_killed_harness_takes_its_children_with_it():
    parent = subprocess.Popen([sys.executable, "-c", PARENT], env=program_env(), stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    fd = os.pidfd_open(child)  # readable once the child has ended (it is not ours to wait for)
    try:
        assert select.select([fd], [], [], 0)[0] == []  # running while its parent runs
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        assert select.select([fd], [], [], 30)[0] == [fd]  # and ended with it
    finally:
        os.close(fd)
