"""A real browser (Playwright driving Debian's Chromium) on the SOC console:
log in, see the markers move, approve a pending clearance, see the aircraft
start taxiing and the audit row appear; a viewer's and an unauthenticated
command refused. Screenshots go to out/screenshots/. Every wait is bounded
(Playwright timeouts)."""
from __future__ import annotations

import asyncio
import math
import threading
import time

from safetaxi.wire.mavlink.telemetry import adsb_icao
from safetaxi.wire.mavlink.dialect import CMD_CLEARANCE_REQUEST, mavlink
from tests.browser import chromium, log_in, playwright_or_skip

from .helpers import AIRCRAFT, PASSWORDS, ROOT, FakeCompanion, load

CART = "cart1"
SHOTS = ROOT / "out" / "screenshots"


class SocThread:
    """The SOC on its own asyncio loop, plus fake companions at 10 Hz that taxi
    along their cleared route once approved."""

    def __init__(self, cfg) -> None:
        from soc.app import Soc

        self.loop = asyncio.new_event_loop()
        self.soc = Soc(cfg)
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self.soc.start(), self.loop).result(30)
        self.starts = {a: w[0] for a, w in self.soc.core.map.to_json()["routes"].items()}
        self.peers = {a: FakeCompanion(self.soc.mavlink_port, s) for a, s in AIRCRAFT.items()}
        self.pos = {a: list(self.starts[a]) for a in AIRCRAFT}
        self._stop = threading.Event()
        self.sim = threading.Thread(target=self._run, daemon=True)
        self.sim.start()

    def _run(self) -> None:
        k = 0
        while not self._stop.is_set():
            k += 1
            for a, p in self.peers.items():
                for m in p.pump():
                    if m.get_type() == "COMMAND_ACK" and m.command == CMD_CLEARANCE_REQUEST \
                            and m.result == mavlink.MAV_RESULT_ACCEPTED and p.clearance is not None:
                        p.state = 3  # taxiing
                if p.state == 3 and p.clearance is not None:
                    goal = p.clearance.waypoints[-1]
                    x, y = self.pos[a]
                    d = math.hypot(goal.east - x, goal.north - y)
                    if d > 0.05:
                        self.pos[a] = [x + 0.05 * (goal.east - x) / d, y + 0.05 * (goal.north - y) / d]
                # a small wobble so the markers move even while waiting
                x, y = self.pos[a]
                p.telemetry(x + 0.02 * math.sin(k / 5), y)
                if a == "nv1" and k % 5 == 0:  # 2 Hz: a cart nv1 tracks, rolling East
                    p.obstacle(CART, *self.cart(k), ve=0.1)
                if k % 20 == 1 and p.state in (1, 2):
                    p.request()
            time.sleep(0.1)  # the telemetry rate of the stand-ins, not a test decision

    @staticmethod
    def cart(k: int) -> tuple[float, float]:
        return (-1.0 + 0.01 * k, 2.0)

    def close(self) -> None:
        self._stop.set()
        self.sim.join(5)
        for p in self.peers.values():
            p.close()
        asyncio.run_coroutine_threadsafe(self.soc.stop(), self.loop).result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


def test_console_in_chromium(tmp_path):
    sync_api = playwright_or_skip()
    SHOTS.mkdir(parents=True, exist_ok=True)
    rig = SocThread(load(tmp_path))
    try:
        with chromium(sync_api) as browser:
            ctx = browser.new_context(viewport={"width": 1500, "height": 1000})
            page = ctx.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            requests_out: list[str] = []
            page.on("request", lambda r: requests_out.append(r.url))
            log_in(page, rig.soc.web_url, "alice", PASSWORDS["alice"])
            marker = page.locator("[data-testid=marker-nv1]")
            marker.wait_for(timeout=15000)
            for a in AIRCRAFT:
                page.locator(f"[data-testid=marker-{a}]").wait_for(timeout=5000)
            # the markers move (live over the WebSocket)
            x0 = marker.get_attribute("data-x")
            page.wait_for_function(
                "x0 => document.querySelector('[data-testid=marker-nv1]').getAttribute('data-x') !== x0",
                arg=x0, timeout=5000)
            # the cart nv1 tracks is drawn live where nv1 reports it, apart from the map's obstacles
            cart = page.locator(f"[data-testid=tracked-{adsb_icao(CART):06x}]")
            cart.wait_for(timeout=5000)
            assert cart.get_attribute("data-callsign") == CART
            cx0 = float(cart.get_attribute("data-x"))
            assert cx0 >= -1.02 and abs(float(cart.get_attribute("data-y")) - 2.0) < 0.02
            page.wait_for_function(
                "([sel, x0]) => parseFloat(document.querySelector(sel).getAttribute('data-x')) > x0 + 0.05",
                arg=[f"[data-testid=tracked-{adsb_icao(CART):06x}]", cx0], timeout=5000)
            page.wait_for_selector("[data-testid=approve-nv2]:not([disabled])", timeout=15000)
            page.wait_for_selector("#timeline rect", timeout=5000)
            page.screenshot(path=str(SHOTS / "soc_pending.png"))
            # the rows are updated in place: a button under the operator's pointer is the same
            # element after the next snapshot (a replaced one would lose the click)
            page.evaluate("() => { document.querySelector('[data-testid=approve-nv2]').dataset.kept = '1'; window.seen = LAST; }")
            page.wait_for_function("() => LAST !== window.seen", timeout=5000)
            assert page.get_attribute("[data-testid=approve-nv2]", "data-kept") == "1"
            page.click("[data-testid=approve-nv2]")
            page.wait_for_selector("#audit tr[data-kind=decision]", timeout=10000)
            row = page.locator("#audit tr[data-kind=decision]").first.inner_text()
            assert "alice" in row and "nv2" in row and "approve" in row
            page.wait_for_function(
                "() => document.querySelector('[data-testid=marker-nv2]').getAttribute('data-state') === 'taxiing'",
                timeout=10000)
            y0 = float(page.locator("[data-testid=marker-nv2]").get_attribute("data-y"))
            page.wait_for_function(
                "y0 => parseFloat(document.querySelector('[data-testid=marker-nv2]').getAttribute('data-y')) > y0 + 0.2",
                arg=y0, timeout=10000)
            assert page.locator("[data-testid=status-nv2]").inner_text().startswith("approved")
            page.screenshot(path=str(SHOTS / "soc_taxiing.png"))
            assert not errors, errors
            assert all(u.startswith(rig.soc.web_url.rstrip("/")) or u.startswith("ws://127.0.0.1")
                       for u in requests_out), [u for u in requests_out if "127.0.0.1" not in u]

            # a viewer sees everything but gets no buttons, and a forged command is refused
            vctx = browser.new_context(viewport={"width": 1500, "height": 1000})
            vpage = vctx.new_page()
            log_in(vpage, rig.soc.web_url, "bob", PASSWORDS["bob"])
            vpage.locator("[data-testid=marker-nv1]").wait_for(timeout=15000)
            assert vpage.locator("[data-testid=approve-nv1]").count() == 0
            assert not vpage.locator("[data-testid=hold-all]").is_visible()
            status = vpage.evaluate("() => fetch('/api/aircraft/nv1/approve', {method: 'POST'}).then(r => r.status)")
            assert status == 403
            vpage.screenshot(path=str(SHOTS / "soc_viewer.png"))
            # unauthenticated
            actx = browser.new_context()
            apage = actx.new_page()
            apage.goto(rig.soc.web_url)
            apage.wait_for_selector("#login:not(.hidden)", timeout=10000)
            assert apage.evaluate("() => fetch('/api/aircraft/nv1/hold', {method: 'POST'}).then(r => r.status)") == 401
        refused = rig.soc.core.audit.rows(kind="refused")
        assert {r.details["status"] for r in refused} == {401, 403}
    finally:
        rig.close()


ATTACK_PAGE = """<!doctype html><html><body>
<form id="hold" method="POST" action="{soc}api/hold-all" enctype="text/plain" target="sink">
  <input name='{{"x":"' value='"}}'></form>
<form id="login" method="POST" action="{soc}api/login" enctype="text/plain" target="sink2">
  <input name='{{"username":"mallory","password":"' value='mallory-password"}}'></form>
<iframe name="sink"></iframe><iframe name="sink2"></iframe>
<script>
const out = {{}};
document.getElementById("hold").submit();
document.getElementById("login").submit();
fetch("{soc}api/aircraft/nv1/hold", {{method: "POST", mode: "no-cors", credentials: "include",
  headers: {{"Content-Type": "text/plain"}}, body: "{{}}"}}).then(() => out.fetch = "sent", () => out.fetch = "error");
const ws = new WebSocket("{ws}ws");
ws.onopen = () => {{ out.ws = "open"; }};
ws.onmessage = (m) => {{ out.ws = "message"; }};
ws.onclose = () => {{ if (!out.ws) out.ws = "refused"; }};
setInterval(() => {{ document.title = JSON.stringify(out); }}, 50);
</script></body></html>"""


def test_hostile_page_on_another_port_cannot_command_or_watch(tmp_path):
    """Issue 13, break 1 and 2: a page on another port of the same host (same site, so the
    SameSite=Strict cookie goes along) auto-submits forms to hold-all and to the login, sends
    a no-cors fetch and opens the WebSocket, while the operator is logged in: all refused, and
    the refusals audited; nothing is held, no session is made."""
    sync_api = playwright_or_skip()
    import http.server
    import json

    rig = SocThread(load(tmp_path))
    soc_url = rig.soc.web_url
    page_html = ATTACK_PAGE.format(soc=soc_url, ws=soc_url.replace("http", "ws")).encode()

    class Attacker(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(page_html)

        def log_message(self, *args) -> None:
            pass

    evil = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Attacker)
    threading.Thread(target=evil.serve_forever, daemon=True).start()
    try:
        with chromium(sync_api) as browser:
            ctx = browser.new_context()
            page = ctx.new_page()
            log_in(page, soc_url, "alice", PASSWORDS["alice"])
            page.locator("[data-testid=marker-nv1]").wait_for(timeout=15000)
            evil_page = ctx.new_page()
            evil_page.goto(f"http://127.0.0.1:{evil.server_address[1]}/")
            evil_page.wait_for_function(
                "() => { try { const o = JSON.parse(document.title); return o.ws && o.fetch; }"
                " catch (e) { return false; } }", timeout=10000)
            seen = json.loads(evil_page.title())
            assert seen["ws"] == "refused", seen  # no live state for the hostile page
            evil_page.wait_for_timeout(300)  # the forms' posts land in the iframes (bounded)
            # the operator's own console still commands (token and JSON from the page itself)
            page.click("[data-testid=hold-all]")
            page.wait_for_selector("#audit tr[data-kind=command]", timeout=10000)
        core = rig.soc.core
        holds = [r for r in core.audit.rows(kind="command")]
        assert [r.details["command"] for r in holds] == ["hold_all"] and holds[0].operator == "alice"
        assert not [r for r in core.audit.rows(kind="login") if r.operator == "mallory"]
        core.refusals.flush(force=True)
        refused = core.audit.rows(kind="refused")
        whats = {(r.details["what"], r.details["why"]) for r in refused}
        assert ("hold_all", "cross-origin request") in whats, whats
        assert ("login", "cross-origin request") in whats, whats
        assert ("ws", "cross-origin WebSocket") in whats, whats
        assert ("hold", "cross-origin request") in whats, whats
    finally:
        evil.shutdown()
        rig.close()
