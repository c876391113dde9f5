"""The stock tools as peers: MAVProxy (non-interactive) and MAVSDK-Python see the aircraft as a
vehicle -- one MAVLink system, its autopilot component 1 (mode, armed, health, position, heading) --
through the real SOC's GCS output and through the real companion's own GCS link; a ground
station's commands to the autopilot are routed to it by the companion and their ACKs come back.

One rig for the module (:class:`hil.rigs.lab_rig.LabRig`, real time: the tools have their own
timeouts): the QTM emulator, the ArduPilot Rover emulator, the SOC process and the companion
process. Every wait is bounded."""
from __future__ import annotations

import asyncio
import math
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from hil.rigs.lab_rig import PASSPHRASE, SYSTEM_ID, LabRig, free_udp_port
from safetaxi.wire.mavlink.dialect import mavlink

MAVPROXY = shutil.which("mavproxy.py") or str(Path(os.sys.executable).parent / "mavproxy.py")
POSE = (1.0, 2.0, math.pi / 2)  # ENU: facing North


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    ports = {name: free_udp_port() for name in ("soc_mavproxy", "soc_mavsdk", "comp_mavproxy", "comp_mavsdk")}
    rig = LabRig(tmp_path_factory.mktemp("lab"), pose=POSE,
                 soc_gcs_ports=(ports["soc_mavproxy"], ports["soc_mavsdk"]),
                 companion_gcs_ports=(ports["comp_mavproxy"], ports["comp_mavsdk"]))
    try:
        rig.start()
        # the autopilot has external navigation and its EKF origin from the companion
        assert rig.wait(lambda: rig.fc.origin is not None and rig.fc.nav_fresh(), 30), rig.stderr("companion")
        rig.ports = ports
        yield rig
    finally:
        rig.close()


class MavProxy:
    """``mavproxy.py --non-interactive``: its commands from ``--cmd`` (``repeat`` re-runs them),
    its output read from a file; HOME in the test directory (``~/.mavproxy/signing.keys``)."""

    def __init__(self, tmp: Path, port: int, cmds: str, signing_passphrase: str | None = None) -> None:
        self.out_path = tmp / f"mavproxy-{port}.out"
        home = tmp / f"home-{port}"
        (home / ".mavproxy").mkdir(parents=True, exist_ok=True)
        master = f"udpin:127.0.0.1:{port}"
        if signing_passphrase:  # MAVProxy's own key file: "device passphrase"
            (home / ".mavproxy" / "signing.keys").write_text(f"{master} {signing_passphrase}\n")
        env = {**os.environ, "HOME": str(home), "MAVLINK20": "1"}
        self._out = open(self.out_path, "wb")
        self.proc = subprocess.Popen([MAVPROXY, f"--master={master}", "--non-interactive", "--no-state",
                                      "--default-modules=misc,mode,arm,param,link,signing,cmdlong",
                                      "--cmd", cmds], cwd=str(tmp), env=env, stdin=subprocess.DEVNULL,
                                     stdout=self._out, stderr=subprocess.STDOUT, start_new_session=True)

    def text(self) -> str:
        return self.out_path.read_text(errors="replace")

    def wait_for(self, *needles: str, timeout_s: float = 40.0) -> str:
        ok = LabRig.wait(lambda: all(n in self.text() for n in needles), timeout_s, 0.1)
        assert ok, f"MAVProxy never printed {needles!r}:\n{self.text()[-3000:]}"
        return self.text()

    def close(self) -> None:
        from hil.processes import stop_process_group

        stop_process_group(self.proc)
        self._out.close()


def _status_line(text: str, msg: str) -> str:
    """The last ``status`` line of a message ("<count>: <NAME> {field : value, ...}")."""
    import re

    lines = [ln for ln in text.splitlines() if re.match(rf"\d+: {msg} {{", ln)]
    assert lines, f"no {msg} in MAVProxy's status output"
    return lines[-1]


def _field(line: str, name: str) -> float:
    import re

    m = re.search(rf"\b{name}\s*:\s*(-?[0-9.]+)", line)
    assert m, (name, line)
    return float(m.group(1))


def _check_vehicle_in_mavproxy(text: str) -> None:
    assert f"Detected vehicle {SYSTEM_ID}:1" in text and f"online system {SYSTEM_ID}" in text
    assert "Mode MANUAL" in text  # the autopilot's mode, from its HEARTBEAT
    gpi = _status_line(text, "GLOBAL_POSITION_INT")
    assert _field(gpi, "hdg") in (0.0, 36000.0)  # facing North
    assert _field(gpi, "lat") != 0 and _field(gpi, "lon") != 0
    sys_status = _status_line(text, "SYS_STATUS")
    assert int(_field(sys_status, "onboard_control_sensors_health")) & mavlink.MAV_SYS_STATUS_AHRS


STATUS = "repeat add 1 status HEARTBEAT GLOBAL_POSITION_INT SYS_STATUS VFR_HUD"


def test_mavproxy_sees_the_vehicle_through_the_soc_gcs_output(lab, tmp_path):
    mp = MavProxy(tmp_path, lab.ports["soc_mavproxy"], STATUS)
    try:
        text = mp.wait_for(f"online system {SYSTEM_ID}", "Mode MANUAL", "GLOBAL_POSITION_INT {", "SYS_STATUS {")
        _check_vehicle_in_mavproxy(text)
    finally:
        mp.close()


def test_mavproxy_through_the_companion_changes_mode_and_is_refused_arming(lab, tmp_path):
    """Signed with the aircraft's passphrase (MAVProxy's signing.keys): the mode change reaches the
    autopilot through the companion and its ACK comes back; arming is refused by the autopilot's
    checks (a board whose safety switch is on) with its PreArm text and a FAILED ACK."""
    with lab.fc_lock:
        lab.fc.params["BRD_SAFETY_DEFLT"] = 1.0
    mp = MavProxy(tmp_path, lab.ports["comp_mavproxy"],
                  f"{STATUS}; repeat add 2 mode STEERING; repeat add 3 arm throttle", PASSPHRASE)
    try:
        text = mp.wait_for(f"online system {SYSTEM_ID}", "Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", "Mode STEERING",
                           "Got COMMAND_ACK: COMPONENT_ARM_DISARM", "GLOBAL_POSITION_INT {")
        _check_vehicle_in_mavproxy(text)
        assert lab.fc.mode == 3 and lab.fc.stats.commands[mavlink.MAV_CMD_DO_SET_MODE] >= 1
        assert "Got COMMAND_ACK: COMPONENT_ARM_DISARM: FAILED" in text and "PreArm: Hardware safety switch" in text
        assert not lab.fc.armed
        assert f"Received {len(lab.fc.params)} parameters" in mp.wait_for("parameters")
    finally:
        mp.close()
        with lab.fc_lock:
            lab.fc.mode = 0
            lab.fc.params["BRD_SAFETY_DEFLT"] = 0.0


def _mavsdk_view(port: int, timeout_s: float = 60.0) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async def first(gen):
        async for v in gen:
            return v

    async def main() -> dict:
        out: dict = {}
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{port}")
            s = await m.first_autopilot(30.0)
            assert s is not None, "MAVSDK saw no autopilot"
            out["system_id"] = await s.get_system_id()
            from mavsdk.autopilot import Autopilot

            t = TelemetryAsync(s)
            out["flight_mode"] = (await asyncio.wait_for(first(t.subscribe_flight_mode()), 20)).name
            # read after the flight mode, which comes from the autopilot's HEARTBEAT: MAVSDK can find
            # the component from other messages first, and reports GENERIC until it has seen one
            out["autopilot"] = Autopilot(int(await s.autopilot_type())).name
            out["armed"] = await asyncio.wait_for(first(t.subscribe_armed()), 20)
            h = await asyncio.wait_for(first(t.subscribe_health()), 20)
            out["health"] = {k: getattr(h, k) for k in ("is_gyrometer_calibration_ok", "is_accelerometer_calibration_ok",
                                                        "is_local_position_ok", "is_global_position_ok",
                                                        "is_home_position_ok", "is_armable")}
            p = await asyncio.wait_for(first(t.subscribe_position()), 20)
            out["position"] = (p.latitude_deg, p.longitude_deg, p.absolute_altitude_m)
            out["heading"] = (await asyncio.wait_for(first(t.subscribe_heading()), 20)).heading_deg
        return out

    return asyncio.run(asyncio.wait_for(main(), timeout_s))


@pytest.mark.parametrize("path", ["soc_mavsdk", "comp_mavsdk"])
def test_mavsdk_sees_the_vehicle(lab, path):
    v = _mavsdk_view(lab.ports[path])
    print(f"\nMAVSDK via {path}: {v}")
    assert v["system_id"] == SYSTEM_ID and v["autopilot"] == "ARDUPILOT", v
    assert v["flight_mode"] == "MANUAL" and v["armed"] is False, v
    lat, lon = lab.fc._global(POSE[1], POSE[0])
    assert v["position"][0] == pytest.approx(lat / 1e7, abs=1e-6) and v["position"][1] == pytest.approx(lon / 1e7, abs=1e-6)
    assert v["heading"] == pytest.approx(0.0, abs=1.0) or v["heading"] == pytest.approx(360.0, abs=1.0), v
    assert v["health"]["is_gyrometer_calibration_ok"] and v["health"]["is_accelerometer_calibration_ok"], v


def _rejected_on(lab: LabRig, link: str) -> int:
    """Packets the companion's ``link`` rejected, from its flight log's /signing (flushed each second)."""
    from safetaxi.files.flightlog import read_messages
    import json

    n = 0
    for path in sorted((lab.tmp / "log").glob("*.mcap")):
        for _s, ch, m in read_messages(path):
            if ch.topic == "/signing":
                links = json.loads(m.data)["links"]
                n = max(n, sum(links.get(link, {}).get("rejected", {}).values()))
    return n


def test_commands_from_a_tool_without_the_key_are_refused_by_the_companion(lab, tmp_path):
    """MAVProxy without the passphrase on the companion's link: it sees the vehicle (signed MAVLink 2
    parses without the key), but its mode changes are rejected unsigned and never reach the autopilot."""
    before = lab.fc.stats.commands[mavlink.MAV_CMD_DO_SET_MODE]
    rejected = _rejected_on(lab, "gcs0")
    mp = MavProxy(tmp_path, lab.ports["comp_mavproxy"], f"{STATUS}; repeat add 1 mode HOLD")
    try:
        mp.wait_for(f"online system {SYSTEM_ID}", "GLOBAL_POSITION_INT {")
        assert LabRig.wait(lambda: _rejected_on(lab, "gcs0") >= rejected + 3, 20), "no rejection logged"
        assert lab.fc.stats.commands[mavlink.MAV_CMD_DO_SET_MODE] == before and lab.fc.mode == 0
        assert "DO_SET_MODE: ACCEPTED" not in mp.text()
    finally:
        mp.close()
