"""``safetaxi bench companion``: the companion process's numbers (issue 4), committed.

The REAL process (``python -m companion --config FILE``, ``[clock] source =
"monotonic"``: wall time, as on the aircraft) against emulated hardware on
this machine, nothing mocked inside it:

* mocap: ``hil.emulators.qtm_server.QtmServer`` streaming 6D frames at 100 Hz
  in real time (frames published on a fixed 10 ms schedule from the server's
  own thread) to the companion's ``qtm_rt`` client. Bodies: the own aircraft
  ``nv3``, whose published pose follows the cleared route's reference (the
  companion's own ``clearance_plan``), so the MPC tracks a moving state; 3
  other aircraft (``nv2`` taxiing alongside 1 m off the route, ``nv4``
  crossing ahead, ``nv5`` parked) and 2 obstacles (``box1`` 0.9 m beside the
  route, ``box2`` beside the corner), all configured obstacles: with the
  solver's capacity 8 all 5 are D-CBF constraints of every solve (reported:
  bodies per solve and the minimum h);
* actuators: PPM packets to ``hil.emulators.ppm_converter.PtyPpmConverter``'s
  pseudo-terminal; the benchmark reads the pty master itself in a thread and
  stamps every complete 14-byte packet (``time.monotonic()``);
* FC and SOC: signed pymavlink peers (``hil.rigs.companion_rig.Peer``) with 2 Hz
  heartbeats; the SOC uploads a clearance over the mission protocol and
  approves it, so the aircraft is TAXIING for the whole measured window.

Measured (window: ``window_s`` = 20 s of TAXIING, starting 1 s after the
first ``state = taxiing`` telemetry):

* latency, mocap frame in -> actuator packet out. For every PPM packet read
  from the pty: the time since the publish of the most recent mocap frame
  (``recent``). For the control packets only, also the time since the last
  frame published before the control step started (``step``: it includes
  the whole step, solve and all, even when that is longer than a frame
  period, which ``recent`` would hide). A control step's packet: in TAXIING
  each 10 Hz control step (``Companion._drive``) writes exactly one packet
  and logs one flight-log ``/actuators`` record ``{"safe": false}`` stamped
  with the step's start time on the companion's clock, which is
  ``time.monotonic()`` = the same CLOCK_MONOTONIC the benchmark stamps with;
  each packet read in the window is matched to the latest such record at or
  before its read time (one record per packet, checked), and the step's
  start time is that record's time. Publish times are taken just before
  ``QtmServer.publish`` writes the frame to the socket; read times just after
  ``os.read`` returns, so both include the benchmark's own scheduling.
* CPU % of one core of the companion process: ``/proc/PID/stat`` utime +
  stime over the window / window wall time;
* memory: ``VmRSS`` and the peak ``VmHWM`` from ``/proc/PID/status`` at the
  end of the window;
* start-up: process spawn -> first HEARTBEAT from the companion at the SOC
  peer. With a warm compile cache (``$SAFETAXI_CACHE``, default
  ``~/.cache/safetaxi``: the measured run and ``warm_starts`` more starts),
  and, with ``cold_start``, once with an empty temporary cache: the first run
  after an install, which compiles the MPC's native code.

Targets (issue 4): latency p99 <= 20 ms at 10 Hz, CPU <= 25 % of one core,
RSS <= 300 MB; start-up <= 5 s with a warm cache. The latency verdict is
given for the control packets twice: ``recent`` (the definition above) and
the stricter ``step``. The numbers are wall-clock numbers of a shared
machine: the load average at the start is reported with them. Every wait is bounded; every
process, socket, pty, thread and temporary directory is closed, also on error.
"""
from __future__ import annotations

import asyncio
import math
import os
import select
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from safetaxi.wire.mavlink.clearance import ClearanceCodec, TaxiClearance, Waypoint
from safetaxi.wire.mavlink.dialect import (
    COMP_MISSIONPLANNER,
    COMP_ONBOARD_COMPUTER,
    clearance_ack,
    mavlink,
)
from safetaxi.wire.mavlink.mission_transfer import MissionUploader
from safetaxi.wire import ppm

from .core import machine
from .procstat import cpu_seconds, memory_mb

OWN, SYSTEM_ID = "nv3", 3
OBSTACLES = {"nv2": 0.25, "nv4": 0.25, "nv5": 0.25, "box1": 0.3, "box2": 0.3}
RATE_HZ = 100.0
TARGETS = {"latency_p99_ms": 20.0, "cpu_percent": 25.0, "rss_mb": 300.0, "startup_s": 5.0}
# the cleared route: 7 m east, then 3 m north; planned times (s after the epoch)
ROUTE = ((0.0, 0.0, 3.0), (7.0, 0.0, 22.0), (7.0, 3.0, 31.0))
SETTLE_S = 1.0
SPAWN_TIMEOUT_S = 300.0
HEARTBEAT_S = 0.5




def pct(a: list[float] | np.ndarray) -> dict[str, float | int]:
    x = np.asarray(a, float)
    if x.size == 0:
        return {"n": 0, "p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {"n": int(x.size), "p50_ms": float(np.percentile(x, 50)), "p99_ms": float(np.percentile(x, 99)),
            "max_ms": float(x.max())}


# ------------------------------------------------------------------ the scene
class Scene:
    """Poses of every body at monotonic time t (the own body follows ``plan``)."""

    def __init__(self) -> None:
        self.plan: Any = None  # PlannedRoute on the Unix time scale (clock_offset 0)
        self.unix_minus_mono = time.time() - time.monotonic()

    def poses(self, t: float) -> dict[str, Any]:
        from hil.rigs.companion_rig import rotation

        u = t + self.unix_minus_mono
        x, y, th = ROUTE[0][0], ROUTE[0][1], 0.0
        plan = self.plan
        if plan is not None and u >= plan.t_start:
            s = plan.reference.window(u, 0)[0]
            x, y, th = float(s[0]), float(s[1]), float(s[2])
        k = (u % 1000.0)  # the others move on a 1000 s cycle: continuous over a run

        def body(px: float, py: float, theta: float = 0.0) -> tuple:
            return ((px * 1000.0, py * 1000.0, 0.0), rotation(theta))

        return {
            OWN: body(x, y, th),
            "nv2": body(-2.0 + 0.3 * (k % 60.0), -1.0),  # taxiing alongside, 1 m off the route
            "nv4": body(9.5, -8.0 + 0.3 * (k % 60.0), math.pi / 2),  # crossing ahead of the corner
            "nv5": body(-2.0, 2.5, -math.pi / 2),  # parked
            "box1": body(3.0, 0.9),
            "box2": body(7.9, 1.6),
        }


class Pacer:
    """Publishes a frame every 1/rate s on the QTM server's loop; records publish times."""

    def __init__(self, qtm: Any, scene: Scene, rate_hz: float = RATE_HZ) -> None:
        self.qtm, self.scene, self.period = qtm, scene, 1.0 / rate_hz
        self.times: list[float] = []
        self.late = 0  # frames published more than one period after their due time
        self._stop = False
        self._future = asyncio.run_coroutine_threadsafe(self._run(), qtm.loop)

    async def _run(self) -> None:
        server = self.qtm.server
        t0 = time.monotonic()
        k = 0
        while not self._stop:
            k += 1
            due = t0 + k * self.period
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            elif delay < -self.period:
                self.late += 1
            poses = self.scene.poses(time.monotonic())
            t = time.monotonic()
            server.publish(k, int(round(k * self.period * 1e6)), poses)
            self.times.append(t)

    def stop(self) -> None:
        self._stop = True
        try:
            self._future.result(2.0)
        except Exception:
            self._future.cancel()


class PpmTap(threading.Thread):
    """Reads the pty master (what the companion writes) and stamps every packet."""

    def __init__(self, fd: int) -> None:
        super().__init__(daemon=True, name="ppm-tap")
        self.fd = fd
        self.packets: list[tuple[float, tuple[int, ...]]] = []
        self.bad = 0
        self._stop = threading.Event()

    def run(self) -> None:
        parser = ppm.PacketParser()
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self.fd], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not r:
                continue
            try:
                data = os.read(self.fd, 4096)
            except BlockingIOError:
                continue
            except OSError:
                return
            t = time.monotonic()
            for values in parser.feed(data):
                self.packets.append((t, tuple(values)))
        self.bad = parser.bad_checksums if hasattr(parser, "bad_checksums") else 0

    def stop(self) -> None:
        self._stop.set()
        self.join(2.0)


# ------------------------------------------------------------------ the set-up
class Bench:
    """QTM, pty, FC and SOC peers and a config in a temporary directory."""

    def __init__(self) -> None:
        from hil.emulators.ppm_converter import PtyPpmConverter
        from hil.rigs.companion_rig import FC_SYS, Peer, QtmThread, write_config
        from safetaxi.constants import SOC_SYSTEM_ID

        self._parts: list[Any] = []
        self.tmpdir = tempfile.TemporaryDirectory(prefix="safetaxi-bench-companion-")
        try:
            self.tmp = Path(self.tmpdir.name)
            self.scene = Scene()
            self.qtm = self._own(QtmThread([OWN, *OBSTACLES], frequency_hz=RATE_HZ))
            self.pacer = self._own(Pacer(self.qtm, self.scene))
            self.pty = self._own(PtyPpmConverter(now=time.monotonic))
            self.tap = self._own(PpmTap(self.pty.fileno()))
            self.tap.start()
            self.fc = self._own(Peer("fc", FC_SYS, 1))
            self.soc = self._own(Peer("soc", SOC_SYSTEM_ID, COMP_MISSIONPLANNER))
            self.cfg = write_config(self.tmp, name=OWN, system_id=SYSTEM_ID, fc_port=self.fc.port,
                                    soc_port=self.soc.port, qtm_port=self.qtm.port, ppm_dev=self.pty.device,
                                    clock="monotonic", obstacles=OBSTACLES,
                                    overrides={"aircraft": {"radius": 0.2},
                                               "failsafe": {"step_deadline_s": 0.1}})
        except BaseException:
            self.close()
            raise
        self._next_hb = 0.0
        self.hooks: list[Callable[[], None]] = []

    def _own(self, part: Any) -> Any:
        self._parts.append(part)
        return part

    def pump(self, until: Callable[[], bool], timeout: float) -> bool:
        """Serve the FC / SOC peers (drain, 2 Hz heartbeats, hooks) until ``until()`` (bounded)."""
        from hil.rigs.companion_rig import fc_heartbeat, soc_heartbeat

        end = time.monotonic() + timeout
        while True:
            if until():
                return True
            now = time.monotonic()
            if now >= end:
                return False
            if now >= self._next_hb:
                self._next_hb = now + HEARTBEAT_S
                if self.fc.conn.clients:
                    self.fc.send(fc_heartbeat())
                if self.soc.conn.clients:
                    self.soc.send(soc_heartbeat())
            r, _, _ = select.select([self.fc.fileno(), self.soc.fileno()], [], [],
                                    max(0.0, min(0.01, end - now)))
            self.fc.drain()
            self.soc.drain()
            for hook in list(self.hooks):
                hook()

    def heartbeats_since(self, n: int) -> list[float]:
        return [t for m, t in zip(self.soc.got[n:], self.soc.times[n:])
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == SYSTEM_ID
                and m.get_srcComponent() == COMP_ONBOARD_COMPUTER]

    def states_since(self, n: int) -> list[tuple[float, float]]:
        return [(t, m.value) for m, t in zip(self.soc.got[n:], self.soc.times[n:])
                if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "state"]

    def spawn(self, env: dict[str, str] | None = None, tag: str = "run") -> tuple[Any, float, int]:
        """Start the companion; returns (process, start-up s, SOC message index at spawn)."""
        from hil.rigs.companion_rig import CompanionProcess

        n = len(self.soc.got)
        proc = CompanionProcess(self.cfg, self.tmp, self.tmp / f"stderr-{tag}.txt", env=env)
        self._parts.append(proc)
        # bounded; generous because a cold compile cache means compiling the MPC first
        ok = self.pump(lambda: bool(self.heartbeats_since(n)) or proc.poll() is not None, SPAWN_TIMEOUT_S)
        if not ok or proc.poll() is not None:
            raise RuntimeError(f"companion sent no heartbeat (exit {proc.poll()}):\n{proc.stderr_text()[-3000:]}")
        return proc, self.heartbeats_since(n)[0] - proc.t_spawn, n

    def stop(self, proc: Any) -> int:
        """SIGTERM while serving the peers (bounded)."""
        import signal as _signal

        if proc.poll() is None:
            proc.proc.send_signal(_signal.SIGTERM)
        self.pump(lambda: proc.poll() is not None, 15.0)
        rc = proc.terminate(1.0)
        self.soc.forget_clients()
        self.fc.forget_clients()
        return rc

    def close(self) -> None:
        for part in reversed(self._parts):
            try:
                if isinstance(part, (Pacer, PpmTap)):
                    part.stop()
                else:
                    part.close()
            except Exception:
                pass
        self._parts.clear()
        self.tmpdir.cleanup()


def _cache_files() -> set[str]:
    from safetaxi.core.mpc_functions import cache_dir

    d = cache_dir()
    return {p.name for p in d.glob("*.so")} if d.is_dir() else set()


def _read_log(tmp: Path) -> dict[str, list[tuple[float, dict]]]:
    import json

    from safetaxi.files.flightlog import read_messages

    out: dict[str, list[tuple[float, dict]]] = {"/actuators": [], "/controller": []}
    for path in sorted((tmp / "log").glob("*.mcap")):
        for _s, ch, m in read_messages(str(path)):
            if ch.topic in out:
                out[ch.topic].append((m.log_time / 1e9, json.loads(m.data)))
    for v in out.values():
        v.sort(key=lambda r: r[0])
    return out


# ------------------------------------------------------------------ the run
def _measured_run(b: Bench, window_s: float) -> dict:
    from companion.config import load_config
    from companion.runtime import clearance_plan

    cache_before = _cache_files()
    proc, startup_s, n0 = b.spawn(tag="measured")
    compiled = bool(_cache_files() - cache_before)
    try:
        if not b.pump(lambda: any(v == 1.0 for _t, v in b.states_since(n0)), 30.0):
            raise RuntimeError("companion never became ready (mocap):\n" + proc.stderr_text()[-3000:])
        # clearance: the route starts 3 s from now; the SOC uploads it and approves it
        cfg = load_config(b.cfg)
        epoch = time.time()
        c = TaxiClearance(SYSTEM_ID, 1, epoch, tuple(Waypoint(e, n, t) for e, n, t in ROUTE))
        b.scene.plan = clearance_plan(cfg, c, 0.0)
        up = MissionUploader(ClearanceCodec(cfg.geo).encode(c), target_system=SYSTEM_ID,
                             target_component=COMP_ONBOARD_COMPUTER, timeout=0.5)
        for m in up.start(time.monotonic()):
            b.soc.send(m)
        seen = [len(b.soc.got)]

        def feed() -> None:
            for m in b.soc.got[seen[0]:]:
                for out in up.handle(m, time.monotonic()):
                    b.soc.send(out)
            seen[0] = len(b.soc.got)
            for out in up.poll(time.monotonic()):
                b.soc.send(out)

        b.hooks.append(feed)
        try:
            if not b.pump(lambda: up.done or up.failed, 10.0) or not up.done:
                raise RuntimeError(f"clearance upload failed: {up.error}")
        finally:
            b.hooks.remove(feed)
        if not b.pump(lambda: any(v == 2.0 for _t, v in b.states_since(n0)), 5.0):
            raise RuntimeError("companion did not report the clearance")
        b.soc.send(clearance_ack(mavlink.MAV_RESULT_ACCEPTED, target_system=SYSTEM_ID,
                                 target_component=COMP_ONBOARD_COMPUTER, validity_s=60))
        if not b.pump(lambda: any(v == 3.0 for _t, v in b.states_since(n0)), ROUTE[0][2] + 5.0):
            raise RuntimeError("companion never started taxiing:\n" + proc.stderr_text()[-3000:])
        t_taxi = next(t for t, v in b.states_since(n0) if v == 3.0)
        b.pump(lambda: time.monotonic() >= t_taxi + SETTLE_S, SETTLE_S + 1.0)
        w0, cpu0 = time.monotonic(), cpu_seconds(proc.pid)
        n_w0 = len(b.soc.got)
        b.pump(lambda: time.monotonic() >= w0 + window_s, window_s + 1.0)
        w1, cpu1 = time.monotonic(), cpu_seconds(proc.pid)
        mem = memory_mb(proc.pid)
        states = [v for _t, v in b.states_since(n_w0)]
        rej = [m.value for m in b.soc.got[n_w0:] if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "sig_rej"]
    finally:
        rc = b.stop(proc)
    stderr = proc.stderr_text()
    log = _read_log(b.tmp)

    # ---- latency
    pub = np.asarray(b.pacer.times, float)
    packets = list(b.tap.packets)

    def recent_ms(t: float) -> float | None:
        i = int(np.searchsorted(pub, t, side="right")) - 1
        return float(t - pub[i]) * 1e3 if i >= 0 else None

    first_pub = pub[0] if pub.size else math.inf
    all_recent = [r for t, _v in packets if t >= first_pub and (r := recent_ms(t)) is not None]
    acts = [(t, rec) for t, rec in log["/actuators"] if not rec.get("safe")]
    act_t = np.array([t for t, _r in acts])
    ctl_recent, ctl_step, matched, to_step, step_to_out = [], [], [], [], []
    throttles = []
    for t, values in packets:
        if not (w0 <= t <= w1):
            continue
        j = int(np.searchsorted(act_t, t, side="right")) - 1
        if j < 0 or t - act_t[j] > 0.1:  # no control step record: not a control packet
            continue
        matched.append(j)
        t_step = act_t[j]
        i = int(np.searchsorted(pub, t_step, side="right")) - 1
        ctl_step.append(float(t - pub[i]) * 1e3)
        to_step.append(float(t_step - pub[i]) * 1e3)
        step_to_out.append(float(t - t_step) * 1e3)
        ctl_recent.append(recent_ms(t))
        throttles.append(values[0])
    one_to_one = len(matched) == len(set(matched))
    in_window = [r for t, r in log["/controller"] if w0 - 0.1 <= t <= w1]
    solve = [r["solve_ms"] for r in in_window if r.get("solve_ms") is not None]
    step = [r["step_ms"] for r in in_window if r.get("step_ms") is not None]
    n_obs = [len(r["obstacles"]) for r in in_window]
    min_h = [r["min_h"] for r in in_window if r.get("min_h") is not None]
    sources: dict[str, int] = {}
    for r in in_window:
        sources[r["source"]] = sources.get(r["source"], 0) + 1
    intervals = np.diff([pk[0] for pk in packets if w0 <= pk[0] <= w1]) * 1e3
    return {
        "startup_s": startup_s,
        "startup_compiled": compiled,
        "exit_code": rc,
        "window_s": w1 - w0,
        "states_in_window": sorted(set(states)),
        "latency_all_packets": pct(all_recent),
        "latency_control_recent": pct(ctl_recent),
        "latency_control_step": pct(ctl_step),
        "frame_to_step_start": pct(to_step),
        "step_start_to_packet": pct(step_to_out),
        "control_packets": len(ctl_step),
        "packets_in_window": sum(1 for t, _v in packets if w0 <= t <= w1),
        "control_records_in_window": int(np.sum((act_t >= w0 - 0.1) & (act_t <= w1))),
        "one_packet_per_step": one_to_one,
        "packet_interval_ms": {"median": float(np.median(intervals)) if intervals.size else math.nan,
                               "max": float(intervals.max()) if intervals.size else math.nan},
        "throttle_us": {"min": min(throttles, default=0), "max": max(throttles, default=0)},
        "frames_published": len(pub),
        "frames_late": b.pacer.late,
        "cpu_percent": 100.0 * (cpu1 - cpu0) / (w1 - w0),
        "rss_mb": mem.get("VmRSS", math.nan),
        "peak_rss_mb": mem.get("VmHWM", math.nan),
        "solve_ms": pct(solve),
        "step_ms": pct(step),
        "obstacles_per_solve": {"min": min(n_obs, default=0), "max": max(n_obs, default=0)},
        "min_h_m2": min(min_h) if min_h else math.nan,
        "sources": sources,
        "signing_rejections": rej[-1] if rej else 0.0,
        "stderr_errors": [ln for ln in stderr.splitlines() if " ERROR " in ln][:5],
    }


def _startup_only(b: Bench, env: dict[str, str] | None, tag: str) -> dict:
    before = _cache_files() if env is None else set()
    proc, s, _n = b.spawn(env=env, tag=tag)
    compiled = bool(_cache_files() - before) if env is None else True
    rc = b.stop(proc)
    return {"startup_s": s, "compiled": compiled, "exit_code": rc}


def run(window_s: float = 20.0, warm_starts: int = 2, cold_start: bool = True) -> dict:
    """Run the benchmark; returns the numbers and a ``text`` report."""
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)  # the benchmark's threads stamp times: keep GIL hand-offs short
    load = os.getloadavg()
    b = None
    cold_dir = None
    try:
        b = Bench()
        cold = None
        if cold_start:
            cold_dir = tempfile.mkdtemp(prefix="safetaxi-cold-cache-")
            env = dict(os.environ, SAFETAXI_CACHE=cold_dir)
            cold = _startup_only(b, env, "cold")
        measured = _measured_run(b, window_s)
        warm = [_startup_only(b, None, f"warm{i}") for i in range(warm_starts)]
    finally:
        if b is not None:
            b.close()
        sys.setswitchinterval(old_switch)
        if cold_dir is not None:
            shutil.rmtree(cold_dir, ignore_errors=True)
    warm_values = [w["startup_s"] for w in warm if not w["compiled"]]
    if not measured["startup_compiled"]:
        warm_values.append(measured["startup_s"])
    report = {
        "machine": machine(),
        "load_average": load,
        "rate_hz": RATE_HZ,
        "bodies": {"own": OWN, "others": OBSTACLES},
        **measured,
        "startup_warm_s": {"runs": warm_values, "max": max(warm_values) if warm_values else math.nan},
        "startup_cold_s": cold["startup_s"] if cold else None,
        "targets": TARGETS,
    }
    report["pass"] = {
        "latency_p99": bool(report["latency_control_recent"]["p99_ms"] <= TARGETS["latency_p99_ms"]),
        "latency_p99_step": bool(report["latency_control_step"]["p99_ms"] <= TARGETS["latency_p99_ms"]),
        "cpu": bool(report["cpu_percent"] <= TARGETS["cpu_percent"]),
        "rss": bool(report["peak_rss_mb"] <= TARGETS["rss_mb"]),
        "startup": bool(report["startup_warm_s"]["max"] <= TARGETS["startup_s"]),
        "taxiing_throughout": report["states_in_window"] == [3.0],
    }
    report["text"] = _text(report)
    return report


def _lat(name: str, d: dict) -> str:
    return (f"  {name:<44} n={d['n']:>5}  p50 {d['p50_ms']:6.2f}  p99 {d['p99_ms']:6.2f}  "
            f"max {d['max_ms']:6.2f} ms")


def _text(r: dict) -> str:
    ok = lambda b: "OK" if b else "MISSED"  # noqa: E731
    t = r["targets"]
    lines = [
        "safetaxi bench companion: the real companion process, monotonic (wall) clock",
        f"machine: {r['machine']}; load average at start {', '.join(f'{x:.2f}' for x in r['load_average'])}",
        f"mocap: QtmServer 6D at {r['rate_hz']:.0f} Hz real time ({r['frames_published']} frames, "
        f"{r['frames_late']} late > 1 period); own body {r['bodies']['own']} following its reference; "
        f"tracked: {', '.join(r['bodies']['others'])}",
        f"window: {r['window_s']:.1f} s while TAXIING (states seen: {r['states_in_window']}); "
        f"PPM packets {r['packets_in_window']}, control packets {r['control_packets']} "
        f"(control-step records {r['control_records_in_window']}, one packet per step: {r['one_packet_per_step']}), "
        f"packet interval median {r['packet_interval_ms']['median']:.1f} ms, max {r['packet_interval_ms']['max']:.1f} ms; "
        f"throttle {r['throttle_us']['min']}..{r['throttle_us']['max']} us",
        f"MPC: {r['obstacles_per_solve']['min']}..{r['obstacles_per_solve']['max']} bodies as D-CBF "
        f"constraints per solve, min h {r['min_h_m2']:.3f} m^2, sources {r['sources']}",
        "latency, mocap frame publish -> PPM packet read:",
        _lat("every packet (since the most recent frame)", r["latency_all_packets"]),
        _lat("control packets (since the most recent frame)", r["latency_control_recent"])
        + f"   target p99 <= {t['latency_p99_ms']:.0f} ms: {ok(r['pass']['latency_p99'])}",
        _lat("control packets (since the step's last frame)", r["latency_control_step"])
        + f"   (stricter) target: {ok(r['pass']['latency_p99_step'])}",
        _lat("  = that frame -> step start", r["frame_to_step_start"]),
        _lat("  + step start -> packet read", r["step_start_to_packet"]),
        _lat("solve (companion's own timing)", r["solve_ms"]),
        _lat("control step (companion's own timing)", r["step_ms"]),
        f"CPU: {r['cpu_percent']:.1f} % of one core (utime+stime over the window)"
        f"   target <= {t['cpu_percent']:.0f} %: {ok(r['pass']['cpu'])}",
        f"memory: VmRSS {r['rss_mb']:.1f} MB, peak VmHWM {r['peak_rss_mb']:.1f} MB"
        f"   target <= {t['rss_mb']:.0f} MB: {ok(r['pass']['rss'])}",
        "start-up (spawn -> first heartbeat): warm cache "
        + ", ".join(f"{s:.2f}" for s in r["startup_warm_s"]["runs"])
        + f" s (max {r['startup_warm_s']['max']:.2f} s)   target <= {t['startup_s']:.0f} s: {ok(r['pass']['startup'])}",
    ]
    if r["startup_cold_s"] is not None:
        lines.append(f"  first run (empty compile cache, compiles the MPC): {r['startup_cold_s']:.2f} s")
    if r["startup_compiled"]:
        lines.append(f"  the measured run compiled into the default cache: its start-up {r['startup_s']:.2f} s is a first run")
    lines.append(f"exit code after SIGTERM: {r['exit_code']}; signing rejections: {r['signing_rejections']:.0f}")
    if r["stderr_errors"]:
        lines.append("companion errors: " + " | ".join(r["stderr_errors"]))
    return "\n".join(lines)


__all__ = ["run"]
