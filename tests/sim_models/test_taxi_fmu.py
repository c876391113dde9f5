"""Tests of the TaxiAircraft FMU (sim_models/taxi_aircraft) through fmpy."""

from __future__ import annotations

import math
import zipfile

import numpy as np
import pytest

pytest.importorskip("fmpy")

from fmpy import read_model_description  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from sim_models.build import FmuBuildError, build_fmu, validate  # noqa: E402
from sim_models.plant import TaxiPlant, rudder_to_us, throttle_to_us  # noqa: E402

DT = 0.01  # 100 Hz, as the harness runs
G = 9.81


@pytest.fixture(scope="module")
def fmu():
    return build_fmu()


@pytest.fixture
def make(fmu):
    plants = []

    def _make(params=None, start_state=None):
        p = TaxiPlant(fmu, params=params, start_state=start_state)
        plants.append(p)
        return p

    yield _make
    for p in plants:
        p.close()


def run(plant, seconds, throttle_us, rudder_us, wind=(0.0, 0.0), dt=DT, record=None):
    """Hold the inputs for `seconds`, stepping at dt; optionally record outputs."""
    n = int(round(seconds / dt))
    plant.set_inputs(throttle_us, rudder_us, wind)
    rows = []
    for _ in range(n):
        plant.step(plant.time, dt)
        if record is not None:
            o = plant.outputs()
            rows.append([plant.time] + [o[k] for k in record])
    return np.array(rows)


def steady_speed(p, throttle):
    """Analytic steady speed of the longitudinal model (no quadratic drag)."""
    m = p["mass"]
    return (p["k_thrust"] * throttle - p["mu_roll"] * m * G) / p["c_drag"]


# --------------------------------------------------------------------- build
def test_build_is_valid_fmi2_cosim(fmu):
    assert fmu.name == "TaxiAircraft.fmu" and fmu.is_file()
    assert validate_fmu(str(fmu)) == []
    md = read_model_description(str(fmu), validate=True)
    assert md.fmiVersion == "2.0"
    assert md.coSimulation.modelIdentifier == "TaxiAircraft"
    assert md.coSimulation.canHandleVariableCommunicationStepSize
    with zipfile.ZipFile(fmu) as zf:
        names = set(zf.namelist())
    assert {"modelDescription.xml", "sources/taxi_aircraft.c",
            "binaries/linux64/TaxiAircraft.so"} <= names
    by = {v.name: v for v in md.modelVariables}
    for n in ("ppm_throttle_us", "ppm_rudder_us", "wind_x", "wind_y"):
        assert by[n].causality == "input"
    for n in ("px", "py", "theta", "v", "throttle_filtered", "rudder_angle"):
        assert by[n].causality == "output"
    for n in ("mass", "wheelbase", "tau_motor", "tau_rudder", "k_thrust", "mu_roll",
              "mu_static", "c_drag", "rudder_max", "k_drift", "k_weathercock",
              "px0", "py0", "theta0", "v0"):
        assert by[n].causality == "parameter", n


def test_build_is_cached_and_rebuilds_on_hash_change(tmp_path):
    a = build_fmu(tmp_path)
    mtime = a.stat().st_mtime_ns
    assert build_fmu(tmp_path) == a and a.stat().st_mtime_ns == mtime  # cache hit
    (tmp_path / "TaxiAircraft.fmu.sha256").write_text("stale\n")
    b = build_fmu(tmp_path)
    assert b == a and validate_fmu(str(b)) == []
    assert (tmp_path / "TaxiAircraft.fmu.sha256").read_text().strip() != "stale"


def test_invalid_fmu_raises_clear_error(fmu, tmp_path):
    bad = tmp_path / "Bad.fmu"
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                data = data.replace(b'<Real unit="us" start="1000.0" min="0.0"/>',
                                    b'<Real unit="us" min="0.0"/>')
            dst.writestr(item, data)
    with pytest.raises(FmuBuildError, match="ppm_throttle_us.*no start value"):
        validate(bad)


# ------------------------------------------------------ longitudinal dynamics
def test_throttle_step_speed_and_motor_lag(make):
    p = make()
    thr = 0.18
    rec = run(p, 12.0, throttle_to_us(thr), 1500, record=["throttle_filtered", "v", "py", "theta"])
    t, thf, v = rec[:, 0], rec[:, 1], rec[:, 2]
    # steady taxi speed ~0.45 m/s at trim throttle 0.18 (Night Vapor lab values)
    v_ss = steady_speed(p.params, thr)
    assert 0.40 <= v_ss <= 0.50
    assert v[-1] == pytest.approx(v_ss, abs=1e-4)
    # rudder neutral, no wind: straight along +x
    assert np.all(rec[:, 3] == 0.0) and np.all(rec[:, 4] == 0.0)
    # 63 % rise time of the filtered throttle = tau_motor (31 ms)
    target = (1.0 - math.exp(-1.0)) * thr
    tt = np.concatenate([[0.0], t])
    yy = np.concatenate([[0.0], thf])
    i = int(np.argmax(yy >= target))
    t63 = tt[i - 1] + (target - yy[i - 1]) * (tt[i] - tt[i - 1]) / (yy[i] - yy[i - 1])
    assert t63 == pytest.approx(0.031, abs=0.002)
    # and each 100 Hz sample lies on the first-order response
    tau_est = -t[:10] / np.log(1.0 - thf[:10] / thr)
    assert np.allclose(tau_est, 0.031, rtol=1e-6)


def test_rudder_lag_and_ppm_mapping(make):
    p = make()
    rec = run(p, 1.0, 1000, 2000, record=["rudder_angle"])
    t, d = rec[:, 0], rec[:, 1]
    dmax = math.radians(30.0)
    assert d[-1] == pytest.approx(dmax, rel=1e-6)  # > 1500 us = positive (CCW)
    tau_est = -t[:10] / np.log(1.0 - d[:10] / dmax)
    assert np.allclose(tau_est, 0.056, rtol=1e-6)
    run(p, 1.0, 2600, 400)  # out-of-range pulses are clamped
    o = p.outputs()
    assert o["throttle_filtered"] == pytest.approx(1.0, abs=1e-9)
    assert o["rudder_angle"] == pytest.approx(-dmax, rel=1e-6)
    assert throttle_to_us(0.18) == pytest.approx(1180) and rudder_to_us(1.0) == 2000


def test_static_friction_breakaway(make):
    defaults = make().params
    breakaway = defaults["mu_static"] * defaults["mass"] * G / defaults["k_thrust"]
    assert 0.05 < breakaway < 0.17  # starts moving below trim throttle
    p = make()
    run(p, 5.0, throttle_to_us(breakaway - 0.005), 2000, wind=(0.3, 0.4))
    assert p.state() == (0.0, 0.0, 0.0, 0.0)  # stuck: no creep, drift or yaw
    run(p, 2.0, throttle_to_us(breakaway + 0.005), 1500)
    assert p.state()[3] > 0.0 and p.state()[0] > 0.0


def test_rolling_below_breakaway_then_stop(make):
    p = make(params={"v0": 0.45, "throttle_filtered0": 0.18})
    pr = p.params
    thr = 0.06  # above rolling-friction threshold, below breakaway: keeps rolling
    assert pr["mu_roll"] * pr["mass"] * G < pr["k_thrust"] * thr < pr["mu_static"] * pr["mass"] * G
    run(p, 15.0, throttle_to_us(thr), 1500)
    assert p.state()[3] == pytest.approx(steady_speed(pr, thr), abs=1e-4)
    run(p, 3.0, 1000, 1500)  # throttle cut: comes to rest and stays there, never reverses
    x_stop = p.state()[0]
    assert p.state()[3] == 0.0
    run(p, 2.0, throttle_to_us(thr), 1500)  # below breakaway: does not restart
    assert p.state() == (x_stop, 0.0, 0.0, 0.0)


# --------------------------------------------------------------- kinematics
def fit_circle(x, y):
    a = np.column_stack([x, y, np.ones_like(x)])
    b = -(x ** 2 + y ** 2)
    c = np.linalg.lstsq(a, b, rcond=None)[0]
    xc, yc = -c[0] / 2, -c[1] / 2
    return xc, yc, math.sqrt(xc ** 2 + yc ** 2 - c[2])


@pytest.mark.parametrize("rudder_us, wheelbase", [(2000, 0.5), (1250, 0.5), (2000, 1.0)])
def test_turn_radius_matches_bicycle(make, rudder_us, wheelbase):
    p = make(params={"wheelbase": wheelbase})
    run(p, 2.0, throttle_to_us(0.18), rudder_us)  # settle lags and speed
    rec = run(p, 6.0, throttle_to_us(0.18), rudder_us, record=["px", "py", "theta", "rudder_angle"])
    delta = (rudder_us - 1500) / 500 * math.radians(30.0)
    assert rec[-1, 4] == pytest.approx(delta, rel=1e-9)
    xc, yc, r = fit_circle(rec[:, 1], rec[:, 2])
    assert r == pytest.approx(wheelbase / math.tan(abs(delta)), rel=2e-3)
    # turn sense: rudder > 1500 us -> centre on the left (CCW), else right (CW)
    px, py, th = rec[-1, 1:4]
    left = -math.sin(th) * (xc - px) + math.cos(th) * (yc - py)
    assert (left > 0) == (rudder_us > 1500)


def reference_bicycle(p, schedule, dt, h=2.5e-4):
    """Independent Python RK4 of the full continuous model (zero wind, rolling)."""
    def f(x, u_t, d_c):
        thr, dl, v, px, py, th = x
        return np.array([
            (u_t - thr) / p["tau_motor"],
            (d_c - dl) / p["tau_rudder"],
            (p["k_thrust"] * thr - p["mu_roll"] * p["mass"] * G - p["c_drag"] * v
             - p["c_drag_quad"] * v * v) / p["mass"],
            v * math.cos(th), v * math.sin(th), v / p["wheelbase"] * math.tan(dl)])

    x = np.array([p["throttle_filtered0"], p["rudder_angle0"], p["v0"],
                  p["px0"], p["py0"], p["theta0"]], dtype=float)
    out = []
    n_sub = int(round(dt / h))
    for thr_us, rud_us in schedule:
        u_t = min(max((thr_us - 1000) / 1000, 0.0), 1.0)
        d_c = min(max((rud_us - 1500) / 500, -1.0), 1.0) * p["rudder_max"]
        for _ in range(n_sub):
            k1 = f(x, u_t, d_c)
            k2 = f(x + h / 2 * k1, u_t, d_c)
            k3 = f(x + h / 2 * k2, u_t, d_c)
            k4 = f(x + h * k3, u_t, d_c)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x.copy())
    return np.array(out)


def test_zero_wind_matches_kinematic_bicycle_reference(make):
    start = (1.0, -2.0, 0.3, 0.4)
    p = make(params={"throttle_filtered0": 0.18, "c_drag_quad": 0.01}, start_state=start)
    t = np.arange(400) * DT  # 4 s at 100 Hz: throttle steps, rudder sine
    schedule = [(1250.0 if ti < 2.0 else 1170.0, 1500.0 + 450.0 * math.sin(1.5 * ti)) for ti in t]
    got = []
    for thr_us, rud_us in schedule:
        p.set_inputs(thr_us, rud_us)
        p.step(p.time, DT)
        o = p.outputs()
        got.append([o["throttle_filtered"], o["rudder_angle"], o["v"], o["px"], o["py"], o["theta"]])
    got = np.array(got)
    ref = reference_bicycle(p.params, schedule, DT)
    assert np.all(ref[:, 2] > 0.1)  # stays in the rolling regime
    assert np.max(np.abs(got[:, :5] - ref[:, :5])) < 1e-6
    dth = (got[:, 5] - ref[:, 5] + math.pi) % (2 * math.pi) - math.pi
    assert np.max(np.abs(dth)) < 1e-6
    assert np.ptp(got[:, 4]) > 0.3  # it did actually turn


def test_variable_communication_step_size(make):
    a, b = make(), make()
    a.set_inputs(1300, 1800)
    b.set_inputs(1300, 1800)
    for _ in range(100):
        a.step(a.time, 0.01)
    for dt in [0.003, 0.017, 0.0005, 0.0795, 0.4, 0.5] :
        b.step(b.time, dt)
    assert b.time == pytest.approx(a.time)
    assert np.allclose(a.state(), b.state(), atol=1e-6)


# --------------------------------------------------------------- crosswind
def test_crosswind_drift_and_weathercock(make):
    trim = {"v0": 0.446, "throttle_filtered0": 0.18}
    # pure drift (weathercock off): lateral velocity k_drift * crosswind
    p = make(params={**trim, "k_weathercock": 0.0})
    run(p, 2.0, 1180, 1500, wind=(0.0, 1.0))
    px, py, th, v = p.state()
    assert th == 0.0
    assert py == pytest.approx(p.params["k_drift"] * 1.0 * 2.0, rel=1e-9)
    # with weathercock: nose turns into the wind (wind towards +y comes from the right)
    q = make(params=trim)
    run(q, 2.0, 1180, 1500, wind=(0.0, 1.0))
    assert q.state()[1] > 0.0 and q.state()[2] < -0.1
    # a pure headwind/tailwind has no lateral effect
    r = make(params=trim)
    run(r, 2.0, 1180, 1500, wind=(-1.5, 0.0))
    assert r.state()[1] == 0.0 and r.state()[2] == 0.0
    # gusts: the harness can vary the wind between steps
    s = make(params=trim)
    run(s, 1.0, 1180, 1500, wind=(0.0, -1.0))  # gust from the left (north)
    _, y1, th1, _ = s.state()
    assert y1 < 0.0 and th1 > 0.0  # pushed south, nose yawed left into it
    run(s, 1.0, 1180, 1500, wind=(0.0, 0.0))  # calm again: plain kinematics
    _, y2, th2, v2 = s.state()
    assert th2 == pytest.approx(th1, abs=1e-12)
    assert y2 - y1 == pytest.approx(v2 * math.sin(th1) * 1.0, rel=1e-3)


# ---------------------------------------------------------- parameters/API
def test_parameter_override(make):
    p = make(params={"k_thrust": 0.2, "mass": 0.03, "tau_motor": 0.05},
             start_state={"px": 1.0, "py": 2.0, "theta": math.pi / 2, "v": 0.0})
    assert p.state() == (1.0, 2.0, pytest.approx(math.pi / 2), 0.0)
    assert p.get("k_thrust") == 0.2 and p.get("mass") == 0.03
    rec = run(p, 10.0, 1180, 1500, record=["throttle_filtered", "v", "px"])
    assert -math.log(1 - rec[0, 1] / 0.18) == pytest.approx(DT / 0.05, rel=1e-6)
    assert rec[-1, 2] == pytest.approx(steady_speed(p.params, 0.18), abs=1e-4)
    assert rec[-1, 3] == pytest.approx(1.0, abs=1e-9)  # heading north: x unchanged
    # tunable parameters can change between steps, fixed ones cannot
    p.set_param("c_drag", 0.08)
    run(p, 10.0, 1180, 1500)
    assert p.state()[3] == pytest.approx(steady_speed(p.params, 0.18), abs=1e-4)
    with pytest.raises(ValueError, match="wheelbase"):
        p.set_param("wheelbase", 1.0)


def test_bad_parameters_raise(fmu):
    with pytest.raises(ValueError, match="'wheel_base'"):
        TaxiPlant(fmu, params={"wheel_base": 0.4})
    with pytest.raises(ValueError, match="'px'"):
        TaxiPlant(fmu, params={"px": 1.0})  # an output, not a parameter
    with pytest.raises(ValueError, match="mass"):
        TaxiPlant(fmu, params={"mass": float("nan")})
    with pytest.raises(ValueError, match="rejected"):
        TaxiPlant(fmu, params={"mass": -1.0})
    with pytest.raises(ValueError, match="px0"):
        TaxiPlant(fmu, params={"px0": 1.0}, start_state=(2.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        TaxiPlant(fmu, start_state=(0.0, 0.0, 0.0))


def test_fmu_state_rewind_and_reset(fmu):
    with TaxiPlant(fmu, params={"v0": 0.3}) as p:
        p.set_inputs(1200, 1700, (0.2, 0.1))
        f = p._fmu
        s = f.getFMUstate()
        for i in range(50):
            p.step(i * DT, DT)
        first = p.state()
        f.setFMUstate(s)
        for i in range(50):
            p.step(i * DT, DT)
        assert p.state() == first
        blob = f.serializeFMUstate(s)
        s2 = f.deSerializeFMUstate(blob)
        f.setFMUstate(s2)
        assert p.state()[3] == 0.3
        f.freeFMUstate(s)
        f.freeFMUstate(s2)


def test_instances_are_independent(make):
    a = make(params={"wheelbase": 0.5})
    b = make(params={"wheelbase": 2.0})
    run(a, 3.0, 1180, 2000)
    run(b, 3.0, 1180, 2000)
    assert a.state()[2] != pytest.approx(b.state()[2])
    assert a.get("wheelbase") == 0.5 and b.get("wheelbase") == 2.0


def test_simulate_fmu_runs(fmu):
    from fmpy import simulate_fmu
    res = simulate_fmu(str(fmu), stop_time=2.0, output_interval=0.01,
                       start_values={"ppm_throttle_us": 1180.0, "ppm_rudder_us": 1600.0})
    assert res["v"][-1] > 0.3 and res["theta"][-1] > 0.0
