"""A re-plan amends only the clearances whose flight plan it changed: the SOC on its injected
clocks, four signed companion stand-ins over real UDP taking their uploads with the real mission
receiver; the last aircraft through the intersection falls behind (it stays at its start), the
others report where their plans have them. When the late one's MISSION_ACKs are lost, the SOC
learns from its telemetry that it took the amendment."""
from __future__ import annotations

import asyncio
import itertools

import numpy as np

from safetaxi.clock import ManualClock
from soc.operations import SocCore

from .helpers import AIRCRAFT, FakeCompanion, load, wait_for


def test_a_replan_amends_only_the_aircraft_it_re_timed(tmp_path):
    asyncio.run(_replan(tmp_path, lose_acks=False))


def test_an_amendment_whose_acks_were_lost_is_taken_from_the_telemetry(tmp_path):
    asyncio.run(_replan(tmp_path, lose_acks=True))


async def _replan(tmp_path, lose_acks: bool):
    mono, wall = ManualClock(1000.0), ManualClock(1_790_000_000.0)
    core = SocCore(load(tmp_path), mono=mono.now, wall=wall.now)
    await core.endpoint.open()
    peers = {a: FakeCompanion(core.endpoint.port, s) for a, s in AIRCRAFT.items()}
    routes = core.map.to_json()["routes"]

    def step(dt: float) -> None:
        mono.advance(dt)
        wall.advance(dt)
        core.tick()
        for p in peers.values():
            p.pump()

    def replans() -> list:
        return [r for r in core.audit.rows(kind="system") if r.details.get("event") == "replan"]

    try:
        for a, p in peers.items():
            p.telemetry(*routes[a][0])
        assert await wait_for(lambda: all(core.fleet.by_id[a].position is not None for a in peers), 5,
                              lambda: step(0.0))
        for p in peers.values():
            p.request()
        assert await wait_for(lambda: all(core.entries.get(a) is not None and core.entries[a].status == "pending"
                                          for a in peers), 20, lambda: step(0.02))
        for a in peers:
            core.command("alice", a, "approve")
        traffic = core.planner.traffic
        (order,) = [o for o in traffic.plan.passing_order.values() if len(o) == len(peers)]
        late = order[-1]  # the last one through: no one waits on it
        uploads = {a: len(p.accepted) for a, p in peers.items()}
        versions = {a: fp.version for a, fp in traffic.flight_plans.items()}
        peers[late].drop_acks = lose_acks

        def report() -> dict:
            t = core.planner.t(wall.now() + 0.1)
            sent = {}
            for a, p in peers.items():
                if a == late:
                    sent[a] = np.asarray(routes[a][0], float)
                else:
                    s, _v, _a = core.planner.traffic.flight_plans[a].reference.progress(t)
                    sent[a] = core.planner.traffic.members[a].route.point_at(s)
                p.telemetry(*sent[a])
            return sent

        for _ in range(300):  # 30 s on the SOC's clocks, at the traffic's period
            sent = report()
            # the SOC has taken them in before its clocks move on
            assert await wait_for(lambda: all(np.hypot(*(np.asarray(core.fleet.by_id[a].position) - sent[a])) < 0.02
                                              for a in peers), 5, lambda: step(0.0))
            step(0.1)
            if replans():
                break
        (replan,) = replans()[:1]
        assert replan.details["lateness_s"][late] > 1.0 and replan.details["retimed"] == [late], replan.details
        # its amendment goes up; the others keep the flight plans and clearances they have
        assert await wait_for(lambda: len(peers[late].accepted) > uploads[late], 10, lambda: step(0.02))
        amended = peers[late].accepted[-1][1]
        assert amended.amends is not None
        for a in peers:
            if a != late:
                assert len(peers[a].accepted) == uploads[a], a
                assert traffic.flight_plans[a].version == versions[a], a
        assert traffic.flight_plans[late].version == traffic.version > versions[late]
        entry = core.entries[late]
        if not lose_acks:
            assert await wait_for(lambda: entry.planned.clearance.clearance_id == amended.clearance_id, 5,
                                  lambda: step(0.02))
            return
        # no ACK reaches the SOC: its upload times out (the retries cover ~6 s), then the telemetry,
        # which names the clearance the aircraft holds, makes it take the amendment as uploaded
        held = entry.planned.clearance.clearance_id
        reports = itertools.count()

        def step_reporting() -> None:
            step(0.02)
            if next(reports) % 10 == 0:
                report()

        def timed_out() -> bool:
            return any(r.details.get("clearance_id") == amended.clearance_id and not r.details["ok"]
                       for r in core.audit.rows(kind="upload"))

        assert await wait_for(timed_out, 30, step_reporting)
        assert await wait_for(lambda: entry.planned.clearance.clearance_id == amended.clearance_id, 10,
                              step_reporting)
        (decision,) = [r for r in core.audit.rows(kind="decision")
                       if r.details.get("clearance_id") == amended.clearance_id]
        assert decision.details["confirmed"] == "telemetry" and decision.details["amends"] == held
        assert not entry.unconfirmed
    finally:
        for p in peers.values():
            p.close()
        core.close()
