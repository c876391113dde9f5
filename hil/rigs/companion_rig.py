"""Peers of the real companion process, shared by its process tests and by
``safetaxi bench companion``.

* :class:`QtmThread` -- :class:`hil.emulators.qtm_server.QtmServer` on its own
  asyncio loop in a daemon thread (``publish`` is synchronous and thread-safe);
* :class:`Peer` -- a MAVLink 2 signed pymavlink peer listening on 127.0.0.1
  UDP (the companion's ``udpout:`` link sends to it), with the bad-input
  senders the security tests need (unsigned, wrong key, MAVLink 1, captured
  bytes for replay);
* :func:`write_config` -- a companion TOML config for these peers;
* :class:`Rig` -- the whole lockstep set-up: QTM server, PTY PPM converter,
  FC and SOC peers, the companion process and a ``LockstepDriver``; the test
  owns simulation time, so no sleep decides an outcome (every wait is bounded);
* clearance helpers: :func:`upload`, :func:`download`, :func:`approve`,
  :func:`start_taxiing`.

Everything here closes what it opened (``close()`` is idempotent) and never
waits without a bound.
"""
from __future__ import annotations

import asyncio
import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping

from safetaxi.constants import LAB_ORIGIN, RIG_TICK_US, SIM_START_US, SOC_SYSTEM_ID
from safetaxi.files.companion_config import COMPANION, AircraftConfig, FailsafeConfig, lab_config
from safetaxi.files.toml_write import dumps, merged, to_toml
from safetaxi.paths import program_env
from safetaxi.wire.lockstep import LockstepDriver
from safetaxi.wire.mavlink.clearance import ClearanceCodec, GeoReference, MapBounds, TaxiClearance
from safetaxi.wire.mavlink.dialect import (COMP_MISSIONPLANNER, COMP_ONBOARD_COMPUTER, clearance_ack,
                                       mavlink)
from safetaxi.wire.mavlink.mission_transfer import MissionDownloader, MissionUploader
from safetaxi.wire.mavlink.signing import SigningPolicy
from safetaxi.wire.mavlink.url import parse_link_url
from hil.emulators.ppm_converter import PtyPpmConverter
from hil.emulators.qtm_server import QtmServer
from hil.ports import free_udp_port

KEY = hashlib.sha256(b"safe-taxi companion process test").digest()
WRONG_KEY = hashlib.sha256(b"not the aircraft's key").digest()
GEO = GeoReference(*LAB_ORIGIN, 1.0)
IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def rotation(theta: float) -> tuple:
    """Body -> ENU rotation of a body at heading ``theta`` (rad, CCW from East)."""
    import math

    c, s = math.cos(theta), math.sin(theta)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


# ---------------------------------------------------------------- QTM
class QtmThread:
    """QtmServer on its own asyncio loop in a thread; publish() is synchronous."""

    def __init__(self, bodies: list[str], *, frequency_hz: float = 100.0) -> None:
        self.loop = asyncio.new_event_loop()
        self.server = QtmServer("127.0.0.1", 0, bodies, frequency_hz=frequency_hz)
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True, name="qtm-server")
        self.thread.start()
        self._closed = False
        try:
            asyncio.run_coroutine_threadsafe(self.server.start(), self.loop).result(10)
        except BaseException:
            self.close()
            raise
        self.port = self.server.port

    def call(self, fn: Callable[[], Any], timeout: float = 5.0) -> Any:
        """Run ``fn()`` on the server's loop and return its result (bounded)."""
        async def run() -> Any:
            return fn()

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(timeout)

    def publish(self, frame: int, t_us: int, poses: Mapping[str, Any]) -> int:
        return self.call(lambda: self.server.publish(frame, t_us, poses))

    def wait_streaming(self, timeout: float, n: int = 1) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.server.streaming_client_count >= n:
                return True
            time.sleep(0.02)
        return False

    def wait_no_clients(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.server.client_count == 0:
                return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self.loop.is_running():
                asyncio.run_coroutine_threadsafe(self.server.stop(), self.loop).result(5)
        except Exception:
            pass
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5)
            if not self.thread.is_alive():
                self.loop.close()


# ---------------------------------------------------------------- MAVLink
def fc_heartbeat() -> Any:
    """An armed ArduPilot rover's HEARTBEAT (mode 15 = GUIDED)."""
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
        mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 15, mavlink.MAV_STATE_ACTIVE, 3)


def soc_heartbeat() -> Any:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3)


class Peer:
    """A signed pymavlink peer listening on 127.0.0.1 (the companion sends to it)."""

    def __init__(self, name: str, system: int, component: int, key: bytes = KEY) -> None:
        self.name = name
        self.conn = parse_link_url("udpin://127.0.0.1:0").open(source_system=system,
                                                               source_component=component)
        try:
            self.policy = SigningPolicy(key, link_name=name)
            self.policy.attach(self.conn)
            self.port = self.conn.port.getsockname()[1]
        except BaseException:
            self.conn.close()
            raise
        self.got: list[Any] = []
        #: receive time (time.monotonic()) of each message in ``got``
        self.times: list[float] = []
        self._last_addr: tuple[str, int] | None = None

    def fileno(self) -> int:
        return self.conn.port.fileno()

    def drain(self) -> list[Any]:
        new = []
        while True:
            try:
                m = self.conn.recv_msg()
            except Exception:  # a parse error on our side must not end a test run
                continue
            if m is None:
                break
            if m.get_type() != "BAD_DATA":
                new.append(m)
        now = time.monotonic()
        self.got.extend(new)
        self.times.extend([now] * len(new))
        return new

    def send(self, msg: Any) -> None:
        self.conn.mav.send(msg)

    @property
    def companion_address(self) -> tuple[str, int]:
        """The address the companion sends from (the most recent one seen)."""
        last = getattr(self.conn, "last_address", None)
        clients = self.conn.clients
        if last in clients:
            return last
        return next(iter(clients))

    def forget_clients(self) -> None:
        """Drop the addresses seen so far (a restarted companion sends from a new port)."""
        self.conn.clients.clear()
        self.conn.clients_last_alive.clear()

    def _encoder(self) -> Any:
        return mavlink.MAVLink(None, self.conn.mav.srcSystem, self.conn.mav.srcComponent)

    def send_raw(self, data: bytes) -> None:
        self.conn.port.sendto(bytes(data), self.companion_address)

    def send_unsigned(self, msg: Any) -> bytes:
        buf = msg.pack(self._encoder())
        self.send_raw(buf)
        return bytes(buf)

    def send_mavlink1(self, msg: Any) -> bytes:
        buf = msg.pack(self._encoder(), force_mavlink1=True)
        self.send_raw(buf)
        return bytes(buf)

    def send_wrong_key(self, msg: Any, key: bytes = WRONG_KEY) -> bytes:
        """Signed, but with another key (timestamp current, so only the key is wrong)."""
        enc = self._encoder()
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = self.conn.mav.signing.link_id
        enc.signing.timestamp = self.conn.mav.signing.timestamp + 1
        buf = msg.pack(enc)
        self.send_raw(buf)
        return bytes(buf)

    def send_captured(self, msg: Any) -> bytes:
        """Send ``msg`` signed with our key and return the exact bytes (for a replay)."""
        mav = self.conn.mav
        buf = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        self.send_raw(buf)
        return buf

    def of(self, mtype: str, since: int = 0) -> list[Any]:
        return [m for m in self.got[since:] if m.get_type() == mtype]

    def nvf(self, name: str, since: int = 0) -> list[float]:
        return [m.value for m in self.got[since:] if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name]

    def texts(self, since: int = 0) -> list[str]:
        return [m.text for m in self.of("STATUSTEXT", since)]

    def acks(self, command: int, since: int = 0) -> list[Any]:
        return [m for m in self.of("COMMAND_ACK", since) if m.command == command]

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:
            pass


# ---------------------------------------------------------------- config
def write_config(tmp: Path, *, name: str = "nv3", system_id: int = 3, fc_port: int | None,
                 soc_port: int, qtm_port: int, ppm_dev: str, clock: str,
                 obstacles: Mapping[str, float] | None = None, key: bytes = KEY,
                 overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Path:
    """Write ``<tmp>/<name>.toml`` (+ key file) for a companion talking to these peers.

    ``overrides``: ``{section: {key: value}}`` (TOML values) put over the choices below; the
    result is checked here (a bad override fails the test at once, naming the key).
    """
    (tmp / "nv.key").write_text(key.hex() + "\n")
    os.chmod(tmp / "nv.key", 0o600)
    cfg = lab_config(aircraft=AircraftConfig(id=name, system_id=system_id, length=0.5, radius=0.2, speed=0.4),
                     fc_port=fc_port, soc_port=soc_port, qtm_port=qtm_port, ppm_device=ppm_dev, clock=clock,
                     key_file="nv.key", obstacles=obstacles if obstacles is not None else {"box": 0.2}, geo=GEO,
                     map=MapBounds(-20.0, 20.0, -20.0, 20.0),
                     failsafe=FailsafeConfig(step_deadline_s=0.5))
    path = tmp / f"{name}.toml"
    checked = COMPANION.parse(merged(to_toml(cfg), overrides), path)
    path.write_text(dumps(checked))
    return path


# ---------------------------------------------------------------- process
class CompanionProcess:
    """``python -m companion --config FILE`` with stderr captured to a file."""

    def __init__(self, cfg: Path, cwd: Path, stderr_path: Path, env: Mapping[str, str] | None = None) -> None:
        self.stderr_path = stderr_path
        self._err = open(stderr_path, "ab")
        e = program_env(env)
        self.t_spawn = time.monotonic()
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "companion", "--config", str(cfg)],
                                         cwd=str(cwd), env=e, stdout=subprocess.DEVNULL, stderr=self._err)
        except BaseException:
            self._err.close()
            raise

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def terminate(self, timeout: float = 15.0) -> int:
        """SIGTERM and wait (bounded); kill after ``timeout``: returns -999 then."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return -999

    def kill(self) -> int | None:
        """SIGKILL (kill -9) and reap (bounded)."""
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            return self.proc.wait(10)
        except subprocess.TimeoutExpired:
            return None

    def stderr_text(self) -> str:
        try:
            self._err.flush()
        except ValueError:
            pass
        return self.stderr_path.read_text(errors="replace")

    def close(self) -> None:
        self.kill()
        self._err.close()


# ---------------------------------------------------------------- lockstep rig
class Rig:
    """QTM + PPM + FC/SOC peers + the companion process, in lockstep.

    ``pose(t)``: the own body's pose ``(east, north[, theta])`` in metres at
    simulation time ``t`` (Unix s), or ``None`` for occluded. ``others(t)``:
    the other bodies' poses ``{name: (pos_mm, R)}`` (default: ``box`` and the
    unknown ``stranger`` far away). ``fc_alive`` / ``soc_alive``: send the
    2 Hz heartbeats of that peer.
    """

    AIRCRAFT = 3
    NAME = "nv3"

    def __init__(self, tmp: Path, soc_port: int | None = None, *,
                 overrides: Mapping[str, Mapping[str, Any]] | None = None,
                 obstacles: Mapping[str, float] | None = None,
                 bodies: list[str] | None = None) -> None:
        self.tmp = tmp
        self.k = 0
        self.frame = 0
        self.pose: Callable[[float], Any] = lambda t: (0.0, 0.0)
        self.others: Callable[[float], dict] = lambda t: {
            "box": ((8000.0, 8000.0, 0.0), IDENTITY),
            "stranger": ((-5000.0, 0.0, 0.0), IDENTITY),
        }
        self.fc_alive = True
        self.soc_alive = True
        self.throttles: list[int] = []
        self.qtm = self.ppm = self.fc = self.soc = self.driver = self.proc = None  # type: ignore[assignment]
        self.loop = asyncio.new_event_loop()  # the driver's (the rig itself is blocking)
        self._closed = False
        try:
            self.qtm = QtmThread(bodies or [self.NAME, "box", "stranger"])
            self.ppm = PtyPpmConverter(now=self.now)
            self.fc = Peer("fc", self.AIRCRAFT, 1)  # the autopilot: component 1 of the aircraft's system
            self.soc = Peer("soc", SOC_SYSTEM_ID, COMP_MISSIONPLANNER)
            self.lockstep_port = free_udp_port()
            self.cfg = write_config(tmp, name=self.NAME, system_id=self.AIRCRAFT, fc_port=self.fc.port,
                                    soc_port=soc_port or self.soc.port, qtm_port=self.qtm.port,
                                    ppm_dev=self.ppm.device, clock=f"lockstep://127.0.0.1:{self.lockstep_port}",
                                    obstacles=obstacles, overrides=overrides)
            self._spawn()
        except BaseException:
            self.close()
            raise

    def _spawn(self) -> None:
        self.proc = CompanionProcess(self.cfg, self.tmp, self.tmp / "stderr.txt")
        self.driver = LockstepDriver([("127.0.0.1", self.lockstep_port)], timeout_s=10.0, resend_s=0.2)
        self.loop.run_until_complete(self.driver.open())

    @property
    def t_us(self) -> int:
        return SIM_START_US + self.k * RIG_TICK_US

    def now(self) -> float:
        return self.t_us / 1e6

    def tick(self, n: int = 1, before: Callable[[], None] | None = None) -> None:
        for _ in range(n):
            self.k += 1
            self.frame += 1
            t = self.now()
            poses: dict[str, Any] = dict(self.others(t))
            pose = self.pose(t)
            if pose is not None:  # None: own body occluded (QTM sends NaN)
                theta = pose[2] if len(pose) > 2 else 0.0
                poses[self.NAME] = ((pose[0] * 1000, pose[1] * 1000, 0.0), rotation(theta))
            self.qtm.publish(self.frame, self.k * RIG_TICK_US, poses)
            if self.k % 25 == 0:  # 2 Hz heartbeats from FC and SOC
                if self.fc_alive:
                    self.fc.send(fc_heartbeat())
                if self.soc_alive:
                    self.soc.send(soc_heartbeat())
            if before is not None:
                before()
            self.loop.run_until_complete(self.driver.tick(self.t_us))
            self.fc.drain()
            self.soc.drain()
            self.ppm.poll()
            self.throttles.append(self.ppm.firmware.current_values(self.now())[0])

    def channels(self) -> tuple[int, ...]:
        """The converter's TAERM values now (after the last poll)."""
        return tuple(self.ppm.firmware.current_values(self.now()))

    def state(self) -> float | None:
        v = self.soc.nvf("state")
        return v[-1] if v else None

    def tick_until(self, cond: Callable[[], bool], max_ticks: int, before=None) -> bool:
        for _ in range(max_ticks):
            if cond():
                return True
            self.tick(1, before)
        return cond()

    def start(self) -> None:
        # start-up before the first DONE: imports, solver set-up and, with a cold compile
        # cache, compiling the MPC (measured 13 s idle, up to ~50 s on a loaded 2-core machine)
        self.driver.timeout_s = 120.0
        self.tick(1)  # the first TICK sets the clock; the mocap client starts after it
        self.driver.timeout_s = 10.0
        assert self.qtm.wait_streaming(30), "companion never streamed from QTM:\n" + self.stderr_text()

    def restart(self, *, kill: bool = True) -> None:
        """Stop the companion (``kill -9`` or SIGTERM) and start it again with the
        same config and state directory; simulation time goes on."""
        if kill:
            self.proc.kill()
        else:
            self.proc.terminate()
        self.proc.close()
        self.driver.close()
        assert self.qtm.wait_no_clients(10), "the old companion's QTM connection did not close"
        self.fc.drain()
        self.soc.drain()
        self.fc.forget_clients()
        self.soc.forget_clients()
        self._spawn()
        self.start()

    def stop(self) -> int:
        return self.proc.terminate()

    def stderr_text(self) -> str:
        return self.proc.stderr_text() if self.proc is not None else ""

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for part in (self.proc, self.driver, self.fc, self.soc, self.ppm, self.qtm):
            if part is not None:
                try:
                    part.close()
                except Exception:
                    pass
        self.loop.close()


# ---------------------------------------------------------------- clearance
def _transfer(rig: Rig, machine, max_ticks: int):
    """Drive a mission-protocol state machine against the companion, ticking until it ends (bounded)."""
    for m in machine.start(rig.now()):
        rig.soc.send(m)
    seen = len(rig.soc.got)

    def feed() -> None:
        nonlocal seen
        for m in rig.soc.got[seen:]:
            for out in machine.handle(m, rig.now()):
                rig.soc.send(out)
        seen = len(rig.soc.got)
        for out in machine.poll(rig.now()):
            rig.soc.send(out)

    rig.tick_until(lambda: machine.done or machine.failed, max_ticks, before=feed)
    return machine


def upload(rig: Rig, clearance: TaxiClearance, *, max_ticks: int = 200) -> MissionUploader:
    """Upload a clearance over the mission protocol."""
    items = ClearanceCodec(GEO).encode(clearance)
    return _transfer(rig, MissionUploader(items, target_system=rig.AIRCRAFT, target_component=COMP_ONBOARD_COMPUTER,
                                          timeout=0.5), max_ticks)


def download(rig: Rig, *, max_ticks: int = 100) -> MissionDownloader:
    """Read the held clearance back as a stock GCS does."""
    return _transfer(rig, MissionDownloader(target_system=rig.AIRCRAFT, target_component=COMP_ONBOARD_COMPUTER,
                                            timeout=0.5), max_ticks)


def approve(rig: Rig, validity_s: int = 60) -> None:
    rig.soc.send(clearance_ack(mavlink.MAV_RESULT_ACCEPTED, target_system=rig.AIRCRAFT,
                               target_component=COMP_ONBOARD_COMPUTER, validity_s=validity_s))


def start_taxiing(rig: Rig, clearance: TaxiClearance, max_ticks: int = 50) -> None:
    """Upload ``clearance``, approve it and tick until the companion reports taxiing."""
    up = upload(rig, clearance)
    assert up.done, (up.error, rig.soc.texts())
    rig.tick(5)
    approve(rig)
    assert rig.tick_until(lambda: rig.state() == 3.0, max_ticks), (rig.soc.nvf("state")[-5:], rig.soc.texts())


__all__ = ["KEY", "WRONG_KEY", "GEO", "IDENTITY",
           "free_udp_port", "rotation", "QtmThread", "fc_heartbeat", "soc_heartbeat", "Peer",
           "write_config", "CompanionProcess", "Rig", "upload", "download", "approve", "start_taxiing"]
