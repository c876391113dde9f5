"""The SOC over real HTTP / WebSocket on localhost, with signed pymavlink peers
standing in for companions (every wait bounded)."""
from __future__ import annotations

import asyncio
import csv
import io
import json
import time

import aiohttp

from safetaxi.wire.mavlink.dialect import CMD_CLEARANCE_REQUEST, CMD_PAUSE_CONTINUE, mavlink
from soc.app import Soc
from soc.db import export_audit

from .helpers import AIRCRAFT, PASSWORDS, SOC_SYS, FakeCompanion, key_of, load, wait_for


async def _login(session: aiohttp.ClientSession, base: str, user: str) -> int:
    """Log in; the session then sends the CSRF token with every request, as the console does."""
    async with session.post(base + "api/login", json={"username": user, "password": PASSWORDS[user]}) as r:
        if r.status == 200:
            session.headers["X-CSRF-Token"] = (await r.json())["csrf"]
        return r.status


def test_soc_api_end_to_end(tmp_path):
    asyncio.run(_end_to_end(tmp_path))


async def _end_to_end(tmp_path):
    cfg = load(tmp_path)
    soc = Soc(cfg)
    await soc.start()
    peers = {a: FakeCompanion(soc.mavlink_port, s) for a, s in AIRCRAFT.items()}
    starts = {a: w[0] for a, w in soc.core.map.to_json()["routes"].items()}
    intruder = FakeCompanion(soc.mavlink_port, 1, key=key_of(99))  # wrong key, claims system 1
    base = soc.web_url
    try:
        def pump_all() -> None:
            for a, p in peers.items():
                p.pump()

        # 1. telemetry: every aircraft shows up at its scaled ENU position
        for a, p in peers.items():
            p.telemetry(*starts[a])
        assert await wait_for(lambda: all(t.position is not None for t in soc.core.fleet.tracks.values()), 5)
        for a, t in soc.core.fleet.by_id.items():
            assert abs(t.position[0] - starts[a][0]) < 0.01 and abs(t.position[1] - starts[a][1]) < 0.01
            assert abs(t.heading) < 1e-3 and t.state == 1

        # 2. a request with the wrong key is ignored (no queue entry)
        intruder.request()
        await asyncio.sleep(0.05)  # nothing should happen; the assertion below does not depend on timing
        assert "nv1" not in soc.core.entries

        # 3. clearance requests -> planned together -> uploaded -> pending
        for p in peers.values():
            p.request()
        ok = await wait_for(lambda: all(e.status == "pending" for e in soc.core.entries.values())
                            and len(soc.core.entries) == 4, 10, pump_all)
        assert ok, {a: (e.status, e.error) for a, e in soc.core.entries.items()}
        assert all(p.clearance is not None for p in peers.values())
        plan = soc.core.last_plan
        assert plan is not None and plan.schedules[0].order == ["nv2", "nv1", "nv3", "nv4"]
        for a, p in peers.items():
            c = soc.core.entries[a].planned.clearance
            assert p.clearance.clearance_id == c.clearance_id and len(p.clearance.slots) == 1
            assert abs(p.clearance.slots[0].t_in - c.slots[0].t_in) < 1e-3
        assert any(m.command == CMD_CLEARANCE_REQUEST and m.result == mavlink.MAV_RESULT_IN_PROGRESS
                   for m in peers["nv1"].of("COMMAND_ACK"))

        async with aiohttp.ClientSession() as anon, aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as viewer, \
                aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as op:
            # 4. unauthenticated -> 401, viewer -> 403, bad password -> 401
            async with anon.post(base + "api/aircraft/nv1/approve") as r:
                assert r.status == 401
            async with anon.get(base + "api/state") as r:
                assert r.status == 401
            async with anon.post(base + "api/login", json={"username": "alice", "password": "wrong-password"}) as r:
                assert r.status == 401
            assert await _login(viewer, base, "bob") == 200
            async with viewer.get(base + "api/state") as r:
                assert r.status == 200 and len((await r.json())["aircraft"]) == 4
            async with viewer.post(base + "api/aircraft/nv1/approve") as r:
                assert r.status == 403
            async with viewer.post(base + "api/hold-all") as r:
                assert r.status == 403
            assert soc.core.entries["nv1"].status == "pending"
            assert not any(m.command == CMD_CLEARANCE_REQUEST and m.result == mavlink.MAV_RESULT_ACCEPTED
                           for m in peers["nv1"].pump() + peers["nv1"].got if m.get_type() == "COMMAND_ACK")

            # 5. the operator approves nv2 -> signed COMMAND_ACK(3001, ACCEPTED) from the SOC
            assert await _login(op, base, "alice") == 200
            async with op.post(base + "api/aircraft/nv2/approve", json={}) as r:
                assert r.status == 200, await r.text()
            n2 = peers["nv2"]

            def accepted() -> list:
                return [m for m in n2.of("COMMAND_ACK")
                        if m.command == CMD_CLEARANCE_REQUEST and m.result == mavlink.MAV_RESULT_ACCEPTED]
            assert await wait_for(lambda: bool(accepted()), 5, pump_all)
            ack = accepted()[0]
            assert ack.get_signed() and ack.get_srcSystem() == SOC_SYS and ack.target_system == 2
            assert ack.result_param2 == 60
            assert soc.core.entries["nv2"].status == "approved"
            # approving again is a conflict (409), deny nv4
            async with op.post(base + "api/aircraft/nv2/approve", json={}) as r:
                assert r.status == 409
            async with op.post(base + "api/aircraft/nv4/deny", json={}) as r:
                assert r.status == 200
            assert await wait_for(lambda: any(m.command == CMD_CLEARANCE_REQUEST and m.result == mavlink.MAV_RESULT_DENIED
                                              for m in peers["nv4"].of("COMMAND_ACK")), 5, pump_all)

            # 6. HOLD goes out signed; the aircraft's ACK is audited
            async with op.post(base + "api/aircraft/nv2/hold", json={}) as r:
                assert r.status == 200
            assert await wait_for(lambda: any(m.command == CMD_PAUSE_CONTINUE and m.param1 == 0
                                              for m in n2.of("COMMAND_LONG")), 5, pump_all)
            hold = [m for m in n2.of("COMMAND_LONG") if m.command == CMD_PAUSE_CONTINUE][0]
            assert hold.get_signed() and hold.target_system == 2
            n2.send(mavlink.MAVLink_command_ack_message(CMD_PAUSE_CONTINUE, mavlink.MAV_RESULT_ACCEPTED, 0, 0,
                                                        SOC_SYS, 190))
            assert await wait_for(lambda: bool(soc.core.audit.rows(kind="ack")), 5)
            async with op.post(base + "api/hold-all", json={}) as r:
                assert r.status == 200 and all((await r.json())["sent"].values())

            # 7. the WebSocket pushes map + state at >= 5 Hz
            async with op.ws_connect(base.replace("http", "ws") + "ws") as ws:
                first = json.loads((await asyncio.wait_for(ws.receive(), 5)).data)
                assert first["type"] == "map" and first["map"]["intersections"][0]["id"] == "X1"
                stamps = []
                while len(stamps) < 8:
                    m = json.loads((await asyncio.wait_for(ws.receive(), 5)).data)
                    if m["type"] == "state":
                        stamps.append(time.monotonic())
                        st = m["state"]
                rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
                assert rate >= 5.0, rate
                assert {a["id"] for a in st["aircraft"]} == set(AIRCRAFT)
                assert st["schedule"]["intersections"][0]["order"] == ["nv2", "nv1", "nv3", "nv4"]
            async with anon.get(base + "ws") as r:
                assert r.status == 401

            # 8. the audit trail has all of it, and exports
            async with op.get(base + "api/audit?limit=1000") as r:
                rows = await r.json()
            kinds = [x["kind"] for x in rows]
            for k in ("request", "plan", "upload", "decision", "command", "ack", "login", "refused"):
                assert k in kinds, (k, kinds)
            refused = [x for x in rows if x["kind"] == "refused" and x["details"].get("what") != "mavlink"]
            assert {x["details"]["status"] for x in refused} == {401, 403}
            # the intruder's packet (wrong key) is audited too, as a refusal of aircraft nv1's link
            assert any(x["details"].get("what") == "mavlink" and x["details"]["why"] == "bad_signature"
                       and x["aircraft"] == "nv1" for x in rows if x["kind"] == "refused")
            assert any(x["operator"] == "bob" for x in refused)
            dec = [x for x in rows if x["kind"] == "decision" and x["aircraft"] == "nv2"][0]
            assert dec["operator"] == "alice" and dec["details"]["command"] == "approve"
            logins = [x for x in rows if x["kind"] == "login"]
            assert any(not x["details"]["ok"] for x in logins)
            async with op.get(base + "api/audit/export?format=csv") as r:
                assert r.status == 200 and r.content_type == "text/csv"
                csv_rows = list(csv.DictReader(io.StringIO(await r.text())))
            assert len(csv_rows) >= len(rows) - 5
            async with op.get(base + "api/audit/export?format=json") as r:
                doc = json.loads(await r.text())
            assert any(x["kind"] == "decision" for x in doc)
            # the page and its files are served by the SOC itself
            async with anon.get(base) as r:
                html = await r.text()
                assert r.status == 200 and "app.js" in html and "http" not in html.replace("http-equiv", "")
            for f in ("app.js", "app.css"):
                async with anon.get(base + "static/" + f) as r:
                    assert r.status == 200
        # 9. lost link alert when a peer goes silent (link_timeout_s = 2 s)
        for a in ("nv1", "nv2", "nv3"):
            peers[a].telemetry(*starts[a])
        # (nv1..3 keep talking: any lost-link alert of theirs from the slow steps above clears)
        active = soc.core.monitor.active
        assert await wait_for(lambda: ("lost_link", "nv4") in active and ("lost_link", "nv1") not in active, 8,
                              lambda: [peers[a].telemetry(*starts[a]) for a in ("nv1", "nv2", "nv3")]), active
    finally:
        for p in peers.values():
            p.close()
        intruder.close()
        await soc.stop()
    out = tmp_path / "export.json"
    n = export_audit(cfg.database, "json", out)
    assert n > 10 and any(r["kind"] == "alert" and r["details"].get("kind") == "lost_link"
                          for r in json.loads(out.read_text()))
