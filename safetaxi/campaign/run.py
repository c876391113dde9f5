"""Running a campaign: every (family, seed, method) case on a pool of workers, results as they arrive.

Each case generates its scenario from the family and seed (:mod:`.families`) and runs it with
one method: through ``simulate`` here (:func:`run_case`), or through the HIL harness with a
fault file (``hil.campaign_case.run_case``, given as the ``runner``). Its row is the run's
summary with the family, the seed and the wall time. Rows go to ``results.jsonl`` in the
output directory one line per case as soon as it finishes, so a cancelled campaign keeps what
it finished and ``resume`` continues it (cases already in the file are not run again). A
failing case (:func:`failing`) has its scenario written to ``failing/`` as a scenario file, to
rerun with ``safetaxi simulate`` and keep as a regression fixture. The pool is a local process
pool or a Ray cluster (:mod:`.pools`): the same cases, the same rows.
"""
from __future__ import annotations

import json
import sys
import time
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from .families import document, scenario_text

RESULTS = "results.jsonl"
FAILING = "failing"
THROUGH = ("sim", "hil")


@dataclass(frozen=True)
class Case:
    family: str
    seed: int
    method: str
    separation: str | None = None  # the planner's mode, when not the project default
    through: str = "sim"  # "sim": simulate; "hil": the HIL harness (lockstep), compared with simulate
    fault_file: str | None = None  # a fault file for a HIL run (its path)

    @property
    def key(self) -> tuple[str, int, str, str, str | None]:
        return self.family, self.seed, self.method, self.through, self.fault_file

    @property
    def name(self) -> str:
        """Unique in a campaign: a file name and a JUnit test case's."""
        tail = "" if self.fault_file is None else "-" + Path(self.fault_file).stem
        return f"{self.family}-{self.seed}-{self.method}" + ("-hil" if self.through == "hil" else "") + tail


def key_of(row: dict[str, Any]) -> tuple[str, int, str, str, str | None]:
    """A result row's case key (a row without ``through`` is a simulate run without a fault file)."""
    return row["family"], row["seed"], row["method"], row.get("through", "sim"), row.get("fault_file")


def scenario_of(family: str, seed: int, separation: str | None = None):
    """The scenario of a case (the family's document through the scenario reader)."""
    from safetaxi.files.scenario_file import parse_scenario

    return parse_scenario(document(family, seed, separation), f"{family}-{seed}")


def row_of(case: Case) -> dict[str, Any]:
    """The fields of a case every row starts with."""
    return {"family": case.family, "seed": case.seed, "separation": case.separation, "through": case.through,
            "fault_file": case.fault_file}


def run_case(case: Case, out_dir: str | None = None) -> dict[str, Any]:
    """One case through ``simulate``, in a worker: the run's summary with the case and the wall
    time. (``out_dir``: where a runner may keep files; this one keeps none.)"""
    from safetaxi.core.closed_loop import simulate
    from safetaxi.files.results import RunResult

    t0 = time.perf_counter()
    summary = RunResult.from_sim(simulate(scenario_of(case.family, case.seed, case.separation), case.method)).to_json()
    return {**row_of(case), **summary, "wall_s": round(time.perf_counter() - t0, 3)}


def failing(row: dict[str, Any]) -> bool:
    """A run to keep as a regression case: one that crashed, a HIL run whose outcome is not
    simulate's or whose fault expectations failed, a SAFE-TAXI run that did not complete
    (refusals aside) or had an incident."""
    if row["outcome"] == "error" or row.get("diverged") or row.get("faults_ok") is False:
        return True
    return row["method"] == "safetaxi" and (row["outcome"] not in ("completed", "refused") or bool(row["incidents"]))


def cases(families: Iterable[str], n: int, methods: Iterable[str], first_seed: int = 0,
          separation: str | None = None, through: str = "sim",
          fault_files: Iterable[str | None] = (None,)) -> list[Case]:
    """Seed by seed across the families (then methods, then fault files), so a campaign cut
    short covers every family alike."""
    families, methods, fault_files = list(families), list(methods), list(fault_files)
    return [Case(f, s, m, separation, through, x) for s in range(first_seed, first_seed + n)
            for f in families for m in methods for x in fault_files]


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


def run_campaign(todo: list[Case], out_dir: Path, pool: Any, *, runner: Callable[[Case, str], dict[str, Any]] = run_case,
                 resume: bool = False, on_result: Callable[[dict[str, Any], list[dict[str, Any]], int], None] | None = None
                 ) -> list[dict[str, Any]]:
    """Run the cases not yet in ``out_dir`` (all of them unless ``resume``) on ``pool``
    (:mod:`.pools`; ``pool.slots`` cases are kept in flight); every result is appended to
    ``results.jsonl`` as it arrives, then ``on_result(row, rows so far, total)``. Returns every
    result of the campaign."""
    out_dir.mkdir(parents=True, exist_ok=True)
    done = load_results(out_dir) if resume else []
    if not resume:
        (out_dir / RESULTS).write_text("")
    wanted = {c.key for c in todo}
    seen = {key_of(r) for r in done}
    pending = [c for c in todo if c.key not in seen]
    rows = [r for r in done if key_of(r) in wanted]
    total = len(rows) + len(pending)
    in_flight = 2 * max(1, pool.slots)
    with open(out_dir / RESULTS, "a") as sink:
        running = {pool.submit(runner, c, str(out_dir)): c for c in pending[:in_flight]}
        queue = pending[in_flight:]
        while running:
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for f in finished:
                c = running.pop(f)
                try:
                    row = f.result()
                except Exception as exc:  # a case that crashed is a result too, never lost
                    row = {**row_of(c), "method": c.method, "outcome": "error",
                           "error": f"{type(exc).__name__}: {exc}", "incidents": [], "wall_s": None}
                sink.write(json.dumps(row) + "\n")
                sink.flush()
                rows.append(row)
                if failing(row):
                    d = out_dir / FAILING
                    d.mkdir(exist_ok=True)
                    (d / f"{c.family}-{c.seed}.toml").write_text(scenario_text(c.family, c.seed, c.separation))
                if on_result is not None:
                    on_result(row, rows, total)
                if queue:
                    nxt = queue.pop(0)
                    running[pool.submit(runner, nxt, str(out_dir))] = nxt
    return rows


class Progress:
    """A one-line progress bar on stderr: done / total, failing, elapsed, ETA."""

    WIDTH = 30

    def __init__(self, total: int, stream: Any = sys.stderr, *, already: int = 0) -> None:
        self.total, self.stream = max(total, 1), stream
        self.already = already  # done by an earlier run (resume): not in the rate
        self.t0 = time.monotonic()
        self.failing = 0

    def __call__(self, row: dict[str, Any], rows: list[dict[str, Any]], total: int) -> None:
        done = len(rows)
        self.failing += failing(row)
        elapsed = time.monotonic() - self.t0
        eta = elapsed / max(done - self.already, 1) * max(self.total - done, 0)
        filled = int(self.WIDTH * done / self.total)
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.WIDTH - filled)}] {done}/{self.total} "
                          f"failing {self.failing}  {elapsed:5.0f} s, ETA {eta:5.0f} s")
        self.stream.flush()
        if done >= self.total:
            self.stream.write("\n")


__all__ = ["Case", "cases", "run_case", "run_campaign", "load_results", "failing", "scenario_of", "row_of", "key_of",
           "Progress", "RESULTS", "FAILING", "THROUGH"]
