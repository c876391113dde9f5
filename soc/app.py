"""The SOC process: MAVLink endpoint + planner + web console + audit trail in one
asyncio loop.

``run_soc(config) -> int`` (config: a :class:`SocConfig` or a path) is what
``safetaxi soc [--config FILE]`` calls: it prints the console's address,
runs until SIGINT / SIGTERM and returns 0 (2 for a bad configuration).
``Soc`` is the same thing for tests and the HIL harness::

    soc = Soc(cfg); await soc.start(); ...; await soc.stop()
    soc.web_url, soc.mavlink_port

Clocks (``[clock] source``): ``system`` -- monotonic time for timeouts, Unix
time for plans and the audit trail, the core ticked every 50 ms. ``lockstep://
HOST:PORT`` -- the HIL harness's simulation time (``safetaxi.wire.lockstep``, Unix
scale): the SOC binds HOST:PORT; on each TICK it sets its clock, handles every
MAVLink datagram that arrived before it (held until then, see
``MavlinkEndpoint.deferred``), runs the core's tick and answers DONE; so the
SOC's plans, uploads, approvals and timeouts happen at the same simulation
times in every run. The web console stays on wall time (it only watches).
"""
from __future__ import annotations

import asyncio
import logging
import os
import signal
import ssl
import sys
from pathlib import Path
from typing import Any

from aiohttp import web

from .auth import AccountError, Authenticator
from .config import FormatError, SocConfig, load_config
from safetaxi.heap import freeze_startup_heap
from safetaxi.wire.lockstep import LockstepFollower, SimClock

from .operations import SocCore
from .tls import ensure_self_signed, fingerprint, server_context
from .web import make_app

log = logging.getLogger("soc")
TICK_S = 0.05


class Soc:
    def __init__(self, cfg: SocConfig) -> None:
        self.cfg = cfg
        self.auth = Authenticator(cfg.accounts_file, ttl_s=cfg.web.session_ttl_s)
        self.clock: SimClock | None = SimClock() if cfg.clock.lockstep else None
        if self.clock is not None:  # lockstep time is Unix time: one clock serves both
            self.core = SocCore(cfg, mono=self.clock.now, wall=self.clock.now)
        else:
            self.core = SocCore(cfg)
        self.app = make_app(self.core, self.auth, update_hz=cfg.web.update_hz, tls=cfg.web.tls)
        self.runner: web.AppRunner | None = None
        self._tick_task: asyncio.Task | None = None
        self._lockstep: LockstepFollower | None = None
        self.web_port = 0
        self._started: dict[str, object] = {}
        self.warnings: list[str] = []  # printed and audited at start-up
        self.foxglove: Any = None  # soc.foxglove_view.SocFoxgloveView when [foxglove] is configured

    async def start(self) -> None:
        await self.core.endpoint.open()
        ssl_ctx = self._tls()
        if self.cfg.foxglove is not None:
            from .foxglove_view import SocFoxgloveView

            self.foxglove = SocFoxgloveView(self.core, self.cfg.foxglove)
        self.runner = web.AppRunner(self.app, access_log=None)
        await self.runner.setup()
        site = web.TCPSite(self.runner, self.cfg.web.host, self.cfg.web.port, ssl_context=ssl_ctx)
        await site.start()
        server = site._server  # the bound port (port 0 = any)
        self.web_port = int(server.sockets[0].getsockname()[1]) if server and server.sockets else self.cfg.web.port
        self._started = {"event": "soc started", "web": self.web_url, "mavlink_port": self.mavlink_port,
                         "pid": os.getpid(), "map": self.core.map.source, "clock": self.cfg.clock.source,
                         "aircraft": {a.id: a.system_id for a in self.cfg.aircraft},
                         "gcs": [str(u) for u in self.cfg.gcs],
                         "foxglove": self.foxglove.view.url if self.foxglove is not None else None}
        for text in self.warnings:
            log.warning("%s", text)
        self._started["warnings"] = list(self.warnings)
        if self.clock is None:
            self.core.audit.append("system", details=self._started)
            self._tick_task = asyncio.ensure_future(self._ticker())
        else:  # the start is audited at the first TICK, when the SOC has a time
            self.core.endpoint.deferred = []
            self._lockstep = LockstepFollower(self.cfg.clock.lockstep_host, self.cfg.clock.lockstep_port,
                                              self.clock, self._on_tick)
            self._tick_task = asyncio.ensure_future(self._lockstep.run())

    def _tls(self) -> ssl.SSLContext | None:
        """The console's SSL context (``None``: plain HTTP, with a warning unless on loopback)."""
        w = self.cfg.web
        if w.tls_cert is None or w.tls_key is None:
            if not w.loopback:
                self.warnings.append(f"the console on {w.host} is reachable from other machines WITHOUT TLS: "
                                     "passwords and session cookies cross the network in clear text; "
                                     "set [web] tls_cert / tls_key (or tls_self_signed = true)")
            return None
        if w.tls_self_signed and ensure_self_signed(w.tls_cert, w.tls_key, w.host):
            self.warnings.append(f"made a self-signed certificate {w.tls_cert} (SHA-256 {fingerprint(w.tls_cert)}): "
                                 "check this fingerprint when the browser asks to trust it")
        try:
            return server_context(w.tls_cert, w.tls_key)
        except (ssl.SSLError, OSError) as exc:
            raise FormatError(self.cfg.source, "web.tls_cert", f"cannot use {str(w.tls_cert)!r} with "
                              f"{str(w.tls_key)!r}: {exc}") from None

    @property
    def mavlink_port(self) -> int:
        return self.core.endpoint.port

    @property
    def web_url(self) -> str:
        host = self.cfg.web.host
        if host in ("0.0.0.0", ""):
            host = "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"{'https' if self.cfg.web.tls else 'http'}://{host}:{self.web_port}/"

    def _publish_view(self) -> None:
        if self.foxglove is not None:
            try:
                self.foxglove.maybe_publish()
            except Exception:  # a viewer must never stop the SOC
                log.exception("Foxglove view failed")

    async def _ticker(self) -> None:
        while True:
            try:
                self.core.tick()
            except Exception:
                log.exception("SOC tick failed")
            self._publish_view()
            await asyncio.sleep(TICK_S)

    def _on_tick(self, now: float, first: bool) -> None:
        if first:
            self.core.audit.append("system", details=self._started)
        try:
            self.core.endpoint.drain()
            self.core.tick()
        except Exception:
            log.exception("SOC tick failed")
        self._publish_view()

    async def stop(self) -> None:
        if self._tick_task is not None:
            self._tick_task.cancel()
            try:
                await self._tick_task
            except (asyncio.CancelledError, Exception):
                pass
            self._tick_task = None
        if self._lockstep is not None:
            self._lockstep.close()
            self._lockstep = None
        if self.runner is not None:
            await self.runner.cleanup()
            self.runner = None
        if self.foxglove is not None:
            self.foxglove.close()
            self.foxglove = None
        try:
            self.core.audit.append("system", details={"event": "soc stopped"})
        except Exception:
            pass
        self.core.close()
        self.auth.close()


async def serve(cfg: SocConfig, *, ready: Any = None) -> int:
    soc = Soc(cfg)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    await soc.start()
    freeze_startup_heap()
    print(f"SOC console: {soc.web_url}  MAVLink: udp port {soc.mavlink_port}  audit: {cfg.database}"
          + (f"  Foxglove: {soc.foxglove.view.url}" if soc.foxglove is not None else ""), flush=True)
    if ready is not None:
        ready(soc)
    try:
        await stop.wait()
    finally:
        await soc.stop()
    return 0


def run_soc(config: SocConfig | str | os.PathLike[str]) -> int:
    """Run the SOC until SIGINT / SIGTERM. Returns the exit status."""
    try:
        cfg = config if isinstance(config, SocConfig) else load_config(Path(config))
        return asyncio.run(serve(cfg))
    except (FormatError, AccountError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. the port is taken
        print(f"error: {exc}", file=sys.stderr)
        return 1


__all__ = ["Soc", "serve", "run_soc"]
