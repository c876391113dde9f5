"""What a HIL run may leave behind, for the tests that check it leaves nothing:
live processes, child processes of the test, temporary directories, open
sockets and pseudo-terminals of the test process."""
from __future__ import annotations

import glob
import os
from hil.scratch import scratch_root


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie is dead for our purposes only if reaped; the harness waits for its children
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def children() -> list[int]:
    me = os.getpid()
    out = []
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            with open(stat) as f:
                parts = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(parts[1]) == me:
            out.append(int(stat.split("/")[2]))
    return out


def hil_tmpdirs() -> set[str]:
    return set(glob.glob(os.path.join(scratch_root(), "safetaxi-hil-*")))


def open_endpoints() -> set[str]:
    """The test process's open sockets and ptys (``/proc/self/fd`` link targets)."""
    out = set()
    for fd in glob.glob("/proc/self/fd/*"):
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:") or target.startswith("/dev/pts/") or target == "/dev/ptmx":
            out.add(f"{os.path.basename(fd)}->{target}")
    return out
