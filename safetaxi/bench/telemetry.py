"""``safetaxi bench telemetry``: the companion's stream rates against their configured rates.

The real companion process on the monotonic clock (``hil.rigs.lab_rig.LabRig``: the QTM emulator
at 100 Hz, the ArduPilot Rover emulator, the real SOC with a GCS output), for each configuration
of (``[telemetry] rate_hz``, ``odometry_hz``) in :data:`CONFIGS`. Counted where they arrive:

* ODOMETRY at the autopilot emulator (configured ``odometry_hz``);
* GLOBAL_POSITION_INT, ATTITUDE, LOCAL_POSITION_NED and NAMED_VALUE_FLOAT ``state`` of the
  companion (component 191) at a GCS on the SOC's GCS output (configured ``rate_hz``), and its
  HEARTBEAT (1 Hz);

after :data:`WARM_UP_S`, over ``seconds``. Rate = (n - 1) / (last - first arrival), on the
receiver's monotonic clock; error = rate / configured - 1. Pass: every |error| <= 2 %.
"""
from __future__ import annotations

import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

CONFIGS = ((10.0, 30.0), (20.0, 50.0))
WARM_UP_S = 3.0
TOLERANCE = 0.02
STREAMS = ("GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED", "state", "HEARTBEAT")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rate(times: list[float]) -> float:
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) >= 2 and times[-1] > times[0] else 0.0


def measure(rate_hz: float, odometry_hz: float, seconds: float) -> dict[str, Any]:
    from hil.rigs.lab_rig import LabRig
    from safetaxi.wire.mavlink.dialect import COMP_ONBOARD_COMPUTER, mavutil
    from safetaxi.wire.mavlink.telemetry import text_of

    port = _free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    arrivals: dict[str, list[float]] = {k: [] for k in (*STREAMS, "ODOMETRY")}
    stop = threading.Event()
    measuring = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            m = gcs.recv_match(blocking=True, timeout=0.1)
            if m is None or not measuring.is_set() or m.get_srcComponent() != COMP_ONBOARD_COMPUTER:
                continue
            t = time.monotonic()
            kind = m.get_type()
            if kind == "NAMED_VALUE_FLOAT":
                kind = text_of(m.name)
            if kind in arrivals:
                arrivals[kind].append(t)

    with tempfile.TemporaryDirectory(prefix="safetaxi-bench-telemetry-") as tmp:
        rig = LabRig(Path(tmp), soc_gcs_ports=(port,), telemetry_hz=rate_hz, odometry_hz=odometry_hz)
        th = threading.Thread(target=listen, daemon=True)
        try:
            rig.start()
            th.start()
            time.sleep(WARM_UP_S)  # a benchmark: the companion settles before the count starts
            odo_counted = rig.fc.stats.odometry
            measuring.set()
            t0 = time.monotonic()
            time.sleep(seconds)
            measuring.clear()
            odo = rig.fc.stats.odometry - odo_counted
            span = time.monotonic() - t0
        finally:
            stop.set()
            th.join(5)
            rig.close()
            gcs.close()
    want = {k: (1.0 if k == "HEARTBEAT" else rate_hz) for k in STREAMS}
    rows = {k: {"configured_hz": want[k], "measured_hz": round(_rate(arrivals[k]), 3), "n": len(arrivals[k])}
            for k in STREAMS}
    # ODOMETRY counted by the autopilot emulator (its own arrival clock is the harness step, 5 ms)
    rows["ODOMETRY"] = {"configured_hz": odometry_hz, "measured_hz": round(odo / span, 3), "n": odo}
    for r in rows.values():
        r["error_pct"] = round(100.0 * (r["measured_hz"] / r["configured_hz"] - 1.0), 2)
    return {"rate_hz": rate_hz, "odometry_hz": odometry_hz, "seconds": round(span, 2), "streams": rows}


def run(seconds: float = 20.0) -> dict[str, Any]:
    results = [measure(r, o, seconds) for r, o in CONFIGS]
    worst = max(abs(s["error_pct"]) for res in results for s in res["streams"].values())
    lines = ["telemetry rates, the real companion on the monotonic clock (counted at the receivers)",
             f"{'config':>16} {'stream':>20} {'configured':>10} {'measured':>9} {'error %':>8}"]
    for res in results:
        cfg = f"{res['rate_hz']:g} / {res['odometry_hz']:g} Hz"
        for name, s in res["streams"].items():
            lines.append(f"{cfg:>16} {name:>20} {s['configured_hz']:>10.3f} {s['measured_hz']:>9.3f} "
                         f"{s['error_pct']:>8.2f}")
    ok = worst <= 100 * TOLERANCE
    lines.append(f"worst |error| {worst:.2f} % ({'within' if ok else 'OUTSIDE'} {100 * TOLERANCE:g} %)")
    return {"results": results, "worst_error_pct": worst, "ok": ok, "text": "\n".join(lines)}


__all__ = ["run", "measure", "CONFIGS"]
