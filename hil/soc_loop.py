"""The real SOC in a HIL run's loop (``soc="real"``): its process on the lockstep clock,
between the relays that carry each aircraft's SOC link (and its faults), the operator
commands of a fault file through its console API, and what it planned and recorded.

Each tick: the relays forward what the companions sent, the SOC ticks, the relays
forward its answers (the companions tick after that). Scenario time 0 is the SOC's plan
epoch plus its start delay, learned from the console's state once it planned (every
0.1 s until then): the prelude lasts as long as the SOC takes.
"""
from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Iterable, Optional

from safetaxi.constants import HIL_TICK_US, SIM_START_US
from safetaxi.files.results import SocCommand, SocResult
from safetaxi.wire.lockstep import LockstepDriver

from .faults import FaultInjector
from .ports import free_udp_port
from .processes import HarnessError
from .soc_process import SocProcess

SOC_PLAN_TIMEOUT_S = 30.0  # simulation time: the real SOC must have planned by then


class SocLoop:
    """The SOC process and its lockstep channel (module text); :meth:`start` makes one."""

    def __init__(self, process: SocProcess, lockstep: LockstepDriver, injector: FaultInjector,
                 actions: list[tuple[float, str, str, int]], auto_approve: bool) -> None:
        self.process = process
        self.lockstep = lockstep
        self.injector = injector
        self.auto_approve = auto_approve
        self._actions = sorted(actions)  # (scenario time, aircraft, command, fault)
        self.commands: list[SocCommand] = []
        self._final: dict[str, Any] = {}
        self.planned_order: dict[str, list[str]] = {}
        self.exit_code: Optional[int] = None

    @classmethod
    async def start(cls, run_dir: Path, scenario_path: Path, aircraft: Iterable[tuple[str, int, bytes]],
                    injector: FaultInjector, *, auto_approve: bool, web_port: int = 0,
                    accounts: Optional[Path] = None, paced: bool = False) -> SocLoop:
        """The SOC process for ``aircraft`` (id, system id, signing key), started (``paced``: the
        run keeps to the wall clock)."""
        run_dir.mkdir()
        members = []
        for aid, system_id, key in aircraft:  # the SOC's own copy of each aircraft's key, as deployed
            key_file = run_dir / f"{aid}.key"
            key_file.write_text(key.hex() + "\n")
            os.chmod(key_file, 0o600)
            members.append((aid, system_id, key_file))
        port = free_udp_port()
        soc = SocProcess(run_dir, scenario_path, members, lockstep_port=port, auto_approve=auto_approve,
                         web_port=web_port, accounts_file=accounts, paced=paced)
        await soc.start()
        lockstep = LockstepDriver([("127.0.0.1", port)])
        await lockstep.open()
        actions = [(t, aid, kind, i) for aid, _s, _k in members for t, kind, i in injector.operator_actions(aid)]
        return cls(soc, lockstep, injector, actions, auto_approve)

    @property
    def mavlink_port(self) -> int:
        return self.process.mavlink_port

    def check_alive(self) -> None:
        if not self.process.alive():
            raise HarnessError(f"the SOC exited with {self.process.proc.returncode}:\n{self.process.stderr_tail()}")

    async def tick(self, now: float, t_us: int, relays: list[Any], timeout_s: float,
                   on_wait: Callable[[], None]) -> None:
        """The SOC's part of one tick, between the relays' two steps."""
        for r in relays:
            r.step(now)
        await self.lockstep.tick(t_us, timeout_s, on_wait=on_wait)
        for r in relays:
            r.step(now)

    async def planned_start_tick(self, k: int) -> Optional[int]:
        """The tick of scenario time 0 once the SOC planned, else None (:class:`HarnessError`
        when it has not planned within ``SOC_PLAN_TIMEOUT_S``)."""
        sched = (await self.process.state()).get("schedule")
        if sched and sched.get("epoch") is not None:
            t0 = float(sched["epoch"]) + self.process.start_delay_s
            return int(round((t0 * 1e6 - SIM_START_US) / HIL_TICK_US))
        if k * HIL_TICK_US / 1e6 > SOC_PLAN_TIMEOUT_S:
            raise HarnessError(f"the SOC planned no clearance within {SOC_PLAN_TIMEOUT_S:.0f} s "
                               f"(simulation time):\n{self.process.stderr_tail()}")
        return None

    async def operator_commands(self, t: float) -> None:
        """The fault file's operator commands due at scenario time t, through the console's API."""
        while self._actions and self._actions[0][0] <= t + 1e-9:
            t_act, aid, what, fault = self._actions.pop(0)
            r = await self.process.command(aid, what)
            if r["status"] == 200:
                self.injector.hit(fault)
            self.commands.append(SocCommand(round(t, 3), t_act, aid, what, r["status"], r["body"]))

    async def collect(self) -> None:
        """What the SOC planned and recorded (its console state and audit trail), at the end."""
        st = await self.process.state()
        rows = await self.process.audit()
        sched = st.get("schedule") or {}
        self.planned_order = {i["id"]: i["order"] for i in sched.get("intersections", [])}
        self._final = {
            "plan_epoch_unix": sched.get("epoch"),
            "queue": {q["aircraft"]: q["status"] for q in st.get("queue", [])},
            "alerts": [a.get("kind") for a in st.get("alerts", [])],
            "audit_rows": dict(sorted(Counter(r["kind"] for r in rows).items())),
            "decisions": [(r["operator"], r["aircraft"], r["details"].get("command")) for r in rows
                          if r["kind"] == "decision"],
        }

    async def stop(self) -> Optional[int]:
        """Stop the SOC (idempotent); its exit status."""
        self.exit_code = await self.process.stop()
        return self.exit_code

    def result(self) -> SocResult:
        return SocResult(console=self.process.web_url, clock="lockstep", auto_approve=self.auto_approve,
                         exit_code=self.exit_code, commands=self.commands, **self._final)

    async def close(self) -> None:
        self.lockstep.close()
        try:
            await self.process.stop()  # idempotent: the normal end already stopped it
        except Exception:
            pass


__all__ = ["SocLoop", "SOC_PLAN_TIMEOUT_S"]
