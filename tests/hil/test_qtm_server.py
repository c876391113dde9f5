"""QTM RT server emulation, exercised with Qualisys' own client SDK (qtm-rt)."""
from __future__ import annotations

import asyncio
import math
import socket
import struct
import xml.etree.ElementTree as ET

import pytest

from safetaxi.clock import ManualClock
from safetaxi.wire import qtm_frame as qf
from hil.emulators.qtm_server import FramePacer, QtmServer

qtm_rt = pytest.importorskip("qtm_rt")
from qtm_rt.packet import QRTComponentType  # noqa: E402

BODIES = ["cub1", "cub2", "obstacle 1"]
TIMEOUT = 10.0  # generous: a hang fails instead of blocking the suite


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, TIMEOUT))


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def yaw(psi: float):
    c, s = math.cos(psi), math.sin(psi)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


async def _started(bodies=BODIES, **kw) -> QtmServer:
    srv = QtmServer("127.0.0.1", 0, bodies, **kw)
    await srv.start()
    assert srv.port > 0
    return srv


async def _connect(srv: QtmServer, version="1.25"):
    conn = await qtm_rt.connect("127.0.0.1", port=srv.port, version=version, timeout=5)
    assert conn is not None, "qtm_rt refused the emulator's handshake"
    return conn


def _names(xml) -> list[str]:
    return [e.text.strip() for e in ET.fromstring(xml).findall("*/Body/Name")]


# ------------------------------------------------------------------ codec (pure)
def test_rotation_wire_order_is_column_major():
    R = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
    assert qf.rotation_to_qtm(R) == (1.0, 4.0, 7.0, 2.0, 5.0, 8.0, 3.0, 6.0, 9.0)
    assert qf.rotation_from_qtm(qf.rotation_to_qtm(R)) == tuple(tuple(r) for r in R)
    flat = (9.0, 8.0, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0)
    assert qf.rotation_to_qtm(flat) == flat  # flat input = already wire order
    with pytest.raises(ValueError):
        qf.rotation_to_qtm([[1.0, 0.0], [0.0, 1.0]])


def test_data_packet_layout_and_round_trip():
    bodies = qf.bodies_from_poses(
        ["a", "b"], {"a": ((1.5, -2.25, 3.0), yaw(0.3), 0.75), "b": None}
    )
    pkt = qf.encode_6d_frame(123456789, 42, bodies, (qf.ComponentType.C6D, qf.ComponentType.C6D_RES))
    size, ptype = struct.unpack_from("<II", pkt)
    assert size == len(pkt) and ptype == qf.PacketType.DATA == 3
    ts, fn, ncomp = struct.unpack_from("<qII", pkt, 8)
    assert (ts, fn, ncomp) == (123456789, 42, 2)
    csize, ctype = struct.unpack_from("<II", pkt, 24)
    assert ctype == 5 and csize == 8 + 8 + 2 * 48
    count, drop, oos = struct.unpack_from("<ihh", pkt, 32)
    assert (count, drop, oos) == (2, 0, 0)
    csize2, ctype2 = struct.unpack_from("<II", pkt, 24 + csize)
    assert ctype2 == 11 and csize2 == 8 + 8 + 2 * 52
    frame = qf.decode_data_payload(pkt[8:])
    a, b = frame.components[qf.ComponentType.C6D_RES]
    assert a.position == (1.5, -2.25, 3.0) and a.residual == 0.75
    assert not a.occluded and b.occluded
    assert all(math.isnan(v) for v in b.matrix) and math.isnan(b.residual)
    with pytest.raises(ValueError, match="unknown body"):
        qf.bodies_from_poses(["a"], {"zz": None})


# ------------------------------------------------------------------ with qtm_rt
def test_handshake_and_body_names_from_6d_parameters():
    async def main():
        srv = await _started()
        try:
            conn = await _connect(srv)
            assert srv.client_count == 1
            assert (await conn.byte_order()) == b"Byte order is little endian"
            assert (await conn.qtm_version()).startswith(b"QTM Version is")
            assert (await conn.get_state()) == qtm_rt.QRTEvent.EventConnected
            xml6d = await conn.get_parameters(parameters=["6d"])
            assert _names(xml6d) == BODIES
            xml_all = await conn.get_parameters(parameters=["all"])
            root = ET.fromstring(xml_all)
            assert float(root.find("General/Frequency").text) == 100.0
            assert _names(xml_all) == BODIES
            conn.disconnect()
        finally:
            await srv.stop()

    run(main())


def test_unsupported_version_is_refused():
    async def main():
        srv = await _started()
        try:
            conn = await qtm_rt.connect("127.0.0.1", port=srv.port, version="1.1", timeout=5)
            assert conn is None  # qtm_rt got the error packet and gave up
            ok = await _connect(srv, version="1.8")
            ok.disconnect()
        finally:
            await srv.stop()

    run(main())


def test_stream_6d_positions_rotations_and_occlusion_exact():
    async def main():
        srv = await _started()
        try:
            conn = await _connect(srv)
            names = _names(await conn.get_parameters(parameters=["6d"]))
            q: asyncio.Queue = asyncio.Queue()
            # before any frame the stream starts with a "no more data" packet
            assert await conn.stream_frames(components=["6d"], frames="allframes", on_packet=q.put_nowait) == b"Ok"
            await srv.wait_for_streaming_clients(1)

            R1 = yaw(0.7)
            R2 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # 90 deg yaw
            sent = []
            for k in range(5):
                poses = {
                    "cub1": ((1000.0 + k, -2500.125, 87.5), R1),
                    "cub2": None if k == 2 else ((10.0 * k, 20.0, 30.0), R2),
                    # "obstacle 1" missing -> occluded
                }
                srv.publish(100 + k, 10_000 * k, poses)
                sent.append(poses)

            for k in range(5):
                pkt = await q.get()
                assert pkt.framenumber == 100 + k
                assert pkt.timestamp == 10_000 * k
                info, bodies = pkt.get_6d()
                assert info.body_count == len(names) == 3
                assert pkt.get_6d_residual() is None  # only what was asked for
                (pos1, rot1), (pos2, rot2), (pos3, rot3) = bodies
                assert tuple(pos1) == tuple(f32(v) for v in sent[k]["cub1"][0])
                assert qf.rotation_from_qtm(rot1.matrix) == tuple(
                    tuple(f32(v) for v in row) for row in R1
                )
                if k == 2:
                    assert all(math.isnan(v) for v in pos2)
                    assert all(math.isnan(v) for v in rot2.matrix)
                else:
                    assert tuple(pos2) == (10.0 * k, 20.0, 30.0)
                    # QTM order on the wire: column-major; body x axis -> global +y
                    assert rot2.matrix == (0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
                assert all(math.isnan(v) for v in pos3)
            assert q.empty()

            await conn.stream_frames_stop()
            # a command round trip orders us after the server handled the stop
            assert (await conn.byte_order()) == b"Byte order is little endian"
            assert srv.publish(200, 2_000_000, {}) == 0
            # had a frame been sent, qtm_rt would have handed it to this request
            assert (await conn.byte_order()) == b"Byte order is little endian"
            assert q.empty()
            conn.disconnect()
        finally:
            await srv.stop()

    run(main())


def test_stream_6dres_with_frequency_divisor_and_two_clients():
    async def main():
        srv = await _started(frequency_hz=100.0)
        try:
            c_res = await _connect(srv)
            c_all = await _connect(srv)
            q_res: asyncio.Queue = asyncio.Queue()
            q_all: asyncio.Queue = asyncio.Queue()
            srv.publish(1, 0, {"cub1": ((1.0, 2.0, 3.0), yaw(0.0), 0.25)})
            # the stream starts with the latest frame
            await c_res.stream_frames(components=["6dres"], frames="frequency:50", on_packet=q_res.put_nowait)
            await c_all.stream_frames(components=["6D", "6DRes"], frames="allframes", on_packet=q_all.put_nowait)
            await srv.wait_for_streaming_clients(2)
            assert (await q_res.get()).framenumber == 1
            assert (await q_all.get()).framenumber == 1
            for fn in range(2, 11):
                srv.publish(fn, (fn - 1) * 10_000, {"cub1": ((fn, 0.0, 0.0), yaw(0.1 * fn), 0.5 * fn), "cub2": None})
            got_res = [await q_res.get() for _ in range(4)]
            got_all = [await q_all.get() for _ in range(9)]
            # 50 Hz out of 100 Hz: every second frame after the first one sent
            assert [p.framenumber for p in got_res] == [3, 5, 7, 9]
            # round trip on that connection: any frame 10 would have arrived by now
            assert (await c_res.byte_order()) == b"Byte order is little endian"
            assert q_res.empty()
            assert [p.framenumber for p in got_all] == list(range(2, 11))
            for p in got_res:
                assert p.get_6d() is None
                info, bodies = p.get_6d_residual()
                pos, rot, res = bodies[0]
                assert pos.x == p.framenumber and res.residual == 0.5 * p.framenumber
                assert all(math.isnan(v) for v in bodies[1][0])
                assert math.isnan(bodies[1][2].residual)
            for p in got_all:
                assert QRTComponentType.Component6d in p.components
                assert QRTComponentType.Component6dRes in p.components
                _, b6 = p.get_6d()
                _, b6r = p.get_6d_residual()
                assert tuple(b6[0][0]) == tuple(b6r[0][0])
                assert b6[0][1].matrix == b6r[0][1].matrix
            c_res.disconnect()
            c_all.disconnect()
        finally:
            await srv.stop()

    run(main())


def test_get_current_frame():
    async def main():
        srv = await _started()
        try:
            conn = await _connect(srv)
            with pytest.raises(qtm_rt.QRTCommandException):
                await conn.get_current_frame(components=["6d"])  # nothing published yet
            srv.publish(7, 70_000, {"cub2": ((5.0, 6.0, 7.0), yaw(1.0))})
            pkt = await conn.get_current_frame(components=["6dres"])
            assert pkt.framenumber == 7 and pkt.timestamp == 70_000
            _, bodies = pkt.get_6d_residual()
            assert tuple(bodies[1][0]) == (5.0, 6.0, 7.0)
            assert bodies[1][2].residual == 0.0
            conn.disconnect()
        finally:
            await srv.stop()

    run(main())


def test_garbage_commands_do_not_kill_the_server():
    async def main():
        srv = await _started()
        try:
            conn = await _connect(srv)
            proto = conn._protocol  # raw command path of the real client
            for bad in ("blah", "", "getparameters nonsense", "streamframes", "streamframes sometimes 6d",
                        "streamframes allframes 3d", "streamframes frequency:-5 6d", "version x.y",
                        "getcurrentframe", "\x01\x02\xff"):
                with pytest.raises(qtm_rt.QRTCommandException):
                    await asyncio.wait_for(proto.send_command(bad), 5)
            with pytest.raises(qtm_rt.QRTCommandException):
                await conn.send_xml("<QTM_Settings/>")
            # the same connection still works
            assert _names(await conn.get_parameters(parameters=["6d"])) == BODIES

            # a raw client sending an impossible header gets an error and is dropped
            reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
            welcome = await reader.readexactly(8 + len(qf.WELCOME_MESSAGE) + 1)
            assert qf.decode_text(welcome[8:]) == qf.WELCOME_MESSAGE
            writer.write(struct.pack("<II", 3, 1) + b"\xde\xad\xbe\xef" * 4)
            await writer.drain()
            rest = await reader.read()  # until the server closes
            (ptype, payload), = qf.PacketReader().feed(rest)
            assert ptype == qf.PacketType.ERROR and "Parse error" in qf.decode_text(payload)
            writer.close()

            # a client vanishing mid-packet is harmless too
            s = socket.create_connection(("127.0.0.1", srv.port))
            s.sendall(struct.pack("<II", 100, 1) + b"half")
            s.close()

            # server alive: existing and new clients are served
            assert (await conn.byte_order()) == b"Byte order is little endian"
            conn2 = await _connect(srv)
            assert _names(await conn2.get_parameters(parameters=["6d"])) == BODIES
            assert srv.errors_sent >= 12
            conn.disconnect()
            conn2.disconnect()
        finally:
            await srv.stop()

    run(main())


def test_frame_pacer_on_simulated_clock():
    async def main():
        srv = await _started(bodies=["cub1"])
        try:
            conn = await _connect(srv)
            q: asyncio.Queue = asyncio.Queue()
            await conn.stream_frames(components=["6d"], on_packet=q.put_nowait)
            await srv.wait_for_streaming_clients(1)
            clock = ManualClock(5.0)
            pacer = FramePacer(srv, 100.0, clock.now, lambda t: {"cub1": ((t * 1000.0, 0.0, 0.0), yaw(0.0))})
            assert pacer.step() == 1  # frame 0 due at start
            clock.advance(0.035)
            assert pacer.step() == 3  # frames at +10, +20, +30 ms
            assert pacer.step() == 0  # clock did not move
            pkts = [await q.get() for _ in range(4)]
            assert [p.framenumber for p in pkts] == [1, 2, 3, 4]
            assert [p.timestamp for p in pkts] == [0, 10_000, 20_000, 30_000]
            assert [p.get_6d()[1][0][0].x for p in pkts] == [f32(5000.0 + 10.0 * i) for i in range(4)]
            conn.disconnect()
        finally:
            await srv.stop()

    run(main())


def test_stop_closes_clients_and_port():
    async def main():
        srv = await _started()
        port = srv.port
        disconnected = asyncio.Event()
        conn = await qtm_rt.connect("127.0.0.1", port=port, on_disconnect=lambda exc: disconnected.set())
        assert conn is not None
        await srv.stop()
        await disconnected.wait()
        assert not conn.has_transport()
        assert await qtm_rt.connect("127.0.0.1", port=port, timeout=2) is None

    run(main())
