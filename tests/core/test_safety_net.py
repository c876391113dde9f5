"""The safety net and the outcome monitor: a command that would leave no way to stop with
h >= 0 is replaced by braking; what no command could have avoided is reported apart."""
import math

import pytest

from safetaxi.core.outcome import COLLISION, STRUCK, AircraftInfo, OutcomeMonitor
from safetaxi.core.safety_net import Body, SafetyNet

def net() -> SafetyNet:
    """A fresh net (it keeps the commands that went out: each test starts clean)."""
    return SafetyNet(length=0.5, d_safe=0.35, dt=0.1, beta_max=1.0, horizon_s=1.2)


def test_a_command_with_room_to_stop_passes():
    v = net().check([0, 0, 0, 0.5], [0.0, 0.5], [Body("box", (3.0, 0.0), (0, 0), 0.25)])
    assert v.safe and v.u[1] == 0.5 and v.min_h > 0


def test_a_command_that_leaves_no_room_is_replaced_by_braking():
    # 0.5 m/s, box 0.9 m ahead: stopping takes 0.125 m + the step; h must stay >= 0 (0.6 m)
    v = net().check([0, 0, 0, 0.5], [0.0, 1.0], [Body("box", (0.85, 0.0), (0, 0), 0.25)])
    assert not v.safe and v.body == "box" and v.u[1] < 0 and v.u[0] == 0.0


def test_a_leader_that_may_stop_is_checked_braking_too():
    # at 1 m/s, 1.1 m behind a leader at 0.3 m/s: enough room if it keeps going (it is 1.46 m
    # ahead when we have stopped 0.6 m on), not if it brakes now (1.145 m: 0.545 < 0.6)
    ahead = Body("lead", (1.1, 0.0), (0.3, 0.0), 0.25)
    assert net().check([0, 0, 0, 1.0], [0.0, 0.0], [ahead]).safe
    braking = Body("lead", (1.1, 0.0), (0.3, 0.0), 0.25, decel=1.0)
    assert not net().check([0, 0, 0, 1.0], [0.0, 0.0], [braking]).safe


def _coast_to_a_stop(net, v0, gap, *, coast=(0.294, 1.6), steps=300, delay_ms=0):
    """An aircraft that cannot brake (idle: it slows by a + b v, the FMU plant's friction and
    drag) running at a stopped one on its taxiway, at v0 from ``gap`` m, under the net whatever
    the command asks (full throttle); each command acts ``delay_ms`` after the state it was
    computed from; the plant integrated finely. Min h over the run."""
    x, v, h_min = 0.0, v0, math.inf
    acting = [0.0] * delay_ms  # ms by ms, the command in force (before the first: none)
    for _ in range(steps):
        verdict = net.check([x, 0.0, 0.0, v], [0.0, 1.0], [Body("parked", (gap, 0.0), (0.0, 0.0), 0.25)])
        acting += [float(verdict.u[1])] * 100
        for _k in range(100):  # 1 ms plant steps over the 0.1 s control period
            beta = acting.pop(0)
            a = beta if beta >= 0 else -(coast[0] + coast[1] * v)  # a negative command is idle
            x += 1e-3 * v
            v = max(v + 1e-3 * a, 0.0)
            h_min = min(h_min, (gap - x) ** 2 - 0.6 ** 2)
    return h_min


@pytest.mark.parametrize("v0", [0.1, 0.17, 0.3, 0.5])
def test_an_aircraft_without_brakes_is_stopped_in_time_when_the_net_knows_it(v0):
    coasting = SafetyNet(length=0.5, d_safe=0.35, dt=0.1, beta_max=1.0, horizon_s=1.2, brake_decel=0.294,
                         brake_drag=1.6)
    gaps = (0.85, 1.0, 1.3, 2.0)  # from each it can still stop (0.6 m + 0.16 m coasting from 0.5 m/s)
    for gap in gaps:
        assert _coast_to_a_stop(coasting, v0, gap) >= 0.0, gap
    # the net that takes beta_max for granted lets it run into the d_safe margin
    assert min(_coast_to_a_stop(net(), v0, gap) for gap in gaps) < 0.0
    with pytest.raises(ValueError):
        SafetyNet(length=0.5, d_safe=0.35, dt=0.1, beta_max=1.0, brake_decel=0.0)


def test_a_command_that_acts_late_is_checked_with_the_last_one_acting_meanwhile():
    late = dict(length=0.5, d_safe=0.35, dt=0.1, beta_max=1.0, horizon_s=1.2, brake_decel=0.294, brake_drag=1.6)
    gaps = (1.0, 1.3, 2.0)
    for v0 in (0.2, 0.5):
        assert min(_coast_to_a_stop(SafetyNet(**late, latency_s=0.15), v0, g, delay_ms=150) for g in gaps) >= 0.0
    # the same aircraft checked as if its commands acted at once runs into the margin
    assert min(_coast_to_a_stop(SafetyNet(**late), 0.5, g, delay_ms=150) for g in gaps) < 0.0
    with pytest.raises(ValueError):
        SafetyNet(**late, latency_s=-0.1)


def test_nan_state_or_command_brakes():
    assert not net().check([0, 0, math.nan, 0.3], [0, 0], []).safe
    assert not net().check([0, 0, 0, 0.3], [math.nan, 0], []).safe


def test_a_body_crossing_our_path_is_predicted_and_none_at_all_is_safe():
    # a body 1.2 m to the side coming at 1.5 m/s toward our path
    assert not net().check([0, 0, 0, 0.6], [0.0, 0.5], [Body("cart", (0.4, -1.2), (0.0, 1.5), 0.2)]).safe
    v = net().check([0, 0, 0, 1.0], [0.5, 1.0], [])
    assert v.safe and v.min_h == math.inf


def test_the_backup_brakes_to_rest_and_never_reverses():
    assert net().brake([0, 0, 0, 0.05]).tolist() == pytest.approx([0.0, -0.5])
    assert net().brake([0, 0, 0, -0.2]).tolist() == pytest.approx([0.0, 0.0])
    path = net().trajectory([0, 0, 0, 0.3], [0.0, -1.0])
    assert all(b[0] >= a[0] - 1e-12 for a, b in zip(path, path[1:]))  # x never decreases
    with pytest.raises(ValueError):
        SafetyNet(length=0, d_safe=0.35, dt=0.1, beta_max=1.0)


def test_braked_in_a_turn_it_stops_on_its_turn_not_on_the_tangent():
    # turning left at 1 m/s, steering 0.4 rad: the backup holds the steering of the command
    # that went out, so its brake follows the arc. With the rudder centred it slid straight on,
    # which at full scale left an aircraft braked mid-turn metres outside its corner, facing the
    # one holding for it, both at rest for good
    n = net()
    assert n.check([0, 0, 0, 1.0], [0.4, 0.0], []).safe
    x = [0.1, 0.0, 0.08, 1.0]
    brake = n.brake(x)
    assert brake[0] == pytest.approx(0.4) and brake[1] < 0
    arc = n.trajectory(x, brake)
    straight = n.trajectory(x, [0.0, brake[1]])
    assert arc[-1][1] > straight[-1][1] + 0.05  # it turned on while it stopped
    # a body on the tangent: the arc stops outside its d_safe margin (0.6 m), the tangent would not
    def closest(path):
        return min(math.dist(p, (1.22, 0.0)) for p in path)
    assert closest(arc) >= 0.6 > closest(straight)


def test_it_gives_way_before_a_slow_cart_sweeps_across_its_path():
    # a cart 0.7 m to the left of our path, crossing it at 0.1 m/s 1.5 m ahead: nothing comes
    # near within the short look-ahead, but stopping near its line leaves us in its way
    cart = Body("cart", (1.5, 0.7), (0.0, -0.1), 0.2)
    assert net().check([0, 0, 0, 0.5], [0.0, 0.0], [cart]).safe  # far: room to stop short of its sweep
    # the last step from which braking still ends outside the sweep (this one would not)
    near = net().check([0.75, 0, 0, 0.5], [0.0, 0.0], [cart])
    assert not near.safe and near.giving_way and near.body == "cart" and near.u[1] < 0
    # committed: braking now would end in the sweep too, so the command goes on (ahead of it)
    assert net().check([1.2, 0, 0, 0.5], [0.0, 0.0], [cart]).safe
    # an aircraft there (it brakes for us as well) is not given way to like that
    assert net().check([0.75, 0, 0, 0.5], [0.0, 0.0], [Body("a2", (1.5, 0.7), (0.0, -0.1), 0.2, decel=1.0)]).safe


def monitor(**kw):
    return OutcomeMonitor({"a": AircraftInfo(0.25, (9.0, 0.0)), "b": AircraftInfo(0.25, (-9.0, 0.0))},
                          {"cart": 0.2}, 0.35, 0.15, kw.get("deadlock_time", 5.0), 60.0)


def test_a_centimetre_of_overlap_is_a_collision_with_its_details():
    m = monitor()
    out = m.step(1.0, {"a": [0, 0, 0, 0.3], "b": [0.49, 0, math.pi, 0.2]}, {})
    assert out == COLLISION
    inc = m.collided
    assert inc.bodies == ("a", "b") and inc.t == 1.0 and inc.min_clearance == pytest.approx(-0.01)
    assert inc.speeds == (0.3, 0.2)


def test_struck_while_stopped_is_reported_apart_and_does_not_end_the_run():
    m = monitor()
    # the aircraft is at rest; the cart moves into it
    out = m.step(1.0, {"a": [0, 0, 0, 0.0], "b": [-5, 0, 0, 0.0]}, {"cart": ((0.5, 0.0), (-0.3, 0.0))})
    assert out is None
    assert [i.kind for i in m.incidents] == [STRUCK] and m.violations == []
    assert m.min_h[-1] > 0  # left out of min h
    # a moving aircraft that gets too close is not "struck"
    m2 = monitor()
    m2.step(1.0, {"a": [0, 0, 0, 0.4], "b": [-5, 0, 0, 0.0]}, {"cart": ((0.5, 0.0), (0.0, 0.0))})
    assert m2.violations and m2.min_h[-1] < 0


def test_deadlock_names_who_is_stuck_but_not_while_a_cart_moves_near():
    m = monitor(deadlock_time=2.0)
    still = {"a": [0, 0, 0, 0.0], "b": [-5, 0, 0, 0.0]}
    cart = {"cart": ((0.0, 1.5), (0.1, 0.0))}
    for k in range(40):
        assert m.step(k * 0.1, still, cart, {"a": "waiting for cart1"}) is None
    for k in range(40, 80):
        out = m.step(k * 0.1, still, {}, {"a": "holding for b"})
        if out:
            break
    assert out == "deadlock"
    assert {s.aircraft for s in m.stuck} == {"a", "b"}
    reasons = {s.aircraft: s.reason for s in m.stuck}
    assert reasons["a"] == "holding for b" and "from its goal" in reasons["b"]


def test_completed_only_when_everyone_arrived_and_passing_order_has_everyone():
    m = OutcomeMonitor({"a": AircraftInfo(0.25, (1.0, 0.0)), "b": AircraftInfo(0.25, (0.0, 1.0))},
                       {}, 0.35, 0.15, 5.0, 60.0, [("X", (0.0, 0.0), 0.5)])
    m.step(0.0, {"a": [0.1, 0.0, 0, 0.5], "b": [0.0, -3, 0, 0.5]}, {})
    m.step(1.0, {"a": [1.0, 0.0, 0, 0.0], "b": [0.0, 0.2, 0, 0.5]}, {})
    assert m.passing_order() == {"X": ["a", "b"]}
    assert m.step(2.0, {"a": [1.0, 0.0, 0, 0.0], "b": [0.0, 1.0, 0, 0.0]}, {}) == "completed"
    assert m.comp_time == 2.0
