"""A live Foxglove view: a Foxglove WebSocket server (``foxglove-sdk``; WebSocket
subprotocol ``foxglove.sdk.v1``) on which a program publishes the same messages it
writes to its MCAP files -- the same topics, JSON encoding and JSON Schemas, log times in Unix
nanoseconds -- so the Foxglove app (Open connection -> Foxglove WebSocket -> ``ws://HOST:PORT``)
watches a run as it happens.

:class:`LiveView` owns its own ``foxglove.Context`` (several views in one process never mix) and
one channel per topic, created on its first message. Publishing never blocks the caller on a
slow client: the SDK queues per client and drops the oldest messages of a client that does not
keep up. ``foxglove`` is imported only when a view is opened: the flight install has no need of it.
"""
from __future__ import annotations

import json
from typing import Any


class LiveView:
    def __init__(self, name: str, *, host: str = "127.0.0.1", port: int = 8765) -> None:
        import foxglove

        self._fg = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=int(port), context=self.context)
        self.host = host
        self._channels: dict[str, Any] = {}
        self.published = 0

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def publish(self, topic: str, schema_name: str, schema: dict[str, Any], log_time_ns: int, data: bytes) -> None:
        """One JSON message (already encoded) on ``topic`` with its JSON Schema."""
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._fg.Channel(
                topic, message_encoding="json", context=self.context,
                schema=self._fg.Schema(name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode()))
        ch.log(data, log_time=int(log_time_ns))
        self.published += 1

    def close(self) -> None:
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:
                pass
        self._channels.clear()
        self.server.stop()


__all__ = ["LiveView"]
