"""The failsafe monitor's timeouts and events on a ManualClock (the safety net under the MPC is
the core's: tests/core/test_safety_net.py)."""
from __future__ import annotations

import math


from safetaxi.clock import ManualClock
from companion.failsafe import ACTUATOR, DEADLINE, FC_LOST, MOCAP_STALE, SOC_LOST, SOLVER, FailsafeMonitor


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


def test_a_brake_at_rest_on_an_infeasible_solve_is_a_wait_not_a_solver_failure():
    m = FailsafeMonitor(start=0.0, solver_fail_limit=3, step_deadline_s=0.1)
    for _ in range(10):  # waiting at rest: no motion is safe, and rest is the safe answer
        assert m.control_step("brake", 0.01, waits=True) == set()
    assert m.waits == 10 and m.solver_failures == 0 and SOLVER not in m.causes(0.0, 0.0)
    # ... neither does it reset the count of brakes of a moving aircraft
    m.control_step("brake", 0.01)
    m.control_step("brake", 0.01, waits=True)
    m.control_step("brake", 0.01)
    assert m.control_step("brake", 0.01) == {SOLVER}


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
