"""The real companion process (``python -m companion --config FILE``) against
emulated hardware, in lockstep: the test owns simulation time and sends every
TICK, so no sleep decides an outcome (every wait is bounded).

Peers: ``hil.emulators.qtm_server.QtmServer`` (the companion's real ``qtm_rt``
client connects to it), ``hil.emulators.ppm_converter.PtyPpmConverter`` (the
PPM converter firmware behind a pty, checked for throttle), and pymavlink
peers on 127.0.0.1 UDP for the FC and the SOC, signed with a test key.
"""
from __future__ import annotations

import asyncio
import hashlib
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from companion.lockstep import LockstepDriver
from companion.mavlink.clearance import ClearanceCodec, GeoReference, TaxiClearance, Waypoint
from companion.mavlink.dialect import (CMD_CLEARANCE_REQUEST, CMD_PAUSE_CONTINUE, COMP_MISSIONPLANNER,
                                       COMP_ONBOARD_COMPUTER, clearance_ack, hold_command, mavlink,
                                       resume_command)
from companion.mavlink.mission_transfer import MissionDownloader, MissionUploader
from companion.mavlink.signing import SigningPolicy
from companion.mavlink.url import parse_link_url
from hil.emulators.ppm_converter import PtyPpmConverter
from hil.emulators.qtm_server import QtmServer

ROOT = Path(__file__).resolve().parents[2]
KEY = hashlib.sha256(b"safe-taxi companion process test").digest()
AIRCRAFT, FC_SYS, SOC_SYS = 3, 1, 250
T0_US = 1_700_000_000_000_000  # simulation start, Unix microseconds (fixed: reproducible)
TICK_US = 20_000  # 50 Hz ticks, one mocap frame each
GEO = GeoReference(40.4237, -86.9212, 180.0, 1.0)
IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
WALL_LIMIT_S = 45.0  # bounded: no single scenario may take longer


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class QtmThread:
    """QtmServer on its own asyncio loop in a thread; publish() is synchronous."""

    def __init__(self, bodies: list[str]) -> None:
        self.loop = asyncio.new_event_loop()
        self.server = QtmServer("127.0.0.1", 0, bodies)
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self.server.start(), self.loop).result(10)
        self.port = self.server.port

    def publish(self, frame: int, t_us: int, poses: dict) -> None:
        async def pub() -> int:
            return self.server.publish(frame, t_us, poses)

        asyncio.run_coroutine_threadsafe(pub(), self.loop).result(5)

    def wait_streaming(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.server.streaming_client_count >= 1:
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        try:
            asyncio.run_coroutine_threadsafe(self.server.stop(), self.loop).result(5)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5)
            self.loop.close()


class Peer:
    """A signed pymavlink peer listening on 127.0.0.1 (the companion sends to it)."""

    def __init__(self, name: str, system: int, component: int, key: bytes = KEY) -> None:
        self.conn = parse_link_url("udpin://127.0.0.1:0").open(source_system=system,
                                                               source_component=component)
        self.policy = SigningPolicy(key, link_name=name)
        self.policy.attach(self.conn)
        self.port = self.conn.port.getsockname()[1]
        self.got: list[Any] = []

    def drain(self) -> list[Any]:
        new = []
        while True:
            m = self.conn.recv_msg()
            if m is None:
                break
            if m.get_type() != "BAD_DATA":
                new.append(m)
        self.got.extend(new)
        return new

    def send(self, msg: Any) -> None:
        self.conn.mav.send(msg)

    def send_unsigned(self, msg: Any) -> None:
        enc = mavlink.MAVLink(None, self.conn.mav.srcSystem, self.conn.mav.srcComponent)
        self.conn.port.sendto(msg.pack(enc), self.companion_address)

    @property
    def companion_address(self) -> tuple[str, int]:
        return next(iter(self.conn.clients))

    def of(self, mtype: str, since: int = 0) -> list[Any]:
        return [m for m in self.got[since:] if m.get_type() == mtype]

    def nvf(self, name: str) -> list[float]:
        return [m.value for m in self.got if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name]

    def close(self) -> None:
        self.conn.close()


def write_config(tmp: Path, *, fc_port: int, soc_port: int, qtm_port: int, ppm_dev: str,
                 lockstep_port: int) -> Path:
    (tmp / "nv.key").write_text(KEY.hex() + "\n")
    os.chmod(tmp / "nv.key", 0o600)
    cfg = tmp / "nv3.toml"
    cfg.write_text(f"""
[aircraft]
id = "nv3"
system_id = {AIRCRAFT}
length = 0.5
radius = 0.2
speed = 0.4

[links]
fc = "udpout:127.0.0.1:{fc_port}"
soc = "udpout:127.0.0.1:{soc_port}"
mocap = "qtm://127.0.0.1:{qtm_port}?body=nv3"
actuators = "ppm:{ppm_dev}?baud=57600"
fc_system_id = {FC_SYS}
soc_system_id = {SOC_SYS}

[signing]
key_file = "nv.key"
state_file = "state/signing.json"

[geo]
lat = {GEO.lat0}
lon = {GEO.lon0}
alt = {GEO.h0}

[map]
east_min = -20.0
east_max = 20.0
north_min = -20.0
north_max = 20.0

[clock]
source = "lockstep://127.0.0.1:{lockstep_port}"

[failsafe]
step_deadline_s = 0.5

[obstacles]
box = 0.2

[log]
dir = "log"
""")
    return cfg


class Rig:
    def __init__(self, tmp: Path, soc_port: int | None = None) -> None:
        self.tmp = tmp
        self.k = 0
        self.frame = 0
        self.qtm = QtmThread(["nv3", "box", "stranger"])
        self.ppm = PtyPpmConverter(now=self.now)
        self.fc = Peer("fc", FC_SYS, 1)
        self.soc = Peer("soc", SOC_SYS, COMP_MISSIONPLANNER)
        self.lockstep_port = free_udp_port()
        self.cfg = write_config(tmp, fc_port=self.fc.port, soc_port=soc_port or self.soc.port, qtm_port=self.qtm.port,
                                ppm_dev=self.ppm.device, lockstep_port=self.lockstep_port)
        self.stderr = open(tmp / "stderr.txt", "wb")
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen([sys.executable, "-m", "companion", "--config", str(self.cfg)],
                                     cwd=str(tmp), env=env, stdout=subprocess.DEVNULL, stderr=self.stderr)
        self.driver = LockstepDriver("127.0.0.1", self.lockstep_port, timeout_s=10.0, resend_s=0.2)
        self.pose: Callable[[float], tuple] = lambda t: (0.0, 0.0)
        self.throttles: list[int] = []

    @property
    def t_us(self) -> int:
        return T0_US + self.k * TICK_US

    def now(self) -> float:
        return self.t_us / 1e6

    def tick(self, n: int = 1, before: Callable[[], None] | None = None) -> None:
        for _ in range(n):
            self.k += 1
            self.frame += 1
            poses: dict[str, Any] = {
                "box": ((8000.0, 8000.0, 0.0), IDENTITY),
                "stranger": ((-5000.0, 0.0, 0.0), IDENTITY),
            }
            pose = self.pose(self.now())
            if pose is not None:  # None: own body occluded (QTM sends NaN)
                poses["nv3"] = ((pose[0] * 1000, pose[1] * 1000, 0.0), IDENTITY)
            self.qtm.publish(self.frame, self.k * TICK_US, poses)
            if self.k % 25 == 0:  # 2 Hz heartbeats from FC and SOC
                self.fc.send(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                    mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 15, mavlink.MAV_STATE_ACTIVE, 3))
                self.soc.send(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
            if before is not None:
                before()
            self.driver.tick(self.t_us)
            self.fc.drain()
            self.soc.drain()
            self.ppm.poll()
            self.throttles.append(self.ppm.firmware.current_values(self.now())[0])

    def state(self) -> float | None:
        v = self.soc.nvf("state")
        return v[-1] if v else None

    def tick_until(self, cond: Callable[[], bool], max_ticks: int, before=None) -> bool:
        for _ in range(max_ticks):
            if cond():
                return True
            self.tick(1, before)
        return cond()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            return -999

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.driver.close()
        self.fc.close()
        self.soc.close()
        self.ppm.close()
        self.qtm.close()
        self.stderr.close()

    def start(self) -> None:
        self.driver.timeout_s = 40.0  # start-up (imports, solver set-up) before the first DONE
        self.tick(1)  # the first TICK sets the clock; the mocap client starts after it
        self.driver.timeout_s = 10.0
        assert self.qtm.wait_streaming(30), "companion never streamed from QTM:\n" + self.stderr_text()

    def stderr_text(self) -> str:
        self.stderr.flush()
        return (self.tmp / "stderr.txt").read_text(errors="replace")


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def upload(rig: Rig, clearance: TaxiClearance, *, bounds_check: bool = True) -> MissionUploader:
    items = ClearanceCodec(GEO).encode(clearance)
    up = MissionUploader(items, target_system=AIRCRAFT, target_component=COMP_ONBOARD_COMPUTER,
                         timeout=0.5)
    for m in up.start(rig.now()):
        rig.soc.send(m)
    seen = len(rig.soc.got)

    def feed() -> None:
        nonlocal seen
        for m in rig.soc.got[seen:]:
            for out in up.handle(m, rig.now()):
                rig.soc.send(out)
        seen = len(rig.soc.got)
        for out in up.poll(rig.now()):
            rig.soc.send(out)

    rig.tick_until(lambda: up.done or up.failed, 200, before=feed)
    return up


def test_companion_process_lockstep(rig: Rig):
    wall0 = time.monotonic()
    rig.start()
    # 1. mocap -> ready, clearance request
    rig.tick(50)
    assert rig.soc.of("HEARTBEAT"), rig.stderr_text()
    hb = rig.soc.of("HEARTBEAT")[-1]
    assert hb.get_srcComponent() == COMP_ONBOARD_COMPUTER and hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.get_signed()
    assert rig.state() == 1.0  # ready
    reqs = [m for m in rig.soc.of("COMMAND_LONG") if m.command == CMD_CLEARANCE_REQUEST]
    assert reqs and reqs[0].param1 == AIRCRAFT and reqs[0].target_system == SOC_SYS
    # telemetry >= 5 Hz in standard messages
    gpi = rig.soc.of("GLOBAL_POSITION_INT")
    assert len(gpi) >= 5
    assert abs(gpi[-1].lat / 1e7 - GEO.lat0) < 1e-6 and abs(gpi[-1].lon / 1e7 - GEO.lon0) < 1e-6
    assert rig.soc.of("LOCAL_POSITION_NED") and rig.soc.of("ATTITUDE")
    assert rig.fc.of("ODOMETRY") and rig.fc.of("HEARTBEAT")
    assert all(t == 1000 for t in rig.throttles[-10:])

    # 2. a clearance off the map is refused: MISSION_ACK error + STATUSTEXT, state kept
    epoch = rig.now()
    bad = TaxiClearance(AIRCRAFT, 1, epoch, (Waypoint(0, 0, 1.0), Waypoint(100.0, 0, 30.0)))
    up = upload(rig, bad)
    assert up.failed and up.result not in (None, mavlink.MAV_MISSION_ACCEPTED)
    texts = [m.text for m in rig.soc.of("STATUSTEXT")]
    assert any("clearance rejected" in t for t in texts), texts
    assert rig.state() == 1.0

    # 3. a valid clearance -> cleared; no motion before approval
    epoch = rig.now()
    good = TaxiClearance(AIRCRAFT, 2, epoch, (Waypoint(0, 0, 0.5), Waypoint(4.0, 0, 12.0),
                                              Waypoint(4.0, 3.0, 21.0)))
    up = upload(rig, good)
    assert up.done, up.error
    rig.tick(10)
    assert rig.state() == 2.0  # cleared, awaiting approval
    n = len(rig.throttles)
    rig.tick(50)
    assert all(t == 1000 for t in rig.throttles[n:]), "moved before approval"

    # a stock GCS can read the cleared route back
    dl = MissionDownloader(target_system=AIRCRAFT, target_component=COMP_ONBOARD_COMPUTER, timeout=0.5)
    for m in dl.start(rig.now()):
        rig.soc.send(m)
    seen = len(rig.soc.got)

    def feed_dl() -> None:
        nonlocal seen
        for m in rig.soc.got[seen:]:
            for out in dl.handle(m, rig.now()):
                rig.soc.send(out)
        seen = len(rig.soc.got)

    rig.tick_until(lambda: dl.done or dl.failed, 100, before=feed_dl)
    assert dl.done and ClearanceCodec(GEO).decode(dl.items).clearance_id == 2

    # 4. approval: COMMAND_ACK(ARM_AUTHORIZATION_REQUEST, ACCEPTED) -> taxiing, throttle above idle
    rig.soc.send(clearance_ack(mavlink.MAV_RESULT_ACCEPTED, target_system=AIRCRAFT,
                               target_component=COMP_ONBOARD_COMPUTER, validity_s=60))
    assert rig.tick_until(lambda: rig.state() == 3.0, 20), rig.soc.nvf("state")[-5:]
    n = len(rig.throttles)
    rig.tick(30)
    assert max(rig.throttles[n:]) > 1000, rig.throttles[n:]

    # 5. an unsigned HOLD is rejected (no ACK, still taxiing) and counted in telemetry
    rej0 = rig.soc.nvf("sig_rej")[-1]
    acks0 = len(rig.soc.got)
    rig.soc.send_unsigned(hold_command(AIRCRAFT))
    rig.tick(10)
    assert not [m for m in rig.soc.of("COMMAND_ACK", acks0) if m.command == CMD_PAUSE_CONTINUE]
    assert rig.state() == 3.0
    assert rig.soc.nvf("sig_rej")[-1] >= rej0 + 1

    # 6. a signed HOLD: COMMAND_ACK in the same tick, idle within one control period (0.1 s)
    since = len(rig.soc.got)
    rig.tick(1, before=lambda: rig.soc.send(hold_command(AIRCRAFT)))
    acks = [m for m in rig.soc.of("COMMAND_ACK", since) if m.command == CMD_PAUSE_CONTINUE]
    assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED and acks[0].target_system == SOC_SYS
    n = len(rig.throttles)
    rig.tick(5)
    assert rig.throttles[-1] == 1000, rig.throttles[n - 3:]
    assert rig.state() == 4.0  # holding
    # RESUME continues (approval kept)
    since = len(rig.soc.got)
    rig.tick(1, before=lambda: rig.soc.send(resume_command(AIRCRAFT)))
    acks = [m for m in rig.soc.of("COMMAND_ACK", since) if m.command == CMD_PAUSE_CONTINUE]
    assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.tick_until(lambda: rig.state() == 3.0, 10)

    # 7. garbage on the SOC link does not hurt
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for i in range(20):
            junk.sendto(os.urandom(40 + i) + b"\xfd\x09\x00\x00", rig.soc.companion_address)
    finally:
        junk.close()
    rig.tick(10)
    assert rig.proc.poll() is None and rig.state() == 3.0

    # 8. mocap stale (own body occluded) > 0.3 s -> failsafe, idle, STATUSTEXT; back + RESUME -> taxiing
    since = len(rig.soc.got)
    rig.pose = lambda t: None
    k0 = rig.k
    assert rig.tick_until(lambda: rig.state() == 6.0, 40)
    assert (rig.k - k0) * TICK_US / 1e6 <= 0.3 + 0.1 + 0.1 + 0.02  # timeout + control period + telemetry
    assert any("mocap_stale" in m.text for m in rig.soc.of("STATUSTEXT", since))
    rig.tick(5)
    assert rig.throttles[-1] == 1000
    rig.pose = lambda t: (0.0, 0.0)
    rig.tick(10)
    assert rig.state() == 6.0  # latched until an operator resumes
    since = len(rig.soc.got)
    rig.tick(1, before=lambda: rig.soc.send(resume_command(AIRCRAFT)))
    assert rig.tick_until(lambda: rig.state() == 3.0, 10), (
        [(m.command, m.result) for m in rig.soc.of("COMMAND_ACK", since)],
        [m.text for m in rig.soc.of("STATUSTEXT", since)])

    # 9. SIGTERM: safe command, exit 0, log closed
    rc = rig.stop()
    assert rc == 0, rig.stderr_text()
    rig.ppm.poll()
    assert rig.ppm.firmware.current_values(rig.now() + 0.05)[0] == 1000
    logs = list((rig.tmp / "log").glob("*.mcap"))
    assert logs
    from companion.flightlog import read_messages

    topics = {ch.topic for _s, ch, _m in read_messages(str(logs[0]))}
    assert {"/controller", "/actuators", "/signing"} <= topics, topics
    assert "rejected" in rig.stderr_text()
    assert time.monotonic() - wall0 < WALL_LIMIT_S


def test_bad_config_exits_2_with_one_line(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[aircraft]\nid = "nv1"\nsystem_id = 0\nlength = 0.5\nradius = 0.2\n')
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "companion", "--config", str(cfg)], env=env,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert str(cfg) in lines[0] and "aircraft.system_id" in lines[0] and "Traceback" not in p.stderr


class MavsdkGcs:
    """The real ``mavsdk`` package (ctypes binding of MAVSDK's C++ library) as a
    ground station listening on UDP, on its own asyncio loop in a thread."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.positions: list[Any] = []
        self.values: list[Any] = []
        self.system_info: dict[str, Any] = {}
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported by the test
            self.error = exc

    async def _main(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{self.port}")
            systems: list[Any] = []
            for _ in range(300):
                if self._stop.is_set():
                    return
                systems = await m.get_systems()
                if systems:
                    break
                await asyncio.sleep(0.05)
            if not systems:
                return
            s = systems[0]
            self.system_info = {"system_id": await s.get_system_id(), "components": await s.component_ids()}

            async def positions() -> None:
                async for p in TelemetryAsync(s).subscribe_position():
                    self.positions.append(p)

            async def values() -> None:
                async for msg in MavlinkDirectAsync(s).subscribe_message("NAMED_VALUE_FLOAT"):
                    self.values.append(msg)

            tasks = [asyncio.ensure_future(positions()), asyncio.ensure_future(values())]
            while not self._stop.is_set():
                await asyncio.sleep(0.05)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(10)


def test_mavsdk_reads_companion_telemetry(tmp_path):
    pytest.importorskip("mavsdk")
    port = free_udp_port()
    gcs = MavsdkGcs(port)
    rig = Rig(tmp_path, soc_port=port)
    try:
        rig.pose = lambda t: (1.5, -2.0)
        rig.start()
        ok = rig.tick_until(lambda: len(gcs.positions) >= 3 and any(
            '"name":"state"' in v.fields_json for v in gcs.values), 250)
        assert ok, (gcs.error, gcs.system_info, len(gcs.positions), len(gcs.values), rig.stderr_text())
        assert gcs.system_info["system_id"] == AIRCRAFT and COMP_ONBOARD_COMPUTER in gcs.system_info["components"]
        p = gcs.positions[-1]
        lat, lon = GEO.to_geodetic(1.5, -2.0)
        assert abs(p.latitude_deg - lat) < 2e-7 and abs(p.longitude_deg - lon) < 2e-7  # ~2 cm
        assert abs(p.absolute_altitude_m - GEO.h0) < 0.01
        # MAVSDK, as a GCS, sends its own unsigned requests to the companion: rejected and counted
        assert rig.stop() == 0
    finally:
        gcs.close()
        rig.close()
