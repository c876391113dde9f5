"""Running a campaign: every (family, seed, method) case on all cores, results as they arrive.

Each case generates its scenario from the family and seed (:mod:`.families`), runs
``simulate`` with one method and keeps the run's summary with the family, the seed and the
wall time. Results go to ``results.jsonl`` in the output directory one line per case as soon
as it finishes, so a cancelled campaign keeps what it finished and ``resume`` continues it
(cases already in the file are not run again). A case whose SAFE-TAXI run did not complete
(refusals aside), or had an incident, has its scenario written to ``failing/`` as a scenario
file, to rerun with ``safetaxi simulate`` and keep as a regression fixture.
"""
from __future__ import annotations

import json
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from .families import document

RESULTS = "results.jsonl"
FAILING = "failing"


@dataclass(frozen=True)
class Case:
    family: str
    seed: int
    method: str
    separation: str | None = None  # the planner's mode, when not the project default

    @property
    def key(self) -> tuple[str, int, str]:
        return self.family, self.seed, self.method


def scenario_of(family: str, seed: int, separation: str | None = None):
    """The scenario of a case (the family's document through the scenario reader)."""
    from safetaxi.files.scenario_file import parse_scenario

    return parse_scenario(document(family, seed, separation), f"{family}-{seed}")


def run_case(case: Case) -> dict[str, Any]:
    """One case, in a worker process: the run's summary, the family, seed and wall time."""
    from safetaxi.core.closed_loop import simulate
    from safetaxi.files.results import RunResult

    t0 = time.perf_counter()
    summary = RunResult.from_sim(simulate(scenario_of(case.family, case.seed, case.separation), case.method)).to_json()
    return {"family": case.family, "seed": case.seed, "separation": case.separation, **summary,
            "wall_s": round(time.perf_counter() - t0, 3)}


def failing(row: dict[str, Any]) -> bool:
    """A SAFE-TAXI run to keep as a regression case."""
    return row["method"] == "safetaxi" and (row["outcome"] not in ("completed", "refused") or bool(row["incidents"]))


def cases(families: Iterable[str], n: int, methods: Iterable[str], first_seed: int = 0,
          separation: str | None = None) -> list[Case]:
    """Seed by seed across the families, so a campaign cut short covers every family alike."""
    families, methods = list(families), list(methods)
    return [Case(f, s, m, separation) for s in range(first_seed, first_seed + n) for f in families for m in methods]


def load_results(out_dir: Path) -> list[dict[str, Any]]:
    path = out_dir / RESULTS
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by a kill: that case runs again
    return rows


def run_campaign(todo: list[Case], out_dir: Path, *, workers: int | None = None, resume: bool = False,
                 on_result: Callable[[dict[str, Any], int, int], None] | None = None,
                 scenario_text: Callable[[str, int, str | None], str] | None = None) -> list[dict[str, Any]]:
    """Run the cases not yet in ``out_dir`` (all of them unless ``resume``); every result is
    appended to ``results.jsonl`` as it arrives. Returns every result of the campaign."""
    out_dir.mkdir(parents=True, exist_ok=True)
    done = load_results(out_dir) if resume else []
    if not resume:
        (out_dir / RESULTS).write_text("")
    seen = {(r["family"], r["seed"], r["method"]) for r in done}
    pending = [c for c in todo if c.key not in seen]
    rows = [r for r in done if (r["family"], r["seed"], r["method"]) in {c.key for c in todo}]
    workers = workers or max(1, os.cpu_count() or 1)
    with open(out_dir / RESULTS, "a") as sink, ProcessPoolExecutor(workers) as pool:
        running = {pool.submit(run_case, c): c for c in pending[: 2 * workers]}
        queue = pending[2 * workers:]
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in finished:
                c = running.pop(f)
                try:
                    row = f.result()
                except Exception as exc:  # a case that crashed is a result too, never lost
                    row = {"family": c.family, "seed": c.seed, "separation": c.separation, "method": c.method,
                           "outcome": "error",
                           "error": f"{type(exc).__name__}: {exc}", "incidents": [], "wall_s": None}
                sink.write(json.dumps(row) + "\n")
                sink.flush()
                rows.append(row)
                if scenario_text is not None and (failing(row) or row["outcome"] == "error"):
                    d = out_dir / FAILING
                    d.mkdir(exist_ok=True)
                    (d / f"{c.family}-{c.seed}.toml").write_text(scenario_text(c.family, c.seed, c.separation))
                if on_result is not None:
                    on_result(row, len(rows), len(rows) + len(running) + len(queue) - 1)
                if queue:
                    nxt = queue.pop(0)
                    running[pool.submit(run_case, nxt)] = nxt
    return rows


class Progress:
    """A one-line progress bar on stderr: done / total, failing, elapsed, ETA."""

    WIDTH = 30

    def __init__(self, total: int, stream: Any = sys.stderr, *, already: int = 0) -> None:
        self.total, self.stream = max(total, 1), stream
        self.already = already  # done by an earlier run (resume): not in the rate
        self.t0 = time.monotonic()
        self.failing = 0

    def __call__(self, row: dict[str, Any], done: int, total: int) -> None:
        self.failing += failing(row) or row["outcome"] == "error"
        elapsed = time.monotonic() - self.t0
        eta = elapsed / max(done - self.already, 1) * max(self.total - done, 0)
        filled = int(self.WIDTH * done / self.total)
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.WIDTH - filled)}] {done}/{self.total} "
                          f"failing {self.failing}  {elapsed:5.0f} s, ETA {eta:5.0f} s")
        self.stream.flush()
        if done >= self.total:
            self.stream.write("\n")


__all__ = ["Case", "cases", "run_case", "run_campaign", "load_results", "failing", "scenario_of", "Progress",
           "RESULTS", "FAILING"]
