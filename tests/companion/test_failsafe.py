"""Runtime assurance (independent of the MPC) and the failsafe monitor's timeouts on a ManualClock."""
from __future__ import annotations

import math

import numpy as np
import pytest

from safetaxi.clock import ManualClock
from companion.failsafe import (ACTUATOR, DEADLINE, FC_LOST, MOCAP_STALE, SOC_LOST, SOLVER, Body,
                                FailsafeMonitor, RuntimeAssurance)


def ra(**kw) -> RuntimeAssurance:
    return RuntimeAssurance(length=0.5, radius=0.2, dt=0.1, beta_max=1.0, horizon_s=1.0, margin=0.05, **kw)


def body(x, y, vx=0.0, vy=0.0, r=0.2, name="b"):
    return Body(name, np.array([x, y]), np.array([vx, vy]), r)


def test_clear_road_passes_the_command():
    v = ra().check([0, 0, 0, 0.5], [0.1, 0.5], [body(5, 5)])
    assert v.safe and np.allclose(v.u, [0.1, 0.5]) and v.min_clearance > 4


def test_obstacle_ahead_within_stopping_distance_brakes():
    # 0.5 m/s, body centre 0.65 m ahead: radii + margin 0.45 m; after one more step of
    # accelerating the stop takes ~0.19 m -> violation predicted
    r = ra()
    v = r.check([0, 0, 0, 0.5], [0.0, 1.0], [body(0.65, 0)])
    assert not v.safe and v.body == "b" and v.t_hit is not None
    assert np.allclose(v.u, [0.0, -1.0]) and r.interventions == 1
    # the same body farther away: braking later is still enough
    assert r.check([0, 0, 0, 0.5], [0.0, 1.0], [body(2.0, 0)]).safe


def test_moving_body_crossing_predicted():
    # a body 1.2 m to the side coming at 1 m/s toward our path
    v = ra().check([0, 0, 0, 0.6], [0.0, 0.5], [body(0.4, -1.2, 0.0, 1.5)])
    assert not v.safe


def test_brake_never_reverses_and_nan_state_brakes():
    r = ra()
    assert np.allclose(r.brake(np.array([0, 0, 0, 0.05])), [0, -0.5])
    assert np.allclose(r.brake(np.array([0, 0, 0, -0.2])), [0, 0])
    xs = r.trajectory(np.array([0, 0, 0, 0.3]), np.array([0.0, -1.0]))
    assert np.all(xs[:, 3] >= 0)
    v = r.check([math.nan, 0, 0, 0.3], [0, 0], [])
    assert not v.safe


def test_no_bodies_is_safe():
    v = ra().check([0, 0, 0, 1.0], [0.5, 1.0], [])
    assert v.safe and v.min_clearance == math.inf


def test_monitor_timeouts_on_the_configured_clock():
    clk = ManualClock(100.0)
    m = FailsafeMonitor(start=clk.now())
    assert m.causes(clk.now(), 0.0) == frozenset()  # never heard, within the timeouts
    clk.advance(1.0)
    m.fc_heartbeat(clk.now())
    m.soc_heartbeat(clk.now())
    assert m.causes(clk.now(), 0.3) == frozenset()  # 0.3 s is not stale (> 0.3 s is)
    assert MOCAP_STALE in m.causes(clk.now(), 0.31)
    assert MOCAP_STALE in m.causes(clk.now(), math.inf)
    clk.advance(1.5)
    assert FC_LOST not in m.causes(clk.now(), 0.0)
    clk.advance(0.01)
    assert m.causes(clk.now(), 0.0) == {FC_LOST}
    clk.advance(1.5)
    assert m.causes(clk.now(), 0.0) == {FC_LOST, SOC_LOST}
    m.fc_heartbeat(clk.now())
    m.soc_heartbeat(clk.now())
    assert m.causes(clk.now(), 0.0) == frozenset()
    assert m.fc.losses == 1 and m.soc.losses == 1


def test_never_heard_links_count_as_lost_after_timeout():
    m = FailsafeMonitor(start=0.0, fc_timeout_s=1.5, soc_timeout_s=3.0)
    assert m.causes(1.6, 0.0) == {FC_LOST}
    assert m.causes(3.1, 0.0) == {FC_LOST, SOC_LOST}
    assert FailsafeMonitor(start=0.0, fc_enabled=False).causes(10.0, 0.0) == {SOC_LOST}


def test_solver_failures_deadline_and_actuator_events():
    m = FailsafeMonitor(start=0.0, solver_fail_limit=3, step_deadline_s=0.1)
    assert m.control_step("brake", 0.01) == set()
    assert m.control_step("shifted", 0.01) == set()  # a safe fallback resets the count
    m.control_step("brake", 0.01)
    m.control_step("brake", 0.01)
    assert m.control_step("brake", 0.01) == {SOLVER}
    assert SOLVER in m.causes(0.0, 0.0)
    assert m.control_step("mpc", 0.2) == {DEADLINE}
    assert m.causes(0.0, 0.0) == {DEADLINE}
    m.control_step("mpc", 0.01)
    assert m.causes(0.0, 0.0) == frozenset()
    m.actuator_failed()
    assert ACTUATOR in m.causes(0.0, 0.0)
    m.idle()
    assert m.causes(0.0, 0.0) == frozenset()
    assert m.solver_failures == 1 and m.deadline_misses == 1


def test_bad_parameters():
    with pytest.raises(ValueError):
        RuntimeAssurance(length=0, radius=0.2, dt=0.1, beta_max=1.0)
