"""Taxi clearance codec: round trip through real MAVLink packing, and validation."""
from __future__ import annotations

import math

import pytest

from safetaxi.wire.mavlink.clearance import (
    ClearanceCodec, ClearanceError, ClearanceHold, GeoReference, IntersectionSlot, MapBounds, TaxiClearance,
    Waypoint, hold_seq, slot_seq, time_seq, waypoint_seq,
)
from safetaxi.wire.mavlink.dialect import mavlink

from .helpers import Wire

GEO = GeoReference(lat0=40.4237, lon0=-86.9212, h0=180.0)  # a lab-sized origin
BOUNDS = MapBounds(-60.0, 60.0, -40.0, 40.0)
EPOCH = 1_765_700_000.123  # Unix s (ms resolution)
NOW = EPOCH - 5.0


def clearance(**kw):
    base = dict(
        aircraft_id=2,
        clearance_id=4711,
        epoch=EPOCH,
        waypoints=(
            Waypoint(-50.0, 0.0, 0.0),
            Waypoint(-12.345, 0.004, 40.123),
            Waypoint(0.0, 0.0, 55.001),
            Waypoint(7.891, 20.456, 3599.999),
            Waypoint(33.333, 39.999, 7200.5),
        ),
        slots=(IntersectionSlot(3, 30.5, 60.25), IntersectionSlot(8, 3500.0, 3650.0)),
        holds=(ClearanceHold(0, -2.5, 0.0, 50.37, 3), ClearanceHold(4, 6.0, 18.0, 3590.0, 1)),
        amends=4700,
    )
    base.update(kw)
    return TaxiClearance(**base)


def through_wire(items):
    wire = Wire()
    return [wire.carry((250, 190), it) for it in items]


@pytest.fixture
def codec():
    return ClearanceCodec(GEO, BOUNDS)


def test_layout_is_standard_mission_items(codec):
    c = clearance()
    items = through_wire(codec.encode(c, now=NOW))
    n, m, h = len(c.waypoints), len(c.slots), len(c.holds)
    assert len(items) == 1 + 2 * n + m + h + 1
    assert all(it.get_type() == "MISSION_ITEM_INT" for it in items)
    assert all(it.mission_type == mavlink.MAV_MISSION_TYPE_MISSION for it in items)
    assert [it.seq for it in items] == list(range(len(items)))
    assert all((it.target_system, it.target_component) == (2, 191) for it in items)
    assert (items[0].command, items[0].frame) == (mavlink.MAV_CMD_USER_1, mavlink.MAV_FRAME_MISSION)
    for i in range(n):
        wp, d = items[waypoint_seq(i)], items[time_seq(i)]
        assert wp.command == mavlink.MAV_CMD_NAV_WAYPOINT
        assert wp.frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        assert wp.z == 0.0 and wp.param1 == 0.0 and math.isnan(wp.param4)
        assert d.command == mavlink.MAV_CMD_NAV_DELAY and d.param1 == -1.0
    assert items[slot_seq(n, 0)].command == mavlink.MAV_CMD_USER_2
    hold = items[hold_seq(n, m, 1)]
    assert (hold.command, hold.frame) == (mavlink.MAV_CMD_USER_3, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    assert (hold.param1, hold.param2, hold.z) == (4.0, 1.0, 0.0)
    plan = items[-1]
    assert (plan.command, plan.frame, plan.param1, plan.param2) == (mavlink.MAV_CMD_USER_4, mavlink.MAV_FRAME_MISSION,
                                                                    2.0, 4700.0)
    # the first planned time is the epoch itself: 1765700000.123 = 2025-12-14 08:13:20.123 UTC
    d0 = items[time_seq(0)]
    assert (d0.param2, d0.param3, round(d0.param4 * 1000)) == (8.0, 13.0, 20123)
    # the origin waypoint sits on the geodetic origin
    wp2 = items[waypoint_seq(2)]
    assert (wp2.x, wp2.y) == (404237000, -869212000)


def test_round_trip_exact_to_1ms_and_1cm(codec):
    c = clearance()
    d = codec.decode(through_wire(codec.encode(c, now=NOW)), now=NOW, expected_aircraft_id=2)
    assert (d.aircraft_id, d.clearance_id) == (2, 4711)
    assert round(d.epoch * 1000) == round(EPOCH * 1000)
    for a, b in zip(c.waypoints, d.waypoints):
        assert round(b.t * 1000) == round(a.t * 1000)  # exact to the millisecond
        assert abs(b.t - a.t) <= 0.0005
        assert math.hypot(b.east - a.east, b.north - a.north) < 0.01  # 1 cm
    assert d.slots == c.slots
    assert d.amends == 4700 and [(h.index, h.leader) for h in d.holds] == [(0, 3), (4, 1)]
    for a, b in zip(c.holds, d.holds):
        assert abs(b.t - a.t) < 0.006 and round(b.t / 0.01) == round(a.t / 0.01)  # kept to 10 ms
        assert math.hypot(b.east - a.east, b.north - a.north) < 0.01
    # decode(encode(x)) is a fixed point: nothing drifts on a second pass
    d2 = codec.decode(through_wire(codec.encode(d, now=NOW)), now=NOW)
    assert [round(w.t * 1000) for w in d2.waypoints] == [round(w.t * 1000) for w in d.waypoints]
    assert d2.slots == d.slots and d2.epoch == d.epoch and d2.holds == d.holds


def test_a_version_1_clearance_still_decodes_without_holds(codec):
    c = clearance(holds=(), amends=None)
    items = decoded_items(codec, c)[:-1]  # version 1 had no plan item
    items[0].param1 = 1.0
    d = codec.decode(items, now=NOW)
    assert d.holds == () and d.amends is None and len(d.waypoints) == 5 and d.slots == c.slots


def test_hold_checks(codec):
    n, m = 5, 2
    with pytest.raises(ClearanceError, match="hold 1: index 0 is used twice"):
        codec.encode(clearance(holds=(ClearanceHold(0, 0, 0, 1, 3), ClearanceHold(0, 1, 0, 2, 3))))
    with pytest.raises(ClearanceError, match="hold 0 waits for the aircraft itself"):
        codec.encode(clearance(holds=(ClearanceHold(0, 0, 0, 1, 2),)))
    with pytest.raises(ClearanceError, match="clearance 4711 amends itself"):
        codec.encode(clearance(amends=4711))
    items = decoded_items(codec)
    items[hold_seq(n, m, 0)].x = 404_300_000  # about 700 m north
    expect_error(codec, items, hold_seq(n, m, 0), "hold 0 at E")
    items = decoded_items(codec)
    items[hold_seq(n, m, 1)].param2 = 0.0
    expect_error(codec, items, hold_seq(n, m, 1), "hold 1 leader (param2) 0 out of range 1..255")
    items = decoded_items(codec)
    items[-1].param1 = 3.0  # announces a hold more than there are
    expect_error(codec, items, None, "and 3 holds = 17 items, mission has 16")
    items = decoded_items(codec)
    items[hold_seq(n, m, 0)].param3 = float("nan")
    expect_error(codec, items, hold_seq(n, m, 0), "hold 0 param3 is NaN")


def test_round_trip_with_scale_and_across_midnight():
    geo = GeoReference(40.0, -86.0, 200.0, scale=25.0)  # 1 lab metre = 25 map metres
    codec = ClearanceCodec(geo)
    epoch = 1_765_756_799.5  # 23:59:59.5 UTC
    c = clearance(epoch=epoch, waypoints=(Waypoint(0, 0, 0.0), Waypoint(3.0, 4.0, 0.75),
                                          Waypoint(6.0, -1.0, 3600.0)), slots=())
    d = codec.decode(through_wire(codec.encode(c)))
    assert [w.t for w in d.waypoints] == [0.0, 0.75, 3600.0]
    for a, b in zip(c.waypoints, d.waypoints):
        assert math.hypot(b.east - a.east, b.north - a.north) < 0.001


def test_any_millisecond_round_trips(codec):
    # all sub-second values at the top of a minute, where float32 seconds are coarsest
    for ms in range(0, 1000, 7):
        t = 59.0 + ms / 1000.0
        c = clearance(epoch=1_765_700_000.0, waypoints=(Waypoint(0, 0, 0.0), Waypoint(1, 1, t)), slots=())
        d = codec.decode(through_wire(codec.encode(c)))
        assert round(d.waypoints[1].t * 1000) == 59000 + ms


# ----------------------------------------------------------- validation
def decoded_items(codec, c=None):
    return through_wire(codec.encode(c or clearance(), now=NOW))


def expect_error(codec, items, seq, text, **kw):
    with pytest.raises(ClearanceError) as err:
        codec.decode(items, **kw)
    assert err.value.item == seq
    assert (f"item {seq}" if seq is not None else "clearance") in str(err.value)
    assert text in str(err.value)
    return err.value


def test_nan_rejected(codec):
    items = decoded_items(codec)
    items[time_seq(1)].param4 = float("nan")
    expect_error(codec, items, time_seq(1), "waypoint 1 planned time param4 is NaN")
    items = decoded_items(codec)
    items[0].param3 = float("inf")
    expect_error(codec, items, 0, "header param3 is infinite")
    with pytest.raises(ClearanceError, match="waypoint 1 east is NaN"):
        codec.encode(clearance(waypoints=(Waypoint(0, 0, 0), Waypoint(float("nan"), 0, 1))))


def test_out_of_range_values_rejected(codec):
    items = decoded_items(codec)
    items[waypoint_seq(2)].x = 950_000_000
    expect_error(codec, items, waypoint_seq(2), "latitude 95.0000000 deg out of range")
    items = decoded_items(codec)
    items[waypoint_seq(0)].z = 12.0
    expect_error(codec, items, waypoint_seq(0), "altitude 12.0 m out of range")
    items = decoded_items(codec)
    items[time_seq(3)].param3 = 61.0
    expect_error(codec, items, time_seq(3), "minute (param3) 61 out of range 0..59")
    items = decoded_items(codec)
    items[0].param2 = 0.0
    expect_error(codec, items, 0, "aircraft id (param2) 0 out of range 1..255")
    items = decoded_items(codec)
    items[time_seq(0)].param2 = 7.0  # an hour before the epoch
    expect_error(codec, items, time_seq(0), "before the epoch")
    with pytest.raises(ClearanceError, match="item 0: aircraft id 300 out of range"):
        codec.encode(clearance(aircraft_id=300))


def test_fewer_than_two_waypoints(codec):
    with pytest.raises(ClearanceError, match="item 0: a route needs at least 2 waypoints, got 1"):
        codec.encode(clearance(waypoints=(Waypoint(0, 0, 0),), slots=()))
    items = decoded_items(codec)
    items[0].param4 = 1.0
    expect_error(codec, items, 0, "at least 2 waypoints, got 1")


def test_non_increasing_times(codec):
    wps = (Waypoint(0, 0, 0), Waypoint(1, 0, 10.0), Waypoint(2, 0, 10.0))
    with pytest.raises(ClearanceError, match=r"item 6: waypoint 2 planned time 10.000 s is not after"):
        codec.encode(clearance(waypoints=wps, slots=()))
    items = decoded_items(codec)
    items[time_seq(2)].param4 = items[time_seq(1)].param4  # same time as waypoint 1
    items[time_seq(2)].param3 = items[time_seq(1)].param3
    expect_error(codec, items, time_seq(2), "times must strictly increase")


def test_slot_checks(codec):
    items = decoded_items(codec)
    n = len(clearance().waypoints)
    expect_error(codec, items, slot_seq(n, 0), "slot 0 (intersection 3) ended at", now=EPOCH + 61.0)
    codec.decode(items, now=EPOCH + 59.0)  # slot 0 still open: fine
    items[slot_seq(n, 1)].y = items[slot_seq(n, 1)].x
    expect_error(codec, items, slot_seq(n, 1), "T_out 3500.0 s is not after T_in 3500.0 s")
    with pytest.raises(ClearanceError, match="intersection 3 has more than one slot"):
        codec.encode(clearance(slots=(IntersectionSlot(3, 1, 2), IntersectionSlot(3, 5, 6))))


def test_route_off_the_map(codec):
    c = clearance()
    items = through_wire(ClearanceCodec(GEO).encode(
        clearance(waypoints=c.waypoints[:3] + (Waypoint(80.0, 0.0, 100.0),), slots=())))
    expect_error(codec, items, waypoint_seq(3), "waypoint 3 at E 80.00 m, N 0.00 m is off the map")
    # a receiver configured with another origin sees the route off its map too
    other = ClearanceCodec(GeoReference(40.4247, -86.9212, 180.0), BOUNDS)
    with pytest.raises(ClearanceError, match="off the map"):
        other.decode(decoded_items(codec))


def test_structure_errors(codec):
    items = decoded_items(codec)
    items[-1].seq -= 1  # the last hold left out
    expect_error(codec, items[:-2] + items[-1:], None, "= 16 items, mission has 15")
    items = decoded_items(codec)
    expect_error(codec, items[:-1], 14, "plan: command 31012 is not MAV_CMD_USER_4")
    items = decoded_items(codec)
    items[time_seq(1)].command = mavlink.MAV_CMD_CONDITION_DELAY
    err = expect_error(codec, items, time_seq(1), "is not MAV_CMD_NAV_DELAY (93)")
    assert err.mission_result == mavlink.MAV_MISSION_UNSUPPORTED
    items = decoded_items(codec)
    items[waypoint_seq(1)].frame = mavlink.MAV_FRAME_LOCAL_NED
    err = expect_error(codec, items, waypoint_seq(1), "frame 1 is not 6")
    assert err.mission_result == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    items = decoded_items(codec)
    items[waypoint_seq(1)].param1 = 5.0
    expect_error(codec, items, waypoint_seq(1), "hold time (param1) 5.0 must be 0")
    items = decoded_items(codec)
    items[4].seq = 9
    expect_error(codec, items, 4, "has seq 9, expected 4")
    items = decoded_items(codec)
    items[0].param1 = 3.0
    expect_error(codec, items, 0, "format version 3 is not supported")
    expect_error(codec, decoded_items(codec), 0, "clearance is for aircraft 2, this is aircraft 3",
                 expected_aircraft_id=3)
    expect_error(codec, [], None, "empty mission")
