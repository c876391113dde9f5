"""Lockstep codec, SimClock rules and the harness driver over real UDP."""
from __future__ import annotations

import asyncio
import socket
import threading

import pytest

from safetaxi.wire.lockstep import (SIZE, DoneFlag, Kind, LockstepDriver, LockstepError, Message, SimClock,
                                decode, encode_done, encode_tick)


def test_roundtrip_and_size():
    b = encode_tick(7, 1_700_000_000_123_456)
    assert len(b) == SIZE == 18 and b[:4] == b"STLK"
    m = decode(b)
    assert m == Message(Kind.TICK, 7, 1_700_000_000_123_456, 0)
    assert m.t == pytest.approx(1_700_000_000.123456)
    d = decode(encode_done(7, 5, DoneFlag.DUPLICATE))
    assert d.kind is Kind.DONE and d.flags == DoneFlag.DUPLICATE


@pytest.mark.parametrize("data", [b"", b"STLK", b"XXXX" + bytes(14), b"STLK\x09" + bytes(13), bytes(100)])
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
