"""The real SOC in the loop: ``python -m soc CONFIG`` as its own process, on
the harness's lockstep clock, with an operator account the harness logs in with.

    soc = SocProcess(run_dir, scenario_path, [(id, system_id, key_file), ...],
                     lockstep_port=p, auto_approve=True)
    await soc.start()            # config written, process started, console address read
    soc.mavlink_port, soc.web_url
    await soc.command("nv1", "hold")     # the operator's HTTP API, as the console uses it
    state = await soc.state()            # GET /api/state (the console's snapshot)
    rows = await soc.audit()             # GET /api/audit
    await soc.stop()

The configuration is the deployment format (``soc/config.py``) with these HIL
choices: the scenario file itself is the map, ``[clock] source`` is the harness's
``lockstep://``, ``[planning] start_delay_s`` is 2 s when the SOC approves by
itself, 15 s when a person approves (time to look before the planned start:
approved later, an aircraft starts late and its slots no longer hold), the database, signing state and accounts
live in the run directory. The harness's account ``hil`` (random password) is an
operator; given an accounts file (``accounts_file``: people or a browser test
operate the console), the SOC gets a copy of it with ``hil`` added as a viewer,
so the harness only watches.
"""
from __future__ import annotations

import asyncio
import re
import secrets
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Optional

from safetaxi.files.soc_config import ClockConfig, MapSource, PlanningConfig, WebConfig, loopback_config
from safetaxi.files.toml_write import dumps
from safetaxi.paths import program_env

from .processes import die_with_parent, die_with_parent_batch, stop_process_group
from .scenario_run import GEO, SOC_SYSTEM_ID

HIL_OPERATOR = "hil"
START_DELAY_S = 2.0  # auto-approved: the plan only has to reach the aircraft before it starts
MANUAL_START_DELAY_S = 15.0  # approved by a person (or a browser test): time to review and approve
BATCH_WINDOW_S = 0.5
_READY = re.compile(r"SOC console: (\S+)\s+MAVLink: udp port (\d+)")


class SocProcessError(RuntimeError):
    pass


class SocProcess:
    HIL_OPERATOR = HIL_OPERATOR
    def __init__(self, run_dir: Path, scenario_path: Path, aircraft: list[tuple[str, int, Path]], *,
                 lockstep_port: int, auto_approve: bool, web_host: str = "127.0.0.1", web_port: int = 0,
                 accounts_file: Optional[Path] = None, paced: bool = False) -> None:
        self.dir = Path(run_dir)
        self.paced = paced  # the run keeps to the wall clock (hil.processes.die_with_parent_batch)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.scenario_path = Path(scenario_path).resolve()
        self.aircraft = aircraft
        self.lockstep_port = int(lockstep_port)
        self.auto_approve = auto_approve
        self.web_host, self.web_port = web_host, int(web_port)
        self.start_delay_s = START_DELAY_S if auto_approve else MANUAL_START_DELAY_S
        from safetaxi.files.accounts import add_account

        self.accounts_file = self.dir / "accounts.json"
        if accounts_file is not None:
            shutil.copyfile(accounts_file, self.accounts_file)
        self.hil_role = "operator" if accounts_file is None else "viewer"
        self.password = secrets.token_urlsafe(12)
        add_account(self.accounts_file, HIL_OPERATOR, self.hil_role, self.password)
        self._logged_in = False
        self._csrf = ""
        self.config_path = self.dir / "soc.toml"
        self.database = self.dir / "soc-audit.sqlite"
        self.proc: Optional[subprocess.Popen] = None
        self.web_url = ""
        self.mavlink_port = 0
        self._http: Any = None
        self._out_path = self.dir / "stdout.txt"
        self._err_path = self.dir / "stderr.txt"
        self._files: list[Any] = []

    def write_config(self) -> Path:
        cfg = loopback_config(
            [(a, s, k) for a, s, k in self.aircraft], geo=GEO, map=MapSource(scenario=self.scenario_path),
            system_id=SOC_SYSTEM_ID, database=Path(self.database.name), accounts_file=self.accounts_file,
            web=WebConfig(host=self.web_host, port=self.web_port),
            clock=ClockConfig(f"lockstep://127.0.0.1:{self.lockstep_port}"),
            planning=PlanningConfig(start_delay_s=self.start_delay_s, batch_window_s=BATCH_WINDOW_S,
                                    auto_approve=self.auto_approve))
        self.config_path.write_text(dumps(cfg, header="written by the HIL harness (hil/soc_process.py)"))
        return self.config_path

    async def start(self, timeout_s: float = 60.0) -> None:
        self.write_config()
        out, err = open(self._out_path, "wb"), open(self._err_path, "wb")
        self._files = [out, err]
        env = program_env()
        self.proc = subprocess.Popen([sys.executable, "-m", "soc", str(self.config_path)], cwd=str(self.dir),
                                     env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                                     start_new_session=True,
                                     preexec_fn=die_with_parent if self.paced else die_with_parent_batch)
        end = time.monotonic() + timeout_s
        while True:  # a bounded wait for the line the SOC prints once it listens
            m = _READY.search(self._out_path.read_text(errors="replace"))
            if m:
                self.web_url, self.mavlink_port = m.group(1), int(m.group(2))
                break
            if self.proc.poll() is not None:
                raise SocProcessError(f"the SOC exited with {self.proc.returncode}: {self.stderr_tail()}")
            if time.monotonic() > end:
                raise SocProcessError(f"the SOC did not start within {timeout_s:.0f} s: {self.stderr_tail()}")
            await asyncio.sleep(0.05)
        import aiohttp

        # unsafe=True: keep the session cookie of a host given as an IP address (127.0.0.1)
        self._http = aiohttp.ClientSession(base_url=self.web_url.rstrip("/"), cookie_jar=aiohttp.CookieJar(unsafe=True),
                                           timeout=aiohttp.ClientTimeout(total=30))

    async def _login(self) -> None:
        """Log in on first use: after the first TICK, so the audit row has a simulation time."""
        if self._logged_in:
            return
        async with self._http.post("/api/login", json={"username": HIL_OPERATOR, "password": self.password}) as r:
            if r.status != 200:
                raise SocProcessError(f"cannot log in to the SOC as {HIL_OPERATOR}: HTTP {r.status}")
            self._csrf = (await r.json())["csrf"]  # sent with every command (the console's CSRF check)
        self._logged_in = True

    def stderr_tail(self, n: int = 2000) -> str:
        try:
            return self._err_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    async def command(self, aircraft: str, what: str) -> dict[str, Any]:
        """An operator command over the console's API; returns {"status", "body"} (no raise:
        a refused command is part of what a fault run reports)."""
        await self._login()
        async with self._http.post(f"/api/aircraft/{aircraft}/{what}", json={},
                                   headers={"X-CSRF-Token": self._csrf}) as r:
            return {"status": r.status, "body": await r.text()}

    async def state(self) -> dict[str, Any]:
        await self._login()
        async with self._http.get("/api/state") as r:
            if r.status != 200:
                raise SocProcessError(f"GET /api/state: HTTP {r.status}")
            return await r.json()

    async def audit(self) -> list[dict[str, Any]]:
        """Every audit row, oldest first (the console's JSON export)."""
        await self._login()
        async with self._http.get("/api/audit/export", params={"format": "json"}) as r:
            if r.status != 200:
                raise SocProcessError(f"GET /api/audit/export: HTTP {r.status}")
            return await r.json(content_type=None)

    async def stop(self) -> Optional[int]:
        if self._http is not None:
            await self._http.close()
            self._http = None
        # a blocking wait is fine here: nothing else of the run needs the loop any more
        code = stop_process_group(self.proc, grace_s=10.0) if self.proc is not None else None
        for f in self._files:
            f.close()
        self._files = []
        return code


__all__ = ["SocProcess", "SocProcessError", "HIL_OPERATOR", "START_DELAY_S"]
