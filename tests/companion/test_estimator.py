"""companion.estimator: filter accuracy, NaN/gap handling, heading wrap, obstacles."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.estimator import BodyTrack, FilterParams, StateEstimator, heading_from_rotation, wrap_angle


def yaw(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def straight_run(est, name, rng, *, v=0.5, psi=0.3, n=1000, dt=0.01, t0=0.0, p0=(0.0, 0.0),
                 noise_mm=2.0, noise_rad=0.01, skip=()):
    errs = []
    for k in range(n):
        t = t0 + k * dt
        if k in skip:
            continue
        p = np.array([p0[0] + v * t * math.cos(psi), p0[1] + v * t * math.sin(psi), 0.1]) * 1000
        p = p + rng.normal(0.0, noise_mm, 3)
        est.update(name, t, p, yaw(psi + rng.normal(0.0, noise_rad)))
        if est is not None and name == getattr(est, "own_body", None):
            errs.append((t, est.state()[3] - v))
    return errs


def test_wrap_and_heading():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert heading_from_rotation(yaw(2.0)) == pytest.approx(2.0)
    assert heading_from_rotation(yaw(-3.0)) == pytest.approx(-3.0)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_noisy_straight_run_speed_within_3cm_per_s(seed):
    rng = np.random.default_rng(seed)
    est = StateEstimator("cub1")
    errs = straight_run(est, "cub1", rng)
    settled = [abs(e) for t, e in errs if t >= 1.0]
    assert max(settled) < 0.03, max(settled)
    s = est.state()
    assert s[2] == pytest.approx(0.3, abs=0.02)
    t_end = 999 * 0.01
    assert s[0] == pytest.approx(0.5 * t_end * math.cos(0.3), abs=0.005)
    assert s[1] == pytest.approx(0.5 * t_end * math.sin(0.3), abs=0.005)
    assert est.dropouts == 0 and est.own.invalid_samples == 0


def test_deterministic():
    a = StateEstimator("cub1")
    b = StateEstimator("cub1")
    straight_run(a, "cub1", np.random.default_rng(7), n=200)
    straight_run(b, "cub1", np.random.default_rng(7), n=200)
    assert np.array_equal(a.state(), b.state())


def test_nan_sample_is_not_propagated():
    est = StateEstimator("cub1")
    straight_run(est, "cub1", np.random.default_rng(0), n=100)
    before = est.state().copy()
    nan = float("nan")
    assert not est.update("cub1", 1.00, [nan, nan, nan], np.full((3, 3), nan))
    assert not est.update("cub1", 1.01, [1.0, 2.0, 3.0], None)
    assert not est.update("cub1", 1.02, [nan, 0.0, 0.0], yaw(0.3))
    assert est.own.invalid_samples == 3
    assert np.array_equal(est.state(), before)
    assert np.all(np.isfinite(est.state()))
    assert est.age(1.02) == pytest.approx(1.02 - 0.99)


def test_gap_of_0_17_s_is_detected_counted_and_not_propagated():
    rng = np.random.default_rng(4)
    est = StateEstimator("cub1")
    # samples 300..316 missing: last before at 2.99, next at 3.17 -> 0.18 s interval
    nan = float("nan")
    for k in range(600):
        t = k * 0.01
        p = np.array([0.5 * t, 0.0, 0.0]) * 1000 + rng.normal(0, 2.0, 3)
        if 300 <= k < 317:
            ok = est.update("cub1", t, [nan] * 3, np.full((3, 3), nan))
            assert not ok
            assert est.age(t) == pytest.approx(t - 2.99)
        else:
            assert est.update("cub1", t, p, yaw(rng.normal(0, 0.01)))
        s = est.state()
        assert np.all(np.isfinite(s))
        if k >= 100:
            assert abs(s[3] - 0.5) < 0.03, (t, s)
    assert est.dropouts == 1
    assert est.longest_gap_s == pytest.approx(0.18)
    assert est.own.invalid_samples == 17
    assert est.own.resets == 0
    # an out-of-order or duplicate sample is rejected too
    assert not est.update("cub1", 5.0, [0, 0, 0], yaw(0.0))
    assert est.own.out_of_order == 1


def test_long_gap_resets_track():
    est = StateEstimator("cub1")
    straight_run(est, "cub1", np.random.default_rng(5), n=100)
    est.update("cub1", 5.0, [0.0, 0.0, 0.0], yaw(1.0))  # 4 s later, elsewhere
    assert est.own.resets == 1 and est.dropouts == 1
    s = est.state()
    assert s[0] == 0.0 and s[1] == 0.0 and s[3] == 0.0 and s[2] == pytest.approx(1.0)


def test_heading_wraps_across_pi_and_speed_keeps_sign():
    """Rolling forward along -x, heading dithering around +-pi."""
    rng = np.random.default_rng(9)
    est = StateEstimator("cub1")
    for k in range(400):
        t = k * 0.01
        psi = math.pi + 0.02 * math.sin(2 * math.pi * k / 50)  # crosses +-pi repeatedly
        p = np.array([-0.4 * t, 0.0, 0.0]) * 1000 + rng.normal(0, 0.5, 3)
        est.update("cub1", t, p, yaw(psi))
        th = est.state()[2]
        assert -math.pi < th <= math.pi
        assert abs(wrap_angle(th - math.pi)) < 0.03  # never ~0 (a naive average would give 0)
        if k >= 100:
            assert est.state()[3] == pytest.approx(0.4, abs=0.03)
    # a turn through pi: heading goes smoothly from +3.0 to -3.0
    tr = BodyTrack("x", FilterParams(heading_tau_s=0.05))
    prev = None
    for k in range(100):
        psi = wrap_angle(3.0 + 0.01 * k * 0.283)
        tr.update(k * 0.01, [0, 0, 0], yaw(psi))
        if prev is not None:
            assert abs(wrap_angle(tr.heading - prev)) < 0.01
        prev = tr.heading
    assert tr.heading < 0  # passed through pi


def test_reverse_motion_gives_negative_speed():
    est = StateEstimator("cub1")
    for k in range(200):
        t = k * 0.01
        est.update("cub1", t, [-300.0 * t, 0, 0], yaw(0.0))  # nose +x, moving -x
    assert est.state()[3] == pytest.approx(-0.3, abs=0.01)


def test_other_body_velocity_and_unknown_bodies():
    rng = np.random.default_rng(11)
    est = StateEstimator("cub1", {"obs1": 0.3})
    vx, vy = 0.1, -0.07
    for k in range(500):
        t = k * 0.01
        est.update("cub1", t, [0.0, 0.0, 0.0], yaw(0.0))
        p = np.array([1.0 + vx * t, 2.0 + vy * t, 0.0]) * 1000 + rng.normal(0, 2.0, 3)
        est.update("obs1", t, p, yaw(1.0))
        est.update("stranger", t, [0, 0, 0], yaw(0.0))
    obs = est.obstacles(now=4.99)
    assert len(obs) == 1
    o = obs[0]
    assert o.name == "obs1" and o.radius == 0.3 and o.age == pytest.approx(0.0)
    assert o.velocity == pytest.approx([vx, vy], abs=0.02)
    assert o.position == pytest.approx([1.0 + vx * 4.99, 2.0 + vy * 4.99], abs=0.005)
    # extrapolated to a later now, and filtered out when stale
    o2 = est.obstacles(now=5.49)[0]
    assert o2.position == pytest.approx(o.position + 0.5 * o.velocity)
    assert est.obstacles(now=5.49, max_age=0.3) == []
    assert est.ignored == {"stranger": 500}
    assert est.state()[3] == pytest.approx(0.0, abs=0.01)


def test_before_first_sample():
    est = StateEstimator("cub1", {"o": 0.2})
    assert not est.has_state
    assert est.age(10.0) == math.inf
    with pytest.raises(ValueError):
        est.state()
    assert est.obstacles(0.0) == []
    with pytest.raises(ValueError):
        StateEstimator("cub1", {"cub1": 0.2})
    with pytest.raises(ValueError):
        FilterParams(accel_psd=0.0)
