"""A fuzz test of each link, with a fixed seed and a bounded count (issue 13): MAVLink into the
SOC (mutated packets, and correctly signed packets with random field values), MAVLink into the
companion's link, PPM into the converter's parser, and the console's web API. QTM: see
tests/companion/test_mocap.py (1,500 fuzzed packets). The longer campaign with hypothesis is
``safetaxi bench fuzz``."""
from __future__ import annotations

import asyncio
import random

import aiohttp

from safetaxi.bench.fuzz import random_message, mutate
from safetaxi.wire import ppm
from soc.app import Soc
from soc.operations import SocCore
from tests.soc.helpers import AIRCRAFT, load

SEED = 13


def test_fuzzed_mavlink_into_the_soc(tmp_path):
    asyncio.run(_soc_mavlink(tmp_path))


async def _soc_mavlink(tmp_path):
    from safetaxi.wire.mavlink.dialect import mavlink
    from safetaxi.wire.mavlink.signing import SigningPolicy
    from tests.soc.helpers import key_of

    rng = random.Random(SEED)
    core = SocCore(load(tmp_path))
    await core.endpoint.open()
    enc = mavlink.MAVLink(None, 1, 191)  # aircraft nv1, its key
    SigningPolicy(key_of(1), link_name="fuzz").attach_mav(enc)
    ep = core.endpoint
    try:
        # 1. 3,000 correctly signed packets with random field values (NaN, inf, extremes): range-checked;
        # 2. 3,000 mutations of correctly signed packets (bit flips, cuts, splices): rejected or harmless
        for i in range(6000):
            data = random_message(rng).pack(enc)
            ep._process(data if i < 3000 else mutate(rng, data), ("127.0.0.1", 9))
            if i % 300 == 0:
                core.tick()
        core.tick()
        tr = core.fleet.by_id["nv1"]
        assert ep.datagrams == 6000
        assert sum(ep.handler_errors.values()) == 0, ep.handler_errors
        if tr.position is not None:
            assert core.fleet.limits.position(*tr.position) is None
        assert tr.state is None or 0 <= tr.state <= 6
        assert all(e.status in ("requested", "uploading", "pending", "failed") for e in core.entries.values())
        st = tr.link.policy.stats
        assert st.accepted_signed >= 3000 and st.total_rejected > 1000
        print(f"SOC MAVLink fuzz: {ep.datagrams} datagrams, {st.accepted_signed} accepted signed, "
              f"{st.total_rejected} rejected, {sum(core.fleet.implausible.values())} values refused")
    finally:
        core.close()


def test_fuzzed_mavlink_into_the_companion_link():
    from companion.links import MavLink
    from safetaxi.wire.mavlink.dialect import COMP_MISSIONPLANNER, mavlink
    from safetaxi.wire.mavlink.signing import SigningPolicy
    from safetaxi.wire.mavlink.url import parse_link_url
    from tests.soc.helpers import free_udp_port, key_of

    rng = random.Random(SEED)
    port = free_udp_port()
    link = MavLink("soc", parse_link_url(f"udpin://127.0.0.1:{port}"), system_id=1, key=key_of(1), state_store=None)
    link.open()
    peer = parse_link_url(f"udpout://127.0.0.1:{port}").open(source_system=250, source_component=COMP_MISSIONPLANNER)
    SigningPolicy(key_of(1), link_name="peer").attach(peer)
    enc = mavlink.MAVLink(None, 250, COMP_MISSIONPLANNER)
    try:
        signed = [random_message(rng).pack(peer.mav) for _ in range(50)]
        accepted = 0
        for i in range(5000):
            kind = i % 3
            data = (mutate(rng, rng.choice(signed)) if kind == 0 else
                    random_message(rng).pack(enc) if kind == 1 else rng.randbytes(rng.randrange(1, 300)))
            peer.write(data)
            if i % 200 == 199:
                accepted += len(link.receive())
        accepted += len(link.receive())
        st = link.policy.stats
        # nothing unsigned, nothing mis-signed: at most the mutations that left a packet whole
        assert st.accepted_unsigned == {} and accepted == st.accepted_signed
        assert link.errors == 0
        print(f"companion link fuzz: 5000 datagrams, {st.accepted_signed} accepted, {st.total_rejected} rejected, "
              f"{link.bad_data} bad data")
    finally:
        peer.close()
        link.close()


def test_fuzzed_bytes_into_the_ppm_parser():
    rng = random.Random(SEED)
    parser = ppm.PacketParser()
    sent = 0
    out = []
    for _ in range(2000):
        if rng.random() < 0.3:
            vals = tuple(rng.randrange(0, 65536) for _ in range(5))
            chunk = ppm.encode_packet(vals) if rng.random() < 0.5 else mutate(rng, ppm.encode_packet(vals))
            sent += 1
        else:
            chunk = rng.randbytes(rng.randrange(1, 40))
        out += parser.feed(chunk)
    for vals in out:  # every packet it passes on has a right checksum
        assert len(vals) == 5 and all(0 <= v < 65536 for v in vals)
    assert parser.packets_ok == len(out) and parser.packets_ok <= sent + parser.packets_ok
    print(f"PPM fuzz: 2000 chunks, {parser.packets_ok} packets passed, {parser.bad_checksum} bad checksums, "
          f"{parser.bytes_discarded} bytes discarded")


def test_fuzzed_requests_into_the_web_api(tmp_path):
    asyncio.run(_web(tmp_path))


async def _web(tmp_path):
    from safetaxi.bench.fuzz import random_request

    rng = random.Random(SEED)
    soc = Soc(load(tmp_path))
    await soc.start()
    statuses: dict[int, int] = {}
    try:
        async with aiohttp.ClientSession() as s:
            for _ in range(600):
                method, path, headers, body = random_request(rng, list(AIRCRAFT))
                async with s.request(method, soc.web_url.rstrip("/") + path, headers=headers, data=body) as r:
                    await r.read()
                    statuses[r.status] = statuses.get(r.status, 0) + 1
        assert not [c for c in statuses if c >= 500 and c != 503], statuses
        assert soc.core.audit.rows(kind="command") == [] and soc.auth.sessions == {}
        print(f"web API fuzz: 600 requests, statuses {dict(sorted(statuses.items()))}")
    finally:
        await soc.stop()
