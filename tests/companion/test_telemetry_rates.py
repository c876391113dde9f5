"""The companion's streams at their configured rates, on the lockstep clock (20 ms ticks): the next
deadline is the previous one plus the period, so ODOMETRY at 30 Hz is 30 a second, not the 25 a
second that "next = now + period" makes of a 20 ms loop; and the fields as MAVLink defines them."""
from __future__ import annotations

import math

import pytest

from hil.rigs.companion_rig import GEO, Rig
from safetaxi.wire.mavlink.dialect import COMP_ONBOARD_COMPUTER, mavlink

SECONDS = 3.0


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path, overrides={"telemetry": {"rate_hz": 10.0, "odometry_hz": 30.0},
                                 "geo": {"geoid_height": -33.5}})
    try:
        yield r
    finally:
        r.close()


def test_stream_rates_have_no_drift_and_fields_follow_the_spec(rig: Rig):
    rig.pose = lambda t: (1.0, 2.0, 0.5)
    rig.start()
    rig.tick(50)  # settle: mocap, first telemetry
    fc0, soc0 = len(rig.fc.got), len(rig.soc.got)
    ticks = int(SECONDS / 0.02)
    rig.tick(ticks)
    odo = [m for m in rig.fc.got[fc0:] if m.get_type() == "ODOMETRY"]
    mine = [m for m in rig.soc.got[soc0:] if m.get_srcComponent() == COMP_ONBOARD_COMPUTER]
    gpi = [m for m in mine if m.get_type() == "GLOBAL_POSITION_INT"]
    att = [m for m in mine if m.get_type() == "ATTITUDE"]
    hb = [m for m in mine if m.get_type() == "HEARTBEAT"]
    assert abs(len(odo) - 30 * SECONDS) <= 1, len(odo)
    assert abs(len(gpi) - 10 * SECONDS) <= 1 and abs(len(att) - 10 * SECONDS) <= 1, (len(gpi), len(att))
    assert abs(len(hb) - SECONDS) <= 1, len(hb)
    o = odo[-1]
    assert o.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_MOCAP
    assert (o.frame_id, o.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD)
    assert all(math.isfinite(v) for v in (o.x, o.y, o.z, o.vx, o.vy, o.vz, o.rollspeed, o.pitchspeed, o.yawspeed))
    assert math.isnan(o.pose_covariance[0]) and math.isnan(o.velocity_covariance[0])  # "unknown"
    assert (o.x, o.y) == pytest.approx((2.0, 1.0), abs=0.01)  # north, east
    g = gpi[-1]
    assert g.alt == round((GEO.h0 + 33.5) * 1000)  # MSL = ellipsoidal height - geoid height
    assert all(math.isfinite(v) for m in att for v in (m.roll, m.pitch, m.yaw, m.yawspeed))
