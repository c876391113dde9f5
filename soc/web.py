"""The SOC's web console and HTTP API (aiohttp), everything served locally.

Pages and files: ``GET /`` (index.html), ``GET /static/app.js``, ``/static/app.css``.

API (JSON):

* ``POST /api/login`` ``{"username", "password"}`` -> 200 ``{"username", "role",
  "csrf"}`` and the session cookie ``soc_session`` (HttpOnly, SameSite=Strict,
  ``Secure`` with TLS); 401 on bad credentials (one generic message), 400 for
  a malformed body or an over-long field, 429 (``Retry-After``) while the
  account or the address is locked out (``soc.auth.LoginThrottle``), 503 when
  the hashing pool is full. A successful login is audited (``login``);
  failures are audited aggregated (``soc.refusals``), a lockout as an
  ``alert`` (``login_lockout``).
* ``POST /api/logout``; ``GET /api/me`` (-> ``{"username", "role", "csrf"}``).
* ``GET /api/state`` (any session): the live snapshot; ``GET /api/map``.
* ``GET /api/audit?limit=N`` (any session): the newest rows;
  ``GET /api/audit/export?format=csv|json`` (any session): the whole trail.
* ``POST /api/aircraft/{id}/{approve|deny|hold|resume|abort}``, ``POST /api/aircraft/{id}/reroute``
  ``{"to": NAME}`` (a map on a layout: the route from where it stands to that stand or holding position),
  ``POST /api/hold-all``: operator session only. No or expired session -> 401,
  viewer -> 403; both refusals are audited (``refused``, aggregated). 409 when
  the command cannot be done now (nothing to approve, aircraft not connected).
* ``GET /ws`` (any session): WebSocket; the server sends ``{"type": "map"}``
  once, then ``{"type": "state"}`` snapshots at ``web.update_hz`` (>= 5 Hz)
  and ``{"type": "audit"}`` rows as they are written.

Cross-site request forgery (every ``POST``, the login too): refused with 403
unless (1) the request is same-origin -- ``Sec-Fetch-Site``, when the browser
sends it, is ``same-origin`` or ``none``, and ``Origin``, when sent, is this
server's own ``scheme://host:port`` -- and (2) its ``Content-Type`` is
``application/json`` with a JSON object as body (a cross-site form or a
``no-cors`` fetch cannot send that without a CORS preflight, which this server
never grants). With a session, (3) the header ``X-CSRF-Token`` must equal the
session's CSRF token (from the login answer or ``/api/me``; a page of another
origin cannot read either). The WebSocket handshake is refused (403) when its
``Origin`` is not this server's (cross-site WebSocket hijacking); clients
that are no browser send no ``Origin`` and need the session cookie all the same.
"""
from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from .auth import PASSWORD_MAX, USERNAME_MAX, Authenticator, Session
from .db import format_rows
from .operations import COMMANDS, CommandError, SocCore
from .refusals import clip

log = logging.getLogger("soc.web")
STATIC = Path(__file__).resolve().parent / "static"
COOKIE = "soc_session"
CSRF_HEADER = "X-CSRF-Token"
HSTS = "max-age=31536000"  # one year (RFC 6797); sent only over TLS
LOGIN_BODY_MAX = 4096  # bytes: a login body is two short strings

CORE = web.AppKey("core", SocCore)
AUTH = web.AppKey("auth", Authenticator)
HZ = web.AppKey("hz", float)
SOCKETS = web.AppKey("sockets", set)
TLS = web.AppKey("tls", bool)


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


def jresponse(obj: Any, status: int = 200, headers: dict[str, str] | None = None) -> web.Response:
    return web.Response(text=dumps(obj), status=status, content_type="application/json", headers=headers)


def _session(request: web.Request) -> Session | None:
    return request.app[AUTH].session(request.cookies.get(COOKIE))


def _remote(request: web.Request) -> str:
    return request.remote or "?"


def _error(cls: type, text: str, **headers: str) -> web.HTTPException:
    return cls(text=dumps({"error": text}), content_type="application/json", headers=headers or None)


def _refuse(request: web.Request, status: int, why: str, *, what: str, operator: str = "") -> None:
    """Audit a refused request (aggregated per address and reason)."""
    request.app[CORE].refusals.refuse("refused", _remote(request), f"{status} {why}: {clip(what)}", operator=operator,
                                      aircraft=request.match_info.get("aircraft", ""),
                                      details={"what": clip(what), "status": status, "why": why,
                                               "remote": _remote(request)})


def _own_origin(request: web.Request) -> str:
    return f"{request.scheme}://{request.host}"


def cross_origin(request: web.Request) -> str | None:
    """Why a request is not same-origin (``None``: it is, or it comes from no browser)."""
    site = request.headers.get("Sec-Fetch-Site")
    if site is not None and site not in ("same-origin", "none"):
        return f"Sec-Fetch-Site {clip(site, 20)}"
    origin = request.headers.get("Origin")
    if origin is not None and origin != _own_origin(request):
        return f"Origin {clip(origin)} is not {_own_origin(request)}"
    return None


def _same_origin(request: web.Request, *, what: str) -> None:
    why = cross_origin(request)
    if why is not None:
        _refuse(request, 403, "cross-origin request", what=what)
        raise _error(web.HTTPForbidden, "cross-origin request refused")


async def _json_object(request: web.Request, *, what: str, operator: str = "") -> dict[str, Any]:
    """The body of a state-changing request: a JSON object sent as application/json (403 / 400)."""
    if request.content_type != "application/json":
        _refuse(request, 403, "not application/json", what=what, operator=operator)
        raise _error(web.HTTPForbidden, "send Content-Type: application/json")
    try:
        body = await request.json()
    except ValueError:
        body = None
    if not isinstance(body, dict):
        raise _error(web.HTTPBadRequest, "the body must be a JSON object")
    return body


async def _require(request: web.Request, *, operator: bool, what: str) -> Session:
    """A state-changing request's session, checked in this order, each refusal audited: same
    origin (403), a session (401), the role (403), a JSON body and the session's CSRF token (403)."""
    _same_origin(request, what=what)
    s = _session(request)
    if s is None:
        _refuse(request, 401, "no valid session", what=what)
        raise _error(web.HTTPUnauthorized, "log in first")
    if operator and s.role != "operator":
        _refuse(request, 403, f"role {s.role} may not command", what=what, operator=s.username)
        raise _error(web.HTTPForbidden, f"{s.role}s cannot command")
    await _json_object(request, what=what, operator=s.username)
    token = request.headers.get(CSRF_HEADER, "")
    if not hmac.compare_digest(token.encode("utf-8", "replace"), s.csrf.encode()):
        _refuse(request, 403, "missing or wrong CSRF token", what=what, operator=s.username)
        raise _error(web.HTTPForbidden, f"missing or wrong {CSRF_HEADER}")
    return s


def _require_view(request: web.Request) -> Session:
    s = _session(request)
    if s is None:
        raise _error(web.HTTPUnauthorized, "log in first")
    return s


# ---------------------------------------------------------------- handlers
async def index(request: web.Request) -> web.FileResponse:
    return web.FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})


async def login(request: web.Request) -> web.Response:
    core, auth = request.app[CORE], request.app[AUTH]
    if request.content_length is not None and request.content_length > LOGIN_BODY_MAX:
        _refuse(request, 413, "login body too large", what="login")
        return jresponse({"error": "request too large"}, 413)
    _same_origin(request, what="login")
    body = await _json_object(request, what="login")
    username, password = body.get("username"), body.get("password")
    if not isinstance(username, str) or not isinstance(password, str) \
            or not 0 < len(username) <= USERNAME_MAX or len(password) > PASSWORD_MAX:
        _refuse(request, 400, "malformed login", what="login")
        return jresponse({"error": "send {\"username\": ..., \"password\": ...}"}, 400)
    remote = _remote(request)
    account_key, address_key = f"account {username}", f"address {remote}"
    wait = max(auth.by_account.wait_s(account_key), auth.by_address.wait_s(address_key))
    if wait > 0:
        core.refusals.refuse("login", remote, "locked out", operator=username,
                             details={"ok": False, "why": "locked out", "remote": remote})
        return jresponse({"error": "too many failed logins: try again later"}, 429,
                         headers={"Retry-After": str(math.ceil(wait))})
    fut = auth.pool.submit(lambda: auth.verify(username, password))  # argon2 is slow by design
    if fut is None:
        core.refusals.refuse("login", remote, "hashing pool full", operator=username,
                             details={"ok": False, "why": "busy", "remote": remote})
        return jresponse({"error": "busy: try again later"}, 503, headers={"Retry-After": "1"})
    acc = await asyncio.wrap_future(fut)
    if acc is None:
        core.refusals.refuse("login", remote, "bad credentials", operator=username,
                             details={"ok": False, "why": "bad credentials", "remote": remote})
        for throttle, key, what in ((auth.by_account, account_key, "account"),
                                    (auth.by_address, address_key, "address")):
            lock = throttle.failed(key)
            if lock > 0 and throttle.failures(key) == throttle.free:  # the lockout starts: once per run of failures
                core.audit.append("alert", operator=clip(username) if what == "account" else "", details={
                    "kind": "login_lockout", "by": what, "key": clip(key), "failures": throttle.failures(key),
                    "remote": remote, "backoff": "doubling from 1 s after each further failure"})
        return jresponse({"error": "wrong username or password"}, 401)
    auth.by_account.succeeded(account_key)
    auth.by_address.succeeded(address_key)
    s = auth.open_session(acc)
    core.audit.append("login", operator=s.username, details={"ok": True, "role": s.role, "remote": remote})
    resp = jresponse({"username": s.username, "role": s.role, "csrf": s.csrf})
    resp.set_cookie(COOKIE, s.token, httponly=True, samesite="Strict", max_age=int(auth.ttl_s), path="/",
                    secure=request.app[TLS])
    return resp


async def logout(request: web.Request) -> web.Response:
    s = await _require(request, operator=False, what="logout")
    request.app[AUTH].logout(request.cookies.get(COOKIE))
    request.app[CORE].audit.append("logout", operator=s.username)
    resp = jresponse({"ok": True})
    resp.del_cookie(COOKIE, path="/")
    return resp


async def me(request: web.Request) -> web.Response:
    s = _require_view(request)
    return jresponse({"username": s.username, "role": s.role, "csrf": s.csrf})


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
    s = await _require(request, operator=True, what=what)
    if what not in COMMANDS:
        return jresponse({"error": f"unknown command {what!r}"}, 404)
    try:
        return jresponse(request.app[CORE].command(s.username, aircraft, what))
    except CommandError as exc:
        return jresponse({"error": str(exc)}, exc.status)


async def reroute(request: web.Request) -> web.Response:
    aircraft = request.match_info["aircraft"]
    s = await _require(request, operator=True, what="reroute")
    to = (await request.json()).get("to")
    if not isinstance(to, str) or not 0 < len(to) <= 64:
        return jresponse({"error": 'give {"to": NAME}: a stand or holding position of the layout'}, 400)
    try:
        return jresponse(request.app[CORE].reroute(s.username, aircraft, to))
    except CommandError as exc:
        return jresponse({"error": str(exc)}, exc.status)


async def hold_all(request: web.Request) -> web.Response:
    s = await _require(request, operator=True, what="hold_all")
    return jresponse(request.app[CORE].hold_all(s.username))


async def websocket(request: web.Request) -> web.WebSocketResponse:
    origin = request.headers.get("Origin")
    if origin is not None and origin != _own_origin(request):
        _refuse(request, 403, "cross-origin WebSocket", what="ws")
        raise _error(web.HTTPForbidden, "cross-origin WebSocket refused")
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
    resp.headers.setdefault("Referrer-Policy", "no-referrer")
    if request.app[TLS]:
        resp.headers.setdefault("Strict-Transport-Security", HSTS)
    resp.headers.setdefault("Content-Security-Policy",
                            "default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' data:; "
                            "style-src 'self'; script-src 'self'")
    return resp


def make_app(core: SocCore, auth: Authenticator, *, update_hz: float = 10.0, tls: bool = False) -> web.Application:
    app = web.Application(middlewares=[security_headers])
    app[TLS] = tls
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
    app.router.add_post("/api/aircraft/{aircraft}/reroute", reroute)  # before the commands' pattern
    app.router.add_post("/api/aircraft/{aircraft}/{command}", command)
    app.router.add_post("/api/hold-all", hold_all)
    app.router.add_get("/ws", websocket)

    async def close_sockets(app: web.Application) -> None:
        for ws in list(app[SOCKETS]):
            await ws.close(code=1001, message=b"server shutdown")

    app.on_shutdown.append(close_sockets)
    return app


__all__ = ["make_app", "cross_origin", "COOKIE", "CSRF_HEADER", "HSTS"]
