"""Replay a lab rosbag2 MCAP mocap recording through the QTM emulator into the real
companion process.

The recording (:mod:`hil.rosbag_source`) is streamed, frame by frame with its recorded
frame numbers and QTM timestamps, through a :class:`~hil.emulators.qtm_server.QtmServer`
on an ephemeral port into ``python -m companion`` (the deployment entry point; its
config from the process rig, :func:`hil.rigs.companion_rig.write_config`: the lockstep
clock, this QTM server, a ``null:`` actuator, a SOC link to a rig
:class:`~hil.rigs.companion_rig.Peer`, telemetry at ``TELEMETRY_HZ`` so that every tick
reports). The recording's own body is the companion's aircraft; every other recorded
body is one of its obstacles.

Simulated time, lockstep: 10 ms ticks from ``SIM_START_US``; recording time 0 is the
first tick after the companion streams mocap. Each frame is published before the first
TICK at or after its recorded time, so the companion's step at that tick has it, as on
the aircraft; a recorded dropout is seen live as a growing age of the estimate. No
wall-clock pacing: a 30 s recording replays in seconds, deterministically.

The report (:class:`ReplayReport`) is built from what the companion itself output:

* its flight log: ``/mocap`` (every frame it received, in its order), ``/status`` every
  tick (``mocap_frame``: the newest frame in the estimate; ``mocap_age_s``: the
  estimate's age, for the stale episodes, each from the recording time of its newest
  frame; the last one's sample counters, dropouts, longest gap and resets);
* its telemetry to the SOC peer every tick: ``LOCAL_POSITION_NED`` (position and
  velocity, NED) and ``ATTITUDE`` (yaw), checked for finiteness; the trace has one row
  per frame that was the newest at a tick, at that frame's recording time (the
  estimate is held at its last sample), and gives the speed statistics against the
  recording's own.

CLI (exit 0: every frame arrived and no output was ever non-finite; 1: not so, or the
companion failed; 2: the file cannot be read as a PoseStamped rosbag2 MCAP)::

    safetaxi hil replay-lab RECORDING.mcap [--body cub1] [--topic /cub1/pose] [--json]
    python -m hil.replay_lab RECORDING.mcap [--body cub1] [--topic /cub1/pose] [--json]
"""
from __future__ import annotations

import argparse
import asyncio
import json
import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from hil.emulators.qtm_server import QtmServer
from hil.ports import free_udp_port
from hil.processes import STARTUP_TIMEOUT_S, TICK_TIMEOUT_S, HarnessError
from hil.rigs.companion_rig import CompanionProcess, Peer, write_config
from hil.rosbag_source import ReplayFrame, RosbagPoses, read_rosbag_poses
from hil.scratch import scratch_dir
from safetaxi.constants import HIL_TICK_US, SIM_START_US, SOC_SYSTEM_ID
from safetaxi.files.flightlog import read_messages
from safetaxi.wire.lockstep import LockstepDriver
from safetaxi.wire.mavlink.dialect import COMP_MISSIONPLANNER

__all__ = ["ReplayReport", "replay_recording", "replay_file", "hil_replay_lab", "main"]

GAP_S = 0.05  # a longer interval between samples is a dropout (the companion estimator's gap_s)
TELEMETRY_HZ = 200.0  # above the 100 Hz tick rate: one telemetry set and one /status every tick
SYSTEM_ID = 1
SETTLE_S = 0.5  # the filter's velocity converges within this of the first sample


@dataclass
class ReplayReport:
    """What the companion made of a replayed recording."""

    path: str
    own_body: str
    bodies: list[str]
    duration_s: float
    frames_published: int = 0
    frames_sent: int = 0  # by the server
    frames_received: int = 0  # by the companion (its /mocap log)
    frame_numbers_in_order: bool = True
    samples_accepted: int = 0
    samples_rejected: int = 0
    callback_errors: int = 0
    dropouts: int = 0  # estimator: intervals > GAP_S
    longest_gap_s: float = 0.0
    resets: int = 0
    recorded_gaps: list = field(default_factory=list)  # [(t_s, gap_s)] > GAP_S, from the bag
    live_stale_episodes: list = field(default_factory=list)  # [(t_start_s, max_age_s)] age > stale_s
    max_age_s: float = 0.0
    outputs_checked: int = 0  # ticks the companion reported an estimate at
    nonfinite_outputs: int = 0
    # speeds (m/s): estimator horizontal |v|, estimator forward speed, recording finite differences
    est_speed_p50: float = math.nan
    est_forward_speed_p50: float = math.nan
    rec_speed_p1: float = math.nan
    rec_speed_p50: float = math.nan
    rec_speed_p99: float = math.nan
    speed_err_median: float = math.nan  # |est |v| - rec smoothed speed| at frame times
    speed_err_p95: float = math.nan
    # per-frame trace: t_s (recording time), px, py, theta, v_fwd, vx, vy (ENU)
    trace: Optional[np.ndarray] = None

    def summary(self) -> dict:
        d = asdict(self)
        d.pop("trace")
        return d


@dataclass
class _Telemetry:
    """One tick's telemetry: ENU position, velocity and heading as the companion reported them."""

    k: int
    px: float
    py: float
    vx: float
    vy: float
    theta: float

    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.px, self.py, self.vx, self.vy, self.theta))


@dataclass
class _CompanionOutput:
    telemetry: list[_Telemetry]
    mocap_frames: list[int]  # /mocap, in the order it logged them
    status: dict[int, dict[str, Any]]  # tick -> /status
    frames_sent: int


# ====================================================================== the run
def _telemetry(k: int, msgs: list[Any]) -> Optional[_Telemetry]:
    by_type = {m.get_type(): m for m in msgs}
    lpn, att = by_type.get("LOCAL_POSITION_NED"), by_type.get("ATTITUDE")
    if lpn is None or att is None:
        return None
    # NED -> ENU; yaw clockwise from North -> heading counter-clockwise from East
    theta = math.atan2(math.cos(att.yaw), math.sin(att.yaw))
    return _Telemetry(k, lpn.y, lpn.x, lpn.vy, lpn.vx, theta)


def _read_flight_log(log_dir: Path) -> tuple[list[int], dict[int, dict[str, Any]]]:
    frames: list[int] = []
    status: dict[int, dict[str, Any]] = {}
    for f in sorted(log_dir.glob("*.mcap")):
        for _s, ch, m in read_messages(str(f)):
            if ch.topic == "/mocap":
                frames.append(int(json.loads(m.data)["frame"]))
            elif ch.topic == "/status":
                status[round((m.log_time / 1000 - SIM_START_US) / HIL_TICK_US)] = json.loads(m.data)
    return frames, status


def _start(workdir: Path, own: str, rec: RosbagPoses, qtm: QtmServer, soc: Peer, obstacle_radius_m: float,
           lockstep_port: int) -> CompanionProcess:
    cfg = write_config(workdir, name=own, system_id=SYSTEM_ID, fc_port=None, soc_port=soc.port, qtm_port=qtm.port,
                       ppm_dev="", clock=f"lockstep://127.0.0.1:{lockstep_port}",
                       obstacles={b: obstacle_radius_m for b in rec.bodies if b != own},
                       overrides={"telemetry": {"rate_hz": TELEMETRY_HZ}})
    return CompanionProcess(cfg, workdir, workdir / "stderr.txt")


async def _wait_streaming(qtm: QtmServer, alive: Any) -> None:
    end = time.monotonic() + STARTUP_TIMEOUT_S
    while qtm.streaming_client_count < 1:
        alive()
        if time.monotonic() > end:
            raise HarnessError("the companion never streamed mocap")
        await asyncio.sleep(0.02)


async def _run(rec: RosbagPoses, own: str, frames: list[ReplayFrame], workdir: Path,
               obstacle_radius_m: float) -> _CompanionOutput:
    """The companion through the whole recording, tick by tick; what it output."""
    qtm = QtmServer("127.0.0.1", 0, rec.bodies, frequency_hz=round(rec.nominal_rate_hz()))
    soc = Peer("soc", SOC_SYSTEM_ID, COMP_MISSIONPLANNER)
    port = free_udp_port()
    driver = LockstepDriver([("127.0.0.1", port)])
    proc = None
    try:
        await qtm.start()
        await driver.open()
        proc = _start(workdir, own, rec, qtm, soc, obstacle_radius_m, port)

        def alive() -> None:
            if proc.poll() is not None:
                raise HarnessError(f"the companion exited with {proc.poll()}:\n{proc.stderr_text()[-2000:]}")

        await driver.tick(SIM_START_US, STARTUP_TIMEOUT_S, on_wait=alive)  # start-up before its first DONE
        await _wait_streaming(qtm, alive)
        telemetry = await _stream(frames, qtm, driver, soc, alive)
        code = proc.terminate()  # its shutdown closes the flight log
        if code != 0:
            raise HarnessError(f"the companion exited with {code}:\n{proc.stderr_text()[-2000:]}")
        mocap_frames, status = _read_flight_log(workdir / "log")
        return _CompanionOutput(telemetry, mocap_frames, status, qtm.frames_sent)
    finally:
        if proc is not None:
            proc.close()
        driver.close()
        soc.close()
        try:
            await asyncio.wait_for(qtm.stop(), 5)
        except Exception:
            pass


async def _stream(frames: list[ReplayFrame], qtm: QtmServer, driver: LockstepDriver, soc: Peer,
                  alive: Any) -> list[_Telemetry]:
    """Recording time 0 at tick 1: each frame before the first TICK at or after its time."""
    out: list[_Telemetry] = []
    i, k = 0, 0
    while i < len(frames):
        k += 1
        while i < len(frames) and frames[i].timestamp_us <= (k - 1) * HIL_TICK_US:
            qtm.publish(frames[i].frame_number, frames[i].timestamp_us, frames[i].poses)
            i += 1
        await driver.tick(SIM_START_US + k * HIL_TICK_US, TICK_TIMEOUT_S, on_wait=alive)
        tel = _telemetry(k, soc.drain())  # sent before its DONE: in our socket now
        if tel is not None:
            out.append(tel)
    return out


# ====================================================================== the report
def _stale_episodes(report: ReplayReport, out: _CompanionOutput, frames: list[ReplayFrame], stale_s: float) -> None:
    """The estimate's age every tick: its maximum, and the episodes above ``stale_s``, each
    from the recording time of the estimate's last sample then (its newest frame)."""
    t_of = {f.frame_number: f.t for f in frames}
    start: Optional[float] = None
    peak = 0.0
    for k in sorted(out.status):
        st = out.status[k]
        if st.get("mocap_frame") is None:
            continue  # no estimate yet
        age = st.get("mocap_age_s")
        if age is None:
            report.nonfinite_outputs += 1
            continue
        report.max_age_s = max(report.max_age_s, age)
        if age > stale_s:
            if start is None:
                start, peak = t_of[st["mocap_frame"]], age
            peak = max(peak, age)
        elif start is not None:
            report.live_stale_episodes.append((round(start, 4), round(peak, 4)))
            start = None
    if start is not None:
        report.live_stale_episodes.append((round(start, 4), round(peak, 4)))


def _trace(out: _CompanionOutput, frames: list[ReplayFrame]) -> np.ndarray:
    """One row per frame that was the newest at a tick, at that frame's recording time."""
    t_of = {f.frame_number: f.t for f in frames}
    rows, seen = [], set()
    for tel in out.telemetry:
        fn = out.status.get(tel.k, {}).get("mocap_frame")
        if fn is None or fn in seen or not tel.finite():
            continue
        seen.add(fn)
        v_fwd = tel.vx * math.cos(tel.theta) + tel.vy * math.sin(tel.theta)
        rows.append((t_of[fn], tel.px, tel.py, tel.theta, v_fwd, tel.vx, tel.vy))
    return np.array(rows, dtype=float).reshape(-1, 7)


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


def _speeds(report: ReplayReport, rec: RosbagPoses, own: str, tr: np.ndarray) -> None:
    _, v_rec = rec.horizontal_speed(own)
    if len(v_rec):
        report.rec_speed_p1, report.rec_speed_p50, report.rec_speed_p99 = (
            float(x) for x in np.percentile(v_rec, [1, 50, 99]))
    if not len(tr):
        return
    settle = tr[:, 0] >= tr[0, 0] + SETTLE_S
    v_est = np.hypot(tr[settle, 5], tr[settle, 6])
    if not len(v_est):
        return
    report.est_speed_p50 = float(np.median(v_est))
    report.est_forward_speed_p50 = float(np.median(tr[settle, 4]))
    ts, vs = _smoothed_recorded_speed(rec, own)
    if len(ts):
        err = np.abs(v_est - np.interp(tr[settle, 0], ts, vs))
        report.speed_err_median = float(np.median(err))
        report.speed_err_p95 = float(np.percentile(err, 95))


def _report(rec: RosbagPoses, own: str, frames: list[ReplayFrame], out: _CompanionOutput, stale_s: float,
            keep_trace: bool) -> ReplayReport:
    report = ReplayReport(rec.path, own, list(rec.bodies), rec.duration_s, recorded_gaps=rec.gaps(own, GAP_S))
    report.frames_published = len(frames)
    report.frames_sent = out.frames_sent
    report.frames_received = len(out.mocap_frames)
    report.frame_numbers_in_order = out.mocap_frames == [f.frame_number for f in frames]
    last = out.status[max(out.status)] if out.status else {}
    report.samples_accepted = last.get("mocap_accepted", 0)
    report.samples_rejected = last.get("mocap_rejected", 0)
    report.callback_errors = last.get("mocap_callback_errors", 0)
    report.dropouts = last.get("mocap_dropouts", 0)
    report.longest_gap_s = last.get("mocap_longest_gap_s", 0.0)
    report.resets = last.get("mocap_resets", 0)
    report.outputs_checked = len(out.telemetry)
    report.nonfinite_outputs = sum(1 for tel in out.telemetry if not tel.finite())
    _stale_episodes(report, out, frames, stale_s)
    tr = _trace(out, frames)
    report.trace = tr if keep_trace else None
    _speeds(report, rec, own, tr)
    return report


async def replay_recording(rec: RosbagPoses, own_body: Optional[str] = None, *, obstacle_radius_m: float = 0.5,
                           stale_s: float = 0.1, keep_trace: bool = True,
                           keep_dir: Optional[str | Path] = None) -> ReplayReport:
    """Stream ``rec`` through a QtmServer into the companion process; its report (module text)."""
    if not rec.samples:
        raise ValueError(f"{rec.path}: no pose samples to replay")
    own = own_body or rec.bodies[0]
    if own not in rec.bodies:
        raise ValueError(f"own body {own!r} not in the recording's bodies {rec.bodies}")
    frames = rec.frames()
    workdir = scratch_dir("safetaxi-replay-lab-", keep_dir)
    try:
        out = await _run(rec, own, frames, workdir, obstacle_radius_m)
    finally:
        if keep_dir is None:
            shutil.rmtree(workdir, ignore_errors=True)
    return _report(rec, own, frames, out, stale_s, keep_trace)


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
    except HarnessError as exc:  # the companion failed or hung
        print(f"safetaxi hil replay-lab: {exc}", file=sys.stderr)
        return 1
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
