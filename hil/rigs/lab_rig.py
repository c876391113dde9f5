"""One aircraft as a lab has it, in real time, for the stock tools (MAVProxy, MAVSDK) to look at.

* the QTM RT server emulation publishing the aircraft's body at 100 Hz;
* the autopilot emulator (ArduPilot Rover, component 1 of the aircraft's system,
  ``SYSID_MYGCS`` = that system: the companion is its RC source), signed with
  the aircraft's key, stepped every 5 ms on the monotonic clock;
* the real SOC process (``python -m soc``, monotonic clock) with its
  ``[mavlink] gcs`` output to each of ``soc_gcs_ports`` (127.0.0.1);
* the real companion process (monotonic clock) with a ``links.gcs`` link to each
  of ``companion_gcs_ports`` and RC-override actuators through the autopilot.

The aircraft's key file holds a passphrase (:data:`PASSPHRASE`): the format
MAVProxy takes (``signing key``, ``~/.mavproxy/signing.keys``).
:meth:`LabRig.wait` polls a condition with a bound; nothing here sleeps to decide
an outcome. ``close()`` stops what it started.
"""
from __future__ import annotations

import os
import re
from dataclasses import replace
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from safetaxi.constants import SOC_SYSTEM_ID
from safetaxi.files.accounts import add_account
from safetaxi.files.companion_config import AircraftConfig, FailsafeConfig, TelemetryConfig, lab_config
from safetaxi.files.soc_config import MapSource, loopback_config
from safetaxi.files.toml_write import dumps
from safetaxi.paths import program_env
from safetaxi.wire.actuator_url import parse_actuator_url
from safetaxi.wire.mavlink.signing import key_from_passphrase
from safetaxi.wire.mavlink.url import parse_link_url
from hil.emulators.flight_controller import MODE_MANUAL, FlightControllerEmulator
from hil.processes import stop_process_group
from hil.rigs.companion_rig import GEO, QtmThread, free_udp_port, rotation

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "fixtures" / "scenarios" / "paper_intersection.toml"
AIRCRAFT = "nv1"
SYSTEM_ID = 1
PASSPHRASE = "safetaxi-lab-nv1-passphrase"
_READY = re.compile(r"SOC console: (\S+)\s+MAVLink: udp port (\d+)")


class LabRig:
    def __init__(self, tmp: Path, *, soc_gcs_ports: tuple[int, ...] = (), companion_gcs_ports: tuple[int, ...] = (),
                 pose: tuple[float, float, float] = (1.0, 2.0, 0.0), telemetry_hz: float = 10.0,
                 odometry_hz: float = 30.0) -> None:
        self.tmp = Path(tmp)
        self.pose = pose
        self.key = key_from_passphrase(PASSPHRASE)
        self.soc_gcs_ports = tuple(soc_gcs_ports)
        self.companion_gcs_ports = tuple(companion_gcs_ports)
        self.telemetry_hz, self.odometry_hz = telemetry_hz, odometry_hz
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.procs: list[subprocess.Popen] = []
        self._files: list[Any] = []
        self.qtm: QtmThread | None = None
        self.fc: FlightControllerEmulator | None = None
        self.soc_port = 0
        self.fc_lock = threading.Lock()

    # ------------------------------------------------------------ set-up
    def start(self, timeout_s: float = 120.0) -> "LabRig":
        (self.tmp / "nv1.key").write_text(PASSPHRASE + "\n")
        os.chmod(self.tmp / "nv1.key", 0o600)
        self.qtm = QtmThread([AIRCRAFT])
        self.fc = FlightControllerEmulator(system_id=SYSTEM_ID, key=self.key, mode=MODE_MANUAL,
                                           params={"SYSID_MYGCS": float(SYSTEM_ID)})
        self._thread(self._run_fc, "fc-emulator")
        self._thread(self._run_qtm, "qtm-frames")
        self._start_soc(timeout_s)
        self._start_companion()
        if not self.qtm.wait_streaming(timeout_s):
            raise RuntimeError("the companion never streamed from QTM:\n" + self.stderr("companion"))
        return self

    def _thread(self, fn: Callable[[], None], name: str) -> None:
        th = threading.Thread(target=fn, name=name, daemon=True)
        th.start()
        self._threads.append(th)

    def _run_fc(self) -> None:
        assert self.fc is not None
        while not self._stop.is_set():
            with self.fc_lock:
                self.fc.step(time.monotonic())
            time.sleep(0.005)

    def _run_qtm(self) -> None:
        assert self.qtm is not None
        frame, t0 = 0, time.monotonic()
        while not self._stop.is_set():
            frame += 1
            x, y, th = self.pose
            try:
                self.qtm.publish(frame, int((time.monotonic() - t0) * 1e6),
                                 {AIRCRAFT: ((x * 1000, y * 1000, 0.0), rotation(th))})
            except Exception:
                if self._stop.is_set():
                    return
            self._stop.wait(max(0.0, t0 + frame * 0.01 - time.monotonic()))

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        out = open(self.tmp / f"{name}.out", "wb")
        err = open(self.tmp / f"{name}.err", "wb")
        self._files += [out, err]
        p = subprocess.Popen([sys.executable, "-m", *args], cwd=str(self.tmp), env=program_env(),
                             stdin=subprocess.DEVNULL, stdout=out, stderr=err, start_new_session=True)
        self.procs.append(p)
        return p

    def stderr(self, name: str) -> str:
        p = self.tmp / f"{name}.err"
        return p.read_text(errors="replace")[-3000:] if p.exists() else ""

    def _start_soc(self, timeout_s: float) -> None:
        add_account(self.tmp / "accounts.json", "lab", "viewer", "lab-viewer-password")
        gcs = tuple(parse_link_url(f"udpout:127.0.0.1:{p}") for p in self.soc_gcs_ports)
        cfg = loopback_config([(AIRCRAFT, SYSTEM_ID, "nv1.key")], geo=GEO, map=MapSource(scenario=SCENARIO),
                              system_id=SOC_SYSTEM_ID, gcs=gcs)
        (self.tmp / "soc.toml").write_text(dumps(cfg, header="hil/rigs/lab_rig.py"))
        p = self._spawn("soc", ["soc", "soc.toml"])
        end = time.monotonic() + timeout_s
        while True:
            m = _READY.search((self.tmp / "soc.out").read_text(errors="replace"))
            if m:
                self.soc_port = int(m.group(2))
                return
            if p.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"the SOC did not start: {self.stderr('soc')}")
            time.sleep(0.05)

    def _start_companion(self) -> None:
        assert self.qtm is not None and self.fc is not None
        gcs = tuple(parse_link_url(f"udpout:127.0.0.1:{p}") for p in self.companion_gcs_ports)
        cfg = lab_config(aircraft=AircraftConfig(id=AIRCRAFT, system_id=SYSTEM_ID, length=0.5, radius=0.2),
                         fc_port=self.fc.port, soc_port=self.soc_port, qtm_port=self.qtm.port, ppm_device="",
                         clock="monotonic", key_file="nv1.key", obstacles={}, geo=GEO, map=None,
                         failsafe=FailsafeConfig(step_deadline_s=0.5),
                         telemetry=TelemetryConfig(rate_hz=self.telemetry_hz, odometry_hz=self.odometry_hz))
        cfg = replace(cfg, links=replace(cfg.links, gcs=gcs, actuators=parse_actuator_url("mavlink-rc:")))
        (self.tmp / "nv1.toml").write_text(dumps(cfg, header="hil/rigs/lab_rig.py"))
        self._spawn("companion", ["companion", "--config", "nv1.toml"])

    # ------------------------------------------------------------ use
    @staticmethod
    def wait(cond: Callable[[], Any], timeout_s: float, poll_s: float = 0.05) -> Any:
        end = time.monotonic() + timeout_s
        while True:
            v = cond()
            if v or time.monotonic() > end:
                return v
            time.sleep(poll_s)

    def close(self) -> None:
        self._stop.set()
        for p in reversed(self.procs):
            stop_process_group(p)
        for th in self._threads:
            th.join(5)
        for part in (self.fc, self.qtm):
            if part is not None:
                try:
                    part.close()
                except Exception:
                    pass
        for f in self._files:
            f.close()


__all__ = ["LabRig", "AIRCRAFT", "SYSTEM_ID", "PASSPHRASE", "free_udp_port"]
