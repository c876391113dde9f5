"""What the SOC knows about every aircraft, from its standard MAVLink telemetry,
and the commands it sends them.

Telemetry read (what ``companion.links`` sends): ``HEARTBEAT`` (custom_mode =
taxi state code, system_status CRITICAL = failsafe), ``GLOBAL_POSITION_INT``
(geodetic -> scaled ENU with the same :class:`GeoReference` as the companion;
preferred), ``LOCAL_POSITION_NED`` (x = north, y = east; used when no
GLOBAL_POSITION_INT has come), ``ATTITUDE`` (yaw NED -> heading ENU =
pi/2 - yaw), ``NAMED_VALUE_FLOAT`` (``state``, ``solve_ms``, ``min_h``,
``fallbacks``, ``sig_rej``, ``ra_brakes``), ``STATUSTEXT`` (chunks joined by
``id``), ``COMMAND_ACK`` (answers to our commands), the mission protocol (the
clearance uploads), ``COMMAND_LONG`` clearance requests (passed on), and
``ADSB_VEHICLE`` (the obstacles each aircraft tracks, ``companion.links.adsb_vehicle``).
All of it from the companion (component 191); of the aircraft's other components (its
autopilot, component 1, whose packets the companion routes here for the GCS output) only
``STATUSTEXT`` is read.

Tracked obstacles (:class:`TrackedObstacle`), one per ICAO address (a hash of
the body's name, the same on every aircraft): lat / lon -> scaled ENU with the
geo-reference; hor_velocity (cm/s) and heading (course over ground, cdeg CW
from North) -> ENU velocity when ADSB_FLAGS_VALID_HEADING is set, else only
the speed. Reports of one body from several aircraft merge: the newest view
(time received minus ``tslc``) wins, and every reporter is kept with the time
of its last report. A body no aircraft has reported for ``obstacle_timeout_s``
is dropped. A report without ADSB_FLAGS_VALID_COORDS or with lat / lon out of
range is ignored (counted in ``adsb_ignored``), as is a new body beyond
:data:`MAX_TRACKED`.

Range checks (before any value is used): every value of a signed aircraft's
telemetry is checked against physics and the map (:class:`Limits`): finite,
a position (geodetic or local) inside the map box plus :data:`MAP_MARGIN_M`,
a speed at most ``Limits.max_speed`` (the largest speed any file may give,
:data:`safetaxi.constants.TAXI_SPEED_MAX_M_S`), a heading a finite angle, a
state one of the taxi state codes, a clearance request's param1 finite. A
value that fails is refused -- the message changes nothing -- and counted
(``implausible``, per aircraft and field), and ``on_implausible(track,
field, why)`` is called (the SOC audits it aggregated, logs it once per
interval and raises an alert). ``AircraftTrack.implausible_at`` is when its
last refusal happened: the SOC plans for no aircraft whose position it
cannot trust.

Commands (all signed with the aircraft's own key, from the SOC's system id,
component 190): HOLD / RESUME (``DO_PAUSE_CONTINUE`` 0 / 1), ABORT
(``COMPONENT_ARM_DISARM`` 0, force), approval / denial / in-progress answers
to a clearance request (``COMMAND_ACK`` 3001), clearance uploads
(``MissionUploader``).
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from safetaxi.constants import TAXI_SPEED_MAX_M_S
from safetaxi.wire.mavlink.clearance import GeoReference, MapBounds
from safetaxi.wire.mavlink.dialect import (CMD_CLEARANCE_REQUEST, COMP_ONBOARD_COMPUTER, TaxiState, abort_command,
                                       clearance_ack, hold_command, mavlink, release_command, resume_command)
from safetaxi.wire.mavlink.mission_transfer import MissionUploader
from safetaxi.wire.mavlink.telemetry import VALUE_NAMES, StatusTextAssembler, heading_enu, soc_heartbeat, text_of

from .mavlink_endpoint import AircraftLink, MavlinkEndpoint

CRITICAL_HOLD_S = 5.0  # a CRITICAL STATUSTEXT keeps the failsafe alert this long
#: tracked obstacles kept at most: bounds the memory a (signed, but faulty) aircraft
#: inventing bodies could take; real airfields have tens
MAX_TRACKED = 512
#: a reported position this far outside the map box is refused (m)
MAP_MARGIN_M = 5.0
#: the largest |value| of a NAMED_VALUE_FLOAT accepted (NaN means "none" and is accepted)
VALUE_MAX = 1e9
STATE_CODES = frozenset(s.code for s in TaxiState)


@dataclass(frozen=True)
class Limits:
    """What a value from an aircraft may be (see module text)."""

    bounds: MapBounds | None = None
    max_speed: float = TAXI_SPEED_MAX_M_S  # m/s
    margin: float = MAP_MARGIN_M  # m

    def position(self, east: float, north: float) -> str | None:
        if not (math.isfinite(east) and math.isfinite(north)):
            return f"position ({east}, {north}) is not finite"
        b = self.bounds
        if b is not None and not (b.east_min - self.margin <= east <= b.east_max + self.margin
                                  and b.north_min - self.margin <= north <= b.north_max + self.margin):
            return f"position ({east:.6g}, {north:.6g}) m is outside the map"
        return None

    def speed(self, v: float) -> str | None:
        if not math.isfinite(v) or v > self.max_speed:
            return f"speed {v:.6g} m/s is impossible (> {self.max_speed:g} m/s)"
        return None


@dataclass
class TrackedObstacle:
    """A body the aircraft track (from their ADSB_VEHICLE), scaled ENU."""

    icao: int
    callsign: str
    position: tuple[float, float]  # m
    speed: float | None  # m/s
    velocity: tuple[float, float] | None  # m/s; None without a valid course
    heading: float | None  # course, ENU rad CCW from East
    observed_at: float  # monotonic s: received minus tslc
    reported_by: str  # the aircraft whose report is shown
    reporters: dict[str, float] = field(default_factory=dict)  # aircraft id -> last report, monotonic s

    def to_json(self, now: float) -> dict[str, Any]:
        return {"id": f"{self.icao:06x}", "callsign": self.callsign,
                "position": [round(self.position[0], 3), round(self.position[1], 3)],
                "velocity": None if self.velocity is None else [round(v, 3) for v in self.velocity],
                "speed": self.speed, "heading": self.heading, "reported_by": self.reported_by,
                "seen_by": sorted(self.reporters), "age_s": max(0.0, now - self.observed_at)}


@dataclass
class AircraftTrack:
    id: str
    system_id: int
    link: AircraftLink
    last_seen: float | None = None  # monotonic s
    last_position_at: float | None = None
    position: tuple[float, float] | None = None  # scaled ENU, m
    local_position: tuple[float, float] | None = None
    heading: float | None = None  # ENU rad, CCW from East
    speed: float | None = None  # m/s (scaled ENU)
    state: int | None = None
    heartbeat_status: int | None = None
    values: dict[str, float] = field(default_factory=dict)
    texts: collections.deque = field(default_factory=lambda: collections.deque(maxlen=20))
    trail: collections.deque = field(default_factory=lambda: collections.deque(maxlen=150))
    critical_text: str = ""
    critical_until: float = 0.0
    _texts: StatusTextAssembler = field(default_factory=StatusTextAssembler)
    messages: int = 0
    implausible_at: float | None = None  # monotonic s of its last refused value

    def health(self, now: float, link_timeout: float) -> dict[str, Any]:
        link_age = None if self.last_seen is None else now - self.last_seen
        pos_age = None if self.last_position_at is None else now - self.last_position_at
        v = self.values
        return {
            "link_age_s": link_age,
            "link_ok": link_age is not None and link_age <= link_timeout,
            "position_age_s": pos_age,
            "mocap_ok": self.state not in (None, 0) and pos_age is not None and pos_age <= 1.0,
            "solve_ms": v.get("solve_ms"), "min_h": v.get("min_h"), "fallbacks": v.get("fallbacks"),
            "sig_rej": v.get("sig_rej"), "ra_brakes": v.get("ra_brakes"),
            "soc_rejected": self.link.policy.stats.total_rejected,
        }


def _finite(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


class Fleet:
    def __init__(self, endpoint: MavlinkEndpoint, geo: GeoReference, *,
                 on_request: Callable[[AircraftTrack, Any, float], None],
                 on_command_ack: Callable[[AircraftTrack, Any, float], None],
                 on_text: Callable[[AircraftTrack, int, str, float], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, obstacle_timeout_s: float = 2.0,
                 limits: Limits = Limits(),
                 on_implausible: Callable[[AircraftTrack, str, str], None] | None = None) -> None:
        self.endpoint = endpoint
        self.limits = limits
        self.on_implausible = on_implausible
        self.implausible: collections.Counter[tuple[str, str]] = collections.Counter()
        self.geo = geo
        self.on_request = on_request
        self.on_command_ack = on_command_ack
        self.on_text = on_text
        self.clock = clock
        self.tracks: dict[int, AircraftTrack] = {}
        self.by_id: dict[str, AircraftTrack] = {}
        self.uploads: dict[str, tuple[MissionUploader, Callable[[MissionUploader], None]]] = {}
        self.obstacle_timeout_s = obstacle_timeout_s
        self.obstacles: dict[int, TrackedObstacle] = {}
        self.adsb_ignored = 0

    def add(self, aircraft_id: str, system_id: int, key: bytes) -> AircraftTrack:
        link = self.endpoint.add_aircraft(aircraft_id, system_id, key)
        tr = AircraftTrack(aircraft_id, int(system_id), link)
        self.tracks[int(system_id)] = tr
        self.by_id[aircraft_id] = tr
        return tr

    # ------------------------------------------------------------ inputs
    def handle(self, link: AircraftLink, msg: Any, now: float) -> None:
        tr = self.tracks.get(link.system_id)
        if tr is None:
            return
        tr.last_seen = now
        tr.messages += 1
        t = msg.get_type()
        if msg.get_srcComponent() != COMP_ONBOARD_COMPUTER:
            # the aircraft's other components (its autopilot, routed by the companion) reach the
            # GCS output; the taxi picture is the companion's: only their texts are shown
            if t == "STATUSTEXT":
                self._statustext(tr, msg, now)
            return
        why = self._check(t, msg)
        if why is not None:
            self._refuse(tr, t, why, now)
            return
        if t == "GLOBAL_POSITION_INT":
            e, n = self.geo.to_enu(msg.lat / 1e7, msg.lon / 1e7)
            self._position(tr, (e, n), now)
            ve, vn = msg.vy / 100.0 / self.geo.scale, msg.vx / 100.0 / self.geo.scale
            tr.speed = math.hypot(ve, vn)
            if tr.heading is None and msg.hdg != 65535:
                tr.heading = heading_enu(math.radians(msg.hdg / 100.0))
        elif t == "LOCAL_POSITION_NED":
            tr.local_position = (float(msg.y), float(msg.x))
            if tr.last_position_at is None or tr.position is None or self._gpi_stale(tr, now):
                self._position(tr, tr.local_position, now)
        elif t == "ATTITUDE":
            tr.heading = heading_enu(msg.yaw)
        elif t == "HEARTBEAT":
            if msg.get_srcComponent() == COMP_ONBOARD_COMPUTER:
                tr.state = int(msg.custom_mode)
                tr.heartbeat_status = int(msg.system_status)
        elif t == "NAMED_VALUE_FLOAT":
            name = text_of(msg.name)
            if name in VALUE_NAMES:
                v = _finite(msg.value)
                if name == "state" and v is not None:
                    tr.state = int(v)
                if v is None:
                    tr.values.pop(name, None)
                else:
                    tr.values[name] = v
        elif t == "ADSB_VEHICLE":
            self._adsb(tr, msg, now)
        elif t == "STATUSTEXT":
            self._statustext(tr, msg, now)
        elif t == "COMMAND_LONG" and int(msg.command) == CMD_CLEARANCE_REQUEST:
            self.on_request(tr, msg, now)
        elif t == "COMMAND_ACK":
            self.on_command_ack(tr, msg, now)
        elif t.startswith("MISSION_"):
            up = self.uploads.get(tr.id)
            if up is not None:
                for m in up[0].handle(msg, now):
                    link.send(m)
                self._check_upload(tr.id)

    def _check(self, t: str, msg: Any) -> str | None:
        """Why a message's values cannot be true (``None``: they can)."""
        lim = self.limits
        if t == "GLOBAL_POSITION_INT":
            lat, lon = msg.lat / 1e7, msg.lon / 1e7
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                return f"lat/lon ({lat}, {lon}) out of range"
            why = lim.position(*self.geo.to_enu(lat, lon))
            if why is None:
                why = lim.speed(math.hypot(msg.vx, msg.vy) / 100.0 / self.geo.scale)
            if why is None and msg.hdg != 65535 and not 0 <= msg.hdg < 36000:
                why = f"hdg {msg.hdg} cdeg out of range"
            return why
        if t == "LOCAL_POSITION_NED":
            return lim.position(float(msg.y), float(msg.x)) or lim.speed(math.hypot(msg.vx, msg.vy))
        if t == "ATTITUDE":
            if not (math.isfinite(msg.yaw) and abs(msg.yaw) <= 2 * math.pi + 1e-3):
                return f"yaw {msg.yaw} rad is no angle"
            return None
        if t == "HEARTBEAT":
            if msg.get_srcComponent() == COMP_ONBOARD_COMPUTER and int(msg.custom_mode) not in STATE_CODES:
                return f"custom_mode {msg.custom_mode} is no taxi state"
            return None
        if t == "NAMED_VALUE_FLOAT" and text_of(msg.name) in VALUE_NAMES:
            v = float(msg.value)
            if text_of(msg.name) == "state":
                return None if v in STATE_CODES else f"state {v} is no taxi state"
            if not math.isnan(v) and not abs(v) <= VALUE_MAX:
                return f"{text_of(msg.name)} = {v} out of range"
            return None
        if t in ("COMMAND_LONG", "COMMAND_INT") and int(msg.command) == CMD_CLEARANCE_REQUEST:
            if not math.isfinite(float(msg.param1)):
                return f"param1 {msg.param1} is not finite"
        return None

    def _refuse(self, tr: AircraftTrack, what: str, why: str, now: float) -> None:
        tr.implausible_at = now
        self.implausible[(tr.id, what)] += 1
        if self.on_implausible is not None:
            self.on_implausible(tr, what, why)

    def _gpi_stale(self, tr: AircraftTrack, now: float) -> bool:
        return tr.last_position_at is None or now - tr.last_position_at > 0.5

    def _position(self, tr: AircraftTrack, p: tuple[float, float], now: float) -> None:
        tr.position = (float(p[0]), float(p[1]))
        if not tr.trail or now - tr.trail[-1][2] >= 0.2:
            tr.trail.append((round(p[0], 3), round(p[1], 3), now))
        tr.last_position_at = now

    def _adsb(self, tr: AircraftTrack, msg: Any, now: float) -> None:
        flags = int(msg.flags)
        lat, lon = msg.lat / 1e7, msg.lon / 1e7
        if not flags & mavlink.ADSB_FLAGS_VALID_COORDS or not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            self.adsb_ignored += 1
            return
        icao = int(msg.ICAO_address)
        cur = self.obstacles.get(icao)
        if cur is None and len(self.obstacles) >= MAX_TRACKED:
            self.adsb_ignored += 1
            return
        observed = now - int(msg.tslc)
        if cur is not None:
            cur.reporters[tr.id] = now
            if observed < cur.observed_at:
                return  # an older view than the one shown
        speed = msg.hor_velocity / 100.0 / self.geo.scale if flags & mavlink.ADSB_FLAGS_VALID_VELOCITY else None
        heading = velocity = None
        if flags & mavlink.ADSB_FLAGS_VALID_HEADING:
            heading = heading_enu(math.radians(msg.heading / 100.0))
            if speed is not None:
                velocity = (speed * math.cos(heading), speed * math.sin(heading))
        callsign = text_of(msg.callsign)
        reporters = cur.reporters if cur is not None else {tr.id: now}
        self.obstacles[icao] = TrackedObstacle(icao, callsign, self.geo.to_enu(lat, lon), speed,
                                               velocity, heading, observed, tr.id, reporters)

    def tracked_obstacles(self, now: float) -> list[TrackedObstacle]:
        """The tracked obstacles, after dropping every report older than ``obstacle_timeout_s``."""
        limit = now - self.obstacle_timeout_s
        for icao in list(self.obstacles):
            ob = self.obstacles[icao]
            for a in [a for a, t in ob.reporters.items() if t < limit]:
                del ob.reporters[a]
            if not ob.reporters:
                del self.obstacles[icao]
        return list(self.obstacles.values())

    def _statustext(self, tr: AircraftTrack, msg: Any, now: float) -> None:
        text = tr._texts.feed(msg)
        if text is None:
            return
        sev = int(msg.severity)
        tr.texts.append((time.time(), sev, text))
        if sev <= mavlink.MAV_SEVERITY_CRITICAL:
            tr.critical_text, tr.critical_until = text, now + CRITICAL_HOLD_S
        if self.on_text is not None:
            self.on_text(tr, sev, text, now)

    # ------------------------------------------------------------ outputs
    def send(self, aircraft_id: str, msg: Any) -> bool:
        tr = self.by_id[aircraft_id]
        if tr.link.address is None:
            return False
        return tr.link.send(msg)

    def hold(self, aircraft_id: str) -> bool:
        return self.send(aircraft_id, hold_command(self.by_id[aircraft_id].system_id))

    def resume(self, aircraft_id: str) -> bool:
        return self.send(aircraft_id, resume_command(self.by_id[aircraft_id].system_id))

    def release(self, aircraft_id: str, clearance_id: int, hold: int) -> bool:
        return self.send(aircraft_id, release_command(self.by_id[aircraft_id].system_id, clearance_id, hold))

    def abort(self, aircraft_id: str) -> bool:
        return self.send(aircraft_id, abort_command(self.by_id[aircraft_id].system_id))

    def answer_request(self, aircraft_id: str, result: int, *, validity_s: int = 0, reason: int | None = None) -> bool:
        tr = self.by_id[aircraft_id]
        return self.send(aircraft_id, clearance_ack(result, target_system=tr.system_id,
                                                    target_component=COMP_ONBOARD_COMPUTER,
                                                    validity_s=validity_s, reason=reason))

    def upload(self, aircraft_id: str, items: list[Any], now: float,
               done: Callable[[MissionUploader], None]) -> bool:
        tr = self.by_id[aircraft_id]
        if tr.link.address is None:
            return False
        up = MissionUploader(items, target_system=tr.system_id, target_component=COMP_ONBOARD_COMPUTER,
                             timeout=0.5, max_retries=6)
        self.uploads[aircraft_id] = (up, done)
        for m in up.start(now):
            tr.link.send(m)
        return True

    def _check_upload(self, aircraft_id: str) -> None:
        up = self.uploads.get(aircraft_id)
        if up is not None and (up[0].done or up[0].failed):
            del self.uploads[aircraft_id]
            up[1](up[0])

    def poll(self, now: float) -> None:
        for ac in list(self.uploads):
            up = self.uploads.get(ac)
            if up is None:
                continue
            for m in up[0].poll(now):
                self.by_id[ac].link.send(m)
            self._check_upload(ac)

    def heartbeat(self) -> None:
        hb = soc_heartbeat()
        for tr in self.tracks.values():
            if tr.link.address is not None:
                tr.link.send(hb)


__all__ = ["AircraftTrack", "Fleet", "Limits", "TrackedObstacle", "MAX_TRACKED", "MAP_MARGIN_M"]
