"""Tracked obstacles: ADSB_VEHICLE from signed companion stand-ins over real UDP into the
SOC's snapshot (ENU position back from lat / lon, velocity, reporters, age), merged
across aircraft, expired on the SOC's injected clock; unsigned and wrongly signed
reports ignored."""
from __future__ import annotations

import asyncio

from safetaxi.wire.mavlink.telemetry import adsb_icao, adsb_vehicle
from safetaxi.wire.mavlink.dialect import COMP_ONBOARD_COMPUTER
from safetaxi.wire.mavlink.url import parse_link_url
from soc.operations import SocCore

from .helpers import GEO, FakeCompanion, key_of, load, wait_for


class Clock:
    """The SOC's monotonic clock, moved by the test."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_tracked_obstacles_merge_expire_and_need_a_signature(tmp_path):
    asyncio.run(_tracked(tmp_path))


async def _tracked(tmp_path):
    clock = Clock(1000.0)
    core = SocCore(load(tmp_path, mavlink_extra="obstacle_timeout_s = 2.0"), mono=clock)
    await core.endpoint.open()
    port = core.endpoint.port
    nv1, nv2 = FakeCompanion(port, 1), FakeCompanion(port, 2)
    intruder = FakeCompanion(port, 1, key=key_of(99))  # claims system 1, wrong key
    unsigned = parse_link_url(f"udpout://127.0.0.1:{port}").open(source_system=1,
                                                                  source_component=COMP_ONBOARD_COMPUTER)
    box = f"{adsb_icao('box1'):06x}"

    def tracked() -> dict:
        return {o["id"]: o for o in core.snapshot()["tracked"]}

    try:
        # 1. one report: at its ENU position (degE7 resolution ~1 cm), with its velocity
        nv1.obstacle("box1", 1.234, -2.5, ve=0.2)
        assert await wait_for(lambda: box in tracked(), 5)
        o = tracked()[box]
        assert abs(o["position"][0] - 1.234) < 0.02 and abs(o["position"][1] + 2.5) < 0.02, o
        assert abs(o["velocity"][0] - 0.2) < 0.01 and abs(o["velocity"][1]) < 0.01 and abs(o["speed"] - 0.2) < 0.01
        assert abs(o["heading"]) < 0.01  # course East = 0 rad ENU
        assert o["callsign"] == "box1" and o["reported_by"] == "nv1" and o["seen_by"] == ["nv1"]
        assert o["age_s"] == 0.0

        # 2. the same body from nv2, later: the newest wins, both are listed as reporters
        clock.t += 0.5
        nv2.obstacle("box1", 1.30, -2.5)  # at rest: no course, so no velocity vector
        assert await wait_for(lambda: tracked()[box]["reported_by"] == "nv2", 5)
        o = tracked()[box]
        assert abs(o["position"][0] - 1.30) < 0.02 and o["velocity"] is None and o["speed"] == 0.0
        assert o["seen_by"] == ["nv1", "nv2"]
        # an older view (nv1 last saw it 3 s ago) does not replace it
        nv1.obstacle("box1", 9.0, 9.0, age=3.0)
        nv1.obstacle("sync", 0.0, 0.0)
        assert await wait_for(lambda: f"{adsb_icao('sync'):06x}" in tracked(), 5)
        assert tracked()[box]["reported_by"] == "nv2" and abs(tracked()[box]["position"][0] - 1.30) < 0.02
        clock.t += 0.4
        assert abs(tracked()[box]["age_s"] - 0.4) < 1e-9

        # 3. wrongly signed, unsigned and coordinate-less reports are ignored
        link1 = core.endpoint.links[1]
        rej0 = link1.policy.stats.total_rejected
        intruder.obstacle("ghost1", 0.0, 0.0)
        bad = adsb_vehicle(GEO, _obstacle("ghost2"))
        unsigned.mav.send(bad)
        no_coords = adsb_vehicle(GEO, _obstacle("ghost3"))
        no_coords.flags = 0
        nv1.send(no_coords)
        nv1.obstacle("sync2", 0.0, 0.0)
        assert await wait_for(lambda: f"{adsb_icao('sync2'):06x}" in tracked(), 5)
        ids = set(tracked())
        assert not {f"{adsb_icao(g):06x}" for g in ("ghost1", "ghost2", "ghost3")} & ids, ids
        assert link1.policy.stats.total_rejected == rej0 + 2
        assert core.fleet.adsb_ignored == 1

        # 4. expiry on the SOC's clock: nv1 and nv2 last reported box1 at t0 + 0.5
        last = 1000.5
        clock.t = last + 2.0 - 0.01
        assert box in tracked() and tracked()[box]["seen_by"] == ["nv1", "nv2"]
        clock.t = last + 2.0 + 0.01
        assert box not in tracked()
        clock.t = 1000.9 + 2.0 + 0.01  # the sync bodies' last report + the timeout
        core.tick()  # the monitor expires them too, with no console asking for snapshots
        assert not core.fleet.obstacles
    finally:
        for p in (nv1, nv2, intruder):
            p.close()
        unsigned.close()
        core.close()


def _obstacle(name: str):
    import numpy as np

    from companion.estimator import Obstacle

    return Obstacle(name, np.zeros(2), np.zeros(2), 0.3, 0.0)
