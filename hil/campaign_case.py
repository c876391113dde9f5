"""One campaign case through the HIL harness (``safetaxi campaign --through hil``): the runner
``safetaxi.campaign.run.run_campaign`` calls in a worker, locally or as a Ray task.

The case's scenario is written out as a scenario file and run twice: with ``simulate`` (the
reference outcome) and through :func:`hil.harness.run_scenario` in lockstep (the exact
companion processes, FMU plants, emulators, the scripted SOC), with the case's fault file.
Each run is isolated: its own temporary directory, its own loopback ports and process groups
(the harness's). The row is the HIL run's result with ``sim`` (simulate's outcome and
completion time), ``diverged`` (the outcomes differ) and ``faults_ok`` (every expectation of
the fault file held; None without one). A failing row keeps the run's recording as
``recordings/<case>.mcap`` in the campaign's directory, for ``safetaxi hil replay``.
"""
from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from safetaxi.campaign.families import scenario_text
from safetaxi.campaign.run import Case, failing, row_of, scenario_of
from safetaxi.files.results import RunResult

RECORDINGS = "recordings"


def run_case(case: Case, out_dir: str) -> dict[str, Any]:
    from safetaxi.core.closed_loop import simulate

    from .harness import run_scenario

    t0 = time.perf_counter()
    sim = RunResult.from_sim(simulate(scenario_of(case.family, case.seed, case.separation), case.method))
    with tempfile.TemporaryDirectory(prefix="safetaxi-campaign-hil-") as tmp:
        scenario = Path(tmp) / f"{case.family}-{case.seed}.toml"
        scenario.write_text(scenario_text(case.family, case.seed, case.separation))
        recording = Path(tmp) / "run.mcap"
        result = run_scenario(scenario, case.method, faults=case.fault_file, record=recording,
                              record_flight_logs=False).to_json()
        row = {**row_of(case), **result, "sim": {"outcome": sim.outcome, "comp_time_s": sim.comp_time_s},
               "diverged": result["outcome"] != sim.outcome,
               "faults_ok": None if result.get("faults") is None else all(f["ok"] for f in result["faults"]),
               "wall_s": round(time.perf_counter() - t0, 3)}
        if failing(row) and recording.is_file():
            kept = Path(out_dir) / RECORDINGS / f"{case.name}.mcap"
            kept.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(recording, kept)
            row["recording"] = str(kept.relative_to(out_dir))
    return row


__all__ = ["run_case", "RECORDINGS"]
