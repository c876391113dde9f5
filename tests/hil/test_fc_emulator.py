"""The flight-controller emulator: a signed pymavlink peer (as the companion
talks to it) in injected time, and the real ``mavsdk`` package connecting to
it as to an autopilot."""
from __future__ import annotations

import asyncio
import hashlib
import threading
import time

import pytest

from hil.ports import free_udp_port
from safetaxi.wire.mavlink.telemetry import odometry
from safetaxi.wire.mavlink.dialect import COMP_ONBOARD_COMPUTER, mavlink
from safetaxi.wire.mavlink.signing import SigningPolicy
from safetaxi.wire.mavlink.url import parse_link_url
from hil.emulators.flight_controller import MODE_GUIDED, MODE_HOLD, FlightControllerEmulator

MODE_STEERING = 3

KEY = hashlib.sha256(b"fc emulator test").digest()
SYS = 7


class Companion:
    """The companion's side: udpout to the emulator, signed with the aircraft key."""

    def __init__(self, port: int, key: bytes | None = KEY) -> None:
        self.conn = parse_link_url(f"udpout://127.0.0.1:{port}").open(
            source_system=SYS, source_component=COMP_ONBOARD_COMPUTER)
        if key is not None:
            SigningPolicy(key, link_name="fc").attach(self.conn)
        self.got: list = []

    def send(self, m) -> None:
        self.conn.mav.send(m)

    def drain(self) -> list:
        new = []
        for _ in range(200):
            m = self.conn.recv_msg()
            if m is None:
                break
            if m.get_type() != "BAD_DATA":
                new.append(m)
        self.got.extend(new)
        return new

    def of(self, t: str) -> list:
        return [m for m in self.got if m.get_type() == t]

    def close(self) -> None:
        self.conn.close()


def _cmd(command: int, p1: float = 0.0, p2: float = 0.0):
    return mavlink.MAVLink_command_long_message(SYS, 1, command, 0, p1, p2, 0, 0, 0, 0, 0)


def _settle(fc: FlightControllerEmulator, comp: Companion, t: float) -> None:
    """Let loopback UDP deliver (bounded wall wait), then step the FC at sim time t."""
    for _ in range(50):
        time.sleep(0.002)
        fc.step(t)
        comp.drain()


def test_heartbeat_commands_override_odometry_in_sim_time():
    # the companion is SYSID_MYGCS (the lab's setting); arming checks off (ARMING_CHECK 0)
    fc = FlightControllerEmulator(system_id=SYS, key=KEY, rc_override_timeout_s=3.0, arming_checks=False,
                                  params={"SYSID_MYGCS": SYS})
    comp = Companion(fc.port)
    try:
        comp.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                    mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        t = 100.0
        _settle(fc, comp, t)
        # heartbeats at 1 Hz of the injected time, whatever the wall time
        for k in range(1, 401):
            fc.step(t + k * 0.01)
        time.sleep(0.05)
        comp.drain()
        hbs = comp.of("HEARTBEAT")
        assert len(hbs) == 5, len(hbs)  # t = 100, 101, 102, 103, 104
        hb = hbs[-1]
        assert hb.type == mavlink.MAV_TYPE_GROUND_ROVER and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.get_srcSystem() == SYS and hb.get_srcComponent() == 1 and hb.get_signed()
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        t += 4.0

        # arm -> ACK ACCEPTED, heartbeat shows armed
        comp.send(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
        _settle(fc, comp, t)
        acks = comp.of("COMMAND_ACK")
        assert acks and acks[-1].command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        assert acks[-1].result == mavlink.MAV_RESULT_ACCEPTED and acks[-1].target_system == SYS
        assert acks[-1].target_component == COMP_ONBOARD_COMPUTER and fc.armed
        t += 1.0
        _settle(fc, comp, t)
        assert comp.of("HEARTBEAT")[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED

        # mode: DO_SET_MODE(custom, STEERING) accepted; GUIDED needs a position (none yet) and an
        # unknown mode fails (ArduPilot: FAILED); the SET_MODE message works too
        comp.send(_cmd(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_STEERING))
        _settle(fc, comp, t)
        assert comp.of("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_ACCEPTED and fc.mode == MODE_STEERING
        for bad in (MODE_GUIDED, 99):
            comp.send(_cmd(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, bad))
            _settle(fc, comp, t)
            assert comp.of("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_FAILED and fc.mode == MODE_STEERING
        comp.send(mavlink.MAVLink_set_mode_message(SYS, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_HOLD))
        _settle(fc, comp, t)
        assert fc.mode == MODE_HOLD
        comp.send(_cmd(12345))
        _settle(fc, comp, t)
        assert comp.of("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_UNSUPPORTED

        # RC override: taken, kept while refreshed, released after its own timeout (sim time); in
        # HOLD the outputs stay at trim, in STEERING they follow (throttle RC3, steering RC1)
        ch = [1600, 65535, 1700, 65535, 65535, 65535, 65535, 65535] + [0] * 10
        comp.send(mavlink.MAVLink_rc_channels_override_message(SYS, 1, *ch))
        _settle(fc, comp, t)
        assert fc.rc_input(3) == 1700 and fc.outputs() == (1500, 1500)  # HOLD
        fc.mode = MODE_STEERING
        assert fc.outputs() == (1700, 1600)
        fc.step(t + 2.9)
        assert fc.rc_override_active
        fc.step(t + 3.1)
        assert not fc.rc_override_active and fc.outputs() == (1500, 1500)
        assert fc.stats.rc_override_timeouts == 1
        t += 3.1

        # ODOMETRY accepted and counted
        for k in range(30):
            comp.send(odometry(int((t + k / 30) * 1e6), [1.0, 2.0, 0.5, 0.3], [0.3, 0.0]))
        _settle(fc, comp, t)
        assert fc.stats.odometry == 30 and fc.last_odometry.x == pytest.approx(2.0)

        # unsigned command: rejected (no ACK, state unchanged), counted
        n_acks = len(comp.of("COMMAND_ACK"))
        plain = Companion(fc.port, key=None)
        try:
            plain.send(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0))
            _settle(fc, comp, t)
            plain.drain()
        finally:
            plain.close()
        assert fc.armed and fc.policy.stats.total_rejected >= 1
        assert len(comp.of("COMMAND_ACK")) == n_acks

        # disarm
        comp.send(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0))
        _settle(fc, comp, t)
        assert not fc.armed
        s = fc.summary()
        assert s["odometry"] == 30 and s["signing_rejected"] >= 1
    finally:
        comp.close()
        fc.close()


def test_arming_checks_need_external_navigation_and_the_ekf_origin():
    from safetaxi.constants import LAB_ORIGIN
    from safetaxi.wire.mavlink.clearance import GeoReference
    from safetaxi.wire.mavlink.telemetry import gps_global_origin

    fc = FlightControllerEmulator(system_id=SYS, key=KEY)
    comp = Companion(fc.port)
    try:
        comp.send(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
        _settle(fc, comp, 10.0)
        assert comp.of("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_FAILED
        assert not fc.armed and any("PreArm" in m.text for m in comp.of("STATUSTEXT"))
        sys_status = comp.of("SYS_STATUS")[-1]
        assert not sys_status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
        comp.send(odometry(10_000_000, [0, 0, 0, 0], [0, 0]))
        comp.send(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
        _settle(fc, comp, 10.1)
        assert comp.of("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_FAILED  # no EKF origin yet
        assert "EKF origin" in comp.of("STATUSTEXT")[-1].text
        geo = GeoReference(*LAB_ORIGIN, 1.0, geoid=-33.0)
        comp.send(gps_global_origin(SYS, geo, 0))
        comp.send(odometry(10_200_000, [1.0, 2.0, 0.0, 0.0], [0, 0]))
        comp.send(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
        _settle(fc, comp, 10.2)
        assert comp.of("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_ACCEPTED and fc.armed
        assert comp.of("GPS_GLOBAL_ORIGIN")[-1].altitude == round(geo.msl0 * 1000)
        for k in range(1, 11):  # the EKF's output from the external navigation, 4 Hz
            comp.send(odometry(int((10.2 + k / 4) * 1e6), [1.0, 2.0, 0.0, 0.0], [0, 0]))
            _settle(fc, comp, 10.2 + k / 4)
        gpi = comp.of("GLOBAL_POSITION_INT")[-1]
        assert gpi.alt == round(geo.msl0 * 1000) and gpi.hdg == 9000  # heading East in ENU = 90 deg
        lat, lon = geo.to_geodetic(1.0, 2.0)
        assert gpi.lat == pytest.approx(lat * 1e7, abs=2) and gpi.lon == pytest.approx(lon * 1e7, abs=2)
        assert comp.of("HOME_POSITION") and comp.of("SYS_STATUS")[-1].onboard_control_sensors_health \
            & mavlink.MAV_SYS_STATUS_PREARM_CHECK
    finally:
        comp.close()
        fc.close()


def test_rc_override_refused_as_ardupilot_refuses_it():
    """From a system that is not SYSID_MYGCS (default 255), or to another target: no effect,
    no ACK; on a channel RCMAP does not use: taken as RC input but it steers nothing."""
    fc = FlightControllerEmulator(system_id=SYS, key=KEY, arming_checks=False, armed=True)
    comp = Companion(fc.port)  # system SYS: not 255
    try:
        ch = [1300, 65535, 1800, 65535, 65535, 65535, 65535, 65535] + [0] * 10
        comp.send(mavlink.MAVLink_rc_channels_override_message(SYS, 1, *ch))
        _settle(fc, comp, 1.0)
        assert not fc.rc_override_active and fc.stats.rc_refused["sysid"] == 1
        assert fc.outputs() == (1500, 1500) and not comp.of("COMMAND_ACK")
        fc.params["SYSID_MYGCS"] = SYS
        comp.send(mavlink.MAVLink_rc_channels_override_message(SYS + 1, 1, *ch))  # another system's
        _settle(fc, comp, 1.1)
        assert not fc.rc_override_active
        moved = [65535, 1300, 65535, 1800, 65535, 65535, 65535, 65535] + [0] * 10  # RC2 / RC4: mapped away
        comp.send(mavlink.MAVLink_rc_channels_override_message(SYS, 1, *moved))
        _settle(fc, comp, 1.2)
        assert fc.rc_input(4) == 1800 and fc.outputs() == (1500, 1500)
        comp.send(mavlink.MAVLink_rc_channels_override_message(SYS, 1, *ch))
        _settle(fc, comp, 1.3)
        assert fc.outputs() == (1800, 1300)
        _settle(fc, comp, 1.9)  # SERVO_OUTPUT_RAW at its 2 Hz
        servo = comp.of("SERVO_OUTPUT_RAW")[-1]
        assert (servo.servo1_raw, servo.servo3_raw) == (1300, 1800)
    finally:
        comp.close()
        fc.close()


def test_drop_fault_cuts_both_directions():
    cut = {"on": True}
    fc = FlightControllerEmulator(system_id=SYS, key=KEY, drop=lambda d, now: cut["on"], arming_checks=False)
    comp = Companion(fc.port)
    try:
        comp.send(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
        _settle(fc, comp, 1.0)
        assert not fc.armed and fc.stats.dropped_in >= 1 and not comp.of("HEARTBEAT")
        cut["on"] = False
        comp.send(_cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0))
        _settle(fc, comp, 2.0)
        assert fc.armed and comp.of("HEARTBEAT")
    finally:
        comp.close()
        fc.close()


def _kinds(comp: Companion) -> list[str]:
    return [m.get_type() for m in comp.got if m.get_type() in ("HEARTBEAT", "COMMAND_ACK")]


def test_delay_fault_holds_packets_on_the_sim_clock_in_order():
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    fc = FlightControllerEmulator(system_id=SYS, key=KEY, delay=lambda d, now: 0.5 if now < 10.0 else 0.0,
                                  arming_checks=False)
    comp = Companion(fc.port)
    try:
        comp.send(_cmd(arm, 1.0))
        _settle(fc, comp, 1.0)  # arrived, held until 1.5 s of the sim clock; so is the first heartbeat
        assert not fc.armed and not comp.got
        _settle(fc, comp, 1.49)
        assert not fc.armed and not comp.got
        _settle(fc, comp, 1.5)
        assert fc.armed and _kinds(comp) == ["HEARTBEAT"]  # its ACK held until 2.0 s
        _settle(fc, comp, 2.0)
        assert _kinds(comp) == ["HEARTBEAT", "COMMAND_ACK"]
        # the delay ends while a packet is held: a later packet does not overtake it
        comp.send(_cmd(arm, 0.0))
        _settle(fc, comp, 9.9)  # the disarm is due at 10.4 s
        comp.send(_cmd(arm, 1.0))
        _settle(fc, comp, 10.0)  # no delay any more, but the arm waits behind the disarm
        assert fc.armed and fc.stats.commands[arm] == 1
        _settle(fc, comp, 10.4)
        assert fc.armed and fc.stats.commands[arm] == 3
        assert fc.events[-2:] == [(10.4, "disarmed"), (10.4, "armed")]
        assert fc.summary()["delayed_in"] == 3 and fc.summary()["delayed_out"] >= 3
    finally:
        comp.close()
        fc.close()


def test_mavsdk_connects_as_to_an_autopilot():
    pytest.importorskip("mavsdk")
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = free_udp_port()
    # an FC whose signing is not set up: what a stock GCS such as MAVSDK talks to
    fc = FlightControllerEmulator(f"udpout://127.0.0.1:{port}", system_id=SYS, key=None, arming_checks=False)
    stop = threading.Event()

    def run_fc() -> None:  # real time for MAVSDK's own timeouts
        while not stop.is_set():
            fc.step(time.monotonic())
            time.sleep(0.005)

    th = threading.Thread(target=run_fc, daemon=True)
    th.start()
    result: dict = {}

    async def main() -> None:
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{port}")
            s = await m.first_autopilot(15.0)
            assert s is not None, "MAVSDK saw no autopilot"
            result["system_id"] = await s.get_system_id()
            result["has_autopilot"] = await s.has_autopilot()
            result["connected"] = await s.is_connected()
            from mavsdk.autopilot import Autopilot

            result["autopilot"] = Autopilot(int(await s.autopilot_type())).name
            await asyncio.wait_for(ActionAsync(s).arm(), 15)
            async for armed in TelemetryAsync(s).subscribe_armed():
                if armed:
                    result["armed_seen"] = True
                    break
            await asyncio.wait_for(ActionAsync(s).disarm(), 15)

    try:
        asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        stop.set()
        th.join(5)
        fc.close()
    assert result["system_id"] == SYS and result["has_autopilot"] and result["connected"]
    assert result["autopilot"] == "ARDUPILOT", result["autopilot"]
    assert result.get("armed_seen")
    assert fc.stats.commands[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] >= 2 and not fc.armed
