"""Where a run's scratch files go: the companions' configs, state and flight logs, the SOC's
database, for as long as the run lasts.

In RAM (``/dev/shm``, a tmpfs) when the machine has one, else the system's temporary
directory. A companion fsyncs its signing state every few seconds, as it must on an aircraft
(a replayed packet must not be accepted after a power loss); on a disk each fsync blocks its
tick for milliseconds, and with it the whole lockstep, while on a tmpfs it returns at once.
What outlives the run (a recording, ``keep_dir``) goes where the caller says.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Optional

SHM = Path("/dev/shm")


def scratch_root() -> Path:
    """The directory scratch directories are made in."""
    if SHM.is_dir() and os.access(SHM, os.W_OK | os.X_OK):
        return SHM
    return Path(tempfile.gettempdir())


def scratch_dir(prefix: str, keep_dir: Optional[str | os.PathLike] = None) -> Path:
    """A new directory for one run: in ``keep_dir`` when given (kept), else under :func:`scratch_root`."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir=keep_dir if keep_dir is not None else scratch_root()))


__all__ = ["scratch_root", "scratch_dir"]
