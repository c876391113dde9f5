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


@dataclass
class Received:
    server_info: dict[str, Any] | None = None
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)  # channel id -> advertisement
    messages: list[tuple[str, int, bytes]] = field(default_factory=list)  # topic, log time ns, payload

    def topics(self) -> set[str]:
        return {t for t, _ns, _d in self.messages}

    def of(self, topic: str) -> list[dict[str, Any]]:
        return [json.loads(d) for t, _ns, d in self.messages if t == topic]


async def watch(url: str, until: Callable[[Received], bool], timeout_s: float = 60.0,
                connect_timeout_s: float = 30.0) -> Received:
    """Connect (retrying until ``connect_timeout_s``), subscribe to everything, collect until
    ``until(received)`` or ``timeout_s``; the server closing ends it too."""
    got = Received()
    subs: dict[int, int] = {}  # subscription id -> channel id
    end_connect = time.monotonic() + connect_timeout_s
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
                try:
                    msg = await asyncio.wait_for(ws.receive(), max(0.05, end - time.monotonic()))
                except asyncio.TimeoutError:
                    break
                if msg.type == aiohttp.WSMsgType.TEXT:
                    op = json.loads(msg.data)
                    if op["op"] == "serverInfo":
                        got.server_info = op
                    elif op["op"] == "advertise":
                        new = []
                        for ch in op["channels"]:
                            got.channels[ch["id"]] = ch
                            sid = len(subs) + 1
                            subs[sid] = ch["id"]
                            new.append({"id": sid, "channelId": ch["id"]})
                        try:
                            await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": new}))
                        except ConnectionResetError:  # the server is closing
                            break
                elif msg.type == aiohttp.WSMsgType.BINARY:
                    data = bytes(msg.data)
                    if data[0] == OP_MESSAGE_DATA:
                        sid, log_time = struct.unpack_from("<IQ", data, 1)
                        ch = got.channels[subs[sid]]
                        got.messages.append((ch["topic"], log_time, data[13:]))
                elif msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                    break
        finally:
            await ws.close()
    return got
