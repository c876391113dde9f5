"""Replay a lab rosbag2 MCAP mocap recording through the QTM emulator into the companion.

The recording (:mod:`hil.rosbag_source`) is streamed, frame by frame at its
recorded timestamps, through a :class:`~hil.emulators.qtm_server.QtmServer` on
an ephemeral port into a real :class:`~companion.mocap.QtmClient` (Qualisys'
``qtm_rt`` SDK) feeding a :class:`~companion.estimator.StateEstimator`.

Simulated time, lockstep: a :class:`~safetaxi.clock.ManualClock` is the
companion's clock. For every recorded frame the clock is set to the frame's
time (plus ``latency_s``), the frame is published with its recorded QTM
timestamp, and the replay waits until the client has handed it to the
estimator before going on; between frames the clock advances in ``tick_s``
steps (the companion's control ticks) and the estimate's age is sampled, so a
recorded dropout is seen live as a growing age, exactly as on the aircraft. No
wall-clock pacing: a 30 s recording replays in a few seconds, deterministically.

After every frame and every tick the estimator output (``state()``, velocity)
is checked for finiteness; the report counts any non-finite output.

CLI (exit 0: every frame arrived and no output was ever non-finite; 1: not so;
2: the file cannot be read as a PoseStamped rosbag2 MCAP)::

    safetaxi hil replay-lab RECORDING.mcap [--body cub1] [--topic /cub1/pose] [--json]
    python -m hil.replay_lab RECORDING.mcap [--body cub1] [--topic /cub1/pose] [--json]
"""
from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from typing import Optional, Sequence

import numpy as np

from safetaxi.clock import ManualClock
from companion.estimator import FilterParams, StateEstimator
from companion.mocap import QtmClient
from hil.emulators.qtm_server import QtmServer
from hil.rosbag_source import RosbagPoses, read_rosbag_poses

__all__ = ["ReplayReport", "replay_recording", "replay_file", "hil_replay_lab", "main"]


@dataclass
class ReplayReport:
    """What the companion made of a replayed recording."""

    path: str
    own_body: str
    bodies: list[str]
    duration_s: float
    frames_published: int = 0
    frames_sent: int = 0  # by the server
    frames_received: int = 0  # by the client (handed to the estimator)
    frame_numbers_in_order: bool = True
    samples_accepted: int = 0
    samples_rejected: int = 0
    callback_errors: int = 0
    dropouts: int = 0  # estimator: intervals > gap_s
    longest_gap_s: float = 0.0
    resets: int = 0
    recorded_gaps: list = field(default_factory=list)  # [(t_s, gap_s)] > gap_s, from the bag
    live_stale_episodes: list = field(default_factory=list)  # [(t_start_s, max_age_s)] age > stale_s
    max_age_s: float = 0.0
    outputs_checked: int = 0
    nonfinite_outputs: int = 0
    # speeds (m/s): estimator horizontal |v|, estimator forward speed, recording finite differences
    est_speed_p50: float = math.nan
    est_forward_speed_p50: float = math.nan
    rec_speed_p1: float = math.nan
    rec_speed_p50: float = math.nan
    rec_speed_p99: float = math.nan
    speed_err_median: float = math.nan  # |est |v| - rec smoothed speed| at frame times
    speed_err_p95: float = math.nan
    # per-frame trace: t_s (recording time), px, py, theta, v_fwd, vx, vy
    trace: Optional[np.ndarray] = None

    def summary(self) -> dict:
        d = asdict(self)
        d.pop("trace")
        return d


def _smoothed_recorded_speed(rec: RosbagPoses, body: str, window_s: float = 0.1):
    """Horizontal speed from positions over a ~window_s baseline (robust to time jitter)."""
    t0 = rec.t0_ns
    valid = [s for s in rec.of_body(body) if s.pose is not None]
    t = np.array([(s.t_ns - t0) / 1e9 for s in valid])
    xy = np.array([s.position_mm[:2] / 1000.0 for s in valid]).reshape(-1, 2)
    if len(t) < 2:
        return np.zeros(0), np.zeros(0)
    j = np.searchsorted(t, t + window_s)
    j = np.minimum(j, len(t) - 1)
    i = np.arange(len(t))
    ok = j > i
    v = np.linalg.norm(xy[j[ok]] - xy[i[ok]], axis=1) / (t[j[ok]] - t[i[ok]])
    return 0.5 * (t[i[ok]] + t[j[ok]]), v


async def replay_recording(
    rec: RosbagPoses,
    own_body: Optional[str] = None,
    *,
    obstacle_radius_m: float = 0.5,
    params: Optional[FilterParams] = None,
    latency_s: float = 0.002,
    tick_s: float = 0.01,
    stale_s: float = 0.1,
    clock_start: float = 1000.0,
    frame_timeout_s: float = 2.0,
    keep_trace: bool = True,
) -> ReplayReport:
    """Stream ``rec`` through a QtmServer into a real QtmClient + StateEstimator."""
    if not rec.samples:
        raise ValueError(f"{rec.path}: no pose samples to replay")
    own = own_body or rec.bodies[0]
    if own not in rec.bodies:
        raise ValueError(f"own body {own!r} not in the recording's bodies {rec.bodies}")
    params = params or FilterParams()
    frames = rec.frames()
    rate = rec.nominal_rate_hz()
    report = ReplayReport(rec.path, own, list(rec.bodies), rec.duration_s,
                          recorded_gaps=rec.gaps(own, params.gap_s))

    server = QtmServer("127.0.0.1", 0, rec.bodies, frequency_hz=round(rate))
    await server.start()
    clock = ManualClock(clock_start)
    est = StateEstimator(own, {b: obstacle_radius_m for b in rec.bodies if b != own}, params)
    received: list[int] = []
    got_frame = asyncio.Event()

    def on_frame(t: float, fn: int, samples: list) -> None:
        received.append(fn)
        got_frame.set()

    client = QtmClient(f"qtm://127.0.0.1:{server.port}?body={own}&timeout=5", est,
                       clock=clock, on_frame=on_frame)
    trace: list[tuple] = []
    stale_start: Optional[float] = None
    stale_max = 0.0

    def check_outputs(t_rec: float) -> None:
        nonlocal stale_start, stale_max
        if not est.has_state:
            return
        report.outputs_checked += 1
        s = est.state()
        v = est.own.velocity
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(v))):
            report.nonfinite_outputs += 1
        age = est.age(clock.now())
        if not math.isfinite(age):
            report.nonfinite_outputs += 1
            return
        report.max_age_s = max(report.max_age_s, age)
        if age > stale_s:
            if stale_start is None:
                stale_start, stale_max = t_rec - age, age
            stale_max = max(stale_max, age)
        elif stale_start is not None:
            report.live_stale_episodes.append((round(stale_start, 4), round(stale_max, 4)))
            stale_start = None

    try:
        await client.connect()
        await client.start()
        await asyncio.wait_for(server.wait_for_streaming_clients(1), frame_timeout_s)
        base = clock_start + latency_s
        t_prev: Optional[float] = None
        for k, fr in enumerate(frames):
            # control ticks of the companion between recorded frames (simulated time)
            if t_prev is not None:
                t_tick = t_prev + tick_s
                while t_tick < fr.t:
                    clock.set(base + t_tick)
                    check_outputs(t_tick)
                    t_tick += tick_s
            clock.set(base + fr.t)
            got_frame.clear()
            server.publish(fr.frame_number, fr.timestamp_us, fr.poses)
            report.frames_published += 1
            while len(received) < report.frames_published:
                await asyncio.wait_for(got_frame.wait(), frame_timeout_s)
                got_frame.clear()
            check_outputs(fr.t)
            if est.has_state:
                s = est.state()
                v = est.own.velocity
                trace.append((fr.t, s[0], s[1], s[2], s[3], v[0], v[1]))
            t_prev = fr.t
        if stale_start is not None:
            report.live_stale_episodes.append((round(stale_start, 4), round(stale_max, 4)))
    finally:
        await client.close()
        await server.stop()

    report.frames_sent = server.frames_sent
    report.frames_received = client.frames
    report.frame_numbers_in_order = received == [f.frame_number for f in frames]
    report.samples_accepted = client.samples_accepted
    report.samples_rejected = client.samples_rejected
    report.callback_errors = client.callback_errors
    report.dropouts = est.dropouts
    report.longest_gap_s = est.longest_gap_s
    report.resets = est.own.resets

    tr = np.array(trace, dtype=float).reshape(-1, 7)
    report.trace = tr if keep_trace else None
    _, v_rec = rec.horizontal_speed(own)
    if len(v_rec):
        report.rec_speed_p1, report.rec_speed_p50, report.rec_speed_p99 = (
            float(x) for x in np.percentile(v_rec, [1, 50, 99]))
    if len(tr):
        settle = tr[:, 0] >= tr[0, 0] + 0.5  # let the filter's velocity converge
        v_est = np.hypot(tr[settle, 5], tr[settle, 6])
        if len(v_est):
            report.est_speed_p50 = float(np.median(v_est))
            report.est_forward_speed_p50 = float(np.median(tr[settle, 4]))
            ts, vs = _smoothed_recorded_speed(rec, own)
            if len(ts):
                ref = np.interp(tr[settle, 0], ts, vs)
                err = np.abs(v_est - ref)
                report.speed_err_median = float(np.median(err))
                report.speed_err_p95 = float(np.percentile(err, 95))
    return report


def replay_file(path: str, own_body: Optional[str] = None, topics: Optional[Sequence[str]] = None,
                **kw) -> ReplayReport:
    """Read a rosbag2 MCAP and replay it (blocking; runs its own event loop)."""
    rec = read_rosbag_poses(path, topics)
    return asyncio.run(replay_recording(rec, own_body, **kw))


def hil_replay_lab(recording: str, body: Optional[str] = None, topics: Optional[Sequence[str]] = None,
                   as_json: bool = False) -> int:
    """``safetaxi hil replay-lab``: replay a lab recording, print the report; exit status as in the module text."""
    try:
        rec = read_rosbag_poses(recording, topics)
    except ValueError as exc:  # the reader's own checks name the file and the problem
        print(f"safetaxi hil replay-lab: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # whatever a missing, foreign or damaged file makes the MCAP reader raise
        print(f"safetaxi hil replay-lab: {recording}: cannot be read as an MCAP file ({type(exc).__name__}: {exc})",
              file=sys.stderr)
        return 2
    try:
        rep = asyncio.run(replay_recording(rec, body, keep_trace=False))
    except ValueError as exc:  # e.g. --body not in the recording
        print(f"safetaxi hil replay-lab: {exc}", file=sys.stderr)
        return 2
    s = rep.summary()
    if as_json:
        print(json.dumps(s, indent=2))
    else:
        for k, v in s.items():
            print(f"{k:24s} {v}")
    ok = (rep.nonfinite_outputs == 0 and rep.frames_received == rep.frames_published
          and rep.callback_errors == 0)
    return 0 if ok else 1


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.replay_lab", description=__doc__.split("\n")[0])
    ap.add_argument("recording", help="rosbag2 MCAP file with PoseStamped topic(s)")
    ap.add_argument("--body", help="own aircraft body (default: the first pose topic's body)")
    ap.add_argument("--topic", action="append", help="PoseStamped topic (repeatable; default all)")
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    a = ap.parse_args(argv)
    return hil_replay_lab(a.recording, a.body, a.topic, a.json)


if __name__ == "__main__":
    sys.exit(main())
