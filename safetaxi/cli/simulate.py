"""``safetaxi simulate``: run methods on a scenario and format Table I."""
from __future__ import annotations

import sys

from safetaxi.core.closed_loop import SimResult, simulate
from safetaxi.core.scenario import Scenario


def run_methods(scenario: Scenario, methods: list[str], progress: bool) -> list[SimResult]:
    results = []
    for method in methods:
        if progress:
            results.append(simulate(scenario, method, progress=_ProgressBar(method, scenario.max_time)))
            sys.stderr.write("\n")
        else:
            results.append(simulate(scenario, method))
    return results


class _ProgressBar:
    """A one-line terminal progress bar over simulated time (stderr)."""

    WIDTH = 30

    def __init__(self, label: str, total_s: float) -> None:
        self.label, self.total_s, self._shown = label, total_s, -1

    def __call__(self, t: float) -> None:
        filled = int(self.WIDTH * min(t / self.total_s, 1.0))
        if filled != self._shown:
            self._shown = filled
            sys.stderr.write(f"\r{self.label:<12} [{'#' * filled}{'.' * (self.WIDTH - filled)}] t = {t:5.1f} s")
            sys.stderr.flush()


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table(rows: list[dict]) -> str:
    """Table I from result summaries: ``SimResult.summary()`` or ``safetaxi hil run``'s result
    (the same keys); fallbacks = the shifted-plan and braking steps."""
    head = f"{'method':<12} {'outcome':<10} {'comp-time (s)':>13} {'avg-acc-var':>11} {'min clear (m)':>13} {'min h':>8} {'solve ms med/p99/max':>22} {'fallbacks':>9}"
    lines = [f"scenario: {rows[0]['scenario']}" if rows else "", head, "-" * len(head)]
    for s in rows:
        ms = s["solve_ms"]
        fb = sum(v for k, v in s["fallbacks"].items() if k in ("shifted", "brake"))
        lines.append(
            f"{s['method']:<12} {s['outcome']:<10} {_fmt(s['comp_time_s'], '.1f'):>13} {_fmt(s['avg_acc_var'], '.4f'):>11} "
            f"{_fmt(s['min_clearance_m'], '.3f'):>13} {_fmt(s['min_cbf_h'], '.4f'):>8} "
            f"{_fmt(ms['median'], '7.2f')}/{_fmt(ms['p99'], '6.2f')}/{_fmt(ms['max'], '6.2f')} {fb:>9}"
        )
    return "\n".join(lines)
