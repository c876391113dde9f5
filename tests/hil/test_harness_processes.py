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


def test_lockstep_children_are_batch_scheduled_and_paced_ones_are_not():
    """An unpaced lockstep run's children are ``SCHED_BATCH``; a run paced to the wall clock keeps
    them ``SCHED_OTHER``, so a child woken for its deadline preempts a busy neighbour."""
    from hil.processes import die_with_parent, die_with_parent_batch

    for preexec, policy in ((die_with_parent_batch, os.SCHED_BATCH), (die_with_parent, os.SCHED_OTHER)):
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], preexec_fn=preexec)
        try:
            assert os.sched_getscheduler(child.pid) == policy
        finally:
            child.kill()
            child.wait(timeout=30)
