"""The real companion process (``python -m companion --config FILE``) against
emulated hardware, in lockstep: the test owns simulation time and sends every
TICK, so no sleep decides an outcome (every wait is bounded).

Peers: ``hil.emulators.qtm_server.QtmServer`` (the companion's real ``qtm_rt``
client connects to it), ``hil.emulators.ppm_converter.PtyPpmConverter`` (the
PPM converter firmware behind a pty, checked for throttle), and pymavlink
peers on 127.0.0.1 UDP for the FC and the SOC, signed with a test key (the
shared peers live in ``hil.rigs.companion_rig``; failsafes and signing at process level are
in ``test_process_failsafes.py`` and ``test_process_security.py``).
"""
from __future__ import annotations

import asyncio
import math
import os
import socket
import subprocess
import sys
import threading
import time
from typing import Any

import pytest

from safetaxi.wire.mavlink.clearance import ClearanceCodec, TaxiClearance, Waypoint
from safetaxi.wire.mavlink.dialect import (CMD_CLEARANCE_REQUEST, CMD_PAUSE_CONTINUE, COMP_ONBOARD_COMPUTER,
                                       clearance_ack, hold_command, mavlink, resume_command)
from hil.rigs.companion_rig import GEO, Rig, download, free_udp_port, upload
from safetaxi.constants import RIG_TICK_US, SOC_SYSTEM_ID
from safetaxi.paths import program_env

AIRCRAFT = Rig.AIRCRAFT
WALL_LIMIT_S = 45.0  # bounded: no single scenario may take longer


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def test_companion_process_lockstep(rig: Rig):
    wall0 = time.monotonic()
    rig.start()
    # 1. mocap -> ready, clearance request
    rig.tick(50)
    assert rig.soc.of("HEARTBEAT"), rig.stderr_text()
    hb = [m for m in rig.soc.of("HEARTBEAT") if m.get_srcComponent() == COMP_ONBOARD_COMPUTER][-1]
    assert hb.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    # one system: the autopilot's heartbeat (component 1 of the aircraft's system) routed to the SOC
    assert any(m.get_srcSystem() == AIRCRAFT and m.get_srcComponent() == 1 and m.get_signed()
               for m in rig.soc.of("HEARTBEAT"))
    assert hb.get_signed()
    assert rig.state() == 1.0  # ready
    reqs = [m for m in rig.soc.of("COMMAND_LONG") if m.command == CMD_CLEARANCE_REQUEST]
    assert reqs and reqs[0].param1 == AIRCRAFT and reqs[0].target_system == SOC_SYSTEM_ID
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
    assert math.isnan(rig.soc.nvf("clearance")[-1])  # its telemetry names no clearance held

    # 3. a valid clearance -> cleared; no motion before approval
    epoch = rig.now()
    good = TaxiClearance(AIRCRAFT, 2, epoch, (Waypoint(0, 0, 0.5), Waypoint(4.0, 0, 12.0),
                                              Waypoint(4.0, 3.0, 21.0)))
    up = upload(rig, good)
    assert up.done, up.error
    rig.tick(10)
    assert rig.state() == 2.0  # cleared, awaiting approval
    assert rig.soc.nvf("clearance")[-1] == 2.0  # and names the one it holds
    n = len(rig.throttles)
    rig.tick(50)
    assert all(t == 1000 for t in rig.throttles[n:]), "moved before approval"

    # a stock GCS can read the cleared route back
    dl = download(rig)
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
    assert acks and acks[0].result == mavlink.MAV_RESULT_ACCEPTED and acks[0].target_system == SOC_SYSTEM_ID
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
    assert (rig.k - k0) * RIG_TICK_US / 1e6 <= 0.3 + 0.1 + 0.1 + 0.02  # timeout + control period + telemetry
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
    from safetaxi.files.flightlog import read_messages

    topics = {ch.topic for _s, ch, _m in read_messages(str(logs[0]))}
    assert {"/controller", "/actuators", "/signing", "/mocap"} <= topics, topics
    assert "rejected" in rig.stderr_text()
    assert time.monotonic() - wall0 < WALL_LIMIT_S


def test_bad_config_exits_2_with_one_line(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[aircraft]\nid = "nv1"\nsystem_id = 0\nlength = 0.5\nradius = 0.2\n')
    env = program_env()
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


def test_companion_reports_tracked_obstacles_as_adsb_vehicle(tmp_path):
    """The real process: a moving box is reported to the SOC as ADSB_VEHICLE at
    [telemetry] obstacle_hz, where the mocap has it; a peer aircraft (nv4) is
    avoided but not reported; an occluded box stops being reported once its
    track is older than the controller's obstacle age limit."""
    from safetaxi.wire.mavlink.telemetry import adsb_icao
    from hil.rigs.companion_rig import IDENTITY

    rig = Rig(tmp_path, obstacles={"box": 0.2, "nv4": 0.25}, overrides={"aircraft": {"peers": ["nv4"]}},
              bodies=[Rig.NAME, "box", "nv4"])
    try:
        t0 = rig.now()
        box = lambda t: (2.0 + 0.2 * (t - t0), 1.0)  # East at 0.2 m/s  # noqa: E731
        shown = {"box": True}
        rig.others = lambda t: {**({"box": ((box(t)[0] * 1000, box(t)[1] * 1000, 0.0), IDENTITY)}
                                   if shown["box"] else {}),
                                "nv4": ((-3000.0, 0.0, 0.0), IDENTITY)}
        per_s = 1_000_000 // RIG_TICK_US
        rig.start()
        rig.tick(per_s)  # the mocap client connects, the tracks settle
        since = len(rig.soc.got)
        rig.tick(2 * per_s)
        reports = rig.soc.of("ADSB_VEHICLE", since)
        assert {m.ICAO_address for m in reports} == {adsb_icao("box")}, [m.callsign for m in reports]
        assert len(reports) == 4, len(reports)  # 2 Hz (the default obstacle_hz) over 2 s
        last = reports[-1]
        assert last.get_signed() and last.callsign == "box" and last.tslc == 0
        assert last.flags & mavlink.ADSB_FLAGS_VALID_HEADING and abs(last.heading - 9000) < 300  # East
        assert abs(last.hor_velocity - 20) <= 3
        e, n = GEO.to_enu(last.lat / 1e7, last.lon / 1e7)
        # sent within the last 0.5 s of ticks: the box was between box(now - 0.5) and box(now)
        assert box(rig.now() - 0.55)[0] - 0.05 <= e <= box(rig.now())[0] + 0.05 and abs(n - 1.0) < 0.03, (e, n)
        shown["box"] = False  # occluded: QTM sends NaN for it
        rig.tick(per_s)  # > the age limit, 3 x mocap_timeout_s = 0.9 s
        since = len(rig.soc.got)
        rig.tick(per_s)
        assert not rig.soc.of("ADSB_VEHICLE", since)
        assert rig.stop() == 0, rig.stderr_text()
    finally:
        rig.close()
