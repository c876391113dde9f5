"""companion.calibration: (phi, beta) -> (throttle, rudder)."""
from __future__ import annotations

import math

import pytest

from companion.calibration import SAFE_COMMAND, Calibration
from safetaxi.wire import ppm


def test_defaults_match_plant():
    c = Calibration()
    # plant steady state: k_thrust*thr = mu*m*g + c_drag*v ; m*a = k_thrust*dthr
    m, k, mu, cd, g = 0.025, 0.14, 0.03, 0.04, 9.81
    assert c.offset == pytest.approx(mu * m * g / k, rel=1e-3)
    assert c.gain_v == pytest.approx(cd / k, rel=1e-3)
    assert c.gain_a == pytest.approx(m / k, rel=3e-3)
    assert c.rudder_travel_rad == pytest.approx(math.pi / 6)


def test_throttle_formula_and_clamps():
    c = Calibration()
    thr, rud = c.to_actuators(0.0, 0.5, 0.4)
    v_cmd = 0.4 + 0.5 * 0.1
    assert thr == pytest.approx(0.0526 + 0.2857 * v_cmd + 0.179 * 0.5)
    assert rud == 0.0
    # trim at 0.446 m/s is ~0.18 (README of the FMU)
    assert c.throttle(0.0, 0.446) == pytest.approx(0.18, abs=0.005)
    assert c.throttle(1.0, 10.0) == 1.0
    assert c.throttle(-1.0, 0.05) == 0.0  # stop commanded -> idle
    assert c.throttle(-1.0, 0.0) == 0.0
    assert Calibration(throttle_max=0.4).throttle(1.0, 3.0) == 0.4


def test_rudder_sign_and_travel():
    c = Calibration()
    assert c.rudder(math.pi / 12) == pytest.approx(0.5)
    assert c.rudder(1.0) == 1.0 and c.rudder(-1.0) == -1.0
    # positive phi (left) -> rudder > 0 -> PPM pulse > 1500 us
    assert ppm.axis_to_us(c.rudder(0.2)) > 1500
    assert Calibration(rudder_sign=-1).rudder(0.2) < 0
    assert c.phi_from_rudder(c.rudder(0.3)) == pytest.approx(0.3)


def test_safe_and_errors():
    assert tuple(SAFE_COMMAND) == (0.0, 0.0)
    c = Calibration()
    with pytest.raises(ValueError):
        c.to_actuators(float("nan"), 0.0, 0.0)
    with pytest.raises(ValueError):
        c.to_actuators(0.0, 0.0, float("inf"))
    with pytest.raises(ValueError):
        Calibration(rudder_sign=2)
    with pytest.raises(ValueError):
        Calibration(rudder_travel_rad=0.0)


def test_idle_deceleration_is_the_plants_coast_down():
    """What the safety net takes for braking: the FMU plant coasting at idle slows by a + b v."""
    pytest.importorskip("fmpy")
    from sim_models.plant import TaxiPlant

    a, b = Calibration().idle_deceleration()
    with TaxiPlant(start_state=(0.0, 0.0, 0.0, 0.4)) as p:
        p.set_inputs(1000, 1500)  # idle throttle, rudder centred
        t, dt, seen = 0.0, 0.001, []
        for _ in range(300):
            v0 = p.state()[3]
            p.step(t, dt)
            t += dt
            v1 = p.state()[3]
            if v1 > 0.02:
                seen.append(((v0 - v1) / dt, 0.5 * (v0 + v1)))
    assert len(seen) > 100
    for decel, v in seen[50:]:  # past the motor's lag
        assert decel == pytest.approx(a + b * v, rel=0.03), v
    assert Calibration(gain_a=0.0).idle_deceleration() is None
