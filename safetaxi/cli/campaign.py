"""``safetaxi campaign``: randomized scenarios from named families, every chosen method on all
cores, and the report (``safetaxi.campaign``)."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from safetaxi.campaign.families import FAMILIES, SEPARATIONS, document
from safetaxi.campaign.report import markdown, write_report
from safetaxi.campaign.run import FAILING, Progress, cases, load_results, run_campaign
from safetaxi.core.closed_loop import METHODS
from safetaxi.files.toml_write import dumps_toml

MAX_SCENARIOS = 100_000  # per family: a bound on the work one command line can ask for


def scenario_text(family: str, seed: int, separation: str | None = None) -> str:
    """The case's scenario as a scenario file (rerun it with ``safetaxi simulate``)."""
    return dumps_toml(document(family, seed, separation), header=f"safetaxi campaign: family {family!r}, seed {seed}")


def parse_list(text: str, known: tuple[str, ...] | list[str], what: str) -> list[str]:
    """A comma-separated choice (or ``all``); ValueError naming the unknown one."""
    items = list(known) if text.strip() == "all" else [x.strip() for x in text.split(",") if x.strip()]
    unknown = [x for x in items if x not in known]
    if unknown or not items:
        raise ValueError(f"{what} {', '.join(unknown) or '(none)'}: choose from {', '.join(known)} or all")
    return items


def run(families: str, n: int, methods: str, out: Path, *, first_seed: int, workers: int | None,
        resume: bool, progress: bool, separation: str | None = None) -> int:
    """Run the campaign; 0 when every target holds, 1 when one does not (the report says which)."""
    fams = parse_list(families, list(FAMILIES), "family")
    meths = parse_list(methods, METHODS, "method")
    if not 1 <= n <= MAX_SCENARIOS:
        raise ValueError(f"--n {n}: must be 1..{MAX_SCENARIOS}")
    if separation is not None and separation not in SEPARATIONS:
        raise ValueError(f"--separation {separation}: choose from {', '.join(SEPARATIONS)}")
    if resume:
        other = {r.get("separation") for r in load_results(out)} - {separation}
        if other:
            raise ValueError(f"{out}: its results were run with --separation {sorted(map(str, other))[0]}; "
                             "resume with that, or use another --out")
    todo = cases(fams, n, meths, first_seed, separation)
    out.mkdir(parents=True, exist_ok=True)
    keys = {c.key for c in todo}
    before = sum(1 for r in load_results(out) if (r["family"], r["seed"], r["method"]) in keys) if resume else 0
    bar = Progress(len(todo), already=before) if progress else None
    t0 = time.monotonic()
    rows = run_campaign(todo, out, workers=workers or os.cpu_count() or 1, resume=resume, on_result=bar,
                        scenario_text=scenario_text)
    summary = write_report(rows, out, time.monotonic() - t0, ran=len(rows) - before)
    sys.stdout.write(markdown(summary))
    failing = sorted((out / FAILING).glob("*.toml")) if (out / FAILING).is_dir() else []
    sys.stdout.write(f"\nreport: {out / 'report.md'} (JSON {out / 'report.json'}); results {out / 'results.jsonl'}; "
                     f"{len(failing)} failing scenario files in {out / FAILING}\n")
    return 0 if all(t["ok"] for t in summary["targets"]) else 1


__all__ = ["run", "scenario_text", "parse_list", "MAX_SCENARIOS"]
