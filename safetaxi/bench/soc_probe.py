"""The real SOC process with its benchmark instrumentation read out (``safetaxi bench soc``).

``python -m safetaxi.bench.soc_probe CONFIG STATS_JSON`` runs exactly what
``python -m soc CONFIG`` runs (:func:`soc.app.serve`: endpoint, planner,
web console, audit trail in one asyncio loop) and adds, without changing any
of it:

* the endpoint's own per-datagram processing times
  (``MavlinkEndpoint.processing_ms``: parse + signature check + handler, one
  sample per datagram that held an accepted packet), kept without the
  endpoint's 20000-sample cap;
* the time of every console snapshot (``SocCore.snapshot``, what each
  WebSocket update serialises), wrapped on the instance;
* the event-loop lag: how late a 20 ms ``asyncio.sleep`` wakes up (what a
  datagram waiting in the socket buffer would also wait), with the time of
  each sample;
* the time of every ``MavlinkEndpoint.persist`` call (the tick's signing
  state persistence), wrapped on the instance.

SIGUSR1 starts the measured window (samples and counters so far are dropped);
SIGTERM / SIGINT stop the SOC as usual, then the window's numbers are written
to STATS_JSON.
"""
from __future__ import annotations

from safetaxi.threads import limit_blas_threads

limit_blas_threads()  # an entry point of its own (python -m): before anything imports numpy

import asyncio  # noqa: E402
import collections  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from soc.app import serve  # noqa: E402
from soc.config import FormatError, load_config  # noqa: E402

LAG_PERIOD_S = 0.02


class Probe:
    def __init__(self) -> None:
        self.soc: Any = None
        self.window_start: float | None = None
        self.base: dict[str, Any] = {}
        self.snapshot_ms: list[float] = []
        self.lag_ms: list[float] = []
        self.lag_at: list[float] = []
        self.persist_ms: list[float] = []
        self.persist_at: list[float] = []
        self._lag_task: asyncio.Task | None = None

    def counters(self) -> dict[str, Any]:
        ep = self.soc.core.endpoint
        return {"datagrams": ep.datagrams, "garbage": ep.garbage, "unknown": sum(ep.unknown_system.values()),
                "links": {str(s): {"received": l.received, "bad_data": l.bad_data,
                                   "rejected": l.policy.stats.total_rejected}
                          for s, l in ep.links.items()}}

    def ready(self, soc: Any) -> None:
        self.soc = soc
        soc.core.endpoint.processing_ms = collections.deque()  # unbounded for the run
        orig = soc.core.snapshot

        def timed_snapshot() -> Any:
            t0 = time.perf_counter()
            try:
                return orig()
            finally:
                if self.window_start is not None:
                    self.snapshot_ms.append((time.perf_counter() - t0) * 1000.0)

        soc.core.snapshot = timed_snapshot
        orig_persist = soc.core.endpoint.persist

        def timed_persist(now: float) -> None:
            t0 = time.perf_counter()
            try:
                orig_persist(now)
            finally:
                if self.window_start is not None:
                    self.persist_ms.append((time.perf_counter() - t0) * 1000.0)
                    self.persist_at.append(time.monotonic() - self.window_start)

        soc.core.endpoint.persist = timed_persist
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGUSR1, self.start_window)
        self._lag_task = asyncio.ensure_future(self._lag())

    def start_window(self) -> None:
        self.soc.core.endpoint.processing_ms.clear()
        self.snapshot_ms.clear()
        self.lag_ms.clear()
        self.lag_at.clear()
        self.persist_ms.clear()
        self.persist_at.clear()
        self.base = self.counters()
        self.window_start = time.monotonic()
        print("bench window started", flush=True)

    async def _lag(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            await asyncio.sleep(LAG_PERIOD_S)
            if self.window_start is not None:
                self.lag_ms.append((loop.time() - t0 - LAG_PERIOD_S) * 1000.0)
                self.lag_at.append(time.monotonic() - self.window_start)

    def result(self) -> dict[str, Any]:
        if self._lag_task is not None:
            self._lag_task.cancel()
        if self.soc is None:
            return {"error": "the SOC did not start"}
        end = self.counters()
        return {
            "window_s": None if self.window_start is None else time.monotonic() - self.window_start,
            "window_started": self.window_start is not None,
            "processing_ms": list(self.soc.core.endpoint.processing_ms),
            "snapshot_ms": self.snapshot_ms,
            "loop_lag_ms": self.lag_ms,
            "loop_lag_at_s": self.lag_at,
            "persist_ms": self.persist_ms,
            "persist_at_s": self.persist_at,
            "start": self.base,
            "end": end,
        }


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: python -m safetaxi.bench.soc_probe CONFIG STATS_JSON", file=sys.stderr)
        return 2
    try:
        cfg = load_config(Path(argv[0]))
    except FormatError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    probe = Probe()
    rc = asyncio.run(serve(cfg, ready=probe.ready))
    out = Path(argv[1])
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(probe.result()))
    tmp.replace(out)
    return rc


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main(sys.argv[1:]))
