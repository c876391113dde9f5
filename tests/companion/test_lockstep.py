"""Lockstep codec, SimClock rules and the harness driver over real UDP."""
from __future__ import annotations

import asyncio
import math
import socket
import threading

import pytest

from safetaxi.wire.lockstep import (SIZE, DoneFlag, Kind, LockstepDriver, LockstepError, Message, SimClock,
                                decode, due_us, encode_done, encode_tick)


def test_roundtrip_and_size():
    b = encode_tick(7, 1_700_000_000_123_456)
    assert len(b) == SIZE == 26 and b[:4] == b"STLK"
    m = decode(b)
    assert m == Message(Kind.TICK, 7, 1_700_000_000_123_456, 0, 0)
    assert m.t == pytest.approx(1_700_000_000.123456)
    d = decode(encode_done(7, 5, DoneFlag.DUPLICATE))
    assert d.kind is Kind.DONE and d.flags == DoneFlag.DUPLICATE and d.next_us == 5  # no due time: every tick
    assert decode(encode_done(7, 5, next_us=90_000)).next_us == 90_000


def test_due_us_never_late():
    now_us = 1_700_000_000_000_000
    for k in range(1, 200):  # deadlines on a 1/30 s grid in Unix seconds, as the companion keeps them
        due = now_us / 1e6 + k / 30.0
        n = due_us(due, now_us)
        # the first tick the follower would act at (now >= due - 1e-9) is never before next_us
        first = next(t for t in range(now_us, now_us + 10_000_000, 10_000) if t / 1e6 >= due - 1e-9)
        assert now_us <= n <= first
    assert due_us(now_us / 1e6 - 1.0, now_us) == now_us  # overdue: at once
    assert due_us(math.inf, now_us) == 2**63 - 1 and due_us(-math.inf, now_us) == now_us
    assert due_us(math.nan, now_us) == now_us


@pytest.mark.parametrize("data", [b"", b"STLK", b"XXXX" + bytes(22), b"STLK\x09" + bytes(21), bytes(100)])
def test_garbage_is_refused(data):
    with pytest.raises(LockstepError):
        decode(data)


def test_encode_ranges():
    with pytest.raises(LockstepError):
        encode_tick(-1, 0)
    with pytest.raises(LockstepError):
        encode_tick(2**32, 0)


def test_simclock_rules():
    c = SimClock()
    assert c.now() == 0.0 and not c.started
    assert c.accept(Message(Kind.TICK, 1, 2_000_000)) is DoneFlag.PROCESSED
    assert c.now() == 2.0 and c.started
    assert c.accept(Message(Kind.TICK, 1, 2_000_000)) is DoneFlag.DUPLICATE  # lost DONE: answer again
    assert c.accept(Message(Kind.TICK, 2, 2_000_000)) is DoneFlag.PROCESSED  # time may stand still
    assert c.accept(Message(Kind.TICK, 3, 1_000_000)) is DoneFlag.REJECTED  # backwards
    assert c.accept(Message(Kind.TICK, 1, 9_000_000)) is DoneFlag.REJECTED  # old seq
    assert c.now() == 2.0 and c.ticks == 2 and c.rejected == 2 and c.duplicates == 1


def test_driver_against_a_companion_stand_in():
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    srv.settimeout(5)
    clock = SimClock()
    drop_first = {"done": True}

    def serve() -> None:
        for _ in range(3):  # TICK 1 (DONE lost), TICK 1 again, TICK 2
            data, addr = srv.recvfrom(64)
            m = decode(data)
            flag = clock.accept(m)
            if drop_first["done"]:  # lose the first DONE: the driver re-sends the TICK
                drop_first["done"] = False
                continue
            srv.sendto(encode_done(m.seq, m.t_us, flag), addr)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    member = ("127.0.0.1", srv.getsockname()[1])
    drv = LockstepDriver([member], timeout_s=5, resend_s=0.05)

    async def drive() -> None:
        await drv.open()
        try:
            assert (await drv.tick(1_000))[member].flags == DoneFlag.DUPLICATE  # the re-sent TICK was a duplicate
            assert (await drv.tick(2_000))[member].flags == DoneFlag.PROCESSED
        finally:
            drv.close()

    try:
        asyncio.run(drive())
        assert clock.now() == pytest.approx(0.002)
    finally:
        th.join(5)
        srv.close()


def test_driver_times_out_bounded():
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    drv = LockstepDriver([("127.0.0.1", srv.getsockname()[1])], timeout_s=0.2, resend_s=0.05)

    async def drive() -> None:
        await drv.open()
        try:
            await drv.tick(1)
        finally:
            drv.close()

    try:
        with pytest.raises(TimeoutError):
            asyncio.run(drive())
    finally:
        srv.close()


def test_idle_ticks_go_only_to_members_due_or_woken():
    """Two stand-ins answer DONE with a due time 30 ms on: with ``wake``, the driver TICKs each
    at its first tick, at the ticks its due time has come and at the ticks it is woken for;
    without ``wake``, at every tick."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    got: list[list[int]] = [[], []]
    for s in socks:
        s.bind(("127.0.0.1", 0))
        s.settimeout(5)

    def serve(i: int) -> None:
        while True:
            try:
                data, addr = socks[i].recvfrom(64)
            except (OSError, TimeoutError):
                return
            m = decode(data)
            if m.seq == 0xFFFFFFFF:
                return
            got[i].append(m.t_us)
            socks[i].sendto(encode_done(m.seq, m.t_us, next_us=m.t_us + 30_000), addr)

    threads = [threading.Thread(target=serve, args=(i,), daemon=True) for i in range(2)]
    for th in threads:
        th.start()
    members = [("127.0.0.1", s.getsockname()[1]) for s in socks]
    drv = LockstepDriver(members, timeout_s=5, resend_s=0.05)

    async def drive() -> None:
        await drv.open()
        try:
            for k in range(10):
                wake = [members[1]] if k == 4 else []
                expected = drv.targets(k * 10_000, wake)
                assert set(await drv.tick(k * 10_000, wake=wake)) == set(expected)
            await drv.tick(100_000)  # no wake given: everyone
            for s in socks:
                drv.transport.sendto(encode_tick(0xFFFFFFFF, 0), s.getsockname())
        finally:
            drv.close()

    try:
        asyncio.run(drive())
    finally:
        for th in threads:
            th.join(5)
        for s in socks:
            s.close()
    assert got[0] == [0, 30_000, 60_000, 90_000, 100_000]
    assert got[1] == [0, 30_000, 40_000, 70_000, 100_000]  # woken at 40 ms: due again 30 ms after that
    assert drv.ticks_sent == 10 and drv.ticks_skipped == 12
