"""``safetaxi bench soc``: the SOC under fleet load (issue 6), committed.

Target (issue 6): 50 aircraft sending telemetry at 10 Hz, p99 server
processing <= 10 ms per message, console updates >= 5 Hz.

Set-up, all generated in a temporary directory: 50 aircraft ``nv1`` ..
``nv50`` (system ids 1..50), each with its own random 32-byte signing key;
an airport layout of 50 straight 100 m taxiways (25 west-east lanes crossed
by 25 south-north lanes, an intersection at each of the 625 crossings), one
aircraft route per taxiway; a viewer account.

Processes:

* the SOC: ``python -m safetaxi.bench.soc_probe CONFIG STATS`` = the real SOC
  (``soc.app.serve``, its own process) plus read-out of its own
  instrumentation (see ``soc/bench_server.py``);
* the load generator: ``python -m safetaxi.bench.soc generate ...``,
  one UDP socket per aircraft (own source port, as real companions), signed
  MAVLink 2 from system id N, component 191 (with
  ``safetaxi.wire.mavlink.signing.SigningPolicy``, each aircraft's own key) and
  the very messages ``companion.runtime.Companion._telemetry`` builds
  (``companion.links`` builders), one message per datagram as the companion
  sends them: at 10 Hz GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE and
  a NAMED_VALUE_FLOAT of each of ``VALUE_NAMES`` (state, solve_ms, min_h,
  fallbacks, sig_rej, ra_brakes, deadlines, clearance); HEARTBEAT at 1 Hz:
  111 messages/s per aircraft, 5550/s in all. Aircraft are phase-spread over the 100 ms period and move
  along their taxiways at 0.5 m/s;
* this process: a WebSocket client logged in as a viewer (``/api/login``,
  ``/ws``), exactly what the console page opens.

Measured in a ``window_s`` window after ``warmup_s`` (every aircraft must be
on the console before it starts):

* server processing per message: the SOC's own ``processing_ms`` samples
  (``MavlinkEndpoint.datagram_received``: parse + signature + handler, one
  per datagram), p50 / p99 / p99.9 / max. It does NOT include the time a
  datagram waits in the socket buffer while the loop is busy with something
  else, so the event-loop lag (a 20 ms timer's lateness) and the cost of
  each console snapshot are reported beside it;
* message loss: messages sent by the generator (whole run) vs packets the
  SOC accepted (its per-link counters, whole run), plus signing rejections,
  bad data, unknown systems;
* console: ``state`` updates received by the viewer per second, interval
  p50 / p99 / max, snapshot age at receipt (client wall clock - the
  snapshot's ``time``, same machine), message size, aircraft shown;
* CPU % of one core (``/proc/PID/stat`` over the window) and VmRSS / VmHWM of
  the SOC process, and the generator's CPU and schedule lateness (it shares
  the machine).

Every wait is bounded; both child processes are ended (SIGTERM, then
SIGKILL) and the temporary directory removed, also on error.
"""
from __future__ import annotations

import asyncio
import json
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from safetaxi.constants import LAB_ORIGIN
from safetaxi.paths import program_env

from .procstat import cpu_seconds, memory_mb

N_AIRCRAFT = 50
RATE_HZ = 10.0
HEARTBEAT_HZ = 1.0
WARMUP_S = 3.0
WINDOW_S = 20.0
TARGETS = {"processing_p99_ms": 10.0, "console_hz": 5.0}
GEO = (*LAB_ORIGIN, 1.0)
SPEED = 0.5
LANE = 4.0
LENGTH = 100.0
VIEWER = ("viewer", "bench-viewer-pw")
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 20.0


# ------------------------------------------------------------------ helpers


def stats_ms(a: Any) -> dict[str, float | int]:
    x = np.asarray(a, float)
    if x.size == 0:
        return {"n": 0, "p50": math.nan, "p99": math.nan, "p999": math.nan, "max": math.nan}
    return {"n": int(x.size), "p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
            "p999": float(np.percentile(x, 99.9)), "max": float(x.max())}


def udp_drops(port: int) -> int | None:
    """The kernel's drop counter of the UDP socket bound to 127.0.0.1:port (/proc/net/udp), None if not found."""
    want = f"0100007F:{port:04X}"
    try:
        with open("/proc/net/udp") as f:
            next(f)
            for line in f:
                cols = line.split()
                if cols[1] == want:
                    return int(cols[-1])
    except (OSError, StopIteration, ValueError, IndexError):
        return None
    return None


def route_of(i: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """Aircraft i (0-based): lanes 0..24 run west->east at north = 4k, 25..49 south->north at east = 4k+2."""
    k = i % 25
    if i < 25:
        return (0.0, LANE * k), (LENGTH, LANE * k)
    return (LANE * k + 2.0, -2.0), (LANE * k + 2.0, LENGTH - 2.0)


def pose_at(i: int, t: float) -> tuple[float, float, float, float, float, float]:
    """(east, north, theta, v, ve, vn) at t s: back and forth along the route at SPEED."""
    (x0, y0), (x1, y1) = route_of(i)
    span = math.hypot(x1 - x0, y1 - y0)
    s = (SPEED * t + 7.0 * i) % (2 * span)
    ux, uy = (x1 - x0) / span, (y1 - y0) / span
    if s > span:  # on the way back
        s, ux, uy, x0, y0 = s - span, -ux, -uy, x1, y1
    return (x0 + s * ux, y0 + s * uy, math.atan2(uy, ux), SPEED, SPEED * ux, SPEED * uy)


def write_setup(tmp: Path) -> tuple[Path, dict[int, str]]:
    from safetaxi.core.mpc import MpcParams
    from safetaxi.core.scenario import AircraftSpec, Intersection, PlannerParams
    from safetaxi.files.accounts import add_account
    from safetaxi.files.scenario_file import ControllerTable
    from safetaxi.files.soc_config import MapSource, loopback_config
    from safetaxi.files.toml_write import dumps
    from safetaxi.wire.mavlink.clearance import GeoReference
    from soc.layout import AirportFile, AirportTable, Taxiway

    keys: dict[int, str] = {}
    aircraft = []
    for i in range(N_AIRCRAFT):
        sysid = i + 1
        key = os.urandom(32).hex()
        keys[sysid] = key
        kf = tmp / f"nv{sysid}.key"
        kf.write_text(key + "\n")
        os.chmod(kf, 0o600)
        aircraft.append((f"nv{sysid}", sysid, kf.name))
    add_account(tmp / "accounts.json", VIEWER[0], "viewer", VIEWER[1])
    airport = AirportFile(
        airport=AirportTable("bench_grid_50"), planner=PlannerParams(delta_t_safe=4.0, accel=0.5),
        controller=ControllerTable(MpcParams(phi_max=math.pi / 6, d_safe=0.35, v_max=1.0)),
        taxiway=tuple(Taxiway(f"T{i + 1}", route_of(i)) for i in range(N_AIRCRAFT)),
        intersection=tuple(Intersection(f"X{r}_{c}", (LANE * c + 2.0, LANE * r), 1.5)
                           for r in range(25) for c in range(25)),
        route=tuple(AircraftSpec(f"nv{i + 1}", 1 + i % 3, 0.5, 0.5, 0.25, route_of(i)) for i in range(N_AIRCRAFT)))
    (tmp / "airport.toml").write_text(dumps(airport))
    cfg = tmp / "soc.toml"
    cfg.write_text(dumps(loopback_config(aircraft, geo=GeoReference(*GEO), map=MapSource(airport=Path("airport.toml")),
                                             database=Path("audit.sqlite"))))
    return cfg, keys


def generate(port: int, keys_file: str, duration: float, out_file: str) -> int:
    from safetaxi.wire.mavlink.telemetry import (VALUE_NAMES, attitude, global_position_int, heartbeat, local_position_ned,
                                                 named_value_float)
    from safetaxi.wire.mavlink.clearance import GeoReference
    from safetaxi.wire.mavlink.dialect import COMP_ONBOARD_COMPUTER, mavlink
    from safetaxi.wire.mavlink.signing import SigningPolicy
    from safetaxi.wire.mavlink.dialect import TaxiState

    keys = {int(k): bytes.fromhex(v) for k, v in json.loads(Path(keys_file).read_text()).items()}
    geo = GeoReference(*GEO)
    state_code = TaxiState.TAXIING.code
    period = 1.0 / RATE_HZ

    class Writer:
        def __init__(self, sock: socket.socket) -> None:
            self.sock, self.errors = sock, 0

        def write(self, buf: bytes) -> None:
            try:
                self.sock.send(bytes(buf))
            except OSError:
                self.errors += 1

    ac = []
    for n, (sysid, key) in enumerate(sorted(keys.items())):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.connect(("127.0.0.1", port))
        sock.setblocking(False)
        w = Writer(sock)
        mav = mavlink.MAVLink(w, srcSystem=sysid, srcComponent=COMP_ONBOARD_COMPUTER)
        SigningPolicy(key, link_name=f"bench-aircraft-{sysid}").attach_mav(mav)
        ac.append({"i": n, "sysid": sysid, "sock": sock, "w": w, "mav": mav, "sent": 0,
                   "next": n * period / len(keys), "next_hb": n * (1.0 / HEARTBEAT_HZ) / len(keys)})
    t0 = time.monotonic()
    lateness: list[float] = []
    cpu0 = time.process_time()
    while True:
        now = time.monotonic() - t0
        if now >= duration:
            break
        for a in ac:
            if now >= a["next_hb"]:
                a["next_hb"] += 1.0 / HEARTBEAT_HZ
                a["mav"].send(heartbeat(state_code, moving=True, failsafe=False))
                a["sent"] += 1
            if now >= a["next"]:
                lateness.append((now - a["next"]) * 1000.0)
                a["next"] += period
                e, nn, th, v, ve, vn = pose_at(a["i"], now)
                x = np.array([e, nn, th, v])
                vel = np.array([ve, vn])
                ms = int(now * 1000)
                mav = a["mav"]
                mav.send(global_position_int(ms, geo, x, vel))
                mav.send(local_position_ned(ms, x, vel))
                mav.send(attitude(ms, th))
                for name in VALUE_NAMES:
                    mav.send(named_value_float(ms, name, {"state": float(state_code), "solve_ms": 1.5}.get(name, 0.0)))
                a["sent"] += 3 + len(VALUE_NAMES)
            try:  # drain the SOC's heartbeats
                while True:
                    a["sock"].recv(4096)
            except OSError:
                pass
        nxt = min(min(a["next"], a["next_hb"]) for a in ac)
        delay = nxt - (time.monotonic() - t0)
        if delay > 0:
            time.sleep(delay)
    wall = time.monotonic() - t0
    cpu = time.process_time() - cpu0
    result = {"duration_s": wall, "cpu_percent": 100.0 * cpu / wall,
              "sent": {str(a["sysid"]): a["sent"] for a in ac},
              "send_errors": sum(a["w"].errors for a in ac),
              "lateness_ms": stats_ms(lateness)}
    for a in ac:
        a["sock"].close()
    Path(out_file).write_text(json.dumps(result))
    return 0


# ------------------------------------------------------------------ the viewer
async def viewer(base: str, started: asyncio.Event, window: dict[str, float], stop: asyncio.Event,
                 ready_n: int) -> dict[str, Any]:
    import aiohttp

    recv: list[tuple[float, float, int, int]] = []  # (monotonic, snapshot age s, bytes, aircraft with position)
    async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
        async with s.post(base + "api/login", json={"username": VIEWER[0], "password": VIEWER[1]}) as r:
            if r.status != 200:
                raise RuntimeError(f"viewer login failed: HTTP {r.status}")
            role = (await r.json())["role"]
        async with s.ws_connect(base + "ws", timeout=10.0) as ws:
            while not stop.is_set():
                try:
                    msg = await asyncio.wait_for(ws.receive(), 1.0)
                except TimeoutError:
                    continue
                if msg.type != aiohttp.WSMsgType.TEXT:
                    break
                t, wall = time.monotonic(), time.time()
                d = json.loads(msg.data)
                if d.get("type") != "state":
                    continue
                st = d["state"]
                shown = sum(1 for a in st["aircraft"] if a["position"] is not None
                            and a["health"]["link_ok"])
                if not started.is_set() and shown >= ready_n:
                    started.set()
                if "start" in window and t >= window["start"] and ("end" not in window or t <= window["end"]):
                    recv.append((t, wall - float(st["time"]), len(msg.data), shown))
    return {"role": role, "samples": recv}


# ------------------------------------------------------------------ orchestration
def _spawn(args: list[str], cwd: Path) -> subprocess.Popen:
    env = program_env()
    return subprocess.Popen([sys.executable, *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _stop(p: subprocess.Popen | None, timeout: float = STOP_TIMEOUT_S) -> None:
    if p is None or p.poll() is not None:
        return
    try:
        p.send_signal(signal.SIGTERM)
        p.wait(timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(5)


def _read_banner(p: subprocess.Popen, timeout: float) -> tuple[str, int]:
    end = time.monotonic() + timeout
    buf = ""
    assert p.stdout is not None
    while time.monotonic() < end:
        if p.poll() is not None:
            raise RuntimeError(f"the SOC exited with {p.returncode}: {p.stderr.read() if p.stderr else ''}")
        r, _, _ = select.select([p.stdout], [], [], 0.2)
        if r:
            line = p.stdout.readline()
            buf += line
            if line.startswith("SOC console:"):
                parts = line.split()
                return parts[2], int(parts[parts.index("port") + 1])
    raise RuntimeError(f"the SOC did not start within {timeout:.0f} s: {buf!r}")


def run(*, window_s: float = WINDOW_S, warmup_s: float = WARMUP_S) -> dict[str, Any]:
    from .core import machine

    n_aircraft = N_AIRCRAFT
    tmp = Path(tempfile.mkdtemp(prefix="safetaxi-bench-soc-"))
    soc = gen = None
    try:
        cfg, keys = write_setup(tmp)
        (tmp / "keys.json").write_text(json.dumps({str(k): v for k, v in keys.items()}))
        load_start = os.getloadavg()
        soc = _spawn(["-m", "safetaxi.bench.soc_probe", str(cfg), str(tmp / "soc-stats.json")], tmp)
        base, port = _read_banner(soc, START_TIMEOUT_S)
        gen_duration = warmup_s + window_s + 0.3
        gen = _spawn(["-m", "safetaxi.bench.soc", "generate", str(port), str(tmp / "keys.json"),
                      f"{gen_duration}", str(tmp / "gen-stats.json")], tmp)
        gen_t0 = time.monotonic()
        measured = asyncio.run(_measure(soc, gen, base, gen_t0, warmup_s, window_s, n_aircraft))
        try:
            gen.wait(gen_duration + 30.0)
        except subprocess.TimeoutExpired:
            raise RuntimeError("the load generator did not finish in time") from None
        if gen.returncode != 0:
            raise RuntimeError(f"the load generator failed: {gen.stderr.read() if gen.stderr else ''}")
        time.sleep(0.3)  # the last datagrams in flight
        measured["kernel_drops"] = udp_drops(port)
        _stop(soc)
        if soc.returncode not in (0, None):
            raise RuntimeError(f"the SOC exited with {soc.returncode}: {soc.stderr.read() if soc.stderr else ''}")
        server = json.loads((tmp / "soc-stats.json").read_text())
        g = json.loads((tmp / "gen-stats.json").read_text())
        return _report(server, g, measured, load_start, machine(), n_aircraft, window_s)
    finally:
        _stop(gen)
        _stop(soc)
        shutil.rmtree(tmp, ignore_errors=True)


async def _measure(soc: subprocess.Popen, gen: subprocess.Popen, base: str, gen_t0: float, warmup_s: float,
                   window_s: float, n: int) -> dict[str, Any]:
    started, stop = asyncio.Event(), asyncio.Event()
    window: dict[str, float] = {}
    task = asyncio.ensure_future(viewer(base, started, window, stop, n))
    try:
        try:
            await asyncio.wait_for(started.wait(), 30.0)
        except TimeoutError:
            raise RuntimeError("not every aircraft appeared on the console within 30 s") from None
        await asyncio.sleep(max(0.0, gen_t0 + warmup_s - time.monotonic()))
        if gen.poll() is not None:
            raise RuntimeError("the load generator stopped early")
        os.kill(soc.pid, signal.SIGUSR1)
        cpu0, t0 = cpu_seconds(soc.pid), time.monotonic()
        window["start"] = t0
        await asyncio.sleep(window_s)
        window["end"] = time.monotonic()
        cpu1 = cpu_seconds(soc.pid)
        mem = memory_mb(soc.pid)
        stop.set()
        res = await asyncio.wait_for(task, 10.0)
    finally:
        stop.set()
        if not task.done():
            task.cancel()
    wall = window["end"] - window["start"]
    return {"cpu_percent": 100.0 * (cpu1 - cpu0) / wall, "mem": mem, "window_s": wall,
            "viewer": res}


def _report(server: dict[str, Any], g: dict[str, Any], m: dict[str, Any], load_start: tuple, mach: str,
            n: int, window_s: float) -> dict[str, Any]:
    proc = stats_ms(server["processing_ms"])
    snap = stats_ms(server["snapshot_ms"])
    lag = stats_ms(server["loop_lag_ms"])
    pers = stats_ms(server["persist_ms"])
    slow_persist = [(round(a, 1), round(v, 1)) for a, v in zip(server["persist_at_s"], server["persist_ms"]) if v > 20.0]
    lag_arr = np.asarray(server["loop_lag_ms"], float)
    lag_over = int((lag_arr > TARGETS["processing_p99_ms"]).sum())
    sent = sum(g["sent"].values())
    links_end = server["end"]["links"]
    accepted = sum(v["received"] for v in links_end.values())
    rejected = sum(v["rejected"] for v in links_end.values())
    bad = sum(v["bad_data"] for v in links_end.values())
    lost_per = {s: g["sent"][s] - links_end[s]["received"] for s in g["sent"]}
    w_dgrams = server["end"]["datagrams"] - server["start"]["datagrams"]
    samples = m["viewer"]["samples"]
    t = np.array([s[0] for s in samples])
    iv = np.diff(t) * 1000.0 if t.size > 1 else np.array([])
    rate = (t.size - 1) / (t[-1] - t[0]) if t.size > 1 else 0.0
    age = stats_ms([s[1] * 1000.0 for s in samples])
    size = float(np.mean([s[2] for s in samples])) / 1024.0 if samples else math.nan
    shown_min = min((s[3] for s in samples), default=0)
    ivs = stats_ms(iv)
    ok_proc = proc["p99"] <= TARGETS["processing_p99_ms"]
    ok_console = rate >= TARGETS["console_hz"]
    loss = (sent - accepted) / sent if sent else math.nan
    from safetaxi.wire.mavlink.telemetry import VALUE_NAMES

    rep: dict[str, Any] = {
        "machine": mach, "load_average_at_start": list(load_start),
        "aircraft": n, "telemetry_hz": RATE_HZ, "messages_per_s_offered": n * (3 + len(VALUE_NAMES)) * RATE_HZ + n * HEARTBEAT_HZ,
        "window_s": m["window_s"],
        "server_processing_ms": proc, "window_datagrams": w_dgrams,
        "window_datagrams_per_s": w_dgrams / server["window_s"] if server.get("window_s") else math.nan,
        "snapshot_ms": snap, "loop_lag_ms": lag, "loop_lag_over_10ms": lag_over, "persist_ms": pers,
        "slow_persists_at_s_ms": slow_persist,
        "messages": {"sent": sent, "accepted": accepted, "lost": sent - accepted, "loss_fraction": loss,
                     "max_lost_one_aircraft": max(lost_per.values()) if lost_per else 0,
                     "signing_rejected": rejected, "bad_data": bad,
                     "unknown_system": server["end"]["unknown"], "garbage": server["end"]["garbage"],
                     "generator_send_errors": g["send_errors"], "kernel_udp_drops": m.get("kernel_drops")},
        "console": {"viewer_role": m["viewer"]["role"], "updates": int(t.size), "updates_per_s": rate,
                    "interval_ms": ivs, "snapshot_age_ms": age, "mean_message_kib": size,
                    "min_aircraft_shown": shown_min},
        "soc_process": {"cpu_percent_one_core": m["cpu_percent"], "rss_mb": m["mem"].get("VmRSS"),
                        "peak_rss_mb": m["mem"].get("VmHWM")},
        "generator": {"cpu_percent_one_core": g["cpu_percent"], "lateness_ms": g["lateness_ms"],
                      "duration_s": g["duration_s"]},
        "targets": TARGETS, "pass": {"processing_p99": ok_proc, "console_rate": ok_console},
    }
    f = lambda v: "nan" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"
    lines = [
        f"SOC benchmark (issue 6): {n} aircraft, signed MAVLink 2 telemetry at {RATE_HZ:.0f} Hz over UDP loopback",
        f"  machine: {mach}; load average at start {load_start[0]:.2f} {load_start[1]:.2f} {load_start[2]:.2f}",
        f"  offered load: {rep['messages_per_s_offered']:.0f} messages/s (one message per datagram: per aircraft "
        f"10/tick x {RATE_HZ:.0f} Hz + HEARTBEAT 1 Hz); window {m['window_s']:.1f} s after {WARMUP_S:.0f} s warm-up",
        f"  received in window: {w_dgrams} datagrams ({rep['window_datagrams_per_s']:.0f}/s)",
        "",
        "server processing per message (SOC's own MavlinkEndpoint.processing_ms: parse + signature + handler)",
        f"  n {proc['n']}  p50 {f(proc['p50'])} ms  p99 {f(proc['p99'])} ms  p99.9 {f(proc['p999'])} ms  "
        f"max {f(proc['max'])} ms   target p99 <= {TARGETS['processing_p99_ms']:.0f} ms: {'PASS' if ok_proc else 'FAIL'}",
        f"  not included above: event-loop lag (20 ms timer lateness) p50 {f(lag['p50'])} p99 {f(lag['p99'])} "
        f"max {f(lag['max'])} ms; console snapshot build p50 {f(snap['p50'])} p99 {f(snap['p99'])} "
        f"max {f(snap['max'])} ms (n {snap['n']})",
        f"  loop lag samples > {TARGETS['processing_p99_ms']:.0f} ms: {lag_over} of {lag['n']}; signing-state persist "
        f"(tick, 1 Hz) p50 {f(pers['p50'])} max {f(pers['max'])} ms; persists > 20 ms at (s, ms): {slow_persist}",
        "",
        "messages (whole run, generator sent vs SOC accepted)",
        f"  sent {sent}  accepted {accepted}  lost {sent - accepted} ({100 * loss:.3f} %)  "
        f"signing rejected {rejected}  bad data {bad}  unknown system {server['end']['unknown']}  "
        f"send errors {g['send_errors']}  kernel UDP drops at the SOC socket {m.get('kernel_drops')}",
        "",
        f"console (WebSocket client logged in as {m['viewer']['role']}, state updates in the window)",
        f"  {t.size} updates = {rate:.2f} /s   interval p50 {f(ivs['p50'])} p99 {f(ivs['p99'])} max {f(ivs['max'])} ms"
        f"   target >= {TARGETS['console_hz']:.0f} Hz: {'PASS' if ok_console else 'FAIL'}",
        f"  snapshot age at receipt p50 {f(age['p50'])} p99 {f(age['p99'])} max {f(age['max'])} ms; "
        f"mean message {size:.1f} KiB; aircraft shown (position + link ok) min {shown_min}/{n}",
        "",
        f"SOC process: CPU {m['cpu_percent']:.1f} % of one core, RSS {f(m['mem'].get('VmRSS'))} MB "
        f"(peak {f(m['mem'].get('VmHWM'))} MB)",
        f"load generator (same machine): CPU {g['cpu_percent']:.1f} % of one core, schedule lateness "
        f"p50 {f(g['lateness_ms']['p50'])} p99 {f(g['lateness_ms']['p99'])} max {f(g['lateness_ms']['max'])} ms",
    ]
    rep["text"] = "\n".join(lines)
    return rep


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "generate":
        sys.exit(generate(int(sys.argv[2]), sys.argv[3], float(sys.argv[4]), sys.argv[5]))
    if len(sys.argv) == 1:
        print(run()["text"])
        sys.exit(0)
    print("usage: python -m safetaxi.bench.soc [generate PORT KEYS_JSON DURATION OUT_JSON]", file=sys.stderr)
    sys.exit(2)
