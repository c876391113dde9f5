"""A stock GCS beside the SOC: pymavlink's ``mavlink_connection("udpin:...")`` (what
MAVProxy is built on), without any signing key, on the SOC's ``[mavlink] gcs`` output.
It sees every stand-in aircraft's HEARTBEAT, GLOBAL_POSITION_INT and ADSB_VEHICLE
under the aircraft's system id, byte for byte as the aircraft signed them, and the
SOC's own HEARTBEAT; nothing the SOC rejected; and forwarding costs the endpoint no
measurable processing time."""
from __future__ import annotations

import asyncio
import hashlib
import statistics

import pytest

from safetaxi.wire.mavlink.dialect import mavlink, mavutil
from soc.config import FormatError
from soc.operations import SocCore

from .helpers import AIRCRAFT, SOC_SYS, FakeCompanion, free_udp_port, key_of, load, wait_for


def test_gcs_sees_every_aircraft_signed_and_the_soc(tmp_path):
    asyncio.run(_gcs(tmp_path))


async def _gcs(tmp_path):
    gport = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gport}")  # no setup_signing: no key
    core = SocCore(load(tmp_path, mavlink_extra=f'gcs = ["udpout://127.0.0.1:{gport}"]'))
    await core.endpoint.open()
    peers = {s: FakeCompanion(core.endpoint.port, s) for s in AIRCRAFT.values()}
    intruder = FakeCompanion(core.endpoint.port, 1, key=key_of(99))
    seen: dict[tuple[int, str], list] = {}

    def read_gcs() -> None:
        while (m := gcs.recv_msg()) is not None:
            if m.get_type() != "BAD_DATA":
                seen.setdefault((m.get_srcSystem(), m.get_type()), []).append(m)

    want = {(s, t) for s in AIRCRAFT.values() for t in ("HEARTBEAT", "GLOBAL_POSITION_INT", "ADSB_VEHICLE")}
    try:
        core.tick()  # the SOC's first HEARTBEAT
        intruder.obstacle("ghost", 0.0, 0.0)
        for s, p in peers.items():
            p.telemetry(float(s), 0.0)
            p.obstacle(f"box{s}", float(s), 1.0)
        assert await wait_for(lambda: want <= set(seen) and (SOC_SYS, "HEARTBEAT") in seen, 5, read_gcs), set(seen)
        for (sysid, mtype), msgs in seen.items():
            if sysid == SOC_SYS:
                hb = msgs[0]
                assert mtype == "HEARTBEAT" and hb.type == mavlink.MAV_TYPE_GCS and hb.get_srcComponent() == 190
                continue
            raw = bytes(msgs[0].get_msgbuf())
            # unchanged: still signed, and the signature is the aircraft's own
            assert raw[2] & mavlink.MAVLINK_IFLAG_SIGNED, mtype
            assert hashlib.sha256(key_of(sysid) + raw[:-6]).digest()[:6] == raw[-6:], (sysid, mtype)
        for s in AIRCRAFT.values():
            adsb = seen[(s, "ADSB_VEHICLE")][0]
            assert adsb.callsign == f"box{s}"
            gpi = seen[(s, "GLOBAL_POSITION_INT")][0]
            assert gpi.lat != 0 and gpi.hdg == 9000
        # the intruder's report was rejected by the SOC, so never forwarded
        assert all(m.callsign != "ghost" for m in seen[(1, "ADSB_VEHICLE")])
        assert core.endpoint.links[1].policy.stats.total_rejected == 1

        # processing time of the endpoint with and without forwarding, interleaved in
        # blocks so both see the same machine load
        ep = core.endpoint
        timed: dict[bool, list[float]] = {True: [], False: []}
        forward = ep.forward
        for block in range(30):
            on = block % 2 == 0
            ep.forward = forward if on else None
            n0, d0 = len(ep.processing_ms), ep.datagrams
            for s, p in peers.items():
                p.telemetry(float(s), 0.0)
            assert await wait_for(lambda: ep.datagrams >= d0 + 5 * len(peers), 5)
            timed[on] += list(ep.processing_ms)[n0:]
            read_gcs()
        ep.forward = forward
        with_fwd, without = statistics.median(timed[True]), statistics.median(timed[False])
        # a sendto of ~60 bytes per GCS: tens of microseconds at most, against a 10 ms budget
        assert with_fwd - without < 0.05, (with_fwd, without)
        print(f"endpoint processing_ms p50: {with_fwd:.4f} with forwarding, {without:.4f} without "
              f"({len(timed[True])} / {len(timed[False])} datagrams)")
        assert core.gcs is not None and core.gcs.dropped == 0
    finally:
        for p in (*peers.values(), intruder):
            p.close()
        core.close()
        gcs.close()


@pytest.mark.parametrize("value, problem", [
    ('"udpout://127.0.0.1:14550"', "list"),
    ('["udpin://0.0.0.0:14550"]', "udpout"),
    ('["udpout://0.0.0.0:14550"]', "wildcard"),
    ('[14550]', "udpout"),
])
def test_gcs_config_errors(tmp_path, value, problem):
    with pytest.raises(FormatError) as err:
        load(tmp_path, mavlink_extra=f"gcs = {value}")
    assert "mavlink.gcs" in str(err.value) and problem in str(err.value), str(err.value)


def test_no_gcs_by_default(tmp_path):
    core = SocCore(load(tmp_path))
    try:
        assert core.gcs is None and core.endpoint.forward is None
    finally:
        core.close()
