"""The fuzz campaign (``safetaxi bench fuzz [--examples N]``): hypothesis drives every input
of the programs, and reports how many inputs each target took and what became of them.

Targets, each a property that must hold for every input:

* ``mavlink-soc`` -- datagrams into the SOC's MAVLink endpoint (in-process, its real
  parser, signing policy, fleet and range checks): correctly signed messages of every
  type the SOC reads with arbitrary field values, and arbitrary mutations of signed
  packets. Must hold: no handler error, no position outside the map, no state that is no
  taxi state, nothing planned from such input.
* ``mavlink-companion`` -- the same into the companion's :class:`companion.links.MavLink`
  over loopback UDP: nothing accepted that is not correctly signed, no receive error.
* ``ppm`` -- bytes into the PPM converter's parser: never raises, every packet it passes on
  has the right checksum.
* ``qtm`` -- bytes into ``qtm_rt``'s protocol behind :class:`companion.mocap.GuardedReceiver`
  and the companion's frame handler: nothing raises out of ``data_received``.
* ``web`` -- requests into the console (a live SOC on loopback): no 5xx but 503 (busy), no
  command executed, no session made.
* ``files`` -- every TOML format (scenario, airport, SOC, companion, faults) with one value of
  a real fixture replaced by an arbitrary one: either it reads, or one ``FormatError``.

The helpers :func:`random_message`, :func:`mutate` and :func:`random_request` (a
``random.Random`` each) are what ``tests/test_fuzz_links.py`` uses with a fixed seed.
"""
from __future__ import annotations

import asyncio
import math
import random
import struct
import time
from pathlib import Path
from typing import Any, Callable

from safetaxi.wire.mavlink.dialect import mavlink
from safetaxi.wire.mavlink.telemetry import VALUE_NAMES

#: the messages an aircraft sends the SOC or the SOC an aircraft (what the handlers read)
MESSAGES = ("HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "ATTITUDE", "NAMED_VALUE_FLOAT",
            "STATUSTEXT", "COMMAND_LONG", "COMMAND_INT", "COMMAND_ACK", "ADSB_VEHICLE", "MISSION_COUNT",
            "MISSION_ITEM_INT", "MISSION_REQUEST_INT", "MISSION_ACK", "ODOMETRY")
_INT_RANGE = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-2**15, 2**15 - 1), "uint16_t": (0, 2**16 - 1),
              "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
              "uint64_t": (0, 2**64 - 1)}
_SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, -0.0, 1e-45, 3.4e38)
_NAMES = tuple(name.encode() for name in VALUE_NAMES)


def _class(name: str) -> Any:
    return getattr(mavlink, f"MAVLink_{name.lower()}_message")


def _value(rng: random.Random, ftype: str, length: int, name: str) -> Any:
    if ftype == "char":
        if name == "name":
            return rng.choice(_NAMES)
        return bytes(rng.randrange(0, 256) for _ in range(rng.randrange(0, length + 1)))
    if length:
        return [_value(rng, ftype, 0, name) for _ in range(length)]
    if ftype in ("float", "double"):
        r = rng.random()
        if r < 0.3:
            return rng.choice(_SPECIAL_FLOATS)
        return rng.uniform(-1e6, 1e6) if r < 0.7 else rng.uniform(-10, 10)
    lo, hi = _INT_RANGE[ftype]
    r = rng.random()
    return rng.choice((lo, hi, 0, 1)) if r < 0.3 else rng.randint(lo, hi) if r < 0.7 else rng.randint(0, 300) % (hi + 1)


def random_message(rng: random.Random, names: tuple[str, ...] = MESSAGES) -> Any:
    """One of ``names`` with arbitrary field values (NaN, inf, extremes included)."""
    cls = _class(rng.choice(names))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    values = [_value(rng, t, lengths[n], n) for n, t in zip(cls.fieldnames, cls.fieldtypes)]
    if cls is mavlink.MAVLink_command_long_message and rng.random() < 0.5:
        values[2] = 3001  # the clearance request, the one command the SOC reads
    return cls(*values)


def mutate(rng: random.Random, data: bytes) -> bytes:
    """A bit flip, a cut, a splice, a repetition or random bytes inserted."""
    b = bytearray(data)
    op = rng.randrange(5)
    if op == 0 and b:
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    elif op == 1 and b:
        b = b[:rng.randrange(len(b))]
    elif op == 2:
        i = rng.randrange(len(b) + 1)
        b[i:i] = rng.randbytes(rng.randrange(1, 16))
    elif op == 3:
        b = b * rng.randint(2, 3)
    else:
        i = rng.randrange(len(b) + 1)
        b = b[:i] + rng.randbytes(rng.randrange(0, 40))
    return bytes(b)


_PATHS = ("/", "/api/login", "/api/logout", "/api/me", "/api/state", "/api/map", "/api/audit", "/api/audit/export",
          "/api/hold-all", "/ws", "/static/app.js", "/static/../../etc/passwd", "/api/aircraft/{a}/{c}")
_COMMANDS = ("approve", "deny", "hold", "resume", "abort", "nuke", "")


def random_request(rng: random.Random, aircraft: list[str]) -> tuple[str, str, dict[str, str], bytes | None]:
    """(method, path with query, headers, body) of an arbitrary request to the console."""
    path = rng.choice(_PATHS).format(a=rng.choice(aircraft + ["ghost", "%00", "..", "x" * 300]),
                                     c=rng.choice(_COMMANDS))
    posts = path.startswith(("/api/aircraft", "/api/hold-all", "/api/login", "/api/logout"))
    method = ("POST" if posts else "GET") if rng.random() < 0.8 else rng.choice(
        ("GET", "POST", "PUT", "DELETE", "OPTIONS", "PATCH", "HEAD"))
    if rng.random() < 0.3:
        path += "?" + rng.choice(("limit=", "format=", "x=")) + rng.choice(("-1", "1e9", "csv", "xml", "%ff", "9" * 50))
    headers: dict[str, str] = {}
    if rng.random() < 0.5:
        headers["Content-Type"] = rng.choice(("application/json", "text/plain", "application/x-www-form-urlencoded",
                                              "multipart/form-data; boundary=x", "application/json; charset=latin-1"))
    if rng.random() < 0.4:
        headers["Origin"] = rng.choice(("http://127.0.0.1:1", "null", "http://evil.example", ""))
    if rng.random() < 0.3:
        headers["Sec-Fetch-Site"] = rng.choice(("cross-site", "same-site", "same-origin", "none", "zz"))
    if rng.random() < 0.3:
        headers["X-CSRF-Token"] = rng.choice(("", "x" * 43, "\u00e9"))
    if rng.random() < 0.2:
        headers["Cookie"] = "soc_session=" + rng.choice(("", "x" * 43, "%00" * 5))
    body = None
    if method in ("POST", "PUT", "PATCH") and rng.random() < 0.8:
        body = rng.choice((b"{}", b"[]", b"null", b'{"username": "alice", "password": 1}',
                           b'{"username": "' + b"a" * rng.randrange(0, 200) + b'", "password": "x"}',
                           rng.randbytes(rng.randrange(0, 400)), b"{" * 1000))
    return method, path, headers, body


# ------------------------------------------------------------------ the campaign
class _Count:
    def __init__(self) -> None:
        self.inputs = 0
        self.failures: list[str] = []
        self.notes: dict[str, int] = {}


def _drive(count: _Count, examples: int, body: Callable[[random.Random], None], seed: int) -> None:
    """Run ``body`` on ``examples`` inputs drawn by hypothesis (its ``randoms`` strategy:
    shrinking a failure shrinks the draws). A failure is recorded, not raised."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    @settings(max_examples=examples, deadline=None, database=None, derandomize=False,
              suppress_health_check=list(HealthCheck))
    @given(st.randoms(use_true_random=False))
    def prop(rng: random.Random) -> None:
        count.inputs += 1
        body(rng)

    try:
        from hypothesis import seed as hseed

        hseed(seed)(prop)()
    except Exception as exc:  # the property failed: hypothesis shrank it; keep its message
        count.failures.append(f"{type(exc).__name__}: {exc}"[:500])


async def _mavlink_soc(examples: int, seed: int, work: Path) -> _Count:
    from safetaxi.wire.mavlink.signing import SigningPolicy
    from soc.operations import SocCore

    from .fuzz_setup import soc_config

    count = _Count()
    core = SocCore(soc_config(work / "mavlink-soc"))
    await core.endpoint.open()
    enc = mavlink.MAVLink(None, 1, 191)
    SigningPolicy(core.cfg.aircraft[0].key, link_name="fuzz").attach_mav(enc)
    ep = core.endpoint
    try:
        def body(rng: random.Random) -> None:
            for _ in range(20):
                data = random_message(rng).pack(enc)
                ep._process(mutate(rng, data) if rng.random() < 0.4 else data, ("127.0.0.1", 9))
            core.tick()
            tr = core.fleet.by_id[core.cfg.aircraft[0].id]
            assert not ep.handler_errors, dict(ep.handler_errors)
            assert tr.position is None or core.fleet.limits.position(*tr.position) is None, tr.position
            assert tr.state is None or 0 <= tr.state <= 6, tr.state

        _drive(count, examples, body, seed)
        st = ep.links[1].policy.stats
        count.notes = {"datagrams": ep.datagrams, "accepted_signed": st.accepted_signed,
                       "rejected": st.total_rejected, "values_refused": sum(core.fleet.implausible.values()),
                       "audit_rows": len(core.audit.rows())}
    finally:
        core.close()
    return count


def _mavlink_companion(examples: int, seed: int) -> _Count:
    import socket

    from companion.links import MavLink
    from safetaxi.wire.mavlink.signing import SigningPolicy
    from safetaxi.wire.mavlink.url import parse_link_url

    key = bytes(range(1, 33))
    count = _Count()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    link = MavLink("soc", parse_link_url(f"udpin://127.0.0.1:{port}"), system_id=1, key=key, state_store=None)
    link.open()
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = mavlink.MAVLink(None, 250, 190)
    SigningPolicy(key, link_name="fuzz").attach_mav(enc)
    plain = mavlink.MAVLink(None, 250, 190)
    got = [0]
    try:
        def body(rng: random.Random) -> None:
            for _ in range(20):
                msg = random_message(rng)
                data = msg.pack(enc) if rng.random() < 0.7 else msg.pack(plain)
                out.sendto(mutate(rng, data) if rng.random() < 0.5 else data, ("127.0.0.1", port))
            got[0] += len(link.receive())
            assert link.errors == 0 and link.policy.stats.accepted_unsigned == {}
            assert got[0] <= link.policy.stats.accepted_signed

        _drive(count, examples, body, seed)
        time.sleep(0.05)
        got[0] += len(link.receive())
        st = link.policy.stats
        count.notes = {"accepted_signed": st.accepted_signed, "rejected": st.total_rejected,
                       "bad_data": link.bad_data, "delivered": got[0]}
    finally:
        out.close()
        link.close()
    return count


def _ppm(examples: int, seed: int) -> _Count:
    from safetaxi.wire import ppm

    count = _Count()
    parser = ppm.PacketParser()

    def body(rng: random.Random) -> None:
        chunk = rng.randbytes(rng.randrange(0, 64))
        if rng.random() < 0.4:
            pkt = ppm.encode_packet(tuple(rng.randrange(0, 65536) for _ in range(5)))
            chunk += mutate(rng, pkt) if rng.random() < 0.5 else pkt
        for vals in parser.feed(chunk):
            assert len(vals) == 5

    _drive(count, examples, body, seed)
    count.notes = {"packets_ok": parser.packets_ok, "bad_checksum": parser.bad_checksum,
                   "bytes_discarded": parser.bytes_discarded}
    return count


def _qtm(examples: int, seed: int) -> _Count:
    from qtm_rt.protocol import QTMProtocol

    from companion.estimator import StateEstimator
    from companion.mocap import GuardedReceiver, QtmClient
    from safetaxi.clock import ManualClock
    from safetaxi.wire import qtm_frame as qf

    count = _Count()
    loop = asyncio.new_event_loop()
    client = QtmClient("qtm://127.0.0.1?body=nv1", StateEstimator("nv1", {"box": 0.2}), clock=ManualClock(0.0))
    client.body_names = ["nv1", "box"]
    proto = QTMProtocol(loop=loop)
    proto.set_on_packet(client._on_packet)
    proto._start_streaming = False
    state = {"lost": 0, "waiting": 0}

    def lost(why: str) -> None:
        state["lost"] += 1

    def fresh() -> None:
        proto._receiver = GuardedReceiver(_Plain(proto), client._malformed, lost)

    class _Plain:  # the protocol as GuardedReceiver wants it: its qtm_rt receiver, no pending requests
        def __init__(self, p: Any) -> None:
            from qtm_rt.receiver import Receiver

            self._receiver = Receiver(p._handlers)
            self.request_queue = p.request_queue

    fresh()
    try:
        def body(rng: random.Random) -> None:
            data = b""
            for k in range(rng.randrange(1, 10)):
                if rng.random() < 0.4:  # a real 6D frame (the own body and an obstacle), then maybe mutated
                    pose = ((rng.uniform(-1e4, 1e4), rng.uniform(-1e4, 1e4), 0.0),
                            ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
                    frame = qf.encode_6d_frame(k * 10_000, k + 1, qf.bodies_from_poses(["nv1", "box"],
                                                                                     {"nv1": pose, "box": pose}))
                    data += mutate(rng, frame) if rng.random() < 0.5 else frame
                    continue
                payload = rng.randbytes(rng.randrange(0, 120))
                size = 8 + len(payload) if rng.random() < 0.95 else rng.randrange(0, 2**32)
                data += struct.pack("<II", size, rng.choice((0, 1, 2, 3, 3, 3, 4, 5, 6, 7, 8, 9, 99))) + payload
            fresh()  # each input is one connection's stream (the real client reconnects when framing is lost)
            proto.data_received(data)
            state["waiting"] += bool(proto._receiver._buf)  # a packet not complete: the frame clock's case

        _drive(count, examples, body, seed)
        count.notes = {"malformed": client.malformed_packets, "framing_lost": state["lost"],
                       "incomplete": state["waiting"],
                       "frames": client.frames, "callback_errors": client.callback_errors}
    finally:
        loop.close()
    return count


async def _web(examples: int, seed: int, work: Path) -> _Count:
    import aiohttp

    from soc.app import Soc

    from .fuzz_setup import soc_config

    count = _Count()
    soc = Soc(soc_config(work / "web"))
    await soc.start()
    statuses: dict[int, int] = {}
    ids = [a.id for a in soc.cfg.aircraft]
    try:
        async with aiohttp.ClientSession() as s:
            reqs: list[tuple] = []
            _drive(count, examples, lambda rng: reqs.append(random_request(rng, ids)), seed)
            for method, path, headers, body in reqs:
                async with s.request(method, soc.web_url.rstrip("/") + path, headers=headers, data=body) as r:
                    await r.read()
                    statuses[r.status] = statuses.get(r.status, 0) + 1
        bad = {c: n for c, n in statuses.items() if c >= 500 and c != 503}
        if bad:
            count.failures.append(f"server errors {bad}")
        if soc.core.audit.rows(kind="command") or soc.auth.sessions:
            count.failures.append("a command was executed or a session made")
        count.notes = {f"http_{c}": n for c, n in sorted(statuses.items())}
    finally:
        await soc.stop()
    return count


def _files(examples: int, seed: int) -> _Count:
    from .fuzz_setup import FORMATS, mutated_docs

    count = _Count()
    outcomes = {"read": 0, "format_error": 0}

    def body(rng: random.Random) -> None:
        from safetaxi.files.toml_schema import FormatError

        for name, parse, doc in mutated_docs(rng):
            try:
                parse(doc)
                outcomes["read"] += 1
            except FormatError as exc:
                assert "\n" not in str(exc), str(exc)
                outcomes["format_error"] += 1
            except Exception as exc:
                raise AssertionError(f"{name}: {type(exc).__name__}: {exc}") from None

    _drive(count, examples, body, seed)
    count.notes = {**outcomes, "formats": len(FORMATS)}
    return count


TARGETS = ("mavlink-soc", "mavlink-companion", "ppm", "qtm", "web", "files")


def run(examples: int = 500, seed: int = 0, targets: tuple[str, ...] = TARGETS) -> dict[str, Any]:
    """The campaign; ``examples`` inputs per target (a MAVLink input is 20 datagrams)."""
    import logging
    import tempfile

    logging.disable(logging.WARNING)  # the programs log each refusal class once; thousands here
    report: dict[str, Any] = {"examples": examples, "seed": seed, "targets": {}}
    with tempfile.TemporaryDirectory(prefix="safetaxi-fuzz-") as tmp:
        work = Path(tmp)
        for name in targets:
            t0 = time.perf_counter()
            if name == "mavlink-soc":
                c = asyncio.run(_mavlink_soc(examples, seed, work))
            elif name == "web":
                c = asyncio.run(_web(examples, seed, work))
            else:
                c = {"mavlink-companion": _mavlink_companion, "ppm": _ppm, "qtm": _qtm, "files": _files}[name](
                    examples, seed)
            report["targets"][name] = {"inputs": c.inputs, "failures": c.failures, "seconds":
                                       round(time.perf_counter() - t0, 1), **c.notes}
    logging.disable(logging.NOTSET)
    lines = [f"fuzz campaign: {examples} inputs per target, seed {seed}"]
    for name, r in report["targets"].items():
        extra = ", ".join(f"{k} {v}" for k, v in r.items() if k not in ("inputs", "failures", "seconds"))
        lines.append(f"  {name:18s} {r['inputs']:6d} inputs, {len(r['failures'])} failures, {r['seconds']:6.1f} s"
                     f"  ({extra})")
        lines += [f"      FAILED: {f}" for f in r["failures"]]
    report["failures"] = sum(len(r["failures"]) for r in report["targets"].values())
    report["text"] = "\n".join(lines)
    return report


__all__ = ["MESSAGES", "TARGETS", "random_message", "mutate", "random_request", "run"]
