"""A real browser (Playwright driving Debian's Chromium) on the console of a SOC whose map is the
full-scale small airfield (a scenario on the GeoJSON layout): the runway, taxiways, stands and
holding positions drawn, each aircraft's cleared route and next holding point on its label, a
reroute by the operator, and the redraw rate with 8 and with 50 aircraft reporting."""
from __future__ import annotations

import asyncio
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from safetaxi.files.accounts import add_account
from safetaxi.files.soc_config import MapSource, PlanningConfig, loopback_config
from safetaxi.files.toml_write import dumps_toml, to_toml
from safetaxi.paths import FIXTURES
from soc.config import load_config
from tests.browser import chromium, log_in, playwright_or_skip
from tests.soc.helpers import GEO, PASSWORDS, SOC_SYS, FakeCompanion, key_of

SCENARIO = FIXTURES / "scenarios" / "small_airfield.toml"
AIRCRAFT = {f"N172{c}": i for i, c in enumerate("ABCDEFGH", 1)}
SHOTS = Path(__file__).resolve().parents[2] / "out" / "screenshots"


def _config(tmp: Path, aircraft: dict[str, int] = AIRCRAFT, scenario: Path = SCENARIO):
    for a, s in aircraft.items():
        (tmp / f"{a}.key").write_text(key_of(s).hex() + "\n")
        os.chmod(tmp / f"{a}.key", 0o600)
    add_account(tmp / "accounts.json", "alice", "operator", PASSWORDS["alice"])
    cfg = loopback_config([(a, s, f"{a}.key") for a, s in aircraft.items()], geo=GEO,
                          map=MapSource(scenario=scenario), system_id=SOC_SYS, link_timeout_s=2.0,
                          signing_state_file=Path("state/soc-signing.json"), database=Path("audit.sqlite"),
                          planning=PlanningConfig(start_delay_s=5.0, batch_window_s=0.2, validity_s=60))
    path = tmp / "soc.toml"
    path.write_text(dumps_toml(to_toml(cfg, omit_defaults=False)))
    return load_config(path)


class Rig:
    """The SOC on its own loop and a stand-in per aircraft reporting at 10 Hz, rolling slowly
    along its route from the start."""

    def __init__(self, cfg, aircraft: dict[str, int] = AIRCRAFT) -> None:
        from soc.app import Soc

        self.loop = asyncio.new_event_loop()
        self.soc = Soc(cfg)
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        asyncio.run_coroutine_threadsafe(self.soc.start(), self.loop).result(30)
        self.routes = self.soc.core.map.to_json()["routes"]
        self.peers = {a: FakeCompanion(self.soc.mavlink_port, s) for a, s in aircraft.items()}
        self._stop = threading.Event()
        self.sim = threading.Thread(target=self._run, daemon=True)
        self.sim.start()

    def _run(self) -> None:
        k = 0
        while not self._stop.is_set():
            k += 1
            for a, p in self.peers.items():
                p.pump()
                (x0, y0), (x1, y1) = self.routes[a][0], self.routes[a][1]
                f = min(0.3, 0.002 * k)  # along the first piece of its route
                p.telemetry(x0 + f * (x1 - x0), y0 + f * (y1 - y0))
            time.sleep(0.1)  # the stand-ins' telemetry rate, not a test decision

    def close(self) -> None:
        self._stop.set()
        self.sim.join(5)
        for p in self.peers.values():
            p.close()
        asyncio.run_coroutine_threadsafe(self.soc.stop(), self.loop).result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


def test_full_scale_layout_in_chromium(tmp_path):
    sync_api = playwright_or_skip()
    SHOTS.mkdir(parents=True, exist_ok=True)
    rig = Rig(_config(tmp_path))
    try:
        with chromium(sync_api) as browser:
            page = browser.new_context(viewport={"width": 1500, "height": 1000}).new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            log_in(page, rig.soc.web_url, "alice", PASSWORDS["alice"])
            for a in AIRCRAFT:
                page.locator(f"[data-testid=marker-{a}]").wait_for(timeout=20000)
            assert page.locator("[data-testid='runway-09/27']").count() == 1
            assert page.locator("rect.stand").count() == 10 and page.locator("rect.holding").count() == 3
            labels = page.eval_on_selector_all("text.tw-label", "els => els.map((e) => e.textContent)")
            assert {"A", "B1", "L"} <= set(labels)
            # the marker of an aircraft at full scale is drawn at full scale (scaled up from the lab's)
            assert "scale(" in page.locator("[data-testid=marker-N172A]").get_attribute("transform")
            page.wait_for_function(
                "() => document.querySelector('[data-testid=marker-N172A]').getAttribute('data-next-hold') === 'A1 hold 09'",
                timeout=10000)
            label = page.locator("text.ac-label", has_text="N172A").text_content()
            assert "via L1 L B1 A A1" in label and "hold A1 hold 09" in label
            # the redraw rate the page itself counts over its last 2 s
            time.sleep(3.0)  # let the page's own 2 s window fill (its measurement, not a wait for state)
            rate = float(page.locator("#rate").inner_text().split()[0])
            print(f"\nconsole redraw with {len(AIRCRAFT)} aircraft on the full-scale layout: {rate:.1f} Hz")
            assert rate >= 5.0, rate
            page.screenshot(path=str(SHOTS / "soc_small_airfield.png"))
            # the operator reroutes N172D (no clearance yet) from stand 10 to stand 1: audited,
            # and its label says the new route
            page.select_option("[data-testid=reroute-aircraft]", "N172D")
            page.select_option("[data-testid=reroute-to]", "1")
            page.click("[data-testid=reroute]")
            page.wait_for_selector("#audit tr[data-kind=command]", timeout=10000)
            row = page.locator("#audit tr[data-kind=command]").first.inner_text()
            assert "alice" in row and "N172D" in row and "reroute" in row
            page.wait_for_function(
                "() => [...document.querySelectorAll('text.ac-label')].some((t) => t.textContent.startsWith('N172D') "
                "&& t.textContent.includes('via L') && !t.textContent.includes('L5'))", timeout=10000)
            assert rig.soc.core.planner.specs["N172D"].waypoints[-1] == pytest.approx((-240.0, -160.0), abs=1e-3)
            # a place the layout does not have: refused, said on the page
            page.evaluate("() => { const o = document.createElement('option'); o.value = 'X9'; o.text = 'X9'; "
                          "document.querySelector('[data-testid=reroute-to]').appendChild(o); }")
            page.select_option("[data-testid=reroute-to]", "X9")
            page.click("[data-testid=reroute]")
            page.wait_for_function("() => document.querySelector('#command-error').textContent.includes('X9')",
                                   timeout=5000)
            assert not errors, errors
    finally:
        rig.close()


def test_reroute_supersedes_a_pending_clearance(tmp_path):
    asyncio.run(_reroute_pending(tmp_path))


async def _reroute_pending(tmp_path):
    from soc.app import Soc
    from tests.soc.helpers import wait_for

    soc = Soc(_config(tmp_path))
    await soc.start()
    peers = {a: FakeCompanion(soc.mavlink_port, s) for a, s in AIRCRAFT.items()}
    starts = {a: w[0] for a, w in soc.core.map.to_json()["routes"].items()}
    try:
        def pump() -> None:
            for p in peers.values():
                p.pump()

        for a, p in peers.items():
            p.telemetry(*starts[a])
        assert await wait_for(lambda: all(t.position is not None for t in soc.core.fleet.tracks.values()), 5, pump)
        peers["N172D"].request()
        assert await wait_for(lambda: soc.core.entries.get("N172D") is not None
                              and soc.core.entries["N172D"].status == "pending", 20, pump)
        first = soc.core.entries["N172D"]
        old_id = first.planned.clearance.clearance_id
        out = soc.core.reroute("alice", "N172D", "1")
        assert out["via"] == ["L"] and first.status == "superseded" and "alice" in first.error
        assert await wait_for(lambda: soc.core.entries["N172D"] is not first
                              and soc.core.entries["N172D"].status == "pending", 20, pump)
        again = soc.core.entries["N172D"].planned
        assert again.clearance.clearance_id != old_id
        assert np.allclose(again.route.points[-1], (-240.0, -160.0), atol=1e-3)
        rows = [r for r in soc.core.audit.rows(kind="command") if r.details.get("command") == "reroute"]
        assert rows and rows[-1].operator == "alice" and rows[-1].details["superseded"] is True
        # (a reroute of an approved clearance: tests/layout/test_soc_reroute.py)
    finally:
        for p in peers.values():
            p.close()
        await soc.stop()


FIFTY = {f"ac{i:02d}": i for i in range(1, 51)}


def _fifty_scenario(tmp: Path) -> Path:
    """50 aircraft standing on the small airfield's taxiways A and L, 24 m and 19 m apart, each
    with a short route ahead of it (waypoints, beside the layout's from / to ones)."""
    places = [(-290.0 + 24.0 * k, -80.0, 10.0) for k in range(25)] + [(-230.0 + 19.0 * k, -160.0, 8.0) for k in range(25)]
    lines = ['[scenario]', 'name = "fifty"', f'layout = "{SCENARIO.parent.parent / "airports" / "small_airfield.geojson"}"',
             "max_time = 240.0", "goal_tolerance = 1.0", "", "[controller]", "d_safe = 7.0", "v_max = 4.0", ""]
    for (a, _), (x, y, ahead) in zip(FIFTY.items(), places):
        lines += ["[[aircraft]]", f'id = "{a}"', "priority = 1", "speed = 3.0", "length = 1.6", "radius = 5.5",
                  f"waypoints = [[{x}, {y}], [{x + ahead}, {y}]]", ""]
    path = tmp / "fifty.toml"
    path.write_text("\n".join(lines))
    return path


def test_fifty_aircraft_on_the_full_scale_layout_redraw(tmp_path):
    sync_api = playwright_or_skip()
    rig = Rig(_config(tmp_path, FIFTY, _fifty_scenario(tmp_path)), FIFTY)
    try:
        with chromium(sync_api) as browser:
            page = browser.new_context(viewport={"width": 1500, "height": 1000}).new_page()
            log_in(page, rig.soc.web_url, "alice", PASSWORDS["alice"])
            page.wait_for_function("() => document.querySelectorAll('.aircraft-marker').length === 50", timeout=30000)
            time.sleep(4.0)  # the page counts its redraws over its last 2 s (its measurement)
            rate = float(page.locator("#rate").inner_text().split()[0])
            print(f"\nconsole redraw with 50 aircraft on the full-scale layout: {rate:.1f} Hz")
            page.screenshot(path=str(SHOTS / "soc_small_airfield_50.png"))
            assert rate >= 5.0, rate
    finally:
        rig.close()
