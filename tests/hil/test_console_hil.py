"""The SOC console in a real browser during a real HIL run: `safetaxi hil run
--soc real` (four companion processes, the emulators, FMU plants, the SOC process
on the lockstep clock), operated by Playwright driving Debian's Chromium: log in,
watch the markers, approve every pending clearance, see the aircraft taxi and the
audit rows appear; a viewer's command refused. The run then completes, and its
result names the browser's operator as the one who approved. Screenshots go to
out/screenshots/. Every wait is bounded (Playwright timeouts, the run's own)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from safetaxi.files.accounts import add_account
from tests.browser import chromium, log_in, playwright_or_skip
from tests.hil.harness_cli import console_url, interrupt

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "fixtures" / "scenarios" / "paper_intersection.toml"
SHOTS = ROOT / "out" / "screenshots"
AIRCRAFT = ("nv1", "nv2", "nv3", "nv4")
PASSWORDS = {"carol": "carol-operator-pw", "dave": "dave-viewer-pw"}


def test_operator_approves_a_hil_run_in_chromium(tmp_path):
    sync_api = playwright_or_skip()
    SHOTS.mkdir(parents=True, exist_ok=True)
    accounts = tmp_path / "accounts.json"
    add_account(accounts, "carol", "operator", PASSWORDS["carol"])
    add_account(accounts, "dave", "viewer", PASSWORDS["dave"])
    # speed 2: the 15 s the SOC leaves for approval are 7.5 s of wall time
    proc = subprocess.Popen([sys.executable, "-m", "safetaxi.cli", "hil", "run", str(SCENARIO), "--soc", "real",
                             "--soc-accounts", str(accounts), "--speed", "2", "--json"],
                            cwd=str(ROOT), stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        url = console_url(proc, 180)
        with chromium(sync_api) as browser:
            page = browser.new_context(viewport={"width": 1500, "height": 1000}).new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            log_in(page, url, "carol", PASSWORDS["carol"])
            for a in AIRCRAFT:
                page.locator(f"[data-testid=marker-{a}]").wait_for(timeout=30000)
            for a in AIRCRAFT:  # the SOC planned them as one batch and uploaded the clearances
                page.wait_for_selector(f"[data-testid=approve-{a}]:not([disabled])", timeout=30000)
            page.wait_for_selector("#timeline rect", timeout=5000)
            page.screenshot(path=str(SHOTS / "hil_pending.png"))
            for a in AIRCRAFT:
                page.click(f"[data-testid=approve-{a}]")
            page.wait_for_function("() => document.querySelectorAll('#audit tr[data-kind=decision]').length >= 4",
                                   timeout=10000)
            rows = page.locator("#audit tr[data-kind=decision]").all_inner_texts()
            assert all(any(a in r and "carol" in r and "approve" in r for r in rows) for a in AIRCRAFT), rows
            # nv2 goes first (priority 1): it taxis and its marker moves along its route (north)
            page.wait_for_function(
                "() => document.querySelector('[data-testid=marker-nv2]').getAttribute('data-state') === 'taxiing'",
                timeout=30000)
            y0 = float(page.locator("[data-testid=marker-nv2]").get_attribute("data-y"))
            page.wait_for_function(
                "y0 => parseFloat(document.querySelector('[data-testid=marker-nv2]').getAttribute('data-y')) > y0 + 0.3",
                arg=y0, timeout=30000)
            page.screenshot(path=str(SHOTS / "hil_taxiing.png"))
            assert not errors, errors
            # a viewer watches the same run but cannot command it
            vpage = browser.new_context().new_page()
            log_in(vpage, url, "dave", PASSWORDS["dave"])
            vpage.locator("[data-testid=marker-nv1]").wait_for(timeout=15000)
            assert vpage.locator("[data-testid=approve-nv1]").count() == 0
            status = vpage.evaluate("() => fetch('/api/aircraft/nv1/hold', {method: 'POST'}).then(r => r.status)")
            assert status == 403
        out, err = proc.communicate(timeout=300)
    finally:
        interrupt(proc)
    assert proc.returncode == 0, err.decode(errors="replace")[-3000:]
    result = json.loads(out)
    assert result["outcome"] == "completed" and result["collisions"] == 0
    assert sorted(a for o, a, c in result["soc"]["decisions"] if o == "carol" and c == "approve") == list(AIRCRAFT)
    assert result["soc"]["audit_rows"]["refused"] >= 1  # the viewer's hold
    assert result["passing_order"] == {"X1": ["nv2", "nv1", "nv3", "nv4"]}
