"""An operator reroutes a cleared, taxiing aircraft through the SOC's web API (login + CSRF):
the SOC re-plans the traffic with the new route, holds the aircraft, plans it again from where
it comes to rest, uploads that clearance over the mission protocol to a signed MAVLink peer,
resumes it once the clearance is in so it asks for the approval, and the other cleared aircraft
get their clearances amended (re-timed, same route). A reroute with no route, or with no safe order of passing, is refused (409) and
leaves the clearance in force. Every step is in the audit trail."""
from __future__ import annotations

import asyncio

import aiohttp
import numpy as np

from safetaxi.core.taxi_routing import RouteRequest, find_route
from safetaxi.wire.mavlink.dialect import CMD_CLEARANCE_REQUEST, CMD_PAUSE_CONTINUE, mavlink
from tests.layout.test_console_layout import AIRCRAFT, _config
from tests.soc.helpers import PASSWORDS, FakeCompanion, wait_for


def _off(p, pts) -> float:
    """Distance (m) of ``p`` from the polyline ``pts`` (ENU)."""
    pts = np.asarray(pts, float)
    a, b = pts[:-1], pts[1:]
    d = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * d - p, axis=1)))


def _pause(peer: FakeCompanion, param1: float) -> list[int]:
    """Indices (into ``peer.got``) of the DO_PAUSE_CONTINUE commands it got with ``param1``."""
    return [k for k, m in enumerate(peer.got) if m.get_type() == "COMMAND_LONG" and m.command == CMD_PAUSE_CONTINUE
            and m.param1 == param1]


def _pump(peers: dict[str, FakeCompanion]):
    """Reads what the SOC sent each stand-in."""
    def pump() -> None:
        for p in peers.values():
            p.pump()
    return pump


async def _seen_at_their_starts(core, peers: dict[str, FakeCompanion], pump) -> None:
    """Each stand-in reports from its route's first point until the SOC tracks it there."""
    routes = core.map.to_json()["routes"]
    for a, p in peers.items():
        p.telemetry(*routes[a][0])
    assert await wait_for(lambda: all(core.fleet.by_id[a].position is not None for a in peers), 5, pump)


async def _approved_at_its_start(core, d: FakeCompanion, pump):
    """N172D seen at its route's start, its clearance planned, uploaded and approved: the entry."""
    d.telemetry(*core.map.to_json()["routes"]["N172D"][0])
    assert await wait_for(lambda: core.fleet.by_id["N172D"].position is not None, 5, pump)
    d.request()
    assert await wait_for(lambda: core.entries.get("N172D") is not None
                          and core.entries["N172D"].status == "pending", 20, pump)
    core.command("alice", "N172D", "approve")
    return core.entries["N172D"]


def test_reroute_of_a_taxiing_aircraft(tmp_path):
    asyncio.run(_reroute_taxiing(tmp_path))


async def _reroute_taxiing(tmp_path):
    from soc.app import Soc

    soc = Soc(_config(tmp_path))
    await soc.start()
    core = soc.core
    peers = {a: FakeCompanion(soc.mavlink_port, s) for a, s in AIRCRAFT.items()}
    pump = _pump(peers)
    base = soc.web_url
    try:
        await _seen_at_their_starts(core, peers, pump)
        # N172D (stand 10 to stand 6) and N172C (stand 5 to the A3 hold) are cleared and approved
        for a in ("N172D", "N172C"):
            peers[a].request()
        assert await wait_for(lambda: all(core.entries.get(a) is not None and core.entries[a].status == "pending"
                                          for a in ("N172D", "N172C")), 20, pump)
        async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as op:
            async with op.post(base + "api/login", json={"username": "alice", "password": PASSWORDS["alice"]}) as r:
                assert r.status == 200
                op.headers["X-CSRF-Token"] = (await r.json())["csrf"]
            for a in ("N172D", "N172C"):
                async with op.post(base + f"api/aircraft/{a}/approve", json={}) as r:
                    assert r.status == 200, await r.text()
            first = core.entries["N172D"]
            old_id = first.planned.clearance.clearance_id
            # N172D taxis: 40 m along its route at 3 m/s, reporting taxiing
            d = peers["N172D"]
            along = first.planned.route.point_at(40.0)
            d.state = 3
            d.telemetry(float(along[0]), float(along[1]), speed=3.0)
            assert await wait_for(lambda: np.hypot(*(np.asarray(core.fleet.by_id["N172D"].position) - along)) < 0.05,
                                  5, pump)

            # a destination with no route: 409, the clearance in force stays, nothing sent
            holds_before = len(_pause(d, 0))
            async with op.post(base + "api/aircraft/N172D/reroute", json={"to": "X9"}) as r:
                assert r.status == 409
                assert "no stand or holding position named 'X9'" in (await r.json())["error"]
            assert core.entries["N172D"] is first and first.status == "approved"
            assert core.entries["N172D"].planned.clearance.clearance_id == old_id
            assert core.taxi_routes["N172D"].points[-1] == core.map.scenario.airfield.spot("6").position
            pump()
            assert len(_pause(d, 0)) == holds_before

            c_before = core.entries["N172C"].planned.clearance
            # the reroute: from where it is to stand 1
            sent_before = len(d.got)
            async with op.post(base + "api/aircraft/N172D/reroute", json={"to": "1"}) as r:
                assert r.status == 200, await r.text()
                out = await r.json()
            assert out["replaces"] == old_id and out["status"] == "stopping" and out["via"][-1] == "L"
            assert first.status == "superseded" and "alice" in first.error
            # planned from where it would stop braking at the planner's acceleration, and held; its
            # HOLD goes out again while its telemetry does not say holding
            e = core.entries["N172D"]
            expected_stop = 40.0 + 3.0 ** 2 / (2.0 * core.map.scenario.planner.accel)
            assert e.status == "stopping"
            assert np.linalg.norm(np.asarray(e.start) - first.planned.route.point_at(expected_stop)) < 0.05
            assert await wait_for(lambda: len(_pause(d, 0)) >= holds_before + 2, 5, pump)
            assert not any(m.get_type() == "MISSION_COUNT" for m in d.got[sent_before:])  # nothing up yet
            # it stops harder than planned, 41 m along: its clearance is planned from there
            rest = first.planned.route.point_at(41.0)
            d.state = 4
            d.telemetry(float(rest[0]), float(rest[1]))
            assert await wait_for(lambda: e.status != "stopping", 5, pump)
            new_id = e.planned.clearance.clearance_id
            assert new_id != old_id
            assert await wait_for(lambda: any(c.clearance_id == new_id for _, c in d.accepted), 10, pump)
            at, new = next((k, c) for k, c in d.accepted if c.clearance_id == new_id)
            # held before the new clearance went up, resumed (to ask for its approval) once it was in
            holds = _pause(d, 0)
            first_count = next(k for k, m in enumerate(d.got) if k >= holds[-1] and m.get_type() == "MISSION_COUNT")
            assert holds and holds[-1] < first_count < at
            assert await wait_for(lambda: any(k >= at for k in _pause(d, 1)), 5, pump)
            # the new mission: a new clearance (not an amendment) along the route found from where
            # it stopped to stand 1's stop point
            expected = find_route(core._graph, RouteRequest("N172D", (float(rest[0]), float(rest[1])), "1"))
            wps = np.array([[w.east, w.north] for w in new.waypoints])
            assert new.amends is None
            assert np.linalg.norm(wps[0] - rest) < 0.05
            assert np.linalg.norm(wps[-1] - np.asarray(core.map.scenario.airfield.spot("1").position)) < 0.05
            assert max(_off(p, expected.points) for p in wps) < 1.0
            old_goal = np.asarray(first.planned.route.points[-1])
            assert np.linalg.norm(wps[-1] - old_goal) > 50.0  # somewhere else than stand 6
            assert core.entries["N172D"] is e and e.status == "pending" and e.rerouted_by == "alice"
            # approved as a new clearance is: by the operator
            async with op.post(base + "api/aircraft/N172D/approve", json={}) as r:
                assert r.status == 200, await r.text()
            assert e.status == "approved"
            # N172C keeps its route: its clearance is amended (re-timed) from the new plan
            c_id = c_before.clearance_id
            assert await wait_for(lambda: any(c.amends is not None for k, c in peers["N172C"].accepted
                                              if c.clearance_id != c_id), 10, pump)
            amended = next(c for _, c in peers["N172C"].accepted if c.amends is not None)
            assert np.allclose([amended.waypoints[-1].east, amended.waypoints[-1].north],
                               [c_before.waypoints[-1].east, c_before.waypoints[-1].north], atol=0.05)  # the same goal

        # the audit trail: who rerouted, the old and the new route, the plan, hold, upload, resume,
        # approval; and the refused reroute
        rows = [r for r in core.audit.rows() if r.aircraft == "N172D"]
        rr = [r for r in rows if r.kind == "command" and r.details.get("command") == "reroute"]
        assert rr[0].operator == "alice" and "X9" in rr[0].details["refused"]
        done = rr[-1].details
        assert rr[-1].operator == "alice" and done["old"]["clearance_id"] == old_id and done["old"]["to"] == "6"
        assert done["new"] == {"to": "1", "via": out["via"]}
        assert done["old"]["via"] != done["new"]["via"]
        plan = [r for r in rows if r.kind == "plan" and r.details["clearance_id"] == new_id]
        assert plan and plan[0].details["reason"] == "reroute: at rest" and plan[0].details["operator"] == "alice"
        assert abs(plan[0].details["off_expected_m"] - (expected_stop - 41.0)) < 0.05
        planned = [r for r in rows if r.kind == "plan" and r.details.get("reason") == "reroute"]
        assert planned and planned[-1].id < plan[0].id and planned[-1].details["clearance_id"] != new_id
        hold = [r for r in rows if r.kind == "command" and r.details.get("command") == "hold"]
        assert hold and hold[-1].operator == "alice" and hold[-1].details["sent"] is True
        up = [r for r in rows if r.kind == "upload" and r.details["clearance_id"] == new_id]
        assert up and up[0].details["ok"] is True
        resume = [r for r in rows if r.kind == "command" and r.details.get("command") == "resume"]
        assert resume and resume[-1].details["clearance_id"] == new_id
        dec = [r for r in rows if r.kind == "decision" and r.details.get("clearance_id") == new_id]
        assert dec and dec[0].operator == "alice"
        order = [r.id for r in (rr[-1], planned[-1], hold[-1], plan[0], up[0], resume[-1], dec[0])]
        assert order == sorted(order)
        assert any(m.command == CMD_CLEARANCE_REQUEST and m.result == mavlink.MAV_RESULT_ACCEPTED
                   for m in d.of("COMMAND_ACK"))
    finally:
        for p in peers.values():
            p.close()
        await soc.stop()


def test_a_reroute_whose_upload_fails_leaves_the_aircraft_held(tmp_path):
    asyncio.run(_upload_refused(tmp_path))


async def _upload_refused(tmp_path):
    from soc.app import Soc
    from soc.operations import CommandError

    soc = Soc(_config(tmp_path))
    await soc.start()
    core = soc.core
    peers = {a: FakeCompanion(soc.mavlink_port, s) for a, s in AIRCRAFT.items() if a == "N172D"}
    d = peers["N172D"]
    try:
        pump = _pump(peers)
        first = await _approved_at_its_start(core, d, pump)
        d.receiver.validator = lambda items: (_ for _ in ()).throw(ValueError("refused by the test"))
        core.reroute("alice", "N172D", "1")
        e = core.entries["N172D"]
        d.state = 4  # held, at rest where it stood
        d.telemetry(*core.map.to_json()["routes"]["N172D"][0])
        assert await wait_for(lambda: e.status != "stopping", 5, pump)
        assert await wait_for(lambda: e.status == "failed", 10, pump)
        assert "not holding at rest" not in e.error
        # held, never resumed, its resume refused; the clearance it holds is the first one
        assert _pause(d, 0) and not _pause(d, 1)
        assert d.clearance.clearance_id == first.planned.clearance.clearance_id
        try:
            core.command("alice", "N172D", "resume")
            raise AssertionError("a resume after a failed reroute upload went out")
        except CommandError as exc:
            assert exc.status == 409 and "stays held" in str(exc)
        pump()
        assert not _pause(d, 1)
        up = [r for r in core.audit.rows(kind="upload") if r.details["clearance_id"] == e.planned.clearance.clearance_id]
        assert up and up[0].details["ok"] is False
        assert any(r.details.get("kind") == "upload_failed" for r in core.audit.rows(kind="alert"))
    finally:
        d.close()
        await soc.stop()


def test_a_reroute_with_no_safe_order_is_refused_and_changes_nothing(tmp_path):
    asyncio.run(_no_safe_order(tmp_path))


async def _no_safe_order(tmp_path):
    """N172D, cleared and standing on N172B's route, rerouted to N172B's stand (9): each would
    start within their separation of the other's route, so neither can hold short. Refused with
    the reason, the clearance in force and the traffic as they were, no HOLD sent; audited."""
    from soc.app import Soc
    from soc.operations import CommandError

    soc = Soc(_config(tmp_path))
    await soc.start()
    core = soc.core
    peers = {a: FakeCompanion(soc.mavlink_port, s) for a, s in AIRCRAFT.items() if a in ("N172B", "N172D")}
    pump = _pump(peers)
    try:
        await _seen_at_their_starts(core, peers, pump)
        for a, p in peers.items():
            p.request()
        assert await wait_for(lambda: all(core.entries.get(a) is not None and core.entries[a].status == "pending"
                                          for a in peers), 20, pump)
        for a in peers:
            core.command("alice", a, "approve")
        first = core.entries["N172D"]
        b_route = core.entries["N172B"].planned.route
        d_route = first.planned.route
        # N172D stops where its route runs along N172B's, well clear of N172B's stand
        s = next(s for s in np.arange(20.0, d_route.length - 20.0, 1.0)
                 if _off(d_route.point_at(s), b_route.points) < 0.5
                 and np.linalg.norm(d_route.point_at(s) - b_route.points[0]) > 30.0)
        here = d_route.point_at(float(s))
        peers["N172D"].state = 3
        peers["N172D"].telemetry(float(here[0]), float(here[1]))
        assert await wait_for(lambda: np.hypot(*(np.asarray(core.fleet.by_id["N172D"].position) - here)) < 0.05,
                              5, pump)
        before = (dict(core.planner.traffic.flight_plans), core.planner.traffic.version,
                  core.taxi_routes["N172D"].points)
        holds_before = len(_pause(peers["N172D"], 0))
        try:
            core.reroute("alice", "N172D", "9")
            raise AssertionError("a reroute with no safe order was accepted")
        except CommandError as exc:
            assert exc.status == 409 and "no safe order of passing" in str(exc), exc
            assert "N172D" in str(exc) and "the clearance in force stays" in str(exc)
        traffic = core.planner.traffic
        assert (dict(traffic.flight_plans), traffic.version) == before[:2]
        assert core.taxi_routes["N172D"].points == before[2]
        assert core.entries["N172D"] is first and first.status == "approved"
        pump()
        assert len(_pause(peers["N172D"], 0)) == holds_before  # not held
        refused = [r for r in core.audit.rows(kind="command") if r.aircraft == "N172D"
                   and r.details.get("command") == "reroute"]
        assert refused and refused[-1].operator == "alice" and "no safe order" in refused[-1].details["refused"]
    finally:
        for p in peers.values():
            p.close()
        await soc.stop()


async def _on_injected_clocks(tmp_path):
    """The SOC core on clocks the test moves, and N172D's stand-in: (core, stand-in, monotonic
    clock, ``step(dt)``: the clocks on by dt, one SOC tick, what the stand-in got read)."""
    from safetaxi.clock import ManualClock
    from soc.operations import SocCore

    mono, wall = ManualClock(1000.0), ManualClock(1_790_000_000.0)
    core = SocCore(_config(tmp_path), mono=mono.now, wall=wall.now)
    await core.endpoint.open()
    d = FakeCompanion(core.endpoint.port, AIRCRAFT["N172D"])

    def step(dt: float) -> None:
        mono.advance(dt)
        wall.advance(dt)
        core.tick()
        d.pump()

    return core, d, mono, step


def test_a_rerouted_aircraft_that_does_not_come_to_rest_is_held_again_and_its_reroute_fails(tmp_path):
    asyncio.run(_never_at_rest(tmp_path))


async def _never_at_rest(tmp_path):
    """The SOC on its injected clocks: N172D, rerouted while taxiing, never reports holding
    (its HOLDs lost) and keeps moving. The HOLD goes out again each second; after v / a +
    ``REST_MARGIN_S`` the reroute fails, no clearance goes up, and its resume is refused."""
    from soc.operations import REST_MARGIN_S, CommandError

    core, d, mono, step = await _on_injected_clocks(tmp_path)

    try:
        d.telemetry(*core.map.to_json()["routes"]["N172D"][0])
        assert await wait_for(lambda: core.fleet.by_id["N172D"].position is not None, 5, lambda: step(0.0))
        d.request()
        assert await wait_for(lambda: core.entries.get("N172D") is not None
                              and core.entries["N172D"].status == "pending", 20, lambda: step(0.02))
        core.command("alice", "N172D", "approve")
        route = core.entries["N172D"].planned.route
        d.state = 3
        here = route.point_at(40.0)
        d.telemetry(float(here[0]), float(here[1]), speed=3.0)
        assert await wait_for(lambda: np.hypot(*(np.asarray(core.fleet.by_id["N172D"].position) - here)) < 0.05,
                              5, lambda: step(0.0))
        sent_before = len(d.got)
        core.reroute("alice", "N172D", "1")
        e = core.entries["N172D"]
        assert e.status == "stopping"
        limit = 3.0 / core.map.scenario.planner.accel + REST_MARGIN_S
        t0 = mono.now()
        s = 40.0
        while e.status == "stopping" and mono.now() - t0 < limit + 1.0:
            s += 0.3  # 3 m/s, reported at the traffic's period; the SOC takes each before its clock moves
            p = route.point_at(s)
            d.telemetry(float(p[0]), float(p[1]), speed=3.0)
            assert await wait_for(lambda: np.hypot(*(np.asarray(core.fleet.by_id["N172D"].position) - p)) < 0.05,
                                  5, lambda: step(0.0))
            step(0.1)
        assert e.status == "failed" and "not holding at rest" in e.error, (e.status, e.error)
        assert limit - 0.2 <= mono.now() - t0 <= limit + 0.2
        holds = [m for m in d.got[sent_before:] if m.get_type() == "COMMAND_LONG"
                 and m.command == CMD_PAUSE_CONTINUE and m.param1 == 0]
        assert len(holds) >= int(limit) - 1, len(holds)  # the first, and once a second after it
        assert not any(m.get_type() == "MISSION_COUNT" for m in d.got[sent_before:])
        try:
            core.command("alice", "N172D", "resume")
            raise AssertionError("a resume after a failed reroute went out")
        except CommandError as exc:
            assert exc.status == 409
        alerts = [r for r in core.audit.rows(kind="alert") if r.details.get("kind") == "reroute_failed"]
        assert alerts and alerts[-1].aircraft == "N172D" and "not holding at rest" in alerts[-1].details["error"]
    finally:
        d.close()
        core.close()


def test_a_rerouted_aircraft_is_not_planned_from_a_position_its_telemetry_made_distrusted(tmp_path):
    asyncio.run(_distrusted_at_rest(tmp_path))


async def _distrusted_at_rest(tmp_path):
    """The SOC on its injected clocks: N172D, rerouted, reports a position off the map (refused:
    implausible), then holding at rest where it stopped. Within ``IMPLAUSIBLE_HOLD_S`` of the
    refused value it is not planned; after it, it is, from where it stopped."""
    from soc.operations import IMPLAUSIBLE_HOLD_S

    core, d, mono, step = await _on_injected_clocks(tmp_path)

    try:
        first = await _approved_at_its_start(core, d, lambda: step(0.02))
        rest = first.planned.route.point_at(20.0)
        d.state = 3
        d.telemetry(float(rest[0]), float(rest[1]))
        assert await wait_for(lambda: np.hypot(*(np.asarray(core.fleet.by_id["N172D"].position) - rest)) < 0.05,
                              5, lambda: step(0.0))
        core.reroute("alice", "N172D", "1")
        e = core.entries["N172D"]
        d.telemetry(1e5, 1e5)  # off the map: refused
        assert await wait_for(lambda: core.fleet.by_id["N172D"].implausible_at is not None, 5, lambda: step(0.0))
        refused_at = core.fleet.by_id["N172D"].implausible_at
        d.state = 4
        tr = core.fleet.by_id["N172D"]

        async def at_rest_report() -> None:
            """Holding at rest where it stopped, taken in by the SOC, then its clock moves on."""
            d.telemetry(float(rest[0]), float(rest[1]))
            assert await wait_for(lambda: tr.last_position_at == mono.now(), 5, lambda: step(0.0))
            step(0.1)

        while mono.now() < refused_at + IMPLAUSIBLE_HOLD_S - 0.2:
            await at_rest_report()
            assert e.status == "stopping", (mono.now() - refused_at, e.status)
        for _ in range(10):
            await at_rest_report()
        assert e.status in ("uploading", "pending") and np.linalg.norm(np.asarray(e.start) - rest) < 0.05
    finally:
        d.close()
        core.close()


def test_a_reroute_of_an_aircraft_in_failsafe_is_refused(tmp_path):
    asyncio.run(_in_failsafe(tmp_path))


async def _in_failsafe(tmp_path):
    """The SOC resumes a rerouted aircraft once its clearance is in; for one in failsafe that
    resume would end the failsafe, which only an operator's resume may. Refused (409) with the
    reason, nothing sent, the clearance in force kept; audited."""
    from soc.app import Soc
    from soc.operations import CommandError

    soc = Soc(_config(tmp_path))
    await soc.start()
    core = soc.core
    d = FakeCompanion(soc.mavlink_port, AIRCRAFT["N172D"])
    try:
        pump = _pump({"N172D": d})
        first = await _approved_at_its_start(core, d, pump)
        start = core.map.to_json()["routes"]["N172D"][0]
        d.state = 6  # failsafe
        d.telemetry(*start)
        assert await wait_for(lambda: core.fleet.by_id["N172D"].state == 6, 5, pump)
        sent_before = len(d.got)
        try:
            core.reroute("alice", "N172D", "1")
            raise AssertionError("the reroute of an aircraft in failsafe was accepted")
        except CommandError as exc:
            assert exc.status == 409 and "in failsafe" in str(exc), exc
        assert core.entries["N172D"] is first and first.status == "approved"
        pump()
        assert not any(m.get_type() in ("COMMAND_LONG", "MISSION_COUNT") for m in d.got[sent_before:])
        refused = [r for r in core.audit.rows(kind="command") if r.details.get("command") == "reroute"]
        assert refused and "in failsafe" in refused[-1].details["refused"]
    finally:
        d.close()
        await soc.stop()
