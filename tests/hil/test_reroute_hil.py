"""An operator's reroute of a taxiing aircraft during a real HIL run: `safetaxi hil run
fixtures/scenarios/lab_floor.toml --soc real` (eight companion processes, the emulators, FMU
plants, the SOC process), driven over the SOC's web API as an operator's console drives it. The
first aircraft seen taxiing at speed is rerouted to where it is cleared to (the run at wall-clock
speed, so the API's polls see it brake); the SOC holds it and,
once the real companion reports it at rest, plans its clearance from where it stopped. It is
approved again, goes on, and the run completes. Every wait is bounded."""
from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import aiohttp

from safetaxi.files.accounts import add_account
from tests.hil.harness_cli import console_url, interrupt

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "fixtures" / "scenarios" / "lab_floor.toml"
PASSWORD = "carol-operator-pw"


async def _operate(url: str, proc: subprocess.Popen) -> dict:
    """Approves every clearance that waits for it, reroutes one taxiing aircraft; what it saw."""
    seen: dict = {"rerouted": None, "states": [], "rows": []}
    async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
        async with s.post(url + "api/login", json={"username": "carol", "password": PASSWORD}) as r:
            assert r.status == 200
            s.headers["X-CSRF-Token"] = (await r.json())["csrf"]
        approved: set[tuple[str, int]] = set()
        end = time.monotonic() + 240
        while time.monotonic() < end and proc.poll() is None:
            try:
                async with s.get(url + "api/state") as r:
                    state = await r.json()
                if seen["rerouted"]:
                    async with s.get(url + "api/audit?limit=1000") as r:
                        seen["rows"] = await r.json()
            except aiohttp.ClientConnectorError:  # the run is over: the SOC stopped
                break
            for a in state["aircraft"]:
                q = a["clearance"]
                if q and q["status"] == "pending" and (a["id"], q["clearance_id"]) not in approved:
                    async with s.post(url + f"api/aircraft/{a['id']}/approve", json={}) as r:
                        assert r.status == 200, await r.text()
                    approved.add((a["id"], q["clearance_id"]))
                if a["id"] == seen["rerouted"]:
                    seen["states"].append((a["state_name"], a["speed"], q["status"] if q else None))
            if seen["rerouted"] is None:
                moving = [a for a in state["aircraft"] if a["state_name"] == "taxiing" and (a["speed"] or 0.0) > 0.3
                          and a["cleared"] and a["cleared"]["to"]]
                if moving:
                    a = moving[0]
                    async with s.post(url + f"api/aircraft/{a['id']}/reroute", json={"to": a["cleared"]["to"]}) as r:
                        assert r.status == 200, await r.text()
                        assert (await r.json())["status"] == "stopping"
                    seen["rerouted"], seen["speed"] = a["id"], a["speed"]
            await asyncio.sleep(0.1)
    seen["approved"] = approved
    return seen


def test_a_taxiing_aircraft_rerouted_in_a_hil_run_is_planned_from_where_it_stopped(tmp_path):
    accounts = tmp_path / "accounts.json"
    add_account(accounts, "carol", "operator", PASSWORD)
    proc = subprocess.Popen([sys.executable, "-m", "safetaxi.cli", "hil", "run", str(SCENARIO), "--soc", "real",
                             "--soc-accounts", str(accounts), "--speed", "1", "--json"],
                            cwd=str(ROOT), stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        url = console_url(proc, 180)
        seen = asyncio.run(_operate(url, proc))
        out, err = proc.communicate(timeout=300)
    finally:
        interrupt(proc)
    assert proc.returncode == 0, err.decode(errors="replace")[-3000:]
    a = seen["rerouted"]
    assert a is not None, "no aircraft was seen taxiing at speed"
    # held, not planned until at rest: "stopping" while it still moved, then its clearance went up
    statuses = [q for _s, _v, q in seen["states"]]
    assert "stopping" in statuses and statuses[-1] in ("pending", "approved", "arrived"), statuses
    moving_while_stopping = [v for _s, v, q in seen["states"] if q == "stopping" and v is not None and v > 0.05]
    assert moving_while_stopping, seen["states"]  # the real aircraft was still rolling when it was held
    rows = [r for r in seen["rows"] if r["aircraft"] == a]
    (expected,) = [r for r in rows if r["kind"] == "plan" and r["details"].get("reason") == "reroute"]
    (at_rest,) = [r for r in rows if r["kind"] == "plan" and r["details"].get("reason") == "reroute: at rest"]
    # the clearance starts where it stopped: the plan's first waypoint, where the SOC saw it at rest
    first = at_rest["details"]["waypoints"][0]
    assert math.dist(first[:2], at_rest["details"]["from_position"]) < 0.01
    held_from = next(r for r in rows if r["kind"] == "command" and r["details"].get("command") == "reroute")
    assert abs(at_rest["details"]["off_expected_m"]
               - math.dist(at_rest["details"]["from_position"], held_from["details"]["from_position"])) < 0.002
    assert expected["id"] < at_rest["id"]
    up = [r for r in rows if r["kind"] == "upload" and r["details"]["clearance_id"] == at_rest["details"]["clearance_id"]]
    assert up and up[0]["details"]["ok"] is True
    assert (a, at_rest["details"]["clearance_id"]) in seen["approved"]
    result = json.loads(out)
    assert result["outcome"] == "completed" and result["collisions"] == 0, result["outcome"]
