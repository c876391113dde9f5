"""MCAP flight log (the ``mcap`` package): JSON channels, Foxglove schemas, rotation.

``FlightLog(dir, max_bytes, clock)`` writes ``<dir>/<name>-0000.mcap``, then,
once a file reaches ``max_bytes``, ``<name>-0001.mcap`` and so on (an index
already on disk is never overwritten: a restarted companion continues with
the next free number). The size checked before each message is the file's
size on disk plus the *uncompressed* bytes of the open chunk, so files end
at or a little under ``max_bytes`` (plus the summary written at rotation). Every file is a complete MCAP of its own (header,
schemas and channels repeated, summary, footer after :meth:`FlightLog.close`
or rotation).

Channels (message encoding ``json``), every one with a JSON Schema:

* :meth:`FlightLog.log` ``(topic, obj, t)``: any JSON-able object (dicts,
  lists, numbers, strings, numpy arrays and scalars, dataclasses); NaN and
  infinities become ``null`` (JSON has no NaN). Its schema is ``schema=``
  (registered with :meth:`FlightLog.register_schema`) or the topic's in
  :data:`TOPIC_SCHEMAS` (``/mavlink/...``: ``safetaxi.MavlinkMessage``); a topic
  with neither is refused -- there are no schemaless channels.
* Foxglove's well-known schemas where one fits (JSON Schema, the field names
  Foxglove documents, so its 3D, Map and Log panels understand them):
  ``foxglove.PosesInFrame`` (:meth:`FlightLog.log_poses`),
  ``foxglove.LocationFix`` (:meth:`FlightLog.log_location`), ``foxglove.Log``
  (:meth:`FlightLog.log_text`), ``foxglove.SceneUpdate``
  (:meth:`FlightLog.log_scene`; :mod:`safetaxi.files.foxglove_scene`);
  ``foxglove.FrameTransforms`` is defined here too, for the HIL recordings
  (:mod:`hil.recording`), so every writer takes its Foxglove schemas from here.
* our own JSON Schemas (:data:`SAFETAXI_SCHEMAS`) for the rest: the companion's
  ``/mocap``, ``/controller``, ``/actuators``, ``/status``, ``/clearance``,
  ``/commands``, ``/signing`` and, from :meth:`FlightLog.log_mavlink`,
  ``/mavlink/<link>/in|out`` (``{"dir", "type", "hex", "fields"}``: the raw
  packet in hex and pymavlink's decoded fields).

Time: one time base in every file, Unix time. ``t`` is seconds on the
writer's clock (``clock.now()`` when omitted) and ``unix_offset`` what turns
it into Unix time (0 for a clock on the Unix scale, e.g. the lockstep
simulation time); MCAP log_time / publish_time are ``round((t + unix_offset)
* 1e9)`` ns, and a time before :data:`MIN_UNIX_S` (2001) is refused, so a
clock that is not on the Unix scale cannot slip in. Foxglove timestamps
inside messages are the same instant as ``{"sec", "nsec"}``.

Durability: chunks (zstd) are closed and flushed to the OS whenever the log
time has advanced ``flush_interval`` (default 1 s) since the last flush
(checked on every message and by :meth:`FlightLog.maybe_flush`, which the
runtime should call from its loop), so a killed process loses at most the
last second; ``fsync=True`` also fsyncs (power loss). A file that was never
closed has no summary/footer: :func:`read_messages` reads it up to its last
complete record (``mcap``'s own readers raise at the missing footer, see
the tests). :meth:`FlightLog.close` finishes the file: nothing is lost.
"""
from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import re
import struct
from typing import IO, Any, Iterator, Optional

import numpy as np
import orjson
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer

from .foxglove_scene import SCENE_UPDATE_SCHEMA, foxglove_time

__all__ = ["FlightLog", "FOXGLOVE_SCHEMAS", "SAFETAXI_SCHEMAS", "TOPIC_SCHEMAS", "MIN_UNIX_S", "schema_of_topic",
           "to_jsonable", "read_messages", "foxglove_time"]

PROFILE = ""  # no ROS profile: plain JSON channels
LIBRARY = "safetaxi-companion"

_TIME = {
    "type": "object", "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
}
_VEC3 = {"type": "object", "title": "foxglove.Vector3",
         "properties": {k: {"type": "number"} for k in ("x", "y", "z")}}
_QUAT = {"type": "object", "title": "foxglove.Quaternion",
         "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")}}
_POSE = {"type": "object", "title": "foxglove.Pose",
         "properties": {"position": _VEC3, "orientation": _QUAT}}

#: JSON schemas of the Foxglove message types used (field names as Foxglove documents them).
FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.PosesInFrame": {
        "title": "foxglove.PosesInFrame", "description": "An array of timestamped poses in a frame",
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "poses": {"type": "array", "items": _POSE}},
    },
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame", "description": "A timestamped pose in a frame",
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
    },
    "foxglove.FrameTransforms": {
        "title": "foxglove.FrameTransforms", "description": "An array of FrameTransform messages",
        "type": "object",
        "properties": {"transforms": {"type": "array", "items": {
            "title": "foxglove.FrameTransform", "type": "object",
            "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                           "child_frame_id": {"type": "string"}, "translation": _VEC3,
                           "rotation": _QUAT}}}},
    },
    "foxglove.LocationFix": {
        "title": "foxglove.LocationFix", "description": "A navigation satellite fix",
        "type": "object",
        "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"},
            "latitude": {"type": "number"}, "longitude": {"type": "number"},
            "altitude": {"type": "number"},
            "position_covariance": {"type": "array", "items": {"type": "number"},
                                    "minItems": 9, "maxItems": 9},
            "position_covariance_type": {"type": "integer", "minimum": 0, "maximum": 3},
        },
    },
    "foxglove.Log": {
        "title": "foxglove.Log", "description": "A log message", "type": "object",
        "properties": {"timestamp": _TIME, "level": {"type": "integer", "minimum": 0, "maximum": 5},
                       "message": {"type": "string"}, "name": {"type": "string"},
                       "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}},
    },
    "foxglove.SceneUpdate": SCENE_UPDATE_SCHEMA,
}

_NUMBER_OR_NULL = {"type": ["number", "null"]}
_NUMS = {"type": "array", "items": _NUMBER_OR_NULL}
_STRS = {"type": "array", "items": {"type": "string"}}


def _record(title: str, props: dict, required: tuple[str, ...] | None = None, *, more: bool = False) -> dict:
    return {"title": title, "type": "object", "properties": props,
            "required": list(props if required is None else required), "additionalProperties": more}


#: JSON schemas of the companion's own topics (Foxglove has no well-known schema for them).
SAFETAXI_SCHEMAS: dict[str, dict] = {
    "safetaxi.MocapInput": _record("safetaxi.MocapInput", {
        "frame": {"type": "integer"},
        "bodies": {"type": "array", "items": _record("body", {
            "name": {"type": "string"}, "position_mm": _NUMS,
            "rotation": {"type": ["array", "null"], "items": _NUMS}})}}),
    "safetaxi.ControllerStep": _record("safetaxi.ControllerStep", {
        "x": _NUMS, "xref0": _NUMS, "u": _NUMS, "source": {"type": "string"}, "solve_ms": _NUMBER_OR_NULL,
        "step_ms": _NUMBER_OR_NULL, "min_h": _NUMBER_OR_NULL, "net_safe": {"type": "boolean"},
        "net_min_h": _NUMBER_OR_NULL, "progress": {"type": "number"},
        "plan": {"type": ["array", "null"], "items": _NUMS}, "obstacles": _STRS}),
    "safetaxi.ActuatorCommand": _record("safetaxi.ActuatorCommand", {
        "throttle": {"type": "number"}, "rudder": {"type": "number"}, "safe": {"type": "boolean"}}),
    "safetaxi.CompanionStatus": _record("safetaxi.CompanionStatus", {
        "state": {"type": "string"}, "causes": _STRS, "latched": _STRS, "waits": {"type": "integer"},
        "fc_armed": {"type": ["boolean", "null"]}, "fc_mode": {"type": ["integer", "null"]}}, more=True),
    "safetaxi.Clearance": _record("safetaxi.Clearance", {
        "clearance_id": {"type": "integer"}, "epoch": {"type": "number"}, "amends": {"type": ["integer", "null"]},
        "waypoints": {"type": "array", "items": _NUMS}, "slots": {"type": "array"},
        "holds": {"type": "array", "items": _NUMS},
        "t_start": {"type": "number"}, "t_end": {"type": "number"}}),
    "safetaxi.TaxiCommand": _record("safetaxi.TaxiCommand", {
        "command": {"type": "string"}, "result": {"type": "integer"}, "text": {"type": "string"},
        "from": {"type": "array", "items": {"type": "integer"}},
        "clearance_id": {"type": "integer"}, "hold": {"type": "integer"}},
        required=("command", "result", "text", "from")),
    "safetaxi.SigningRejections": _record("safetaxi.SigningRejections", {
        "rejected_total": {"type": "integer"}, "links": {"type": "object"}}),
    "safetaxi.MavlinkMessage": _record("safetaxi.MavlinkMessage", {
        "dir": {"type": "string"}, "type": {"type": "string"}, "hex": {"type": "string", "pattern": "^[0-9a-f]*$"},
        "fields": {"type": "object"}}),
}
#: the schema of each of the companion's topics (``/mavlink/...``: :func:`schema_of_topic`)
TOPIC_SCHEMAS: dict[str, str] = {
    "/mocap": "safetaxi.MocapInput", "/controller": "safetaxi.ControllerStep", "/actuators": "safetaxi.ActuatorCommand",
    "/status": "safetaxi.CompanionStatus", "/clearance": "safetaxi.Clearance", "/commands": "safetaxi.TaxiCommand",
    "/signing": "safetaxi.SigningRejections", "/events": "foxglove.Log", "/poses": "foxglove.PosesInFrame",
    "/location": "foxglove.LocationFix", "/scene": "foxglove.SceneUpdate",
}
#: 2001-09-09: a log time before it is not on the Unix scale
MIN_UNIX_S = 1e9
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def schema_of_topic(topic: str) -> str:
    """The schema name of one of the companion's topics; "" if it has none."""
    if topic.startswith("/mavlink/"):
        return "safetaxi.MavlinkMessage"
    return TOPIC_SCHEMAS.get(topic, "")
LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


def to_jsonable(obj: Any) -> Any:
    """Recursively convert to plain JSON types; NaN/inf -> None."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return bytes(obj).hex()
    return str(obj)


def _ns(t: float) -> int:
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"log time must be finite, got {t!r}")
    return max(0, int(round(t * 1e9)))


def _yaw_quaternion(theta: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2.0), "w": math.cos(theta / 2.0)}


class FlightLog:
    """Size-rotated MCAP log (see module docstring)."""

    def __init__(
        self,
        directory: str | os.PathLike,
        max_bytes: int = 64 * 1024 * 1024,
        clock: Any = None,
        *,
        name: str = "flight",
        flush_interval: float = 1.0,
        chunk_size: int = 256 * 1024,
        compression: CompressionType = CompressionType.ZSTD,
        fsync: bool = False,
        unix_offset: float = 0.0,
    ) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise ValueError(f"log name {name!r}: use letters, digits, '_', '-', '.'")
        if int(max_bytes) < 4096:
            raise ValueError(f"max_bytes {max_bytes} is too small (>= 4096)")
        if not flush_interval > 0:
            raise ValueError("flush_interval must be > 0")
        self.directory = os.fspath(directory)
        os.makedirs(self.directory, exist_ok=True)
        self.max_bytes = int(max_bytes)
        self.clock = clock
        self.name = name
        self.flush_interval = float(flush_interval)
        self.chunk_size = int(chunk_size)
        self.compression = compression
        self.fsync = bool(fsync)
        self.unix_offset = float(unix_offset)
        self.files: list[str] = []
        self.messages_written = 0
        self.rotations = 0
        self.flushes = 0
        self._index = self._first_free_index()
        self._schemas: dict[str, tuple[str, bytes]] = {}  # name -> (encoding, data)
        self._channels: dict[tuple[str, str], dict] = {}  # (topic, schema) -> metadata
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[tuple[str, str], int] = {}
        self._seq: dict[int, int] = {}
        self._fh: Optional[IO[bytes]] = None
        self._writer: Optional[Writer] = None
        self._pending = 0
        self._last_flush_ns: Optional[int] = None
        self._closed = False
        self.messages_in_file = 0
        for n, s in {**FOXGLOVE_SCHEMAS, **SAFETAXI_SCHEMAS}.items():
            self.register_schema(n, s)
        self._open()

    # ------------------------------------------------------------ files
    def _first_free_index(self) -> int:
        pat = re.compile(re.escape(self.name) + r"-(\d{4,})\.mcap$")
        used = [int(m.group(1)) for f in os.listdir(self.directory) if (m := pat.match(f))]
        return max(used) + 1 if used else 0

    @property
    def path(self) -> Optional[str]:
        """The file being written (None once closed)."""
        return self.files[-1] if self._writer is not None else None

    def _open(self) -> None:
        path = os.path.join(self.directory, f"{self.name}-{self._index:04d}.mcap")
        self._index += 1
        self._fh = open(path, "xb")
        self._writer = Writer(self._fh, chunk_size=self.chunk_size, compression=self.compression)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self.files.append(path)
        self._schema_ids.clear()
        self._channel_ids.clear()
        self._seq.clear()
        self._pending = 0
        self.messages_in_file = 0
        for key in self._channels:  # the channels (and their schemas) of the earlier files, again
            self._channel_id(*key)

    def _finish(self) -> None:
        w, fh = self._writer, self._fh
        self._writer = self._fh = None
        if w is not None:
            w.finish()
        if fh is not None:
            fh.flush()
            if self.fsync:
                os.fsync(fh.fileno())
            fh.close()

    def _size(self) -> int:
        assert self._fh is not None
        return self._fh.tell() + self._pending

    # ------------------------------------------------------------ schemas/channels
    def register_schema(self, name: str, schema: dict | str | bytes, encoding: str = "jsonschema") -> None:
        """Register (or replace) a schema by name; it is written to every file."""
        data = schema if isinstance(schema, bytes) else (
            schema.encode() if isinstance(schema, str) else json.dumps(schema).encode())
        self._schemas[name] = (encoding, data)
        self._schema_ids.pop(name, None)  # written (again) with the next message that uses it

    def _schema_id(self, name: str) -> int:
        sid = self._schema_ids.get(name)
        if sid is None:
            if name not in self._schemas:
                raise ValueError(f"unknown schema {name!r}; register_schema() it first")
            enc, data = self._schemas[name]
            assert self._writer is not None
            sid = self._schema_ids[name] = self._writer.register_schema(name, enc, data)
            self._pending += len(data) + len(name) + 20  # the schema record, in the open chunk
        return sid

    def _channel_id(self, topic: str, schema: str) -> int:
        key = (topic, schema)
        cid = self._channel_ids.get(key)
        if cid is None:
            meta = self._channels.setdefault(key, {})
            sid = self._schema_id(schema) if schema else 0
            assert self._writer is not None
            cid = self._channel_ids[key] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid, metadata=meta)
        return cid

    # ------------------------------------------------------------ writing
    def _now(self, t: Optional[float]) -> float:
        """Unix time (s) of clock time ``t`` (``clock.now()`` when None)."""
        if t is None:
            if self.clock is None:
                raise ValueError("no time given and the FlightLog has no clock")
            t = self.clock.now()
        u = float(t) + self.unix_offset
        if not u >= MIN_UNIX_S:
            raise ValueError(f"log time {u!r} s is not on the Unix time scale (clock time {t!r} + offset "
                             f"{self.unix_offset!r})")
        return u

    def log(self, topic: str, obj: Any, t: Optional[float] = None, *, schema: str = "") -> None:
        """Write one JSON message on ``topic`` at time ``t`` (s on the clock; default ``clock.now()``)."""
        if self._closed:
            raise ValueError("FlightLog is closed")
        if not topic:
            raise ValueError("empty topic")
        self._write(topic, obj, self._now(t), schema or schema_of_topic(topic))

    def _write(self, topic: str, obj: Any, unix: float, schema: str) -> None:
        if not schema:
            raise ValueError(f"topic {topic!r} has no schema (give schema=, see TOPIC_SCHEMAS)")
        ns = _ns(unix)
        try:  # orjson writes NaN/inf as null, numpy arrays and dataclasses as to_jsonable does
            data = orjson.dumps(obj, option=_ORJSON_OPTIONS)
        except TypeError:  # bytes, sets, non-contiguous arrays: the general conversion first
            data = orjson.dumps(to_jsonable(obj), option=_ORJSON_OPTIONS)
        if self._size() + len(data) > self.max_bytes and self.messages_in_file > 0:
            self.rotate()
        cid = self._channel_id(topic, schema)
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        assert self._writer is not None
        self._writer.add_message(channel_id=cid, log_time=ns, data=data, publish_time=ns, sequence=seq)
        self._pending += len(data) + 31  # message record overhead
        self.messages_written += 1
        self.messages_in_file += 1
        self._maybe_flush_ns(ns)

    def log_poses(self, topic: str, poses: Any, t: Optional[float] = None, frame_id: str = "map") -> None:
        """``foxglove.PosesInFrame``. ``poses``: iterable of ``(x, y, theta)`` (planar, m/rad),
        ``(x, y, z, theta)``, or ``(x, y, z, qx, qy, qz, qw)``."""
        tt = self._now(t)
        out = []
        for p in poses:
            p = [float(v) for v in p]
            if len(p) == 3:
                pos, q = {"x": p[0], "y": p[1], "z": 0.0}, _yaw_quaternion(p[2])
            elif len(p) == 4:
                pos, q = {"x": p[0], "y": p[1], "z": p[2]}, _yaw_quaternion(p[3])
            elif len(p) == 7:
                pos, q = {"x": p[0], "y": p[1], "z": p[2]}, {"x": p[3], "y": p[4], "z": p[5], "w": p[6]}
            else:
                raise ValueError(f"pose must have 3, 4 or 7 elements, got {len(p)}")
            out.append({"position": pos, "orientation": q})
        self._write(topic, {"timestamp": foxglove_time(tt), "frame_id": frame_id, "poses": out}, tt,
                    "foxglove.PosesInFrame")

    def log_location(self, topic: str, latitude: float, longitude: float, altitude: float,
                     t: Optional[float] = None, frame_id: str = "", covariance: Any = None,
                     covariance_type: int = 0) -> None:
        """``foxglove.LocationFix`` (degrees, metres; covariance ENU row-major 3x3, m^2)."""
        tt = self._now(t)
        cov = [0.0] * 9 if covariance is None else [float(c) for c in np.asarray(covariance).reshape(-1)]
        if len(cov) != 9:
            raise ValueError("covariance must have 9 elements")
        self._write(topic, {"timestamp": foxglove_time(tt), "frame_id": frame_id,
                         "latitude": float(latitude), "longitude": float(longitude),
                         "altitude": float(altitude), "position_covariance": cov,
                         "position_covariance_type": int(covariance_type)}, tt,
                    "foxglove.LocationFix")

    def log_text(self, topic: str, message: str, level: str = "info", t: Optional[float] = None,
                 name: str = "companion") -> None:
        """``foxglove.Log`` (events, STATUSTEXT copies)."""
        tt = self._now(t)
        if level not in LOG_LEVELS:
            raise ValueError(f"level must be one of {sorted(LOG_LEVELS)}")
        self._write(topic, {"timestamp": foxglove_time(tt), "level": LOG_LEVELS[level],
                         "message": str(message), "name": name, "file": "", "line": 0}, tt, "foxglove.Log")

    def log_scene(self, topic: str, entities: Any, t: Optional[float] = None) -> None:
        """``foxglove.SceneUpdate`` of ``entities`` (:mod:`safetaxi.files.foxglove_scene`: they carry
        their own timestamps, so build them with the Unix time :meth:`unix` gives)."""
        self._write(topic, {"deletions": [], "entities": list(entities)}, self._now(t), "foxglove.SceneUpdate")

    def unix(self, t: Optional[float] = None) -> float:
        """The Unix time of clock time ``t``, as this log stamps it."""
        return self._now(t)

    def log_mavlink(self, topic: str, msg: Any, t: Optional[float] = None, direction: str = "") -> None:
        """A pymavlink message: raw packet as hex plus its decoded fields."""
        try:
            raw = bytes(msg.get_msgbuf())
        except Exception:
            raw = b""
        try:
            fields = msg.to_dict()
        except Exception:
            fields = {}
        self.log(topic, {"dir": direction, "type": msg.get_type(), "hex": raw.hex(),
                         "fields": fields}, t)

    # ------------------------------------------------------------ flushing / rotation
    def _maybe_flush_ns(self, ns: int) -> None:
        if self._last_flush_ns is None:
            self._last_flush_ns = ns
        elif ns - self._last_flush_ns >= int(self.flush_interval * 1e9):
            self.flush()
            self._last_flush_ns = ns

    def maybe_flush(self, t: Optional[float] = None) -> bool:
        """Flush if ``flush_interval`` of log time passed since the last flush; True if it did."""
        if self._closed:
            return False
        ns = _ns(self._now(t))
        before = self.flushes
        self._maybe_flush_ns(ns)
        return self.flushes != before

    def flush(self) -> None:
        """Close the current chunk and hand everything to the OS (fsync if configured)."""
        if self._writer is None:
            return
        self._writer.flush()
        assert self._fh is not None
        if self.fsync:
            os.fsync(self._fh.fileno())
        self._pending = 0
        self.flushes += 1

    def rotate(self) -> None:
        """Finish the current file and start the next one."""
        if self._closed:
            raise ValueError("FlightLog is closed")
        self._finish()
        self.rotations += 1
        self._open()

    def close(self) -> None:
        """Finish the file (summary + footer). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._finish()

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_messages(path: str | os.PathLike, validate_crcs: bool = True) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Messages of a flight log file in file order, tolerating a missing summary/footer.

    A complete file is read as usual; a file whose writer was killed is read
    up to its last complete record (a truncated trailing record is dropped).
    Chunk CRCs are validated.
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=validate_crcs)
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except CRCValidationError:
                raise
            except (McapError, EOFError, ValueError, struct.error):  # end of a file left open
                return
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels[rec.channel_id]
                yield schemas.get(ch.schema_id), ch, rec
