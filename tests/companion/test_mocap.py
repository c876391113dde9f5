"""companion.mocap against the QTM RT emulator, through Qualisys' real qtm_rt SDK."""
from __future__ import annotations

import asyncio
import math
import socket

import numpy as np
import pytest

pytest.importorskip("qtm_rt")

from safetaxi.clock import ManualClock  # noqa: E402
from companion.estimator import StateEstimator  # noqa: E402
from companion.mocap import MocapError, QtmClient, parse_mocap_url  # noqa: E402
from hil.emulators.qtm_server import QtmServer  # noqa: E402

TIMEOUT = 10.0


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, TIMEOUT))


def yaw(psi):
    c, s = math.cos(psi), math.sin(psi)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


async def until(pred, attempts=400):
    """Bounded polling: let the event loop move bytes until pred() holds."""
    for _ in range(attempts):
        if pred():
            return True
        await asyncio.sleep(0.005)
    return pred()


def test_url_parsing():
    u = parse_mocap_url("qtm://10.0.0.5?body=cub1")
    assert (u.host, u.port, u.body, u.frames, u.version) == ("10.0.0.5", 22223, "cub1", "allframes", "1.25")
    u = parse_mocap_url("qtm://h:1234?body=cub%201&frames=frequency:50&version=1.21&timeout=2")
    assert (u.port, u.body, u.frames, u.version, u.timeout) == (1234, "cub 1", "frequency:50", "1.21", 2.0)
    for bad, match in [("tcp://h?body=a", "scheme"), ("qtm://?body=a", "host"),
                       ("qtm://h", "body"), ("qtm://h?body=a&frames=some", "frames"),
                       ("qtm://h?body=a&x=1", "unknown"), ("qtm://h?body=a&version=1.2", "1.8"),
                       ("qtm://h:99999?body=a", "port")]:
        with pytest.raises(ValueError, match=match):
            parse_mocap_url(bad)


def test_streams_into_estimator():
    async def main():
        srv = QtmServer("127.0.0.1", 0, ["cub1", "obs1", "stranger"])
        await srv.start()
        clock = ManualClock(100.0)
        est = StateEstimator("cub1", {"obs1": 0.25})
        frames_seen = []
        client = QtmClient(f"qtm://127.0.0.1:{srv.port}?body=cub1", est, clock=clock,
                           on_frame=lambda t, fn, samples: frames_seen.append((t, fn)))
        try:
            names = await client.connect()
            assert names == ["cub1", "obs1", "stranger"]
            assert client.ignored_bodies == {"stranger"}
            await client.start()
            assert await until(lambda: srv.streaming_client_count == 1)
            psi, v = 0.5, 0.5
            for k in range(60):
                t = k * 0.01
                pos = (1000 * v * t * math.cos(psi), 1000 * v * t * math.sin(psi), 50.0)
                poses = {
                    "cub1": None if 20 <= k < 26 else (pos, yaw(psi)),
                    "obs1": ((2000.0 - 100.0 * t, 500.0, 0.0), yaw(math.pi)),
                    "stranger": ((0.0, 0.0, 0.0), yaw(0.0)),
                }
                clock.set(100.0 + 5.0 + t + 0.002)  # receipt 2 ms after the frame
                srv.publish(k + 1, int(round(t * 1e6)), poses)
                assert await until(lambda: client.frames == k + 1)
            assert [fn for _, fn in frames_seen] == list(range(1, 61))
            # the QTM time base is mapped into the companion clock (offset = min latency)
            assert client.offset == pytest.approx(105.002)
            assert frames_seen[-1][0] == pytest.approx(105.002 + 0.59)
            assert est.age(clock.now()) == pytest.approx(0.0, abs=1e-9)
            s = est.state()
            t_end = 0.59
            assert s[0] == pytest.approx(v * t_end * math.cos(psi), abs=0.002)
            assert s[1] == pytest.approx(v * t_end * math.sin(psi), abs=0.002)
            assert s[2] == pytest.approx(psi, abs=1e-4)  # column-major handled (else -psi)
            assert s[3] == pytest.approx(v, abs=0.03)
            assert est.own.invalid_samples == 6 and est.dropouts == 1
            assert est.longest_gap_s == pytest.approx(0.07)
            assert client.samples_rejected == 6
            assert est.ignored == {"stranger": 60}
            (o,) = est.obstacles(clock.now())
            assert o.name == "obs1" and o.radius == 0.25
            assert o.position == pytest.approx([2.0 - 0.1 * t_end, 0.5], abs=0.002)
            assert o.velocity == pytest.approx([-0.1, 0.0], abs=0.02)
            assert client.callback_errors == 0
            # QTM goes away: disconnect noticed, estimate holds and ages
            await srv.stop()
            assert await until(lambda: not client.connected)
            assert client.disconnects == 1
            clock.advance(0.5)
            assert est.age(clock.now()) == pytest.approx(0.5)
            assert np.all(np.isfinite(est.state()))
        finally:
            await client.close()
            await srv.stop()

    run(main())


def test_raw_qtm_time_without_clock_and_frequency_option():
    async def main():
        srv = QtmServer("127.0.0.1", 0, ["cub1"], frequency_hz=100.0)
        await srv.start()
        est = StateEstimator("cub1")
        client = QtmClient(f"qtm://127.0.0.1:{srv.port}?body=cub1&frames=frequency:50", est)
        try:
            await client.connect()
            await client.start()
            for k in range(10):
                srv.publish(k + 1, 1_000_000 + k * 10_000, {"cub1": ((0.0, 0.0, 0.0), yaw(0.1))})
            assert await until(lambda: client.frames >= 5)
            assert await until(lambda: client.last_frame_number == 9)
            assert client.frames == 5  # every 2nd frame
            assert est.own.t_last == pytest.approx(1.08)
        finally:
            await client.close()
            await srv.stop()

    run(main())


def test_unknown_own_body_and_unreachable_server():
    async def main():
        srv = QtmServer("127.0.0.1", 0, ["other"])
        await srv.start()
        try:
            client = QtmClient(f"qtm://127.0.0.1:{srv.port}?body=cub1", StateEstimator("cub1"))
            with pytest.raises(MocapError, match="not defined"):
                await client.connect()
            assert not client.connected
            assert await until(lambda: srv.client_count == 0)
        finally:
            await srv.stop()
        # a port nobody listens on
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        client = QtmClient(f"qtm://127.0.0.1:{port}?body=cub1&timeout=1", StateEstimator("cub1"))
        with pytest.raises(MocapError, match="cannot connect"):
            await client.connect()

    run(main())
    with pytest.raises(ValueError):
        QtmClient("qtm://h?body=a", StateEstimator("b"))


def _raw(ptype: int, payload: bytes, size: int | None = None) -> bytes:
    """A QTM RT packet: little-endian (size, type) header, then the payload."""
    import struct

    return struct.pack("<II", 8 + len(payload) if size is None else size, ptype) + payload


async def _streaming_client(bodies=("cub1",)):
    srv = QtmServer("127.0.0.1", 0, list(bodies))
    await srv.start()
    clock = ManualClock(100.0)
    est = StateEstimator("cub1")
    client = QtmClient(f"qtm://127.0.0.1:{srv.port}?body=cub1", est, clock=clock)
    await client.connect()
    await client.start()
    assert await until(lambda: srv.streaming_client_count == 1)
    return srv, clock, client


async def _frame(srv, client, clock, k: int) -> bool:
    clock.set(100.0 + 0.01 * k)
    srv.publish(k, k * 10_000, {"cub1": ((10.0 * k, 0.0, 0.0), yaw(0.0))})
    return await until(lambda: client.last_frame_number == k)


def test_malformed_qtm_packets_are_dropped_and_counted_without_losing_the_stream():
    """Issue 13, break 8: one packet of a type qtm_rt does not know made it raise in
    data_received and the connection die; now it is dropped and counted, and so are 1,500
    fuzzed packets (fixed seed) with valid framing: the stream goes on, frames keep coming."""
    import random

    async def main():
        srv, clock, client = await _streaming_client()
        try:
            assert await _frame(srv, client, clock, 1)
            srv.send_raw(_raw(42, b"\x00" * 16))  # an unknown packet type
            assert await _frame(srv, client, clock, 2)
            assert client.malformed_packets == 1 and client.connected and client.disconnects == 0
            rng = random.Random(13)
            for i in range(1500):
                ptype = rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, rng.randrange(10, 2**32)])
                srv.send_raw(_raw(ptype, rng.randbytes(rng.randrange(0, 200))))
                if i % 100 == 99:
                    assert await _frame(srv, client, clock, 3 + i // 100), i
            assert client.connected and client.disconnects == 0 and client.framing_errors == 0
            assert client.malformed_packets > 500 and client.own_streak >= 1
            assert client.estimator.state()[0] == pytest.approx(0.01 * (3 + 1499 // 100), abs=1e-3)
        finally:
            await client.close()
            await srv.stop()

    run(main())


def test_a_bad_qtm_size_header_loses_the_framing_and_disconnects():
    """A size below the header's (qtm_rt looped on it) or of 0x7FFFFFF0 (qtm_rt waited for 2 GiB,
    still 'connected'): the framing is lost, counted, and the connection closed at once, so the
    companion reconnects."""
    async def main():
        for size in (0, 3, 0x7FFFFFF0):
            srv, clock, client = await _streaming_client()
            try:
                assert await _frame(srv, client, clock, 1)
                srv.send_raw(_raw(3, b"", size=size))
                assert await until(lambda: not client.connected), size
                assert client.framing_errors == 1
            finally:
                await client.close()
                await srv.stop()

    run(main())


def test_a_wedged_stream_is_seen_by_its_frame_clock():
    """Connected and streaming, but no frame: stalled after STALL_S of the companion's clock,
    whatever the socket says."""
    from companion.mocap import STALL_S

    async def main():
        srv, clock, client = await _streaming_client()
        try:
            assert await _frame(srv, client, clock, 1)
            assert not client.stalled(clock.now())
            # a legal size the stream never completes: qtm_rt and the guard both wait for it
            srv.send_raw(_raw(3, b"\x00" * 8, size=8 * 2**20))
            for k in range(2, 10):
                srv.publish(k, k * 10_000, {"cub1": ((0.0, 0.0, 0.0), yaw(0.0))})
            clock.advance(STALL_S / 2)
            assert client.connected and not client.stalled(clock.now())
            clock.advance(STALL_S)
            assert client.connected and client.stalled(clock.now()) and client.last_frame_number == 1
            await client.restart()
            assert client.stalls == 1 and not client.connected
        finally:
            await client.close()
            await srv.stop()

    run(main())


def test_deferred_frames_are_taken_on_the_clock_of_the_take():
    """In lockstep, frames wait in the client (``deferred``) until the companion takes them in on
    a TICK, on that TICK's time; the harness's QTM emulator holds them (``hold_frames``) until it
    flushes, before the TICKs. Frames taken three at a time get the sample times they would
    get one by one: QTM time + the smallest latency seen."""

    async def main():
        srv = QtmServer("127.0.0.1", 0, ["cub1"], hold_frames=True)
        await srv.start()
        clock = ManualClock(100.0)
        est = StateEstimator("cub1")
        seen = []
        client = QtmClient(f"qtm://127.0.0.1:{srv.port}?body=cub1", est, clock=clock, deferred=True,
                           on_frame=lambda t, fn, samples: seen.append((fn, t)))
        try:
            await client.connect()
            await client.start()
            assert await until(lambda: srv.streaming_client_count == 1)
            for k in range(1, 10):
                clock.set(100.0 + 0.01 * k)  # the tick of frame k
                srv.publish(k, k * 10_000, {"cub1": ((100.0 * k, 0.0, 0.0), yaw(0.0))})
                if k % 3:
                    continue  # an idle tick: no TICK, no flush
                await asyncio.sleep(0.02)
                assert not client._pending  # held by the server until the flush
                srv.flush()
                assert await until(lambda: len(client._pending) == 3)
                assert client.frames == k - 3  # arrived, not taken in
                client.take_pending()  # the TICK
                assert client.frames == k and not client._pending
            assert [fn for fn, _t in seen] == list(range(1, 10))
            assert [t for _fn, t in seen] == pytest.approx([100.0 + 0.01 * k for k in range(1, 10)], abs=1e-9)
            assert est.age(clock.now()) == pytest.approx(0.0, abs=1e-9)
            assert est.state()[0] == pytest.approx(0.9, abs=1e-3)
            assert client.pending_dropped == 0
        finally:
            await client.close()
            await srv.stop()

    run(main())


def test_deferred_frames_are_bounded():
    """A client that is never ticked keeps the newest MAX_PENDING_FRAMES and counts the rest."""
    from companion.mocap import MAX_PENDING_FRAMES

    client = QtmClient("qtm://127.0.0.1:1?body=cub1", StateEstimator("cub1"), deferred=True)
    for k in range(MAX_PENDING_FRAMES + 25):
        client._on_packet(k)
    assert len(client._pending) == MAX_PENDING_FRAMES and client.pending_dropped == 25
    assert client._pending[0] == 25
