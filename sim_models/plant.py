"""Python wrapper around the TaxiAircraft FMU (fmpy ``FMU2Slave``).

    from sim_models.plant import TaxiPlant
    with TaxiPlant(params={"k_thrust": 0.15}, start_state=(0.0, 0.0, 0.0, 0.0)) as p:
        p.set_inputs(1180, 1500, wind=(0.0, 0.3))
        t, dt = 0.0, 0.01
        for _ in range(100):
            p.step(t, dt)
            t += dt
        px, py, theta, v = p.state()

Conventions (see the header of ``taxi_aircraft/taxi_aircraft.c``): ENU ground
frame, metres, radians, seconds; theta from +x (East), CCW positive;
``rudder_us > 1500`` = yaw left (CCW).

Each instance extracts the FMU into its own temporary folder, so several
aircraft can be simulated side by side in one process.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path
from typing import Mapping, Sequence

OUTPUT_NAMES = ("px", "py", "theta", "v", "throttle_filtered", "rudder_angle")
INPUT_NAMES = ("ppm_throttle_us", "ppm_rudder_us", "wind_x", "wind_y")
STATE_PARAMS = ("px0", "py0", "theta0", "v0")


def throttle_to_us(throttle: float) -> float:
    """Throttle 0..1 -> PPM pulse width 1000..2000 us (as the PPM converter maps it)."""
    return 1000.0 + 1000.0 * min(max(throttle, 0.0), 1.0)


def rudder_to_us(rudder: float) -> float:
    """Rudder -1..1 (positive = yaw left / CCW) -> PPM pulse width 1000..2000 us."""
    return 1500.0 + 500.0 * min(max(rudder, -1.0), 1.0)


class TaxiPlant:
    """One taxiing aircraft simulated by the TaxiAircraft FMU.

    Parameters:
        fmu_path     path of TaxiAircraft.fmu; ``None`` builds it (cached) with
                     :func:`sim_models.build.build_fmu`
        params       overrides of FMU parameters by name (e.g. ``{"mass": 0.03}``);
                     an unknown name or a non-finite value raises ``ValueError``
        start_state  ``(px, py, theta, v)`` or a dict with those keys; sets the
                     parameters px0, py0, theta0, v0 (conflicting values in
                     ``params`` raise ``ValueError``)
        instance_name  FMU instance name (for log messages)
    """

    def __init__(self, fmu_path: str | os.PathLike | None = None,
                 params: Mapping[str, float] | None = None,
                 start_state: Sequence[float] | Mapping[str, float] | None = None,
                 instance_name: str = "taxi_aircraft"):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        if fmu_path is None:
            from sim_models.build import build_fmu
            fmu_path = build_fmu()
        self.fmu_path = Path(fmu_path)
        self.model_description = md = read_model_description(str(self.fmu_path))
        self._vars = {v.name: v for v in md.modelVariables}
        self._vr = {name: v.valueReference for name, v in self._vars.items()}
        self.parameter_names = tuple(n for n, v in self._vars.items() if v.causality == "parameter")
        self.defaults = {n: float(self._vars[n].start) for n in self.parameter_names}

        overrides = self._check_params(dict(params or {}))
        overrides.update(self._start_state_params(start_state, overrides))
        self.params = {**self.defaults, **overrides}

        self._out_vrs = [self._vr[n] for n in OUTPUT_NAMES]
        self._state_vrs = self._out_vrs[:4]
        self._in_vrs = [self._vr[n] for n in INPUT_NAMES]
        self._closed = True
        self._unzip = extract(str(self.fmu_path))
        try:
            self._fmu = FMU2Slave(guid=md.guid, unzipDirectory=self._unzip,
                                  modelIdentifier=md.coSimulation.modelIdentifier,
                                  instanceName=instance_name)
            self._fmu.instantiate()
        except Exception:
            shutil.rmtree(self._unzip, ignore_errors=True)
            raise
        self._closed = False
        try:
            if overrides:
                self._fmu.setReal([self._vr[n] for n in overrides], list(overrides.values()))
            self._fmu.setupExperiment(startTime=0.0)
            self._fmu.enterInitializationMode()
        except Exception:
            self.close()
            raise
        try:
            self._fmu.exitInitializationMode()
        except Exception as e:
            self.close()
            raise ValueError(f"the TaxiAircraft FMU rejected the parameters {overrides} "
                             f"(its log says why): {e}") from e
        self.time = 0.0

    # -- parameters ----------------------------------------------------------
    def _check_params(self, params: dict) -> dict:
        out = {}
        for name, value in params.items():
            if name not in self._vars or self._vars[name].causality != "parameter":
                raise ValueError(f"unknown TaxiAircraft parameter {name!r}; "
                                 f"known parameters: {', '.join(sorted(self.parameter_names))}")
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"parameter {name!r} must be a number, got {value!r}") from None
            if not math.isfinite(value):
                raise ValueError(f"parameter {name!r} must be finite, got {value!r}")
            out[name] = value
        return out

    def _start_state_params(self, start_state, overrides: dict) -> dict:
        if start_state is None:
            return {}
        if isinstance(start_state, Mapping):
            unknown = set(start_state) - {"px", "py", "theta", "v"}
            if unknown:
                raise ValueError(f"unknown start_state key(s) {sorted(unknown)}; use px, py, theta, v")
            values = {f"{k}0": start_state[k] for k in start_state}
        else:
            if len(start_state) != 4:
                raise ValueError("start_state must be (px, py, theta, v)")
            values = dict(zip(STATE_PARAMS, start_state))
        values = self._check_params(values)
        if values.get("v0", 0.0) < 0.0:
            raise ValueError("start_state v must be >= 0 (the aircraft does not reverse)")
        for k, val in values.items():
            if k in overrides and overrides[k] != val:
                raise ValueError(f"{k} given both in params ({overrides[k]}) and start_state ({val})")
        return values

    def set_param(self, name: str, value: float) -> None:
        """Change a *tunable* parameter during the simulation."""
        (name, value), = self._check_params({name: value}).items()
        if self._vars[name].variability != "tunable":
            raise ValueError(f"parameter {name!r} is fixed; it can only be set at construction")
        self._fmu.setReal([self._vr[name]], [value])
        self.params[name] = value

    # -- simulation ----------------------------------------------------------
    def set_inputs(self, throttle_us: float, rudder_us: float,
                   wind: Sequence[float] = (0.0, 0.0)) -> None:
        """PPM pulse widths (us) and the steady wind (wx, wy) in m/s, ENU."""
        wx, wy = wind
        self._fmu.setReal(self._in_vrs, [float(throttle_us), float(rudder_us), float(wx), float(wy)])

    def step(self, t: float, dt: float) -> None:
        """Advance the plant from sim time ``t`` by ``dt`` seconds (any dt > 0)."""
        self._fmu.doStep(t, dt)
        self.time = t + dt

    def state(self) -> tuple[float, float, float, float]:
        """(px, py, theta, v)."""
        px, py, th, v = self._fmu.getReal(self._state_vrs)
        return px, py, th, v

    def outputs(self) -> dict[str, float]:
        """All outputs, including throttle_filtered and rudder_angle."""
        return dict(zip(OUTPUT_NAMES, self._fmu.getReal(self._out_vrs)))

    def get(self, name: str) -> float:
        """Any variable by name."""
        if name not in self._vr:
            raise ValueError(f"unknown TaxiAircraft variable {name!r}")
        return self._fmu.getReal([self._vr[name]])[0]

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            try:
                self._fmu.terminate()
            except Exception:
                pass
            self._fmu.freeInstance()
        finally:
            shutil.rmtree(self._unzip, ignore_errors=True)

    def __enter__(self) -> "TaxiPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # best effort; call close()
        try:
            self.close()
        except Exception:
            pass


def measure_step_cost(fmu_path=None, n: int = 20000, dt: float = 0.01) -> dict[str, float]:
    """Wall-clock cost per step (seconds) of doStep alone and of a full
    set_inputs + step + state cycle, both through fmpy."""
    with TaxiPlant(fmu_path) as p:
        p.set_inputs(1180, 1600)
        t = 0.0
        t0 = time.perf_counter()
        for _ in range(n):
            p._fmu.doStep(t, dt)
            t += dt
        do_step = (time.perf_counter() - t0) / n
        t0 = time.perf_counter()
        for _ in range(n):
            p.set_inputs(1180, 1600, (0.0, 0.2))
            p.step(t, dt)
            p.state()
            t += dt
        cycle = (time.perf_counter() - t0) / n
    return {"doStep": do_step, "set_inputs+step+state": cycle, "dt": dt,
            "internal_substeps_per_step": math.ceil(dt / 0.001 - 1e-9)}


if __name__ == "__main__":
    for k, v in measure_step_cost().items():
        print(f"{k}: {v * 1e6:.1f} us" if isinstance(v, float) and k != "dt" else f"{k}: {v}")
