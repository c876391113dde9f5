"""Taxi clearance codec: one codec for the SOC (encode) and the companion (decode).

A clearance is: the aircraft (its MAVLink system id), a clearance id, a
clearance *epoch* (Unix time, ms resolution), the route as waypoints in the
local ENU frame (metres) each with a planned time (s after the epoch), for
each intersection on the route its slot ``[T_in, T_out]`` (s after the
epoch), its *holds* -- the points where it must stop unless released, each
with the aircraft it waits for and the time it is planned to get there --
and, for an amendment, the clearance it amends (a re-plan: the same route
from where the aircraft is, new timing and holds; the companion takes it
without a new approval, ``companion.taxi``).

Wire format (version 2): a standard mission (``mission_type`` =
MAV_MISSION_TYPE_MISSION) of ``MISSION_ITEM_INT`` items,
``1 + 2 * n_waypoints + n_slots + n_holds + 1`` of them, all ``autocontinue``
= 1, ``current`` = 0, in this order:

========  =======================  ============================================
seq       command (frame)          fields
========  =======================  ============================================
0         ``MAV_CMD_USER_1``       header. param1 = format version (1);
          (31010, MAV_FRAME_       param2 = aircraft system id (1..255);
          MISSION)                 param3 = clearance id (0..16777215);
                                   param4 = number of waypoints n;
                                   x = epoch day (days since 1970-01-01 UTC);
                                   y = epoch millisecond of that day
                                   (0..86399999); z = number of slots m.
1+2i      ``MAV_CMD_NAV_WAYPOINT`` waypoint i. x = latitude, y = longitude
          (16, MAV_FRAME_GLOBAL_   (degE7) of the ENU point geo-referenced as
          RELATIVE_ALT_INT)        below; z = 0 m (on the ground); param1 =
                                   hold 0 s; param2 = acceptance radius 0
                                   (autopilot default); param3 = 0 (pass
                                   through); param4 = NaN (yaw: no change).
2+2i      ``MAV_CMD_NAV_DELAY``    planned time of waypoint i, as MAVLink's
          (93, MAV_FRAME_MISSION)  time-of-day form: param1 = -1 ("use the
                                   time-of-day fields"), param2 = UTC hour,
                                   param3 = UTC minute, param4 = UTC second
                                   with milliseconds (e.g. 7.25) of
                                   ``epoch + t_i``; x = y = 0, z = 0.
1+2n+k    ``MAV_CMD_USER_2``       slot k. param1 = intersection id
          (31011, MAV_FRAME_       (0..16777215); x = T_in, y = T_out, in
          MISSION)                 integer milliseconds after the epoch;
                                   param2..4 = 0, z = 0.
1+2n+m+j  ``MAV_CMD_USER_3``       hold j. x = latitude, y = longitude (degE7)
          (31012, MAV_FRAME_       of the hold point; z = 0 m; param1 = hold
          GLOBAL_RELATIVE_ALT_     index (0..16777215, unique); param2 = the
          INT)                     system id of the aircraft it waits for
                                   (1..255); param3 = its planned time there,
                                   s after the epoch (float32, kept to 10 ms);
                                   param4 = 0. Released by ``COMMAND_LONG``
                                   ``MAV_CMD_USER_3`` (clearance id, index):
                                   :mod:`.dialect`.
last      ``MAV_CMD_USER_4``       plan. param1 = the number of holds h;
          (31013, MAV_FRAME_       param2 = the clearance id this one amends,
          MISSION)                 -1 for none; param3, param4 = 0; x = y = 0,
                                   z = 0.
========  =======================  ============================================

Version 1 (the same without the holds and the plan item) is still decoded:
a clearance without holds that amends nothing.

Why this layout: a stock GCS (MAVProxy ``wp list``, QGroundControl) downloads
and displays it as an ordinary route -- the waypoints on the map, each
followed by "Delay until hh:mm:ss.sss UTC", which is what the planned time
means operationally (not before), and a stock autopilot flying it would hold
at each waypoint until its planned time rather than run early. The USER_1/2
items are MAVLink's reserved user commands, which GCSs list and keep but never
show as flown. Waypoint hold times stay 0 and param4 stays the yaw, so no
field is given a meaning other than its standard one. A hold is an item with a
position (a GCS shows it on the map) but not a waypoint: a stock autopilot
would not stop there; the companion does, until released.

Exactness: times are quantised to 1 ms on encode and round-trip exactly
(hour/minute are exact small integers in float32, and the seconds field has
float32 resolution better than 4 us below 60; slots are int32 ms, good for
24 days). Waypoint times are recovered from the time of day relative to the
epoch's time of day, so they must lie in [0, 12 h) after the epoch (a
time before the epoch then shows up as out of range instead of wrapping).
Positions: degE7 is 1.1 cm of latitude, so positions round-trip to better
than 1 cm for ``scale >= 1``.

Geo-referencing (:class:`GeoReference`): geodetic point of ENU (e, n) =
``pymap3d.enu2geodetic(scale*e, scale*n, 0, lat0, lon0, h0)``; the inverse uses
``geodetic2enu`` and divides by ``scale``. Both sides must use the same origin
and scale (configuration, not carried in the mission; a mismatch is caught by
the map bounding-box check).

Validation (both on encode and on decode) raises :class:`ClearanceError`
naming the mission item (seq) and the problem: NaN / infinite values,
out-of-range values, wrong command / frame / mission type / sequence, fewer
than 2 waypoints, planned times not strictly increasing, a slot with
``T_out <= T_in``, a slot already over at ``now`` (``epoch + T_out <= now``),
a waypoint or hold outside the map bounding box, two holds with one index, a
hold waiting for the aircraft itself, a clearance amending itself.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Iterable, Sequence

import pymap3d

from safetaxi.constants import COORD_MAX_M

from .dialect import COMP_ONBOARD_COMPUTER, mavlink

_EXTENT = {"ge": -COORD_MAX_M, "le": COORD_MAX_M, "unit": "m"}

FORMAT_VERSION = 2
FORMAT_VERSIONS = (1, 2)  # decoded
CMD_HEADER = mavlink.MAV_CMD_USER_1
CMD_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
CMD_TIME = mavlink.MAV_CMD_NAV_DELAY
CMD_SLOT = mavlink.MAV_CMD_USER_2
CMD_HOLD = mavlink.MAV_CMD_USER_3
CMD_PLAN = mavlink.MAV_CMD_USER_4
HOLD_TIME_S = 0.01  # the resolution of a hold's planned time on the wire
FRAME_POSITION = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
#: QGC and others may send the non-INT frame id in MISSION_ITEM_INT; same meaning here.
FRAME_POSITION_ALIASES = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT)
FRAME_NONE = mavlink.MAV_FRAME_MISSION
MISSION_TYPE = mavlink.MAV_MISSION_TYPE_MISSION
MS_PER_DAY = 86_400_000
#: planned times must lie in [0, 12 h) after the epoch: the time-of-day form is
#: unambiguous over 24 h, and the margin turns a time before the epoch (which
#: would wrap around) into a detectable out-of-range value.
HORIZON_MS = 43_200_000
MAX_ID = 2**24 - 1  # exact in float32
MAX_INT32 = 2**31 - 1
ALTITUDE_TOLERANCE_M = 0.01


class ClearanceError(ValueError):
    """An invalid clearance; ``item`` is the mission item seq (or None)."""

    def __init__(self, item: int | None, problem: str,
                 mission_result: int = mavlink.MAV_MISSION_INVALID) -> None:
        self.item = item
        self.problem = problem
        self.mission_result = mission_result
        where = f"item {item}" if item is not None else "clearance"
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True)
class Waypoint:
    east: float  # m, local ENU
    north: float  # m
    t: float  # s after the clearance epoch (planned time at this waypoint)


@dataclass(frozen=True)
class IntersectionSlot:
    intersection_id: int
    t_in: float  # s after the epoch
    t_out: float  # s after the epoch


@dataclass(frozen=True)
class ClearanceHold:
    """Stop short of (east, north) until released: ``leader`` (a system id) passes its gate."""

    index: int
    east: float  # m, local ENU
    north: float  # m
    t: float  # s after the epoch: planned arrival here
    leader: int  # system id of the aircraft it waits for


@dataclass(frozen=True)
class TaxiClearance:
    aircraft_id: int
    clearance_id: int
    epoch: float  # Unix seconds (ms resolution on the wire)
    waypoints: tuple[Waypoint, ...]
    slots: tuple[IntersectionSlot, ...] = field(default_factory=tuple)
    holds: tuple[ClearanceHold, ...] = field(default_factory=tuple)
    amends: int | None = None  # the clearance id this one amends (a re-plan), or None

    def __post_init__(self) -> None:
        object.__setattr__(self, "waypoints", tuple(self.waypoints))
        object.__setattr__(self, "slots", tuple(self.slots))
        object.__setattr__(self, "holds", tuple(self.holds))

    def absolute(self, t: float) -> float:
        """Unix time of a time given relative to the epoch."""
        return self.epoch + t


@dataclass(frozen=True)
class GeoReference:
    """The geodetic origin of the ENU (mocap) frame; the metadata is the ``[geo]`` table of the
    companion's and the SOC's config files (``safetaxi.files``)."""

    lat0: float = field(metadata={"toml": "lat", "gt": -90, "lt": 90, "unit": "deg", "doc": "latitude of the origin"})
    lon0: float = field(metadata={"toml": "lon", "ge": -180, "le": 180, "unit": "deg",
                                  "doc": "longitude of the origin"})
    h0: float = field(default=0.0, metadata={"toml": "alt", "ge": -500, "le": 10_000, "unit": "m",
                                             "doc": "ellipsoidal height of the origin"})
    scale: float = field(default=1.0, metadata={"gt": 0, "le": 1e6, "doc": "geodetic metres per ENU metre"})
    geoid: float = field(default=0.0, metadata={
        "toml": "geoid_height", "ge": -120, "le": 100, "unit": "m",
        "doc": "geoid height (EGM96 undulation) at the origin: MSL altitude = alt - geoid_height "
               "(MAVLink GLOBAL_POSITION_INT.alt is MSL)"})

    @property
    def msl0(self) -> float:
        """The origin's altitude above mean sea level (m)."""
        return self.h0 - self.geoid

    def __post_init__(self) -> None:
        vals = (self.lat0, self.lon0, self.h0, self.scale, self.geoid)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"geo-reference has a non-finite value: {vals}")
        if not (-90.0 < self.lat0 < 90.0 and -180.0 <= self.lon0 <= 180.0):
            raise ValueError(f"geo-reference origin {self.lat0}, {self.lon0} out of range")
        if self.scale <= 0:
            raise ValueError(f"geo-reference scale {self.scale} must be > 0")

    def to_geodetic(self, east: float, north: float) -> tuple[float, float]:
        return _to_geodetic(self, float(east), float(north))

    def to_enu(self, lat: float, lon: float) -> tuple[float, float]:
        # the point lies on the tangent plane (u = 0); find its height there first
        e, n, _u = pymap3d.geodetic2enu(lat, lon, self.h0, self.lat0, self.lon0, self.h0)
        _la, _lo, h = pymap3d.enu2geodetic(e, n, 0.0, self.lat0, self.lon0, self.h0)
        e, n, _u = pymap3d.geodetic2enu(lat, lon, h, self.lat0, self.lon0, self.h0)
        return float(e) / self.scale, float(n) / self.scale


@lru_cache(maxsize=64)
def _to_geodetic(geo: GeoReference, east: float, north: float) -> tuple[float, float]:
    # cached: a companion converts the same estimate for its GLOBAL_POSITION_INT and its log,
    # and pymap3d's conversion (~0.1 ms) was a twentieth of its CPU in a HIL run
    lat, lon, _h = pymap3d.enu2geodetic(east * geo.scale, north * geo.scale, 0.0, geo.lat0, geo.lon0, geo.h0)
    return float(lat), float(lon)


@dataclass(frozen=True)
class MapBounds:
    """Axis-aligned map bounding box in the ENU frame (metres)."""

    east_min: float = field(metadata={**_EXTENT, "doc": "west edge"})
    east_max: float = field(metadata={**_EXTENT, "doc": "east edge (> east_min)"})
    north_min: float = field(metadata={**_EXTENT, "doc": "south edge"})
    north_max: float = field(metadata={**_EXTENT, "doc": "north edge (> north_min)"})

    def __post_init__(self) -> None:
        if not (self.east_min < self.east_max and self.north_min < self.north_max):
            raise ValueError(f"empty map bounding box {self}")

    def contains(self, east: float, north: float) -> bool:
        return self.east_min <= east <= self.east_max and self.north_min <= north <= self.north_max


# ----------------------------------------------------------- layout helpers
def waypoint_seq(i: int) -> int:
    return 1 + 2 * i


def time_seq(i: int) -> int:
    return 2 + 2 * i


def slot_seq(n_waypoints: int, k: int) -> int:
    return 1 + 2 * n_waypoints + k


def hold_seq(n_waypoints: int, n_slots: int, j: int) -> int:
    return 1 + 2 * n_waypoints + n_slots + j


def _ms(seconds: float) -> int:
    return int(round(seconds * 1000.0))


def _item(seq: int, frame: int, command: int, p1: float, p2: float, p3: float, p4: float,
          x: int, y: int, z: float, target_system: int, target_component: int) -> Any:
    return mavlink.MAVLink_mission_item_int_message(
        target_system, target_component, seq, frame, command, 0, 1,
        p1, p2, p3, p4, x, y, z, MISSION_TYPE,
    )


def _finite(seq: int | None, what: str, value: float) -> float:
    value = float(value)
    if math.isnan(value):
        raise ClearanceError(seq, f"{what} is NaN")
    if math.isinf(value):
        raise ClearanceError(seq, f"{what} is infinite")
    return value


def _integral(seq: int, what: str, value: float, low: int, high: int) -> int:
    v = _finite(seq, what, value)
    if v != int(v):
        raise ClearanceError(seq, f"{what} {v} is not an integer")
    if not low <= v <= high:
        raise ClearanceError(seq, f"{what} {int(v)} out of range {low}..{high}")
    return int(v)


class ClearanceCodec:
    """Encode / decode :class:`TaxiClearance` <-> ``MISSION_ITEM_INT`` items."""

    def __init__(self, georef: GeoReference, bounds: MapBounds | None = None) -> None:
        self.georef = georef
        self.bounds = bounds

    # ------------------------------------------------------------ checks
    def validate(self, c: TaxiClearance, *, now: float | None = None) -> None:
        """Semantic checks, on the values as they will be (or were) on the wire."""
        n = len(c.waypoints)
        _integral(0, "aircraft id", c.aircraft_id, 1, 255)
        _integral(0, "clearance id", c.clearance_id, 0, MAX_ID)
        epoch = _finite(0, "epoch", c.epoch)
        if epoch < 0:
            raise ClearanceError(0, f"epoch {epoch} is before 1970")
        if n < 2:
            raise ClearanceError(0, f"a route needs at least 2 waypoints, got {n}")
        if n > MAX_ID:
            raise ClearanceError(0, f"{n} waypoints is too many")
        prev_ms: int | None = None
        for i, wp in enumerate(c.waypoints):
            s = waypoint_seq(i)
            e = _finite(s, f"waypoint {i} east", wp.east)
            nn = _finite(s, f"waypoint {i} north", wp.north)
            if self.bounds is not None and not self.bounds.contains(e, nn):
                b = self.bounds
                raise ClearanceError(
                    s, f"waypoint {i} at E {e:.2f} m, N {nn:.2f} m is off the map "
                       f"[E {b.east_min}..{b.east_max}, N {b.north_min}..{b.north_max}]")
            ts = time_seq(i)
            t = _finite(ts, f"waypoint {i} planned time", wp.t)
            t_ms = _ms(t)
            if not 0 <= t_ms < HORIZON_MS:
                raise ClearanceError(ts, f"waypoint {i} planned time {t} s out of range: must be in "
                                         f"[0, {HORIZON_MS // 1000}) s after the epoch")
            if prev_ms is not None and t_ms <= prev_ms:
                raise ClearanceError(
                    ts, f"waypoint {i} planned time {t_ms / 1000:.3f} s is not after waypoint "
                        f"{i - 1}'s {prev_ms / 1000:.3f} s (times must strictly increase)")
            prev_ms = t_ms
        seen: set[int] = set()
        for k, slot in enumerate(c.slots):
            s = slot_seq(n, k)
            iid = _integral(s, f"slot {k} intersection id", slot.intersection_id, 0, MAX_ID)
            if iid in seen:
                raise ClearanceError(s, f"slot {k}: intersection {iid} has more than one slot")
            seen.add(iid)
            t_in = _finite(s, f"slot {k} T_in", slot.t_in)
            t_out = _finite(s, f"slot {k} T_out", slot.t_out)
            in_ms, out_ms = _ms(t_in), _ms(t_out)
            if not 0 <= in_ms <= MAX_INT32 or not 0 <= out_ms <= MAX_INT32:
                raise ClearanceError(s, f"slot {k} times [{t_in}, {t_out}] s out of range [0, {MAX_INT32 / 1000:.0f}] s")
            if out_ms <= in_ms:
                raise ClearanceError(s, f"slot {k} (intersection {iid}): T_out {t_out} s is not after T_in {t_in} s")
            if now is not None and epoch + out_ms / 1000.0 <= now:
                raise ClearanceError(
                    s, f"slot {k} (intersection {iid}) ended at {epoch + out_ms / 1000.0:.3f}, "
                       f"in the past (now {now:.3f})")
        indices: set[int] = set()
        for j, h in enumerate(c.holds):
            s = hold_seq(n, len(c.slots), j)
            index = _integral(s, f"hold {j} index", h.index, 0, MAX_ID)
            if index in indices:
                raise ClearanceError(s, f"hold {j}: index {index} is used twice")
            indices.add(index)
            leader = _integral(s, f"hold {j} leader", h.leader, 1, 255)
            if leader == c.aircraft_id:
                raise ClearanceError(s, f"hold {j} waits for the aircraft itself ({leader})")
            e = _finite(s, f"hold {j} east", h.east)
            nn = _finite(s, f"hold {j} north", h.north)
            if self.bounds is not None and not self.bounds.contains(e, nn):
                raise ClearanceError(s, f"hold {j} at E {e:.2f} m, N {nn:.2f} m is off the map")
            t = _finite(s, f"hold {j} planned time", h.t)
            if not 0.0 <= t < HORIZON_MS / 1000.0:
                raise ClearanceError(s, f"hold {j} planned time {t} s out of range [0, {HORIZON_MS // 1000}) s")
        if c.amends is not None:
            amends = _integral(None, "amended clearance id", c.amends, 0, MAX_ID)
            if amends == c.clearance_id:
                raise ClearanceError(None, f"clearance {amends} amends itself")

    # ------------------------------------------------------------ encode
    def encode(self, c: TaxiClearance, *, now: float | None = None,
               target_system: int | None = None,
               target_component: int = COMP_ONBOARD_COMPUTER) -> list[Any]:
        self.validate(c, now=now)
        ts = c.aircraft_id if target_system is None else target_system
        tc = target_component
        n, m = len(c.waypoints), len(c.slots)
        epoch_ms = _ms(c.epoch)
        items = [_item(0, FRAME_NONE, CMD_HEADER, float(FORMAT_VERSION), float(c.aircraft_id),
                       float(c.clearance_id), float(n), epoch_ms // MS_PER_DAY,
                       epoch_ms % MS_PER_DAY, float(m), ts, tc)]
        for i, wp in enumerate(c.waypoints):
            x, y = self._degE7(waypoint_seq(i), f"waypoint {i}", wp.east, wp.north)
            items.append(_item(waypoint_seq(i), FRAME_POSITION, CMD_WAYPOINT, 0.0, 0.0, 0.0,
                               math.nan, x, y, 0.0, ts, tc))
            tod = (epoch_ms + _ms(wp.t)) % MS_PER_DAY
            items.append(_item(time_seq(i), FRAME_NONE, CMD_TIME, -1.0, float(tod // 3_600_000),
                               float((tod // 60_000) % 60), (tod % 60_000) / 1000.0, 0, 0, 0.0, ts, tc))
        for k, slot in enumerate(c.slots):
            items.append(_item(slot_seq(n, k), FRAME_NONE, CMD_SLOT, float(slot.intersection_id),
                               0.0, 0.0, 0.0, _ms(slot.t_in), _ms(slot.t_out), 0.0, ts, tc))
        for j, h in enumerate(c.holds):
            seq = hold_seq(n, m, j)
            x, y = self._degE7(seq, f"hold {j}", h.east, h.north)
            items.append(_item(seq, FRAME_POSITION, CMD_HOLD, float(h.index), float(h.leader),
                               round(h.t / HOLD_TIME_S) * HOLD_TIME_S, 0.0, x, y, 0.0, ts, tc))
        items.append(_item(hold_seq(n, m, len(c.holds)), FRAME_NONE, CMD_PLAN, float(len(c.holds)),
                           -1.0 if c.amends is None else float(c.amends), 0.0, 0.0, 0, 0, 0.0, ts, tc))
        return items

    def _degE7(self, seq: int, what: str, east: float, north: float) -> tuple[int, int]:
        lat, lon = self.georef.to_geodetic(east, north)
        x, y = int(round(lat * 1e7)), int(round(lon * 1e7))
        if not (-900_000_000 <= x <= 900_000_000 and -1_800_000_000 <= y <= 1_800_000_000):
            raise ClearanceError(seq, f"{what} maps to lat {lat}, lon {lon}: out of range")
        return x, y

    # ------------------------------------------------------------ decode
    def decode(self, items: Sequence[Any], *, now: float | None = None,
               expected_aircraft_id: int | None = None) -> TaxiClearance:
        items = list(items)
        if not items:
            raise ClearanceError(None, "empty mission (no header item)")
        for idx, it in enumerate(items):
            if getattr(it, "get_type", lambda: "MISSION_ITEM_INT")() != "MISSION_ITEM_INT":
                raise ClearanceError(idx, f"is a {it.get_type()}, expected MISSION_ITEM_INT")
            if int(it.seq) != idx:
                raise ClearanceError(idx, f"has seq {it.seq}, expected {idx}",
                                     mavlink.MAV_MISSION_INVALID_SEQUENCE)
            if int(getattr(it, "mission_type", MISSION_TYPE)) != MISSION_TYPE:
                raise ClearanceError(idx, f"mission_type {it.mission_type} is not MAV_MISSION_TYPE_MISSION",
                                     mavlink.MAV_MISSION_UNSUPPORTED)
        h = items[0]
        self._expect(h, 0, "header", CMD_HEADER, (FRAME_NONE,))
        for p in ("param1", "param2", "param3", "param4", "z"):
            _finite(0, f"header {p}", getattr(h, p))
        version = _integral(0, "header format version (param1)", h.param1, 0, MAX_ID)
        if version not in FORMAT_VERSIONS:
            raise ClearanceError(0, f"format version {version} is not supported "
                                    f"(expected {' or '.join(map(str, FORMAT_VERSIONS))})")
        aircraft = _integral(0, "aircraft id (param2)", h.param2, 1, 255)
        if expected_aircraft_id is not None and aircraft != expected_aircraft_id:
            raise ClearanceError(0, f"clearance is for aircraft {aircraft}, this is aircraft {expected_aircraft_id}")
        clearance_id = _integral(0, "clearance id (param3)", h.param3, 0, MAX_ID)
        n = _integral(0, "waypoint count (param4)", h.param4, 0, MAX_ID)
        m = _integral(0, "slot count (z)", h.z, 0, MAX_ID)
        if n < 2:
            raise ClearanceError(0, f"a route needs at least 2 waypoints, got {n}")
        if int(h.x) < 0:
            raise ClearanceError(0, f"epoch day (x) {h.x} is negative")
        if not 0 <= int(h.y) < MS_PER_DAY:
            raise ClearanceError(0, f"epoch millisecond of day (y) {h.y} out of range 0..{MS_PER_DAY - 1}")
        epoch_ms = int(h.x) * MS_PER_DAY + int(h.y)
        n_holds, amends = 0, None
        if version >= 2:
            if len(items) < 2 + 2 * n + m:
                raise ClearanceError(None, f"header announces {n} waypoints and {m} slots: at least "
                                           f"{2 + 2 * n + m} items, mission has {len(items)}")
            n_holds, amends = self._plan_item(items[-1], len(items) - 1)
        expected = 1 + 2 * n + m + (n_holds + 1 if version >= 2 else 0)
        if len(items) != expected:
            raise ClearanceError(None, f"header announces {n} waypoints, {m} slots and {n_holds} holds = "
                                       f"{expected} items, mission has {len(items)}")
        waypoints = []
        for i in range(n):
            s = waypoint_seq(i)
            w = items[s]
            self._expect(w, s, f"waypoint {i}", CMD_WAYPOINT, FRAME_POSITION_ALIASES)
            for p in ("param1", "param2", "param3"):
                _finite(s, f"waypoint {i} {p}", getattr(w, p))
            if not math.isnan(float(w.param4)):
                _finite(s, f"waypoint {i} yaw (param4)", w.param4)
            if float(w.param1) != 0.0:
                raise ClearanceError(s, f"waypoint {i} hold time (param1) {w.param1} must be 0 "
                                        "(the planned time is in the NAV_DELAY item)")
            z = _finite(s, f"waypoint {i} altitude (z)", w.z)
            if abs(z) > ALTITUDE_TOLERANCE_M:
                raise ClearanceError(s, f"waypoint {i} altitude {z} m out of range (a taxi route is at 0 m)")
            east, north = self._enu(w, s, f"waypoint {i}")

            s2 = time_seq(i)
            d = items[s2]
            self._expect(d, s2, f"waypoint {i} planned time", CMD_TIME, (FRAME_NONE,))
            for p in ("param1", "param2", "param3", "param4", "z"):
                _finite(s2, f"waypoint {i} planned time {p}", getattr(d, p))
            if float(d.param1) != -1.0:
                raise ClearanceError(s2, f"waypoint {i} NAV_DELAY param1 {d.param1} must be -1 (time of day)")
            hour = _integral(s2, f"waypoint {i} hour (param2)", d.param2, 0, 23)
            minute = _integral(s2, f"waypoint {i} minute (param3)", d.param3, 0, 59)
            sec = float(d.param4)
            if not 0.0 <= sec < 60.0:
                raise ClearanceError(s2, f"waypoint {i} second (param4) {sec} out of range [0, 60)")
            sec_ms = min(int(round(sec * 1000.0)), 59_999)
            tod = hour * 3_600_000 + minute * 60_000 + sec_ms
            t_ms = (tod - epoch_ms) % MS_PER_DAY
            if t_ms >= HORIZON_MS:
                raise ClearanceError(s2, f"waypoint {i} time {hour:02d}:{minute:02d}:{sec_ms / 1000:06.3f} UTC "
                                         f"is before the epoch or more than {HORIZON_MS // 3_600_000} h after it")
            waypoints.append(Waypoint(east, north, t_ms / 1000.0))
        slots = []
        for k in range(m):
            s = slot_seq(n, k)
            it = items[s]
            self._expect(it, s, f"slot {k}", CMD_SLOT, (FRAME_NONE,))
            for p in ("param1", "param2", "param3", "param4", "z"):
                _finite(s, f"slot {k} {p}", getattr(it, p))
            iid = _integral(s, f"slot {k} intersection id (param1)", it.param1, 0, MAX_ID)
            if int(it.x) < 0 or int(it.y) < 0:
                raise ClearanceError(s, f"slot {k} times x={it.x}, y={it.y} ms must be >= 0")
            slots.append(IntersectionSlot(iid, int(it.x) / 1000.0, int(it.y) / 1000.0))
        holds = []
        for j in range(n_holds):
            s = hold_seq(n, m, j)
            it = items[s]
            self._expect(it, s, f"hold {j}", CMD_HOLD, FRAME_POSITION_ALIASES)
            for p in ("param1", "param2", "param3", "param4", "z"):
                _finite(s, f"hold {j} {p}", getattr(it, p))
            if abs(float(it.z)) > ALTITUDE_TOLERANCE_M:
                raise ClearanceError(s, f"hold {j} altitude {it.z} m out of range (a taxi route is at 0 m)")
            east, north = self._enu(it, s, f"hold {j}")
            index = _integral(s, f"hold {j} index (param1)", it.param1, 0, MAX_ID)
            leader = _integral(s, f"hold {j} leader (param2)", it.param2, 1, 255)
            holds.append(ClearanceHold(index, east, north, round(float(it.param3) / HOLD_TIME_S) * HOLD_TIME_S,
                                       leader))
        c = TaxiClearance(aircraft, clearance_id, epoch_ms / 1000.0, tuple(waypoints), tuple(slots),
                          tuple(holds), amends)
        self.validate(c, now=now)
        return c

    def _enu(self, item: Any, seq: int, what: str) -> tuple[float, float]:
        lat, lon = int(item.x) / 1e7, int(item.y) / 1e7
        if not -90.0 <= lat <= 90.0:
            raise ClearanceError(seq, f"{what} latitude {lat:.7f} deg out of range [-90, 90]")
        if not -180.0 <= lon <= 180.0:
            raise ClearanceError(seq, f"{what} longitude {lon:.7f} deg out of range [-180, 180]")
        return self.georef.to_enu(lat, lon)

    def _plan_item(self, item: Any, seq: int) -> tuple[int, int | None]:
        """The plan item (the last one): the number of holds and the amended clearance id."""
        self._expect(item, seq, "plan", CMD_PLAN, (FRAME_NONE,))
        for p in ("param1", "param2", "param3", "param4", "z"):
            _finite(seq, f"plan {p}", getattr(item, p))
        n_holds = _integral(seq, "hold count (param1)", item.param1, 0, MAX_ID)
        amends = _integral(seq, "amended clearance id (param2)", item.param2, -1, MAX_ID)
        return n_holds, None if amends < 0 else amends

    @staticmethod
    def _expect(item: Any, seq: int, role: str, command: int, frames: Iterable[int]) -> None:
        if int(item.command) != command:
            raise ClearanceError(seq, f"{role}: command {item.command} is not {_cmd_name(command)} ({command})",
                                 mavlink.MAV_MISSION_UNSUPPORTED)
        frames = tuple(frames)
        if int(item.frame) not in frames:
            raise ClearanceError(seq, f"{role}: frame {item.frame} is not {frames[0]}",
                                 mavlink.MAV_MISSION_UNSUPPORTED_FRAME)


def _cmd_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else str(command)


__all__ = [
    "FORMAT_VERSION", "FORMAT_VERSIONS", "ClearanceError", "Waypoint", "IntersectionSlot", "ClearanceHold",
    "TaxiClearance", "GeoReference", "MapBounds", "ClearanceCodec", "waypoint_seq", "time_seq", "slot_seq",
    "hold_seq",
]
