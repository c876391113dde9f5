"""``safetaxi simulate``: run methods on a scenario and format Table I."""
from __future__ import annotations

import sys

from companion.safetaxi.closed_loop import SimResult, simulate
from companion.safetaxi.scenario import Scenario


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


def table(results: list[SimResult]) -> str:
    head = f"{'method':<12} {'outcome':<10} {'comp-time (s)':>13} {'avg-acc-var':>11} {'min clear (m)':>13} {'min h':>8} {'solve ms med/p99/max':>22} {'fallbacks':>9}"
    lines = [f"scenario: {results[0].scenario}" if results else "", head, "-" * len(head)]
    for r in results:
        s = r.summary()
        ms = s["solve_ms"]
        lines.append(
            f"{r.method:<12} {r.outcome:<10} {_fmt(s['comp_time_s'], '.1f'):>13} {_fmt(s['avg_acc_var'], '.4f'):>11} "
            f"{s['min_clearance_m']:>13.3f} {s['min_cbf_h']:>8.4f} "
            f"{ms['median']:>7.2f}/{ms['p99']:>6.2f}/{ms['max']:>6.2f} {sum(r.events[k] for k in ('shifted', 'brake')):>9}"
        )
    return "\n".join(lines)
