"""The programs the harness runs, as processes: starting a companion, stopping it, and
stopping whatever it forked with it.

Each child runs in its own process group (``start_new_session=True``), so a stop or a
kill reaches everything it started, and is told to end (SIGTERM) when the harness process
ends, however it ends (Linux's parent-death signal, :func:`die_with_parent`): a harness
killed mid-run, or a campaign worker cancelled with it, leaves no companion waiting for
ticks that never come. Bounds on the wall clock here are bounds on a
process that must answer (start-up, a tick), never what decides a result.
"""
from __future__ import annotations

import asyncio
import ctypes
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Optional

from safetaxi.core.scenario import Scenario
from safetaxi.paths import program_env

from .scenario_run import CompanionSetup, companion_config

STARTUP_TIMEOUT_S = 120.0  # wall: imports + solver set-up of every companion on a loaded machine
TICK_TIMEOUT_S = 20.0  # wall: one tick of every companion


class HarnessError(RuntimeError):
    """A program the harness runs failed or did not answer in time."""


_PR_SET_PDEATHSIG = 1  # prctl(2)
try:  # resolved here, not in the forked child (no dynamic loading between fork and exec)
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):
    _prctl = None


def die_with_parent() -> None:
    """In a child between fork and exec: SIGTERM when the parent ends (Linux; elsewhere a no-op)."""
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def die_with_parent_batch() -> None:
    """:func:`die_with_parent`, scheduled as ``SCHED_BATCH``: for an unpaced lockstep run, where
    a child woken by each write of a tick would otherwise preempt the harness before it has
    sent the rest of the tick. Never for a paced run: there the wall clock is the deadline, and
    a batch process woken gives the CPU no priority over a busy neighbour."""
    die_with_parent()
    os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))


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


@dataclass
class CompanionProc:
    """One running ``python -m companion``, its stderr in a file of its state directory."""

    aircraft: str
    setup: CompanionSetup
    proc: subprocess.Popen
    stderr_path: Path
    stderr_file: IO[bytes]
    addr: tuple[str, int]  # its lockstep address

    @property
    def log_dir(self) -> Path:
        """Its flight logs (a restart adds files to the same directory)."""
        return self.setup.dir / "log"

    def stderr_tail(self, n: int = 2000) -> str:
        try:
            self.stderr_file.flush()
            return self.stderr_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def kill(self) -> None:
        """SIGKILL of its group (a fault: no shutdown of its own), reaped at once."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            raise HarnessError(f"companion {self.aircraft} (pid {self.proc.pid}) survived SIGKILL") from None
        self.stderr_file.close()

    def close(self) -> None:
        """Stop the process and whatever it left in its group (SIGTERM, then SIGKILL)."""
        stop_process_group(self.proc)
        try:
            self.stderr_file.close()
        except Exception:
            pass


def start_companion(scenario: Scenario, setup: CompanionSetup, key: bytes, *, paced: bool = False) -> CompanionProc:
    """``python -m companion`` with the harness's generated config, in its own process group
    (``paced``: the run keeps to the wall clock, see :func:`die_with_parent_batch`).

    Writes the key file and the config into ``setup.dir`` (the process's
    working directory: its signing state and flight log end up there)."""
    setup.key_file.write_text(key.hex() + "\n")
    os.chmod(setup.key_file, 0o600)
    (setup.dir / f"{setup.aircraft.id}.toml").write_text(companion_config(scenario, setup))
    return spawn_companion(setup, paced=paced)


def spawn_companion(setup: CompanionSetup, *, paced: bool = False) -> CompanionProc:
    """``python -m companion`` with the config already in ``setup.dir`` (a restart: the same
    config and state dir; stderr appended, so a restart's output follows the killed process's)."""
    d = setup.dir
    err_path = d / "stderr.txt"
    err = open(err_path, "ab")
    proc = subprocess.Popen([sys.executable, "-m", "companion", "--config", str(d / f"{setup.aircraft.id}.toml")],
                            cwd=str(d), env=program_env(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=err, start_new_session=True,
                            preexec_fn=die_with_parent if paced else die_with_parent_batch)
    return CompanionProc(setup.aircraft.id, setup, proc, err_path, err, ("127.0.0.1", setup.lockstep_port))


async def stop_companions(comps: list[CompanionProc], timeout_s: float = 20.0) -> dict[str, Optional[int]]:
    """SIGTERM every companion (its shutdown sends the safe command), then wait; exit codes (None: still running)."""
    for c in comps:
        if c.proc.poll() is None:
            try:
                os.killpg(c.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    codes: dict[str, Optional[int]] = {}
    end = time.monotonic() + timeout_s
    for c in comps:
        while c.proc.poll() is None and time.monotonic() < end:
            await asyncio.sleep(0.02)
        codes[c.aircraft] = c.proc.poll()
    return codes


__all__ = ["HarnessError", "die_with_parent", "die_with_parent_batch", "STARTUP_TIMEOUT_S", "TICK_TIMEOUT_S", "stop_process_group",
           "CompanionProc", "start_companion", "spawn_companion", "stop_companions"]
