"""The console's HTTP API as an attacker sees it (real HTTP on localhost, the SOC in-process):
cross-origin and form-encoded requests, missing CSRF tokens, cross-site WebSocket, login
floods, throttling and lockout, the hashing pool's bound, audit growth under a flood,
sessions (expiry, logout, re-hash), TLS, CSV formula cells. Each test reproduces one of
issue 13's breaks and fails without its fix."""
from __future__ import annotations

import asyncio
import csv
import io
import json
import ssl
import threading
import time
from pathlib import Path

import aiohttp
import pytest
from argon2 import PasswordHasher

from safetaxi.files.accounts import HASHER, load_accounts, save_accounts, Account
from soc.app import Soc
from soc.auth import HASH_WORKERS

from .helpers import PASSWORDS, load


class Clock:
    """The authenticator's clock, moved by the test (sessions and lockouts without sleeping)."""

    def __init__(self) -> None:
        self.t = time.time()

    def __call__(self) -> float:
        return self.t


async def started(cfg) -> tuple[Soc, Clock]:
    soc = Soc(cfg)
    clock = Clock()
    soc.auth.clock = clock
    await soc.start()
    return soc, clock


def jar() -> aiohttp.CookieJar:
    return aiohttp.CookieJar(unsafe=True)  # keep cookies of a host given as an IP address


async def login(s: aiohttp.ClientSession, base: str, user: str, password: str | None = None) -> int:
    async with s.post(base + "api/login", json={"username": user, "password": password or PASSWORDS[user]}) as r:
        if r.status == 200:
            s.headers["X-CSRF-Token"] = (await r.json())["csrf"]
        return r.status


def commands(soc: Soc) -> list:
    return [r for r in soc.core.audit.rows(kind="command")]


def test_csrf_checks_on_state_changing_requests(tmp_path):
    asyncio.run(_csrf(tmp_path))


async def _csrf(tmp_path):
    soc, _clock = await started(load(tmp_path))
    base = soc.web_url
    own = base.rstrip("/")
    try:
        async with aiohttp.ClientSession(cookie_jar=jar()) as op:
            assert await login(op, base, "alice") == 200
            token = op.headers.pop("X-CSRF-Token")
            # a form post from another origin (what a hostile page's <form> sends): refused
            for headers, data in [
                ({"Origin": "http://127.0.0.1:1"}, None),
                ({"Sec-Fetch-Site": "same-site"}, None),
                ({"Sec-Fetch-Site": "cross-site", "Content-Type": "application/x-www-form-urlencoded"}, b"a=1"),
            ]:
                async with op.post(base + "api/hold-all", headers={**headers, "X-CSRF-Token": token}, data=data) as r:
                    assert r.status == 403, (headers, await r.text())
            # same origin but not JSON (a text/plain "simple request"), or JSON without the token: refused
            async with op.post(base + "api/hold-all", data=b"{}", headers={"Content-Type": "text/plain",
                                                                           "X-CSRF-Token": token}) as r:
                assert r.status == 403
            async with op.post(base + "api/hold-all", json={}) as r:
                assert r.status == 403 and "X-CSRF-Token" in await r.text()
            async with op.post(base + "api/aircraft/nv1/hold", json={}, headers={"X-CSRF-Token": token[::-1]}) as r:
                assert r.status == 403
            assert commands(soc) == []  # nothing was done
            # the same request done right: same origin, JSON, the token
            async with op.post(base + "api/hold-all", json={}, headers={"Origin": own, "Sec-Fetch-Site": "same-origin",
                                                                        "X-CSRF-Token": token}) as r:
                assert r.status == 200
            assert [r.details["command"] for r in commands(soc)] == ["hold_all"]
            # login CSRF: JSON sent as text/plain from another page is refused before any password check
            async with aiohttp.ClientSession(cookie_jar=jar()) as victim:
                body = json.dumps({"username": "alice", "password": PASSWORDS["alice"]})
                async with victim.post(base + "api/login", data=body, headers={"Content-Type": "text/plain"}) as r:
                    assert r.status == 403
                async with victim.post(base + "api/login", json={"username": "alice", "password": PASSWORDS["alice"]},
                                       headers={"Origin": "http://127.0.0.1:9"}) as r:
                    assert r.status == 403
                assert not victim.cookie_jar.filter_cookies(base)
            # the WebSocket: another Origin is refused, the own one (with the cookie) is not
            with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                async with op.ws_connect(base.replace("http", "ws") + "ws", origin="http://127.0.0.1:1"):
                    pass
            assert exc.value.status == 403
            async with op.ws_connect(base.replace("http", "ws") + "ws", origin=own) as ws:
                assert json.loads((await asyncio.wait_for(ws.receive(), 5)).data)["type"] == "map"
        soc.core.refusals.flush(force=True)
        whys = {r.details.get("why") for r in soc.core.audit.rows(kind="refused")}
        assert {"cross-origin request", "not application/json", "missing or wrong CSRF token",
                "cross-origin WebSocket"} <= whys, whys
    finally:
        await soc.stop()


def test_login_throttling_lockout_and_bounded_fields(tmp_path):
    asyncio.run(_throttle(tmp_path))


async def _throttle(tmp_path):
    soc, clock = await started(load(tmp_path))
    base = soc.web_url
    db = Path(soc.cfg.database)
    try:
        async with aiohttp.ClientSession(cookie_jar=jar()) as s:
            # 60 wrong passwords, then the right one: locked out (429), not logged in
            statuses = [await login(s, base, "alice", "wrong-password") for _ in range(60)]
            assert statuses[:5] == [401] * 5 and set(statuses[5:]) == {429}, statuses
            async with s.post(base + "api/login", json={"username": "alice", "password": PASSWORDS["alice"]}) as r:
                assert r.status == 429 and int(r.headers["Retry-After"]) >= 1
            lockouts = [r for r in soc.core.audit.rows(kind="alert") if r.details.get("kind") == "login_lockout"]
            assert len(lockouts) == 1 and lockouts[0].details["by"] == "account"  # audited once
            # backoff: after the lock a wrong one locks for twice as long
            clock.t += 1.01
            assert await login(s, base, "alice", "wrong-password") == 401
            clock.t += 1.01
            assert await login(s, base, "alice") == 429
            clock.t += 1.0
            assert await login(s, base, "alice") == 200  # and a success clears the count
            # other accounts are throttled per address too: 20 failures from one address lock it
            clock.t += 10
            got = [await login(s, base, f"nobody{i}", "wrong-password") for i in range(21)]
            assert got[:20] == [401] * 20 and got[20] == 429, got
            assert await login(s, base, "bob") == 429  # the address is locked for everyone
            clock.t += 2
            assert await login(s, base, "bob") == 200
            # bounded fields: a 1,000,000-character username x 20 -> 400, no hashing, a bounded trail
            soc.core.refusals.flush(force=True)
            size0 = db.stat().st_size + Path(str(db) + "-wal").stat().st_size
            rows0 = len(soc.core.audit.rows())
            for _ in range(20):
                async with s.post(base + "api/login", json={"username": "u" * 1_000_000, "password": "x"}) as r:
                    assert r.status in (400, 413)
            soc.core.refusals.flush(force=True)
            grown = db.stat().st_size + Path(str(db) + "-wal").stat().st_size - size0
            assert len(soc.core.audit.rows()) - rows0 <= 2 and grown < 256 * 1024, (grown, len(soc.core.audit.rows()))
            long_rows = [r for r in soc.core.audit.rows() if len(json.dumps(r.details)) > 2000]
            assert not long_rows
            print(f"20 logins with a 1,000,000-character username: the trail grew {grown} bytes")
            # one generic message for a wrong password and an unknown user
            async with s.post(base + "api/login", json={"username": "alice", "password": "nope-nope"}) as r1, \
                    s.post(base + "api/login", json={"username": "nosuchuser", "password": "nope-nope"}) as r2:
                assert (r1.status, await r1.text()) == (r2.status, await r2.text()) == (
                    401, '{"error":"wrong username or password"}')
    finally:
        await soc.stop()


def test_concurrent_bad_logins_are_bounded_by_the_hashing_pool(tmp_path):
    asyncio.run(_concurrent(tmp_path))


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


async def _concurrent(tmp_path):
    soc, _clock = await started(load(tmp_path))
    base = soc.web_url
    peak = [_rss_mb()]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak[0] = max(peak[0], _rss_mb())
            stop.wait(0.005)

    t = threading.Thread(target=sample, daemon=True)
    rss0 = _rss_mb()
    t.start()
    try:
        async with aiohttp.ClientSession(cookie_jar=jar()) as s:
            async def one(i: int) -> int:
                async with s.post(base + "api/login", json={"username": f"user{i}", "password": "wrong-pw"}) as r:
                    return r.status

            statuses = await asyncio.gather(*(one(i) for i in range(120)))
    finally:
        stop.set()
        t.join(2)
        await soc.stop()
    pool = soc.auth.pool
    assert pool.peak_running <= HASH_WORKERS
    assert statuses.count(503) >= 100 and set(statuses) <= {401, 429, 503}, statuses
    growth = peak[0] - rss0
    print(f"120 concurrent bad logins: RSS {rss0:.0f} -> peak {peak[0]:.0f} MB (+{growth:.0f}); "
          f"{statuses.count(503)} refused busy, peak {pool.peak_running} hashing")
    assert growth < 64 * (HASH_WORKERS + 1), growth  # argon2id: 64 MiB per running verification


def test_unauthenticated_flood_grows_the_audit_trail_by_a_bounded_amount(tmp_path):
    asyncio.run(_flood(tmp_path))


async def _flood(tmp_path):
    soc, _clock = await started(load(tmp_path))
    base = soc.web_url
    try:
        rows0 = len(soc.core.audit.rows())
        t0 = time.monotonic()
        async with aiohttp.ClientSession() as anon:
            async def burst(k: int) -> None:
                for i in range(100):
                    async with anon.post(base + f"api/aircraft/nv{1 + (i % 4)}/approve") as r:
                        assert r.status == 401
            await asyncio.gather(*(burst(k) for k in range(10)))
        dt = time.monotonic() - t0
        soc.core.refusals.flush(force=True)
        rows = soc.core.audit.rows()[rows0:]
        refused = [r for r in rows if r.kind == "refused"]
        print(f"1000 unauthenticated commands in {dt:.2f} s: {len(rows)} audit rows")
        assert len(rows) <= 2, [r.details for r in rows]  # the first, and one summary
        assert sum(r.details["count"] for r in refused) == 1000
        assert refused[-1].details["aggregated"] and refused[-1].details["status"] == 401
    finally:
        await soc.stop()


def test_sessions_expire_log_out_and_rehash(tmp_path):
    asyncio.run(_sessions(tmp_path))


async def _sessions(tmp_path):
    cfg = load(tmp_path)
    # an account hashed with older (weaker) argon2 parameters
    accounts = load_accounts(cfg.accounts_file)
    old = PasswordHasher(time_cost=1, memory_cost=8192, parallelism=1)
    accounts["carol"] = Account("carol", "operator", old.hash("carol-operator-pw"))
    save_accounts(cfg.accounts_file, accounts)
    assert HASHER.check_needs_rehash(accounts["carol"].password_hash)
    soc, clock = await started(cfg)
    base = soc.web_url
    try:
        async with aiohttp.ClientSession(cookie_jar=jar()) as s:
            assert await login(s, base, "carol", "carol-operator-pw") == 200
            new_hash = load_accounts(cfg.accounts_file)["carol"].password_hash
            assert new_hash != accounts["carol"].password_hash and not HASHER.check_needs_rehash(new_hash)
            async with s.get(base + "api/me") as r:
                assert r.status == 200
            # expiry: the session ends after session_ttl_s, also for an open WebSocket
            async with s.ws_connect(base.replace("http", "ws") + "ws") as ws:
                clock.t += cfg.web.session_ttl_s + 1
                async with s.get(base + "api/me") as r:
                    assert r.status == 401
                while True:
                    m = await asyncio.wait_for(ws.receive(), 5)
                    if m.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING):
                        break
                assert ws.close_code == 4001
            # the re-hashed password still works; logout ends the session
            s.cookie_jar.clear()
            assert await login(s, base, "carol", "carol-operator-pw") == 200
            async with s.post(base + "api/logout", json={}) as r:
                assert r.status == 200
            async with s.get(base + "api/me") as r:
                assert r.status == 401
        assert [r.operator for r in soc.core.audit.rows(kind="logout")] == ["carol"]
    finally:
        await soc.stop()


def test_csv_export_escapes_formula_cells(tmp_path):
    asyncio.run(_csv(tmp_path))


async def _csv(tmp_path):
    soc, _clock = await started(load(tmp_path))
    base = soc.web_url
    try:
        async with aiohttp.ClientSession(cookie_jar=jar()) as s:
            for evil in ("=HYPERLINK(\"http://x\",\"y\")", "+1+1", "-2+3", "@SUM(A1)"):
                assert await login(s, base, evil, "wrong-password") == 401
            soc.core.refusals.flush(force=True)
            assert await login(s, base, "bob") == 200
            async with s.get(base + "api/audit/export?format=csv") as r:
                text = await r.text()
        cells = [c for row in csv.reader(io.StringIO(text)) for c in row]
        assert not [c for c in cells if c[:1] in ("=", "+", "-", "@")], [c for c in cells if c[:1] in "=+-@"]
        assert "'=HYPERLINK(\"http://x\",\"y\")" in cells
    finally:
        await soc.stop()


def test_tls_self_signed_secure_cookie_and_hsts(tmp_path):
    asyncio.run(_tls(tmp_path))


async def _tls(tmp_path):
    cfg = load(tmp_path, extra='[web]\nhost = "127.0.0.1"\nport = 0\ntls_cert = "tls/cert.pem"\n'
                              'tls_key = "tls/key.pem"\ntls_self_signed = true\n')
    soc, _clock = await started(cfg)
    try:
        assert soc.web_url.startswith("https://")
        assert (tmp_path / "tls" / "key.pem").stat().st_mode & 0o077 == 0
        ctx = ssl.create_default_context(cafile=str(tmp_path / "tls" / "cert.pem"))
        async with aiohttp.ClientSession(cookie_jar=jar(), connector=aiohttp.TCPConnector(ssl=ctx)) as s:
            async with s.post(soc.web_url + "api/login", json={"username": "bob", "password": PASSWORDS["bob"]}) as r:
                assert r.status == 200
                assert r.headers["Strict-Transport-Security"].startswith("max-age=")
                cookie = r.headers["Set-Cookie"]
                assert "Secure" in cookie and "HttpOnly" in cookie and "SameSite=Strict" in cookie
        with pytest.raises(aiohttp.ClientError):  # plain HTTP on the TLS port gets nothing
            async with aiohttp.ClientSession() as plain:
                async with plain.get(soc.web_url.replace("https", "http") + "api/me") as r:
                    await r.text()
    finally:
        await soc.stop()
    # without TLS beyond loopback: a clear warning (checked without binding every interface)
    (tmp_path / "wide").mkdir()
    wide = Soc(load(tmp_path / "wide", extra='[web]\nhost = "0.0.0.0"\nport = 0\n'))
    try:
        assert wide._tls() is None and "WITHOUT TLS" in wide.warnings[0]
    finally:
        wide.core.close()
        wide.auth.close()
