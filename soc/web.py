"""The SOC's web console and HTTP API (aiohttp), everything served locally.

Pages and files: ``GET /`` (index.html), ``GET /static/app.js``, ``/static/app.css``.

API (JSON):

* ``POST /api/login`` ``{"username", "password"}`` -> 200 ``{"username", "role"}`` and
  the session cookie ``soc_session`` (HttpOnly, SameSite=Strict); 401 on bad
  credentials. Every attempt is audited (``login``).
* ``POST /api/logout``; ``GET /api/me``.
* ``GET /api/state`` (any session): the live snapshot; ``GET /api/map``.
* ``GET /api/audit?limit=N`` (any session): the newest rows;
  ``GET /api/audit/export?format=csv|json`` (any session): the whole trail.
* ``POST /api/aircraft/{id}/{approve|deny|hold|resume|abort}``,
  ``POST /api/hold-all``: operator session only. No or expired session -> 401,
  viewer -> 403; both refusals are audited (``refused``). 409 when the
  command cannot be done now (nothing to approve, aircraft not connected).
* ``GET /ws`` (any session): WebSocket; the server sends ``{"type": "map"}``
  once, then ``{"type": "state"}`` snapshots at ``web.update_hz`` (>= 5 Hz)
  and ``{"type": "audit"}`` rows as they are written.
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from .auth import Authenticator, Session
from .db import format_rows
from .operations import COMMANDS, CommandError, SocCore

log = logging.getLogger("soc.web")
STATIC = Path(__file__).resolve().parent / "static"
COOKIE = "soc_session"

CORE = web.AppKey("core", SocCore)
AUTH = web.AppKey("auth", Authenticator)
HZ = web.AppKey("hz", float)
SOCKETS = web.AppKey("sockets", set)


def _clean(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def dumps(obj: Any) -> str:
    return json.dumps(_clean(obj), separators=(",", ":"), default=str)


def jresponse(obj: Any, status: int = 200) -> web.Response:
    return web.Response(text=dumps(obj), status=status, content_type="application/json")


def _session(request: web.Request) -> Session | None:
    return request.app[AUTH].session(request.cookies.get(COOKIE))


def _require(request: web.Request, *, operator: bool, what: str) -> Session:
    s = _session(request)
    core = request.app[CORE]
    aircraft = request.match_info.get("aircraft", "")
    if s is None:
        core.audit.append("refused", aircraft=aircraft, details={
            "what": what, "status": 401, "why": "no valid session", "remote": request.remote})
        raise web.HTTPUnauthorized(text=dumps({"error": "log in first"}), content_type="application/json")
    if operator and s.role != "operator":
        core.audit.append("refused", operator=s.username, aircraft=aircraft, details={
            "what": what, "status": 403, "why": f"role {s.role} may not command", "remote": request.remote})
        raise web.HTTPForbidden(text=dumps({"error": f"{s.role}s cannot command"}), content_type="application/json")
    return s


def _require_view(request: web.Request) -> Session:
    s = _session(request)
    if s is None:
        raise web.HTTPUnauthorized(text=dumps({"error": "log in first"}), content_type="application/json")
    return s


# ---------------------------------------------------------------- handlers
async def index(request: web.Request) -> web.FileResponse:
    return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})


async def login(request: web.Request) -> web.Response:
    core, auth = request.app[CORE], request.app[AUTH]
    try:
        body = await request.json()
        username, password = str(body["username"]), str(body["password"])
    except (ValueError, KeyError, TypeError):
        return jresponse({"error": "send {\"username\": ..., \"password\": ...}"}, 400)
    loop = asyncio.get_running_loop()
    s = await loop.run_in_executor(None, auth.login, username, password)  # argon2 is slow by design
    core.audit.append("login", operator=username, details={"ok": s is not None, "role": s.role if s else None,
                                                           "remote": request.remote})
    if s is None:
        return jresponse({"error": "wrong username or password"}, 401)
    resp = jresponse({"username": s.username, "role": s.role})
    resp.set_cookie(COOKIE, s.token, httponly=True, samesite="Strict", max_age=int(auth.ttl_s), path="/")
    return resp


async def logout(request: web.Request) -> web.Response:
    s = request.app[AUTH].logout(request.cookies.get(COOKIE))
    if s is not None:
        request.app[CORE].audit.append("logout", operator=s.username)
    resp = jresponse({"ok": True})
    resp.del_cookie(COOKIE, path="/")
    return resp


async def me(request: web.Request) -> web.Response:
    s = _require_view(request)
    return jresponse({"username": s.username, "role": s.role})


async def state(request: web.Request) -> web.Response:
    _require_view(request)
    return jresponse(request.app[CORE].snapshot())


async def map_(request: web.Request) -> web.Response:
    _require_view(request)
    return jresponse(request.app[CORE].map.to_json())


async def audit_rows(request: web.Request) -> web.Response:
    _require_view(request)
    try:
        limit = max(1, min(1000, int(request.query.get("limit", "50"))))
    except ValueError:
        return jresponse({"error": "limit must be an integer"}, 400)
    rows = request.app[CORE].audit.rows(limit=limit, newest_first=True)
    return jresponse([r.as_dict() for r in rows])


async def audit_export(request: web.Request) -> web.Response:
    _require_view(request)
    fmt = request.query.get("format", "csv")
    if fmt not in ("csv", "json"):
        return jresponse({"error": "format must be csv or json"}, 400)
    rows = request.app[CORE].audit.rows()
    ctype = "text/csv" if fmt == "csv" else "application/json"
    return web.Response(text=format_rows(rows, fmt), content_type=ctype,
                        headers={"Content-Disposition": f"attachment; filename=soc-audit.{fmt}"})


async def command(request: web.Request) -> web.Response:
    what = request.match_info["command"]
    aircraft = request.match_info["aircraft"]
    s = _require(request, operator=True, what=what)
    if what not in COMMANDS:
        return jresponse({"error": f"unknown command {what!r}"}, 404)
    try:
        return jresponse(request.app[CORE].command(s.username, aircraft, what))
    except CommandError as exc:
        return jresponse({"error": str(exc)}, exc.status)


async def hold_all(request: web.Request) -> web.Response:
    s = _require(request, operator=True, what="hold_all")
    return jresponse(request.app[CORE].hold_all(s.username))


async def websocket(request: web.Request) -> web.WebSocketResponse:
    s = _require_view(request)
    core = request.app[CORE]
    ws = web.WebSocketResponse(heartbeat=10.0)
    await ws.prepare(request)
    request.app[SOCKETS].add(ws)
    queue: asyncio.Queue = asyncio.Queue(maxsize=200)

    def on_audit(row: Any) -> None:
        try:
            queue.put_nowait(row.as_dict())
        except asyncio.QueueFull:
            pass

    core.audit.listeners.append(on_audit)
    period = 1.0 / request.app[HZ]

    async def sender() -> None:
        await ws.send_str(dumps({"type": "map", "map": core.map.to_json(),
                                 "user": {"username": s.username, "role": s.role}}))
        await ws.send_str(dumps({"type": "audit_init",
                                 "rows": [r.as_dict() for r in core.audit.rows(limit=30, newest_first=True)]}))
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while not ws.closed:
            if _session(request) is None:  # logged out or expired
                await ws.close(code=4001, message=b"session ended")
                return
            while not queue.empty():
                await ws.send_str(dumps({"type": "audit", "row": queue.get_nowait()}))
            await ws.send_str(dumps({"type": "state", "state": core.snapshot()}))
            next_t += period
            await asyncio.sleep(max(0.0, next_t - loop.time()))

    task = asyncio.ensure_future(sender())
    try:
        async for msg in ws:
            if msg.type in (WSMsgType.ERROR, WSMsgType.CLOSE):
                break
    finally:
        task.cancel()
        try:
            await task
        except (asyncio.CancelledError, Exception):
            pass
        core.audit.listeners.remove(on_audit)
        request.app[SOCKETS].discard(ws)
    return ws


@web.middleware
async def security_headers(request: web.Request, handler: Any) -> web.StreamResponse:
    resp = await handler(request)
    resp.headers.setdefault("X-Content-Type-Options", "nosniff")
    resp.headers.setdefault("X-Frame-Options", "DENY")
    resp.headers.setdefault("Content-Security-Policy",
                            "default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' data:; "
                            "style-src 'self'; script-src 'self'")
    return resp


def make_app(core: SocCore, auth: Authenticator, *, update_hz: float = 10.0) -> web.Application:
    app = web.Application(middlewares=[security_headers])
    app[CORE] = core
    app[AUTH] = auth
    app[HZ] = float(update_hz)
    app[SOCKETS] = set()
    app.router.add_get("/", index)
    app.router.add_static("/static/", STATIC, show_index=False)
    app.router.add_post("/api/login", login)
    app.router.add_post("/api/logout", logout)
    app.router.add_get("/api/me", me)
    app.router.add_get("/api/state", state)
    app.router.add_get("/api/map", map_)
    app.router.add_get("/api/audit", audit_rows)
    app.router.add_get("/api/audit/export", audit_export)
    app.router.add_post("/api/aircraft/{aircraft}/{command}", command)
    app.router.add_post("/api/hold-all", hold_all)
    app.router.add_get("/ws", websocket)

    async def close_sockets(app: web.Application) -> None:
        for ws in list(app[SOCKETS]):
            await ws.close(code=1001, message=b"server shutdown")

    app.on_shutdown.append(close_sockets)
    return app


__all__ = ["make_app", "COOKIE"]
