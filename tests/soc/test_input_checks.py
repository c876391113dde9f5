"""What a signed aircraft (a faulty or stolen-key companion) may send the SOC: every value
range-checked before use (issue 13, break 9), refusals audited aggregated (break 10's last
point), the audit trail surviving a full disk (break 3), and a SOC config naming an
aircraft the map has no route for (break 10)."""
from __future__ import annotations

import asyncio
import logging
import math
import sqlite3

import pytest

from safetaxi.wire.mavlink.dialect import (CMD_CLEARANCE_REQUEST, COMP_MISSIONPLANNER, mavlink)
from soc.app import run_soc
from soc.config import FormatError, load_config
from soc.db import AuditLog, read_rows
from soc.operations import IMPLAUSIBLE_HOLD_S, SocCore

from .helpers import GEO, SOC_SYS, FakeCompanion, load, wait_for, write_config


class Mono:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_implausible_values_are_refused_counted_logged_once_and_alerted(tmp_path, caplog):
    asyncio.run(_implausible(tmp_path, caplog))


async def _implausible(tmp_path, caplog):
    mono = Mono()
    core = SocCore(load(tmp_path), mono=mono)
    await core.endpoint.open()
    peer = FakeCompanion(core.endpoint.port, 1)
    tr = core.fleet.by_id["nv1"]
    start = core.planner.specs["nv1"].waypoints[0]
    try:
        peer.telemetry(*start)
        assert await wait_for(lambda: tr.position is not None and tr.state == 1, 5)
        good = (tr.position, tr.heading, tr.state)
        caplog.set_level(logging.INFO)
        caplog.clear()
        far_lat, far_lon = GEO.to_geodetic(5_489_000.0, 0.0)
        bad = [
            mavlink.MAVLink_attitude_message(0, 0, 0, math.nan, 0, 0, 0),
            mavlink.MAVLink_attitude_message(0, 0, 0, math.inf, 0, 0, 0),
            mavlink.MAVLink_named_value_float_message(0, b"state", 1e38),
            mavlink.MAVLink_named_value_float_message(0, b"solve_ms", math.inf),
            mavlink.MAVLink_global_position_int_message(0, int(far_lat * 1e7), int(far_lon * 1e7), 0, 0, 0, 0, 0, 0),
            mavlink.MAVLink_global_position_int_message(0, int(GEO.lat0 * 1e7), int(GEO.lon0 * 1e7), 0, 0,
                                                        30000, 0, 0, 0),  # 300 m/s
            mavlink.MAVLink_local_position_ned_message(0, 1e30, 0, 0, 0, 0, 0),
            mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                              0, 99, 0, 3),
            mavlink.MAVLink_command_long_message(SOC_SYS, COMP_MISSIONPLANNER, CMD_CLEARANCE_REQUEST, 0,
                                                 math.nan, 0, 0, 0, 0, 0, 0),
        ]
        for _ in range(20):
            for m in bad:
                peer.send(m)
        want = 20 * len(bad)
        assert await wait_for(lambda: sum(core.fleet.implausible.values()) == want, 5), core.fleet.implausible
        assert (tr.position, tr.heading, tr.state) == good  # nothing of it was used
        assert "nv1" not in core.entries
        assert ("implausible", "nv1") in core.monitor.active
        # logged once per field and interval, with no traceback
        refused_logs = [r for r in caplog.records if "refused" in r.getMessage()]
        assert 0 < len(refused_logs) <= 7 and not [r for r in caplog.records if r.exc_info], \
            [r.getMessage() for r in caplog.records]
        # a clearance request while its telemetry is distrusted: not planned
        peer.request()
        assert await wait_for(lambda: any(m.get_type() == "COMMAND_ACK" and m.command == CMD_CLEARANCE_REQUEST
                                          and m.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                                          for m in peer.pump()), 5)
        assert "nv1" not in core.entries
        # audited, aggregated: a handful of rows for 180 refusals
        core.tick()
        core.refusals.flush(force=True)
        rows = [r for r in core.audit.rows(kind="refused") if r.aircraft == "nv1"]
        assert sum(r.details["count"] for r in rows) >= want and len(rows) <= 2 * 7, len(rows)
        # good telemetry for IMPLAUSIBLE_HOLD_S: the alert clears and the aircraft is planned again
        mono.t += IMPLAUSIBLE_HOLD_S + 0.1
        peer.telemetry(*start)
        assert await wait_for(lambda: tr.messages > 0 and ("implausible", "nv1") not in core.monitor.active,
                              5, core.tick)
        peer.request()
        assert await wait_for(lambda: "nv1" in core.entries, 5)
    finally:
        peer.close()
        core.close()


def test_a_full_disk_is_an_alert_and_loses_no_committed_row(tmp_path):
    core = SocCore(load(tmp_path))
    try:
        audit = core.audit
        for i in range(20):
            audit.append("command", operator="op", details={"n": i})
        pages = audit._conn.execute("PRAGMA page_count").fetchone()[0]
        audit._conn.execute(f"PRAGMA max_page_count = {pages + 1}")  # SQLite's own "disk full" (SQLITE_FULL)
        for i in range(20, 400):
            audit.append("command", operator="op", details={"n": i, "pad": "x" * 500})  # never raises
        assert audit.failure is not None and "full" in audit.failure and audit.pending
        alerts = [a for a in core.snapshot()["alerts"] if a["kind"] == "audit_write_failed"]
        assert alerts and "free disk space" in alerts[0]["text"]
        core.tick()  # still runs
        audit._conn.execute("PRAGMA max_page_count = 1073741823")  # space again
        core.tick()
        assert audit.failure is None and not audit.pending
        assert not [a for a in core.snapshot()["alerts"] if a["kind"] == "audit_write_failed"]
    finally:
        core.close()
    rows = [r for r in read_rows(tmp_path / "audit.sqlite") if r.kind == "command"]
    assert [r.details["n"] for r in rows] == list(range(400))  # every row, in order
    conn = sqlite3.connect(str(tmp_path / "audit.sqlite"))
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    conn.close()
    AuditLog(tmp_path / "audit.sqlite").close()


def test_a_config_naming_an_aircraft_without_a_route_exits_2(tmp_path, capsys):
    path = write_config(tmp_path)
    path.write_text(path.read_text().replace('id = "nv4"', 'id = "ghost"', 1))
    with pytest.raises(FormatError, match=r"aircraft\[3\]\.id: 'ghost' has no route in the map"):
        SocCore(load_config(path))
    assert run_soc(path) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "aircraft[3].id" in err[0] and "Traceback" not in err[0]
