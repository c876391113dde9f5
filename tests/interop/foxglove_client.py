"""A Foxglove WebSocket client (aiohttp), speaking the protocol as the Foxglove app does
(subprotocol ``foxglove.sdk.v1``, which foxglove-sdk 0.30 serves, or the older
``foxglove.websocket.v1``; the same messages): it reads ``serverInfo`` and ``advertise``, subscribes to every
advertised channel (also those advertised later) and decodes the binary ``messageData`` frames
(opcode 1, subscription id u32 LE, log time u64 LE, payload)."""
from __future__ import annotations

import asyncio
import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import aiohttp

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
OP_MESSAGE_DATA = 0x01
RESUBSCRIBE_S = 1.0  # s: a subscribed channel silent this long is subscribed to again


@dataclass
class Received:
    """What came in. A predicate asks ``topics()`` and ``of()`` after every message, so both are
    kept as messages arrive: read off the whole list each time, the client fell behind a run's
    thousands of messages and the server dropped the ones it had queued for it."""

    server_info: dict[str, Any] | None = None
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)  # channel id -> advertisement
    messages: list[tuple[str, int, bytes]] = field(default_factory=list)  # topic, log time ns, payload
    _by_topic: dict[str, list[bytes]] = field(default_factory=dict)
    _decoded: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

    def add(self, topic: str, log_time: int, data: bytes) -> None:
        self.messages.append((topic, log_time, data))
        self._by_topic.setdefault(topic, []).append(data)

    def topics(self) -> set[str]:
        return set(self._by_topic)

    def of(self, topic: str) -> list[dict[str, Any]]:
        """The topic's messages decoded (each one once)."""
        raw, done = self._by_topic.get(topic, []), self._decoded.setdefault(topic, [])
        done.extend(json.loads(d) for d in raw[len(done):])
        return done


async def watch(url: str, until: Callable[[Received], bool], timeout_s: float = 60.0,
                connect_timeout_s: float = 30.0) -> Received:
    """Connect (retrying until ``connect_timeout_s``), subscribe to everything, collect until
    ``until(received)`` or ``timeout_s``; the server closing ends it too. A channel that has
    sent nothing ``RESUBSCRIBE_S`` after its subscription is subscribed to again: foxglove-sdk
    0.30 now and then leaves one of a run's channels silent for the whole connection although
    it publishes (1 to 3 channels in 16 runs of the harness's live view)."""
    got = Received()
    subs: dict[int, int] = {}  # subscription id -> channel id
    since: dict[int, tuple[int, float]] = {}  # channel id -> its subscription, when, while silent
    end_connect = time.monotonic() + connect_timeout_s

    async def subscribe(ws, channel_ids: list[int]) -> bool:
        new, old = [], []
        for cid in channel_ids:
            if cid in since:
                old.append(since[cid][0])
            sid = len(subs) + 1
            subs[sid] = cid
            since[cid] = (sid, time.monotonic())
            new.append({"id": sid, "channelId": cid})
        try:
            if old:
                await ws.send_str(json.dumps({"op": "unsubscribe", "subscriptionIds": old}))
            await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": new}))
        except ConnectionResetError:  # the server is closing
            return False
        return True

    async with aiohttp.ClientSession() as http:
        while True:
            try:
                ws = await http.ws_connect(url, protocols=SUBPROTOCOLS, max_msg_size=0)
                break
            except aiohttp.ClientError:
                if time.monotonic() > end_connect:
                    raise
                await asyncio.sleep(0.1)
        assert ws.protocol in SUBPROTOCOLS, ws.protocol
        end = time.monotonic() + timeout_s
        try:
            while not until(got) and time.monotonic() < end:
                now = time.monotonic()
                silent = [cid for cid, (_sid, t) in since.items() if now - t > RESUBSCRIBE_S]
                if silent and not await subscribe(ws, silent):
                    break
                try:
                    msg = await asyncio.wait_for(ws.receive(), max(0.05, min(RESUBSCRIBE_S, end - now)))
                except asyncio.TimeoutError:
                    continue
                if msg.type == aiohttp.WSMsgType.TEXT:
                    op = json.loads(msg.data)
                    if op["op"] == "serverInfo":
                        got.server_info = op
                    elif op["op"] == "advertise":
                        for ch in op["channels"]:
                            got.channels[ch["id"]] = ch
                        if not await subscribe(ws, [ch["id"] for ch in op["channels"]]):
                            break
                elif msg.type == aiohttp.WSMsgType.BINARY:
                    data = bytes(msg.data)
                    if data[0] == OP_MESSAGE_DATA:
                        sid, log_time = struct.unpack_from("<IQ", data, 1)
                        cid = subs[sid]
                        since.pop(cid, None)
                        got.add(got.channels[cid]["topic"], log_time, data[13:])
                elif msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                    break
        finally:
            await ws.close()
    return got
