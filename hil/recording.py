"""``--record OUT.mcap``: one MCAP of a whole harness run, Foxglove-viewable and replayable.

MCAP profile: none (``profile=""``, library ``safetaxi-hil``); every channel
has message encoding ``json`` and a ``jsonschema`` schema (Foxglove's
well-known schemas where one fits, named as Foxglove names them); chunks are
zstd-compressed. Log time = publish time = the lockstep simulation time in ns
on the Unix scale (``SIM_START_US`` + k ticks), so Foxglove shows the run on the
simulated clock; scenario time 0 is ``prelude_s`` after the start.

Metadata records
----------------
* ``safetaxi.hil.run`` (written when the file is closed: with the real SOC the
  scenario's start is known only once it planned): key ``json`` holds ``{"format",
  "version", "scenario_file", "scenario_text", "method", "faults", "t0_us",
  "tick_us", "epoch_k", "prelude_s", "mocap_hz", "aircraft": [{"id", "system_id"}],
  "bodies", "signing"}`` -- everything a replay (:mod:`hil.replay`) needs to
  regenerate each companion's config and to check and re-sign the recorded
  signed packets (the HIL test keys derive from the scenario's seed,
  :func:`hil.scenario_run.hil_signing_key`);
* ``safetaxi.hil.result`` (written last, absent if the run failed): key
  ``json`` holds the run's result (:meth:`safetaxi.files.results.RunResult.to_json`).

Channels (``{id}`` = aircraft id, ``{link}`` = ``fc`` | ``soc``)
------------------------------------------------------------------
* ``/mocap/qtm`` (``safetaxi.QtmFrame``): each frame as the QTM emulator
  published it: ``frame`` (QTM frame number), ``timestamp_us`` (QTM
  timestamp), ``bodies`` {name: {``position_mm`` [x, y, z] QTM mm,
  ``rotation`` R[row][col] body -> QTM global} or ``null`` when occluded}.
  The numbers are the float32 values that went on the wire (shortest repr),
  so a replay re-publishes exactly the same bytes. Logged at the tick before
  whose TICK the companions had it: a camera faster than 100 Hz
  (``mocap_hz``) puts several frames on one tick, stamped with their capture
  times;
* ``/mocap/tf`` (``foxglove.FrameTransforms``): the same frame for Foxglove's
  3D panel: ``map`` (ENU, metres) -> ``mocap/<body>`` per visible body;
* ``/plant/{id}`` (``safetaxi.PlantState``): FMU plant truth at the tick:
  ``x_m``, ``y_m`` (ENU m), ``theta_rad`` (heading, CCW from East),
  ``v_mps``, and ``pulse_us`` (the converter's five PPM pulse widths, TAERM,
  that drove the plant over the tick that ended here);
* ``/plant/tf`` (``foxglove.FrameTransforms``): ``map`` -> ``truth/<id>``;
* ``/ppm/{id}/packets`` (``safetaxi.PpmPacket``): every packet the companion
  wrote to its PPM converter (its actuator outputs): ``values_us`` (five
  channels, TAERM, microseconds) and ``unplugged`` (a fault kept it from the
  converter), stamped with the tick at which the harness read it;
* ``/mavlink/{id}/{link}/to_companion`` and ``.../from_companion``
  (``safetaxi.MavlinkPacket``): every MAVLink packet the emulated peer (the
  FC emulator, the scripted operator = the SOC) sent or received, as it was
  on the wire: ``hex`` (raw bytes, signature included), ``type``,
  ``msg_id``, ``src`` [system, component], ``seq``, ``signed``, ``fields``
  (pymavlink's decoding; NaN -> ``null``); stamped with the harness time of
  the peer's step that sent / read it;
* ``/faults`` (``safetaxi.FaultEvent``): the fault timeline: ``index``,
  ``kind``, ``fault`` (description), ``phase`` (``start``, ``end``, or ``at``
  for an instantaneous operator action);
* ``/log`` (``foxglove.Log``): the harness's events (fault phases, the
  outcome) for Foxglove's Log panel;
* ``/scene`` (``foxglove.SceneUpdate``, :mod:`safetaxi.files.foxglove_scene`) for the
  3D panel: the taxiway map, every aircraft's route and the conflict zones
  (re-sent every :data:`SCENE_STATIC_S`, so a view opened late has them), and
  every :data:`SCENE_DYNAMIC_S` the aircraft (plant truth) and the obstacles
  (the QTM bodies that are not aircraft, where they were last seen); each
  companion's predicted MPC horizon is its own ``/{id}/scene``;
* ``/{id}/...``: each companion's own flight log (:mod:`safetaxi.files.flightlog`:
  ``/{id}/mocap``, ``/{id}/controller``, ``/{id}/actuators``,
  ``/{id}/mavlink/soc/in``, ``/{id}/poses``, ``/{id}/events`` ...), merged in
  after the run with its schemas and times unchanged.

Every channel has a schema and every log time is Unix time in ns (the lockstep
clock is on the Unix scale, and so is every companion's flight log).

Live: given a :class:`safetaxi.wire.foxglove_live.LiveView`, the recorder
publishes every harness message to it as it writes it (``safetaxi hil run
--foxglove-port N``; without ``--record`` it only publishes); the companions'
flight logs are merged into the file only.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from safetaxi.constants import HIL_TICK_US, SIM_START_US
from safetaxi.files.flightlog import FOXGLOVE_SCHEMAS, LOG_LEVELS, foxglove_time, read_messages, to_jsonable
from safetaxi.files.foxglove_scene import aircraft_entity, obstacle_entity, scene_update
from safetaxi.files.results import RunResult
from safetaxi.files.scenario_file import self_contained_text
from safetaxi.wire.mavlink.dialect import mavlink

from .faults import Fault

FORMAT = "safetaxi-hil-recording"
VERSION = 1
META_RUN = "safetaxi.hil.run"
META_RESULT = "safetaxi.hil.result"
LIBRARY = "safetaxi-hil"
LINKS = ("fc", "soc")
DIRECTIONS = ("to_companion", "from_companion")
PPM_CHANNELS = ("throttle", "aileron", "elevator", "rudder", "mode")  # the converter's TAERM order

#: Every channel of a recording; ``{id}`` / ``{link}`` / ``{direction}`` expand per aircraft, link, direction.
CHANNELS = ("/mocap/qtm", "/mocap/tf", "/plant/{id}", "/plant/tf", "/ppm/{id}/packets",
            "/mavlink/{id}/{link}/{direction}", "/faults", "/log", "/scene")
SCENE_STATIC_S = 2.0
SCENE_DYNAMIC_S = 0.1

_NUM3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
#: JSON schemas of the channels Foxglove has no well-known schema for.
SCHEMAS: dict[str, dict] = {
    "safetaxi.QtmFrame": {
        "title": "safetaxi.QtmFrame", "type": "object",
        "properties": {"frame": {"type": "integer"}, "timestamp_us": {"type": "integer"},
                       "bodies": {"type": "object", "additionalProperties": {
                           "type": ["object", "null"],
                           "properties": {"position_mm": _NUM3,
                                          "rotation": {"type": "array", "items": _NUM3}}}}},
    },
    "safetaxi.PlantState": {
        "title": "safetaxi.PlantState", "type": "object",
        "properties": {"x_m": {"type": "number"}, "y_m": {"type": "number"}, "theta_rad": {"type": "number"},
                       "v_mps": {"type": "number"},
                       "pulse_us": {"type": "array", "items": {"type": "integer"}}},
    },
    "safetaxi.PpmPacket": {
        "title": "safetaxi.PpmPacket", "type": "object",
        "properties": {"values_us": {"type": "array", "items": {"type": "integer"}},
                       "unplugged": {"type": "boolean"}},
    },
    "safetaxi.MavlinkPacket": {
        "title": "safetaxi.MavlinkPacket", "type": "object",
        "properties": {"hex": {"type": "string"}, "type": {"type": "string"}, "msg_id": {"type": "integer"},
                       "src": {"type": "array", "items": {"type": "integer"}}, "seq": {"type": "integer"},
                       "signed": {"type": "boolean"}, "fields": {"type": "object"}},
    },
    "safetaxi.FaultEvent": {
        "title": "safetaxi.FaultEvent", "type": "object",
        "properties": {"index": {"type": "integer"}, "kind": {"type": "string"}, "fault": {"type": "string"},
                       "phase": {"type": "string", "enum": ["start", "end", "at"]}},
    },
}


def _f32(v: float) -> float:
    """The float32 value QTM's wire carries, as the shortest decimal that round-trips it."""
    return float(str(np.float32(v)))


def quaternion_from_matrix(r: Any) -> dict[str, float]:
    """Rotation matrix R[row][col] -> unit quaternion {x, y, z, w} (Shepperd's method)."""
    m = np.asarray(r, float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 1e-300))
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = (v[0], v[1], v[2], (m[k, j] - m[j, k]) / s)
    n = math.sqrt(sum(c * c for c in q))
    return {"x": q[0] / n, "y": q[1] / n, "z": q[2] / n, "w": q[3] / n}


def packet_info(raw: bytes) -> dict[str, Any]:
    """The header facts of one raw MAVLink packet (v1 or v2)."""
    if raw and raw[0] == mavlink.PROTOCOL_MARKER_V1 and len(raw) >= 6:
        return {"msg_id": raw[5], "src": [raw[3], raw[4]], "seq": raw[2], "signed": False}
    if len(raw) >= 10:
        return {"msg_id": raw[7] | (raw[8] << 8) | (raw[9] << 16), "src": [raw[5], raw[6]], "seq": raw[4],
                "signed": bool(raw[2] & mavlink.MAVLINK_IFLAG_SIGNED)}
    return {"msg_id": -1, "src": [0, 0], "seq": 0, "signed": False}


class _LinkTap:
    """One emulated peer's MAVLink traffic as it is on the wire, through pymavlink's own hooks:
    ``mav.send_callback`` sees each packet the peer sends (signed, as written to the socket),
    ``message_hooks`` each packet its connection parsed (before any fault drops it; a packet
    the peer's signing rejected arrives as ``BAD_DATA`` with its bytes)."""

    def __init__(self, rec: "Recorder", aircraft: str, link: str, conn: Any) -> None:
        self.rec, self.aircraft, self.link = rec, aircraft, link
        conn.mav.set_send_callback(self._sent)
        conn.message_hooks.append(self._received)

    def _sent(self, msg: Any) -> None:
        self.rec.mavlink(self.aircraft, self.link, "to_companion", bytes(msg.get_msgbuf()), msg)

    def _received(self, _conn: Any, msg: Any) -> None:
        self.rec.mavlink(self.aircraft, self.link, "from_companion", bytes(msg.get_msgbuf()), msg)


class _DatagramTap:
    """The same for the SOC link: the raw datagrams the harness's end of it (the scripted
    operator, or the :class:`hil.mavlink_relay.MavlinkRelay` to the real SOC) receives and
    sends, parsed here."""

    def __init__(self, rec: "Recorder", aircraft: str, relay: Any) -> None:
        self.rec, self.aircraft = rec, aircraft
        self._parsers = {}
        for direction in ("in", "out"):
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            self._parsers[direction] = parser
        relay.tap = self._datagram

    def _datagram(self, direction: str, data: bytes) -> None:
        to = "from_companion" if direction == "in" else "to_companion"
        for msg in self._parsers[direction].parse_buffer(data) or []:
            self.rec.mavlink(self.aircraft, "soc", to, bytes(msg.get_msgbuf()), msg)


@dataclass(frozen=True)
class RunInfo:
    """The run a recording is of: the ``safetaxi.hil.run`` metadata (module text)."""

    scenario_path: Path
    method: str
    faults: Sequence[Fault]
    epoch_k: int  # the tick of scenario time 0
    prelude_s: float
    mocap_hz: float
    aircraft: Sequence[tuple[str, int]]  # (id, MAVLink system id)
    bodies: Sequence[str]  # the QTM bodies, aircraft and obstacles

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "scenario_file": self.scenario_path.name,
                "scenario_text": self_contained_text(self.scenario_path), "method": self.method,
                "faults": [{"kind": f.kind, "fault": f.describe(), "t0": f.t0, "t1": f.t1} for f in self.faults],
                "t0_us": SIM_START_US, "tick_us": HIL_TICK_US, "epoch_k": self.epoch_k, "prelude_s": self.prelude_s,
                "mocap_hz": self.mocap_hz,
                "aircraft": [{"id": aid, "system_id": sysid} for aid, sysid in self.aircraft],
                "bodies": list(self.bodies),
                "signing": "hil.scenario_run.hil_signing_key(seed, aircraft id): HIL test keys"}


@dataclass(frozen=True)
class AircraftTap:
    """Where the recorder reads one aircraft: its links' ends at the emulated peers, its
    plant and its PPM converter."""

    fc_conn: Any  # the FC emulator's pymavlink connection
    soc_link: Any  # the SOC side of its link, the scripted operator or the relay to the real SOC (its ``tap`` is set)
    plant_state: Callable[[], Sequence[float]]  # the plant truth now: px, py, theta, v
    pulse_us: Callable[[], Sequence[int]]  # the converter's output that drove the plant
    ppm_packets: Sequence[tuple[float, tuple[int, ...], bool]]  # every packet read so far (grows)
    log_dir: Callable[[], Optional[Path]]  # its companion's flight logs (None: never started)


@dataclass(frozen=True)
class RunTaps:
    """Everything the recorder reads of the run it records."""

    now: Callable[[], float]  # simulation time, Unix s
    scenario_time: Callable[[], float]
    faults: Sequence[Fault]
    bodies: Sequence[str]
    aircraft: Mapping[str, AircraftTap]
    run_info: Callable[[], RunInfo]  # called at the end: with the real SOC, scenario time 0 is known late
    #: the 3D scene: the static entities (map, routes, zones) at a time, each aircraft's (length,
    #: radius) and each obstacle's radius (m)
    scene_map: Callable[[float], Sequence[dict]] = lambda t: ()
    shapes: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    obstacle_radii: Mapping[str, float] = field(default_factory=dict)


class Recorder:
    """Writes the recording of one HIL run (see module text), reading it through ``taps``.

    The harness calls :meth:`mocap` when it publishes a frame, :meth:`tick`
    after every lockstep tick, and :meth:`finish` with the result once the
    companions stopped; :meth:`close` (also on an exception) merges the
    companions' flight logs and completes the file."""

    def __init__(self, path: str | Path | None, taps: RunTaps, live: Any = None, flight_logs: bool = True) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path) if path is not None else None
        self.taps = taps
        self.live = live
        self._f: Any = None
        self.w: Any = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "wb")
            self.w = Writer(self._f, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
            self.w.start(profile="", library=LIBRARY)
        self._body_xy: dict[str, tuple[float, float]] = {}  # obstacles where the QTM last saw them
        self._next_static: float | None = None
        self._next_dynamic: float | None = None
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, int] = {}
        self._seen_packets: dict[str, int] = {aid: 0 for aid in taps.aircraft}
        self._fault_phase: dict[int, int] = {}  # fault index -> phases written (0, 1 start/at, 2 end)
        self._t_last = taps.now()
        self._closed = False
        self._merged = not flight_logs  # without them: nothing to merge (a smaller file, replays the same)
        self.link_taps: list[Any] = []
        for aid, a in taps.aircraft.items():
            self.link_taps.append(_LinkTap(self, aid, "fc", a.fc_conn))
            self.link_taps.append(_DatagramTap(self, aid, a.soc_link))

    # ------------------------------------------------------------ low level
    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        key = (name, encoding, data)
        sid = self._schemas.get(key)
        if sid is None:
            sid = self._schemas[key] = self.w.register_schema(name, encoding, data)
        return sid

    def _ch(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            doc = FOXGLOVE_SCHEMAS.get(schema) or SCHEMAS[schema]
            sid = self._schema_id(schema, "jsonschema", json.dumps(doc).encode())
            cid = self._channels[topic] = self.w.register_channel(topic, "json", sid)
        return cid

    def _write(self, topic: str, schema: str, t: float, obj: Any) -> None:
        ns = int(round(t * 1e6)) * 1000  # t is k ticks of whole microseconds: keep it on that grid
        data = json.dumps(to_jsonable(obj), allow_nan=False, separators=(",", ":")).encode()
        if self.w is not None:
            self.w.add_message(self._ch(topic, schema), ns, data, ns)
        if self.live is not None:
            self.live.publish(topic, schema, FOXGLOVE_SCHEMAS.get(schema) or SCHEMAS[schema], ns, data)
        self._t_last = max(self._t_last, t)

    def _scene(self, t: float) -> None:
        """``/scene``: the static picture every SCENE_STATIC_S, the moving one every SCENE_DYNAMIC_S."""
        if self._next_static is None or t >= self._next_static - 1e-9:
            self._next_static = t + SCENE_STATIC_S
            self._write("/scene", "foxglove.SceneUpdate", t, scene_update(self.taps.scene_map(t)))
        if self._next_dynamic is not None and t < self._next_dynamic - 1e-9:
            return
        self._next_dynamic = t + SCENE_DYNAMIC_S
        ents = []
        for k, (aid, a) in enumerate(self.taps.aircraft.items()):
            px, py, th, v = (float(x) for x in a.plant_state())
            length, radius = self.taps.shapes.get(aid, (0.5, 0.25))
            ents.append(aircraft_entity(t, aid, k, px, py, th, length, radius, f"{v:.2f} m/s"))
        for name, (x, y) in self._body_xy.items():
            ents.append(obstacle_entity(t, name, x, y, self.taps.obstacle_radii.get(name, 0.25),
                                        lifetime_s=3 * SCENE_DYNAMIC_S))
        self._write("/scene", "foxglove.SceneUpdate", t, scene_update(ents))

    def _log(self, t: float, text: str, level: str = "info") -> None:
        self._write("/log", "foxglove.Log", t, {"timestamp": foxglove_time(t), "level": LOG_LEVELS[level],
                                                "message": text, "name": "hil", "file": "", "line": 0})

    @staticmethod
    def _transforms(t: float, frames: list[tuple[str, float, float, float, Any]]) -> dict[str, Any]:
        # display only (the exact values are on /mocap/qtm and /plant/<id>): micrometres and
        # 1e-6 quaternion components keep the file small
        return {"transforms": [{"timestamp": foxglove_time(t), "parent_frame_id": "map", "child_frame_id": name,
                                "translation": {"x": round(x, 6), "y": round(y, 6), "z": round(z, 6)},
                                "rotation": {c: round(v, 6) for c, v in quaternion_from_matrix(rot).items()}}
                               for name, x, y, z, rot in frames]}

    # ------------------------------------------------------------ harness hooks
    def mocap(self, t: float, frame: int, timestamp_us: int, poses: dict[str, Any]) -> None:
        bodies: dict[str, Any] = {}
        tf = []
        for name in self.taps.bodies:
            p = poses.get(name)
            if p is None:
                bodies[name] = None
                continue
            pos = [_f32(v) for v in p[0]]
            rot = [[_f32(v) for v in row] for row in p[1]]
            if name not in self.taps.aircraft:
                self._body_xy[name] = (pos[0] / 1000.0, pos[1] / 1000.0)
            bodies[name] = {"position_mm": pos, "rotation": rot}
            tf.append((f"mocap/{name}", pos[0] / 1000.0, pos[1] / 1000.0, pos[2] / 1000.0, rot))
        self._write("/mocap/qtm", "safetaxi.QtmFrame", t,
                    {"frame": int(frame), "timestamp_us": int(timestamp_us), "bodies": bodies})
        self._write("/mocap/tf", "foxglove.FrameTransforms", t, self._transforms(t, tf))

    def mavlink(self, aircraft: str, link: str, direction: str, raw: bytes, msg: Any) -> None:
        mtype = msg.get_type()
        try:
            fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        except Exception:  # BAD_DATA and the like: the raw bytes say it all
            fields = {}
        self._write(f"/mavlink/{aircraft}/{link}/{direction}", "safetaxi.MavlinkPacket", self.taps.now(),
                    {"hex": raw.hex(), "type": mtype, **packet_info(raw), "fields": fields})

    def tick(self, t: float) -> None:
        tf = []
        for aid, a in self.taps.aircraft.items():
            px, py, th, v = (float(x) for x in a.plant_state())
            self._write(f"/plant/{aid}", "safetaxi.PlantState", t,
                        {"x_m": round(px, 6), "y_m": round(py, 6), "theta_rad": round(th, 6), "v_mps": round(v, 6),
                         "pulse_us": list(a.pulse_us())})
            c, s = math.cos(th), math.sin(th)
            tf.append((f"truth/{aid}", px, py, 0.0, ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))))
            seen = self._seen_packets[aid]
            for t_in, vals, unplugged in a.ppm_packets[seen:]:
                self._write(f"/ppm/{aid}/packets", "safetaxi.PpmPacket", t_in,
                            {"values_us": list(vals), "unplugged": unplugged})
            self._seen_packets[aid] = len(a.ppm_packets)
        self._write("/plant/tf", "foxglove.FrameTransforms", t, self._transforms(t, tf))
        self._scene(t)
        self._faults(t, self.taps.scenario_time())

    def _faults(self, t: float, t_scn: float) -> None:
        for i, f in enumerate(self.taps.faults):
            done = self._fault_phase.get(i, 0)
            instant = f.t1 <= f.t0
            if done == 0 and t_scn >= f.t0 - 1e-9:
                phase = "at" if instant else "start"
                done = 2 if instant else 1
                self._write("/faults", "safetaxi.FaultEvent", t,
                            {"index": i, "kind": f.kind, "fault": f.describe(), "phase": phase})
                self._log(t, f"fault {phase}: {f.describe()}", "warning")
            if done == 1 and t_scn >= f.t1 - 1e-9:
                done = 2
                self._write("/faults", "safetaxi.FaultEvent", t,
                            {"index": i, "kind": f.kind, "fault": f.describe(), "phase": "end"})
                self._log(t, f"fault end: {f.describe()}", "warning")
            self._fault_phase[i] = done

    def finish(self, result: RunResult) -> None:
        """The run's outcome and result (after the companions stopped), then :meth:`close`."""
        self._log(self._t_last, f"outcome: {result.outcome}", "info")
        if self.w is not None:
            self.w.add_metadata(META_RESULT, {"json": json.dumps(to_jsonable(result.to_json()))})
        self.close()

    # ------------------------------------------------------------ flight logs
    def _merge_flight_logs(self) -> None:
        """Each companion's flight log under ``/<id>``: schemas, channels and times as logged."""
        self._merged = True
        for aid, a in self.taps.aircraft.items():
            log_dir = a.log_dir()
            if log_dir is None:
                continue
            for path in sorted(log_dir.glob("*.mcap")):
                ids: dict[int, int] = {}
                try:
                    for schema, ch, m in read_messages(str(path)):
                        cid = ids.get(ch.id)
                        if cid is None:
                            sid = 0 if schema is None else self._schema_id(schema.name, schema.encoding, schema.data)
                            cid = ids[ch.id] = self.w.register_channel(f"/{aid}{ch.topic}", ch.message_encoding,
                                                                       sid, dict(ch.metadata))
                        self.w.add_message(cid, m.log_time, m.data, m.publish_time, m.sequence)
                except Exception as exc:  # a damaged log must not cost the rest of the recording
                    self._log(self._t_last, f"flight log {path.name} of {aid}: not merged completely: {exc}", "error")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.w is None:
            return
        try:
            # at the end: with the real SOC the scenario's start (epoch_k) is known only once it planned
            self.w.add_metadata(META_RUN, {"json": json.dumps(self.taps.run_info().to_json())})
            if not self._merged:
                self._merge_flight_logs()
            self.w.finish()
        finally:
            self._f.close()


def read_metadata(reader: Any, name: str) -> Optional[dict[str, Any]]:
    """The JSON of metadata record ``name`` of an MCAP reader, or None."""
    for m in reader.iter_metadata():
        if m.name == name:
            return json.loads(m.metadata["json"])
    return None


__all__ = ["Recorder", "RunTaps", "AircraftTap", "RunInfo", "CHANNELS", "SCHEMAS", "FORMAT", "VERSION", "META_RUN", "META_RESULT", "LINKS",
           "DIRECTIONS", "PPM_CHANNELS", "packet_info", "quaternion_from_matrix", "read_metadata"]
