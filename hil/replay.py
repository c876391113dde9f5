"""``safetaxi hil replay RECORDING.mcap``: the exact companion, open loop, against a recording.

    from hil.replay import load_recording, replay
    report = replay(load_recording("fixtures/recordings/paper_intersection.mcap"))

What runs
---------
One ``python -m companion`` per recorded aircraft, started exactly as the
harness starts it (:func:`hil.processes.start_companion`: the same generated
config from the recording's scenario text, lockstep clock, its HIL test key).
Its inputs are the recording's, at their recorded simulation times, on real
sockets and ptys:

* mocap: every ``/mocap/qtm`` frame (frame number, QTM timestamp, the float32
  values that were on the wire) through the real QTM emulator
  (:class:`hil.emulators.qtm_server.QtmServer`) into the companion's qtm-rt client;
* MAVLink: the bytes the FC emulator and the operator (the SOC) sent to it
  (``/mavlink/<id>/<link>/to_companion``), each from a UDP socket on the port
  its ``links.fc`` / ``links.soc`` point at, to the address the companion
  sends from (learnt from its first datagram, as the emulators do);
* its PPM converter on a pty (:class:`hil.actuator_port.ActuatorPort`), read after
  every tick as the harness reads it.

No plant: the replay is open loop. The companion's outputs are compared, not
fed back, so once it diverges the rest of its run diverges too; what matters
is *where* it starts.

Signed packets. The recorded packets carry signatures made with the HIL test
key (:func:`hil.scenario_run.hil_signing_key`, from the scenario's seed) at
timestamps of the recording's wall clock. Each one is first checked against
that key (a recording whose signatures do not verify is refused), then its
signature block is re-made with the same key at ``timestamp + shift``, one
constant shift that maps the earliest recorded timestamp to the replay's
wall clock: pymavlink refuses a new stream more than 60 s behind its own
timestamp, which the companion takes from the wall clock. Order and spacing of
every stream's timestamps are kept, so replay protection sees what it saw.

Comparison (:func:`compare`), per aircraft, packet by packet in order: the
n-th replayed packet against the n-th recorded one. A packet is within
tolerance when every channel is within ``tolerance_us`` (default
:data:`TOLERANCE_US` = 2 us) and it was read at most one harness tick
(:data:`TIME_TOLERANCE_US` = 10 ms) from the recorded time. Why these: the
converter's pulse widths are whole microseconds, so the same computation gives
the same numbers and a replay on the machine that recorded gives a deviation of
0; 2 us leaves room for a last-bit floating-point difference (another CPU or
libm) flipping a rounding by one unit, and is below a hobby servo's dead band,
so anything beyond it is a behaviour change. One tick in time because the pty
may hand a packet over just after the tick it was written in; a control step
is ten ticks, so a packet of another control step still fails. A missing or
extra packet is a divergence at its index.

Exit status (:func:`hil_replay`): 0 every aircraft within tolerance, 1
diverged (or the companion failed), 2 a bad or unsupported file (not MCAP,
truncated, no SAFE-TAXI HIL run metadata, another format version, signatures
that do not verify) -- one line on stderr, no traceback.
"""
from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import shutil
import socket
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from safetaxi.core.scenario import Scenario
from safetaxi.files.results import RunResult
from safetaxi.files.scenario_file import parse_scenario
from safetaxi.wire.lockstep import LockstepDriver
from safetaxi.wire.mavlink.signing import unix_to_signing_timestamp

from .actuator_port import ActuatorPort
from .ports import free_udp_port
from .processes import (STARTUP_TIMEOUT_S, TICK_TIMEOUT_S, HarnessError, start_companion,
                        stop_companions)
from .recording import FORMAT, LINKS, META_RESULT, META_RUN, PPM_CHANNELS, VERSION, packet_info, read_metadata
from .scenario_run import CompanionSetup, hil_signing_key
from .scratch import scratch_dir

TOLERANCE_US = 2
TIME_TOLERANCE_US = 10_000  # one harness tick
MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(ValueError):
    """The file is not a replayable SAFE-TAXI HIL recording (one-line reason)."""


@dataclass
class Recording:
    path: Path
    run: dict[str, Any]
    scenario: Scenario
    #: tick -> (QTM frame number, QTM timestamp us, poses {body: (position_mm, rotation)}; occluded ones absent)
    frames: dict[int, list[tuple[int, int, dict[str, Any]]]]  # tick -> frames delivered before its TICK
    #: (aircraft, link) -> [(tick, raw packet)] the peer sent to the companion, in recorded order
    inputs: dict[tuple[str, str], list[tuple[int, bytes]]]
    #: aircraft -> [(sim time us, pulse widths)] the companion wrote
    ppm: dict[str, list[tuple[int, tuple[int, ...]]]]
    last_k: int
    result: Optional[RunResult] = None  # the recorded run's

    @property
    def t0_us(self) -> int:
        return int(self.run["t0_us"])

    @property
    def tick_us(self) -> int:
        return int(self.run["tick_us"])

    def scenario_time(self, t_us: int) -> float:
        return (t_us - self.t0_us - int(self.run["epoch_k"]) * self.tick_us) / 1e6


# ====================================================================== reading
def _tick_of(rec_run: dict, log_time_ns: int, topic: str) -> int:
    t_us, rest = divmod(int(log_time_ns), 1000)
    k, off = divmod(t_us - int(rec_run["t0_us"]), int(rec_run["tick_us"]))
    if rest or off or k < 0:
        raise RecordingError(f"{topic}: log time {log_time_ns} ns is not on the recording's tick grid")
    return k


def _verify(raw: bytes, key: bytes, where: str) -> None:
    if not packet_info(raw)["signed"]:
        return
    if len(raw) < 13 + 12 or not hmac.compare_digest(hashlib.sha256(key + raw[:-6]).digest()[:6], raw[-6:]):
        raise RecordingError(f"{where}: a signed packet does not verify with the aircraft's HIL test key "
                             f"(hil_signing_key of the recorded scenario's seed): not replayable")


def load_recording(path: str | Path) -> Recording:
    """Read and check a recording (:class:`RecordingError` with a one-line reason if it cannot be replayed)."""
    from mcap.reader import make_reader

    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"{p}: no such file")
    with open(p, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise RecordingError(f"{p}: not an MCAP file (no MCAP magic)")
    try:
        with open(p, "rb") as f:
            reader = make_reader(f)
            if reader.get_summary() is None:
                raise RecordingError(f"{p}: MCAP without a summary section (truncated, or never finished)")
            run = read_metadata(reader, META_RUN)
            if run is None:
                raise RecordingError(f"{p}: not a SAFE-TAXI HIL recording (no {META_RUN!r} metadata)")
            if run.get("format") != FORMAT or run.get("version") != VERSION:
                raise RecordingError(f"{p}: unsupported recording format {run.get('format')!r} version "
                                     f"{run.get('version')!r} (this replay reads {FORMAT!r} version {VERSION})")
            stored = read_metadata(reader, META_RESULT)
            result = RunResult.from_json(stored) if stored is not None else None
            scenario = parse_scenario(tomllib.loads(run["scenario_text"]), f"{p}:{run['scenario_file']}")
            ids = [a["id"] for a in run["aircraft"]]
            if ids != [a.id for a in scenario.aircraft]:
                raise RecordingError(f"{p}: recorded aircraft {ids} are not the scenario's")
            bodies = set(run["bodies"])
            frames: dict[int, list[tuple[int, int, dict[str, Any]]]] = {}
            inputs: dict[tuple[str, str], list[tuple[int, bytes]]] = {(a, l): [] for a in ids for l in LINKS}
            ppm: dict[str, list[tuple[int, tuple[int, ...]]]] = {a: [] for a in ids}
            keys = {a: hil_signing_key(scenario.seed, a) for a in ids}
            topics = ["/mocap/qtm"] + [f"/mavlink/{a}/{l}/to_companion" for a in ids for l in LINKS] \
                + [f"/ppm/{a}/packets" for a in ids]
            last_k = 0
            for _schema, ch, m in reader.iter_messages(topics=topics, log_time_order=False):
                k = _tick_of(run, m.log_time, ch.topic)
                last_k = max(last_k, k)
                d = json.loads(m.data)
                if ch.topic == "/mocap/qtm":
                    unknown = set(d["bodies"]) - bodies
                    if unknown:
                        raise RecordingError(f"{p}: /mocap/qtm: bodies {sorted(unknown)} are not the run's")
                    poses = {name: (tuple(float(v) for v in b["position_mm"]),
                                    tuple(tuple(float(v) for v in row) for row in b["rotation"]))
                             for name, b in d["bodies"].items() if b is not None}
                    frames.setdefault(k, []).append((int(d["frame"]), int(d["timestamp_us"]), poses))
                elif ch.topic.startswith("/ppm/"):
                    ppm[ch.topic.split("/")[2]].append((m.log_time // 1000, tuple(int(v) for v in d["values_us"])))
                else:
                    _, _, aid, link, _ = ch.topic.split("/")
                    raw = bytes.fromhex(d["hex"])
                    _verify(raw, keys[aid], f"{p}: {ch.topic} at {m.log_time} ns")
                    inputs[(aid, link)].append((k, raw))
    except RecordingError:
        raise
    except Exception as exc:  # whatever a damaged file makes the reader or the decoding raise
        raise RecordingError(f"{p}: damaged or truncated recording ({type(exc).__name__}: {exc})") from None
    if not frames:
        raise RecordingError(f"{p}: no /mocap/qtm frames: nothing to replay")
    return Recording(p, run, scenario, frames, inputs, ppm, last_k, result)


# ====================================================================== the peers
class _ReplayPeer:
    """A UDP socket on the port a companion link points at; sends recorded packets back
    to the address the companion sends from (known after its first datagram)."""

    def __init__(self, key: bytes) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.key = key
        self.addr: Optional[tuple[str, int]] = None
        self.received = 0
        self.sent = 0
        self.undelivered = 0

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def drain(self) -> None:
        while True:
            try:
                _data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable after the companion stopped
                return
            self.addr = addr
            self.received += 1

    def deliver(self, raw: bytes, shift: int) -> None:
        if self.addr is None:
            self.undelivered += 1
            return
        if packet_info(raw)["signed"]:
            ts = int.from_bytes(raw[-12:-6], "little") + shift
            body = raw[:-12] + ts.to_bytes(6, "little")
            raw = body + hashlib.sha256(self.key + body).digest()[:6]
        try:
            self.sock.sendto(raw, self.addr)
            self.sent += 1
        except OSError:
            self.undelivered += 1

    def close(self) -> None:
        self.sock.close()


def _signing_shift(rec: Recording) -> int:
    """One shift for every recorded signing timestamp: the earliest one -> the wall clock now."""
    stamps = [int.from_bytes(raw[-12:-6], "little") for pkts in rec.inputs.values() for _k, raw in pkts
              if packet_info(raw)["signed"]]
    return unix_to_signing_timestamp(time.time()) - min(stamps) if stamps else 0


# ====================================================================== replay
@dataclass
class _Aircraft:
    spec: Any
    system_id: int
    key: bytes
    ppm: Any = None
    peers: dict[str, _ReplayPeer] = field(default_factory=dict)
    comp: Any = None


class _ReplayRun:
    """The recorded aircraft's companions, open loop, tick by tick (module text)."""

    def __init__(self, rec: Recording, keep_dir: Optional[Path]) -> None:
        from hil.emulators.qtm_server import QtmServer

        self.rec = rec
        self.k = 0
        self.tmp = scratch_dir("safetaxi-replay-", keep_dir)
        self.keep = keep_dir is not None
        self.qtm = QtmServer("127.0.0.1", 0, list(rec.run["bodies"]),
                             frequency_hz=float(rec.run.get("mocap_hz", 100.0)), hold_frames=True)
        self.lockstep = LockstepDriver()
        self.craft: dict[str, _Aircraft] = {}
        self.shift = 0  # of the recorded signing timestamps, known once every companion started
        self.ppm_late = 0
        self.wall0 = time.monotonic()

    def now(self) -> float:
        return (self.rec.t0_us + self.k * self.rec.tick_us) / 1e6

    async def start(self) -> None:
        """The QTM emulator and one companion per recorded aircraft, as the harness starts them."""
        rec, sc = self.rec, self.rec.scenario
        await self.qtm.start()
        await self.lockstep.open()
        sysids = {a["id"]: int(a["system_id"]) for a in rec.run["aircraft"]}
        for spec in sc.aircraft:
            a = self.craft[spec.id] = _Aircraft(spec, sysids[spec.id], hil_signing_key(sc.seed, spec.id))
            a.ppm = ActuatorPort(self.now)
            a.peers = {link: _ReplayPeer(a.key) for link in LINKS}
            d = self.tmp / spec.id
            d.mkdir()
            setup = CompanionSetup(spec, a.system_id, a.peers["fc"].port, a.peers["soc"].port, self.qtm.port,
                                   a.ppm.device, free_udp_port(), d, d / "signing.key")
            a.comp = start_companion(sc, setup, a.key)
        self.lockstep.members = [a.comp.addr for a in self.craft.values()]

    def _alive(self) -> None:
        for a in self.craft.values():
            if a.comp.proc.poll() is not None:
                raise HarnessError(f"companion {a.spec.id} exited with {a.comp.proc.returncode}:\n"
                                   + a.comp.stderr_tail())

    async def _wait_streaming(self) -> None:
        """As the harness: every companion streams mocap before time moves on."""
        end = time.monotonic() + STARTUP_TIMEOUT_S
        while self.qtm.streaming_client_count < len(self.craft):
            self._alive()
            if time.monotonic() > end:
                raise HarnessError(f"only {self.qtm.streaming_client_count} of {len(self.craft)} companions "
                                   "streamed mocap")
            await asyncio.sleep(0.02)

    def _inputs(self, pending: dict[tuple[str, str], list[tuple[int, bytes]]]) -> list[tuple[str, int]]:
        """This tick's recorded mocap frames and MAVLink packets, to the companions; the
        companions sent MAVLink (the harness's idle-tick rule: they, and the due ones, get the TICK)."""
        for frame, ts, poses in sorted(self.rec.frames.get(self.k, ()), key=lambda f: f[0]):
            self.qtm.publish(frame, ts, poses)
        woken = []
        for aid, a in self.craft.items():
            for link in LINKS:
                peer, queue = a.peers[link], pending[(aid, link)]
                peer.drain()
                sent = peer.sent
                while queue and queue[-1][0] == self.k:
                    peer.deliver(queue.pop()[1], self.shift)
                if peer.sent != sent and a.comp.addr not in woken:
                    woken.append(a.comp.addr)
        return woken

    async def run(self) -> dict[str, Any]:
        """Every recorded tick; the companions' outputs and the replay's counts."""
        rec = self.rec
        pending = {key: list(reversed(pkts)) for key, pkts in rec.inputs.items()}  # pop() = next in order
        wall_start = self.wall0
        for k in range(rec.last_k + 1):
            self.k = k  # the clock of the converters' firmware (now())
            woken = self._inputs(pending)
            if self.lockstep.targets(rec.t0_us + k * rec.tick_us, woken):
                self.qtm.flush()
            await self.lockstep.tick(rec.t0_us + k * rec.tick_us, STARTUP_TIMEOUT_S if k == 0 else TICK_TIMEOUT_S,
                                     on_wait=self._alive, wake=woken)
            control_tick = k % 10 == 0  # the companions' 0.1 s control grid from T0, as in the harness
            for a in self.craft.values():
                if not a.ppm.collect(control_tick and k > 0):
                    self.ppm_late += 1
            if k == 0:
                await self._wait_streaming()
                self.shift = _signing_shift(rec)  # after every companion took its signing timestamp
                wall_start = time.monotonic()
        wall_end = time.monotonic()
        codes = await stop_companions([a.comp for a in self.craft.values()])
        peers = [p for a in self.craft.values() for p in a.peers.values()]
        return {
            "replayed": {aid: [(int(round(t * 1e6)), v) for t, v, _u in a.ppm.parser_packets]
                         for aid, a in self.craft.items()},
            "inputs": {"mocap_frames": sum(len(f) for f in rec.frames.values()),
                       "mocap_frames_sent": self.qtm.frames_sent,
                       "mavlink_packets": sum(len(v) for v in rec.inputs.values()),
                       "mavlink_sent": sum(p.sent for p in peers),
                       "mavlink_undelivered": sum(p.undelivered for p in peers)},
            "ticks": rec.last_k + 1, "ppm_late_reads": self.ppm_late, "companion_exit_codes": codes,
            "wall_s": {"startup": round(wall_start - self.wall0, 2), "run": round(wall_end - wall_start, 2)},
        }

    async def close(self) -> None:
        for a in self.craft.values():
            if a.comp is not None:
                a.comp.close()
            for obj in (a.ppm, *a.peers.values()):
                if obj is not None:
                    try:
                        obj.close()
                    except Exception:
                        pass
        self.lockstep.close()
        try:
            await asyncio.wait_for(self.qtm.stop(), 5)
        except Exception:
            pass
        if not self.keep:
            shutil.rmtree(self.tmp, ignore_errors=True)


async def _replay(rec: Recording, keep_dir: Optional[Path]) -> dict[str, Any]:
    run = _ReplayRun(rec, keep_dir)
    try:
        await run.start()
        return await run.run()
    finally:
        await run.close()


# ====================================================================== comparison
def compare(recorded: list[tuple[int, tuple[int, ...]]], replayed: list[tuple[int, tuple[int, ...]]],
            rec: Recording, tolerance_us: int = TOLERANCE_US,
            time_tolerance_us: int = TIME_TOLERANCE_US) -> dict[str, Any]:
    """One aircraft's PPM packets, in order (criteria: module text)."""
    n = min(len(recorded), len(replayed))
    first: Optional[dict[str, Any]] = None
    max_dev, max_dt, beyond = 0, 0, 0
    for i in range(n):
        (tr, vr), (tp, vp) = recorded[i], replayed[i]
        devs = [abs(a - b) for a, b in zip(vr, vp)]
        dev, dt = max(devs), abs(tp - tr)
        max_dev, max_dt = max(max_dev, dev), max(max_dt, dt)
        if dev > tolerance_us or dt > time_tolerance_us or len(vr) != len(vp):
            beyond += 1
            if first is None:
                ch = max(range(len(devs)), key=lambda c: devs[c])
                first = {"index": i, "t_scenario_s": round(rec.scenario_time(tr), 3),
                         "t_replayed_s": round(rec.scenario_time(tp), 3),
                         "channel": PPM_CHANNELS[ch] if ch < len(PPM_CHANNELS) else str(ch),
                         "recorded_us": vr[ch], "replayed_us": vp[ch], "recorded": list(vr), "replayed": list(vp)}
    if first is None and len(recorded) != len(replayed):
        longer, what = (recorded, "missing in the replay") if len(recorded) > n else (replayed, "extra in the replay")
        first = {"index": n, "t_scenario_s": round(rec.scenario_time(longer[n][0]), 3), "what": what,
                 "values": list(longer[n][1])}
    return {"packets_recorded": len(recorded), "packets_replayed": len(replayed), "compared": n,
            "max_abs_dev_us": max_dev, "beyond_tolerance": beyond, "max_time_offset_ms": max_dt / 1000,
            "first_divergence": first}


def replay(rec: Recording, tolerance_us: int = TOLERANCE_US, keep_dir: Optional[str | Path] = None) -> dict[str, Any]:
    """Replay a loaded recording and compare (blocking); the report dict."""
    wall0 = time.monotonic()
    out = asyncio.run(_replay(rec, Path(keep_dir) if keep_dir else None))
    aircraft = {aid: compare(rec.ppm[aid], out["replayed"][aid], rec, tolerance_us) for aid in rec.ppm}
    undelivered = out["inputs"]["mavlink_undelivered"]
    ok = all(a["first_divergence"] is None for a in aircraft.values()) and undelivered == 0
    return {"recording": str(rec.path), "scenario": rec.scenario.name, "method": rec.run["method"],
            "tolerance_us": tolerance_us, "time_tolerance_ms": TIME_TOLERANCE_US / 1000,
            "sim_time_s": round(out["ticks"] * rec.tick_us / 1e6, 2), "ok": ok, "aircraft": aircraft,
            "inputs": out["inputs"], "ppm_late_reads": out["ppm_late_reads"],
            "companion_exit_codes": out["companion_exit_codes"],
            "wall_s": {**out["wall_s"], "total": round(time.monotonic() - wall0, 2)}}


def hil_replay(recording: str, tolerance_us: int = TOLERANCE_US, as_json: bool = False) -> int:
    """``safetaxi hil replay``: exit 0 within tolerance, 1 diverged / failed, 2 bad file (module text)."""
    if tolerance_us < 0:
        print(f"safetaxi hil replay: --tolerance-us {tolerance_us}: must be >= 0", file=sys.stderr)
        return 2
    try:
        rec = load_recording(recording)
    except RecordingError as exc:
        print(f"safetaxi hil replay: {exc}", file=sys.stderr)
        return 2
    try:
        report = replay(rec, tolerance_us)
    except KeyboardInterrupt:
        print("safetaxi hil replay: interrupted (everything it started was stopped)", file=sys.stderr)
        return 130
    except Exception as exc:  # the companion failed or hung: a failed replay, not a bad file
        print(f"safetaxi hil replay: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        w = report["wall_s"]
        print(f"{report['recording']}: {report['scenario']} [{report['method']}], {report['sim_time_s']} s "
              f"replayed in {w['total']} s: {'within' if report['ok'] else 'NOT within'} "
              f"{report['tolerance_us']} us / {report['time_tolerance_ms']:g} ms")
        for aid, a in report["aircraft"].items():
            line = (f"  {aid}: {a['compared']} of {a['packets_recorded']} packets compared "
                    f"({a['packets_replayed']} replayed), max |d| {a['max_abs_dev_us']} us, "
                    f"{a['beyond_tolerance']} beyond tolerance")
            f = a["first_divergence"]
            if f is not None:
                if "channel" in f:
                    line += (f"; first divergence at t = {f['t_scenario_s']} s (packet {f['index']}): "
                             f"{f['channel']} recorded {f['recorded_us']} us, replayed {f['replayed_us']} us")
                else:
                    line += f"; first divergence at t = {f['t_scenario_s']} s: packet {f['index']} {f['what']}"
            print(line)
        if report["inputs"]["mavlink_undelivered"]:
            print(f"  {report['inputs']['mavlink_undelivered']} recorded MAVLink packets could not be delivered "
                  "(the companion had not contacted that peer yet)")
    return 0 if report["ok"] else 1


__all__ = ["Recording", "RecordingError", "load_recording", "replay", "compare", "hil_replay",
           "TOLERANCE_US", "TIME_TOLERANCE_US"]
