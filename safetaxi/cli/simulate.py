"""``safetaxi simulate``: run methods on a scenario (Table I: :func:`safetaxi.files.results.table`)."""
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
