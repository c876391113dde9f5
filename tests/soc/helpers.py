"""Shared helpers for the SOC tests: a config in a temp dir, a signed companion stand-in."""
from __future__ import annotations

import asyncio
import hashlib
import math
import os
import time
import tomllib
from pathlib import Path
from typing import Any, Callable

import numpy as np

from companion.estimator import Obstacle
from hil.ports import free_udp_port  # noqa: F401 (the tests take it from here)
from safetaxi.wire.mavlink.telemetry import adsb_vehicle
from safetaxi.wire.mavlink.clearance import ClearanceCodec, GeoReference
from safetaxi.wire.mavlink.dialect import COMP_MISSIONPLANNER, COMP_ONBOARD_COMPUTER, clearance_request_command, mavlink
from safetaxi.wire.mavlink.mission_transfer import MissionReceiver
from safetaxi.wire.mavlink.signing import SigningPolicy
from safetaxi.wire.mavlink.url import parse_link_url
from safetaxi.files.accounts import add_account
from safetaxi.files.soc_config import MapSource, PlanningConfig, loopback_config
from safetaxi.files.toml_write import dumps_toml, to_toml
from soc.config import load_config

ROOT = Path(__file__).resolve().parents[2]
SOC_SYS = 250
GEO = GeoReference(40.4237, -86.9212, 180.0, 1.0)
AIRCRAFT = {"nv1": 1, "nv2": 2, "nv3": 3, "nv4": 4}
PASSWORDS = {"alice": "alice-operator-pw", "bob": "bob-viewer-pw"}


def key_of(sysid: int) -> bytes:
    return hashlib.sha256(f"soc test key {sysid}".encode()).digest()


def write_config(tmp: Path, *, map_line: str | None = None, extra: str = "", mavlink_extra: str = "") -> Path:
    """The tests' SOC config (the one builder, ``loopback_config``) in ``tmp``. TOML text put over it:
    ``map_line`` the [map] table, ``extra`` new sections, ``mavlink_extra`` keys of [mavlink]."""
    for a, s in AIRCRAFT.items():
        (tmp / f"{a}.key").write_text(key_of(s).hex() + "\n")
        os.chmod(tmp / f"{a}.key", 0o600)
    accounts = tmp / "accounts.json"
    if not accounts.exists():
        add_account(accounts, "alice", "operator", PASSWORDS["alice"])
        add_account(accounts, "bob", "viewer", PASSWORDS["bob"])
    scen = ROOT / "fixtures" / "scenarios" / "paper_intersection.toml"
    cfg = loopback_config([(a, s, f"{a}.key") for a, s in AIRCRAFT.items()], geo=GEO, map=MapSource(scenario=scen),
                          system_id=SOC_SYS, link_timeout_s=2.0, signing_state_file=Path("state/soc-signing.json"),
                          database=Path("audit.sqlite"),
                          planning=PlanningConfig(start_delay_s=5.0, batch_window_s=0.2, validity_s=60))
    doc = to_toml(cfg, omit_defaults=False)
    if map_line is not None:
        doc["map"] = tomllib.loads(map_line)
    doc["mavlink"].update(tomllib.loads(mavlink_extra))
    doc.update(tomllib.loads(extra))
    path = tmp / "soc.toml"
    path.write_text(dumps_toml(doc))
    return path


def load(tmp: Path, **kw: Any):
    return load_config(write_config(tmp, **kw))


class FakeCompanion:
    """A signed pymavlink peer standing in for one companion (system id, component 191):
    sends telemetry and clearance requests to the SOC and receives its clearance
    uploads with the real MissionReceiver + ClearanceCodec."""

    def __init__(self, soc_port: int, sysid: int, key: bytes | None = None) -> None:
        self.sysid = sysid
        self.conn = parse_link_url(f"udpout://127.0.0.1:{soc_port}").open(
            source_system=sysid, source_component=COMP_ONBOARD_COMPUTER)
        self.policy = SigningPolicy(key or key_of(sysid), link_name=f"fake{sysid}")
        self.policy.attach(self.conn)
        self.codec = ClearanceCodec(GEO)
        self.clearance = None
        self.receiver = MissionReceiver(own_system=sysid, own_component=COMP_ONBOARD_COMPUTER,
                                        validator=self._validate, on_accept=self._accept)
        self.got: list[Any] = []
        self.accepted: list[tuple[int, Any]] = []  # (index into ``got`` when it came in, clearance)
        self.state = 1
        self.drop_acks = False  # its MISSION_ACKs are lost on the way (the uploads still land)

    def _validate(self, items: list[Any]) -> Any:
        return self.codec.decode(items, expected_aircraft_id=self.sysid)

    def _accept(self, items: list[Any], payload: Any) -> None:
        self.clearance = payload
        self.accepted.append((len(self.got), payload))
        self.state = 2

    def send(self, msg: Any) -> None:
        self.conn.mav.send(msg)

    def telemetry(self, east: float, north: float, theta: float = 0.0, speed: float = 0.0) -> None:
        """Its state and pose (ENU m, heading ``theta`` rad CCW from East) moving at ``speed``
        (m/s) along the heading."""
        lat, lon = GEO.to_geodetic(east, north)
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.state,
                                                    mavlink.MAV_STATE_STANDBY, 3))
        vn, ve = (int(round(100.0 * speed * GEO.scale * f(theta))) for f in (math.sin, math.cos))
        self.send(mavlink.MAVLink_global_position_int_message(0, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                              180000, 0, vn, ve, 0, 9000))
        self.send(mavlink.MAVLink_attitude_message(0, 0, 0, math.pi / 2 - theta, 0, 0, 0))
        self.send(mavlink.MAVLink_named_value_float_message(0, b"state", float(self.state)))
        self.send(mavlink.MAVLink_named_value_float_message(0, b"solve_ms", 0.5))
        held = float(self.clearance.clearance_id) if self.clearance is not None else math.nan
        self.send(mavlink.MAVLink_named_value_float_message(0, b"clearance", held))

    def obstacle(self, name: str, east: float, north: float, ve: float = 0.0, vn: float = 0.0,
                 age: float = 0.0) -> None:
        """The companion's ADSB_VEHICLE for a body it tracks (the real builder)."""
        self.send(adsb_vehicle(GEO, Obstacle(name, np.array([east, north]), np.array([ve, vn]), 0.3, age)))

    def request(self) -> None:
        self.send(clearance_request_command(self.sysid, SOC_SYS, COMP_MISSIONPLANNER))

    def pump(self) -> list[Any]:
        new = []
        while True:
            m = self.conn.recv_msg()
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                continue
            new.append(m)
            self.got.append(m)
            for out in self.receiver.handle(m, time.monotonic()):
                if not (self.drop_acks and out.get_type() == "MISSION_ACK"):
                    self.send(out)
        return new

    def of(self, mtype: str) -> list[Any]:
        return [m for m in self.got if m.get_type() == mtype]

    def close(self) -> None:
        self.conn.close()


async def wait_for(cond: Callable[[], bool], timeout: float = 10.0, step: Callable[[], None] | None = None) -> bool:
    """Poll ``cond`` (calling ``step`` first) every 10 ms, at most ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if step is not None:
            step()
        if cond():
            return True
        await asyncio.sleep(0.01)
    if step is not None:
        step()
    return cond()
