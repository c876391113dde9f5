"""The emulated QTM camera of a HIL run: frames of the plant truth, through the mocap
faults, onto the QTM emulator.

Frame j is captured at ``j / mocap_hz`` from the start (T0): one per lockstep tick at
100 Hz; a faster camera's frames between two ticks are captured at the plant sub-steps
the harness makes there (:meth:`MocapCamera.frames_within`). A capture numbers the frame
(QTM counts a lost frame too), hides, disturbs, delays or loses it as the faults say,
and delivers every captured frame that is due, in capture order, stamped with its
capture time as QTM stamps it.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any, Callable, Mapping, Optional

from .bodies import ObstacleBody
from .faults import FaultInjector
from .outcome import PlantView

IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


def rot_z(theta: float) -> tuple:
    c, s = math.cos(theta), math.sin(theta)
    return ((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0))


class MocapCamera:
    """Captures and delivers the frames of one run (module text).

    ``scenario_time(us)``: the scenario time of a time in microseconds since T0 (the
    real SOC sets scenario time 0 only once it planned). ``on_publish(log_t, frame,
    timestamp_us, poses)``: called for each delivered frame (the recording)."""

    def __init__(self, qtm: Any, mocap_hz: float, aircraft: Mapping[str, PlantView],
                 obstacles: Mapping[str, ObstacleBody], injector: FaultInjector,
                 scenario_time: Callable[[int], float],
                 on_publish: Optional[Callable[[float, int, int, dict[str, Any]], None]] = None) -> None:
        self.qtm = qtm
        self.mocap_hz = mocap_hz
        self.aircraft = aircraft
        self.obstacles = obstacles
        self.injector = injector
        self.scenario_time = scenario_time
        self.on_publish = on_publish
        self.frame = 0  # QTM's frame number of the last capture
        self._j = 0  # the next frame to capture
        # frames captured, not yet delivered (mocap latency): (due us, frame, QTM us, poses)
        self._queue: deque[tuple[int, int, int, dict[str, Any]]] = deque()

    def _frame_us(self, j: int) -> int:
        """Capture time of frame j, microseconds since T0."""
        return int(round(j * 1e6 / self.mocap_hz))

    def at_tick(self, tick_us: int, log_t: float) -> None:
        """Capture the frame due at this tick's time (every tick at 100 Hz)."""
        if self._frame_us(self._j) <= tick_us:
            self.capture(self._frame_us(self._j), log_t)
            self._j += 1

    def frames_within(self, t1_us: int) -> list[int]:
        """Capture times of the frames before ``t1_us`` not captured yet (a camera faster
        than the ticks: the plant sub-steps end there); they count as captured."""
        cuts = []
        while self._frame_us(self._j) < t1_us:
            cuts.append(self._frame_us(self._j))
            self._j += 1
        return cuts

    def capture(self, ts_us: int, log_t: float) -> None:
        """Capture one frame at ``ts_us`` (plant truth, which is at that time, through the mocap
        faults, QTM mm) and deliver every captured frame that is due, in capture order.
        ``log_t``: the harness time it reaches the companions by (for the recording)."""
        t = self.scenario_time(ts_us)
        truth: dict[str, Any] = {}
        for aid, a in self.aircraft.items():
            px, py, th, _v = a.state
            truth[aid] = ((px * 1000.0, py * 1000.0, 0.0), rot_z(th))
        for oid, ob in self.obstacles.items():
            p = ob.position(t)
            if p is None:
                continue  # not on the floor: occluded (NaN), as QTM reports a defined body it cannot see
            truth[oid] = ((float(p[0]) * 1000.0, float(p[1]) * 1000.0, 0.0), IDENTITY)
            if ob.fault is not None:
                self.injector.hit(ob.fault)
        poses = {name: self.injector.mocap_noise(name, t, *pose) for name, pose in truth.items()
                 if not self.injector.mocap_hidden(name, t)}
        self.frame += 1  # QTM numbers every camera frame, also a lost one
        if not self.injector.frame_dropped(t):
            late_us = int(round(self.injector.mocap_latency(t) * 1e6))
            self._queue.append((ts_us + late_us, self.frame, ts_us, poses))
        while self._queue and self._queue[0][0] <= ts_us:
            _due, fn, ts, p = self._queue.popleft()
            self.qtm.publish(fn, ts, p)  # stamped with the capture time, as QTM does
            if self.on_publish is not None:
                self.on_publish(log_t, fn, ts, p)


__all__ = ["MocapCamera", "IDENTITY", "rot_z"]
