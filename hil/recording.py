"""``--record OUT.mcap``: one MCAP of a harness run (JSON channels, sim-time stamps).

Channels: ``/mocap`` (what the QTM emulator published: body -> [x, y, z] mm
and heading, ``null`` when hidden), ``/plant/<id>`` (truth px, py, theta, v
and the PPM pulse widths applied), ``/ppm/<id>/packets`` (every actuator
packet the companion wrote, with its arrival time). The companions' own
flight logs (their MAVLink in/out, controller internals) are written by the
companions; this file is the harness's side. Log times are the lockstep
time in ns (Unix scale), so Foxglove shows the run on the simulated clock.

Not done yet: merging the companions' flight logs into this file, and
``safetaxi hil replay``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

_SCHEMA = json.dumps({"type": "object"}).encode()


class Recorder:
    def __init__(self, path: str | Path, harness: Any) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self.w = Writer(self._f)
        self.w.start(profile="", library="safetaxi-hil")
        self.h = harness
        self._schema = self.w.register_schema("json", "jsonschema", _SCHEMA)
        self._channels: dict[str, int] = {}
        self._seen_packets: dict[str, int] = {}
        self._closed = False

    def _ch(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channels[topic] = self.w.register_channel(topic, "json", self._schema)
        return cid

    def _write(self, topic: str, t: float, obj: Any) -> None:
        ns = int(round(t * 1e9))
        self.w.add_message(self._ch(topic), ns, json.dumps(obj, allow_nan=False).encode(), ns)

    def mocap(self, t: float, poses: dict[str, Any]) -> None:
        out: dict[str, Any] = {}
        for name in self.h.qtm.bodies:
            p = poses.get(name)
            if p is None:
                out[name] = None
            else:
                pos, rot = p[0], p[1]
                out[name] = {"mm": [round(float(v), 3) for v in pos],
                             "heading": round(math.atan2(rot[1][0], rot[0][0]), 6)}
        self._write("/mocap", t, out)

    def tick(self, t: float) -> None:
        for aid, a in self.h.aircraft.items():
            self._write(f"/plant/{aid}", t, {"x": [round(float(v), 6) for v in a.state],
                                             "ppm_us": list(a.ppm.last_output)})
            seen = self._seen_packets.get(aid, 0)
            new = a.ppm.parser_packets[seen:] if hasattr(a.ppm, "parser_packets") else []
            for t_in, vals in new:
                self._write(f"/ppm/{aid}/packets", t_in, {"values": list(vals)})
            self._seen_packets[aid] = seen + len(new)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.w.finish()
        finally:
            self._f.close()


__all__ = ["Recorder"]
