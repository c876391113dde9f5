"""``safetaxi campaign``: randomized scenarios from named families, every chosen method, through
``simulate`` or the HIL harness (crossed with fault files), on this machine's cores or a Ray
cluster, and the report, rewritten as results arrive (``safetaxi.campaign``)."""
from __future__ import annotations

import sys
from pathlib import Path

from safetaxi.campaign.families import FAMILIES, SEPARATIONS
from safetaxi.campaign.pools import make_pool
from safetaxi.campaign.report import LiveReport, markdown
from safetaxi.campaign.run import FAILING, THROUGH, Progress, cases, key_of, load_results, run_campaign, run_case
from safetaxi.core.closed_loop import METHODS

MAX_SCENARIOS = 100_000  # per family: a bound on the work one command line can ask for
HIL_CPUS = 2.0  # a HIL run's companions, plants and harness keep about two cores busy


def parse_list(text: str, known: tuple[str, ...] | list[str], what: str) -> list[str]:
    """A comma-separated choice (or ``all``); ValueError naming the unknown one."""
    items = list(known) if text.strip() == "all" else [x.strip() for x in text.split(",") if x.strip()]
    unknown = [x for x in items if x not in known]
    if unknown or not items:
        raise ValueError(f"{what} {', '.join(unknown) or '(none)'}: choose from {', '.join(known)} or all")
    return items


def run(families: str, n: int, methods: str, out: Path, *, first_seed: int, workers: int | None,
        resume: bool, progress: bool, separation: str | None = None, through: str = "sim",
        faults: list[Path] | None = None, ray: str | None = None) -> int:
    """Run the campaign; 0 when every target holds, 1 when one does not (the report says which)."""
    fams = parse_list(families, list(FAMILIES), "family")
    meths = parse_list(methods, METHODS, "method")
    if not 1 <= n <= MAX_SCENARIOS:
        raise ValueError(f"--n {n}: must be 1..{MAX_SCENARIOS}")
    if separation is not None and separation not in SEPARATIONS:
        raise ValueError(f"--separation {separation}: choose from {', '.join(SEPARATIONS)}")
    if through not in THROUGH:
        raise ValueError(f"--through {through}: choose from {', '.join(THROUGH)}")
    if faults and through != "hil":
        raise ValueError("--faults: fault files act on the HIL harness; add --through hil")
    fault_files = [_checked_fault_file(f) for f in faults or []] or [None]
    if resume:
        other = {(r.get("separation"), r.get("through", "sim")) for r in load_results(out)} - {(separation, through)}
        if other:
            sep, thr = sorted(other, key=str)[0]
            raise ValueError(f"{out}: its results were run with --separation {sep or 'geometry'} --through {thr}; "
                             "resume with those, or use another --out")
    todo = cases(fams, n, meths, first_seed, separation, through, fault_files)
    out.mkdir(parents=True, exist_ok=True)
    keys = {c.key for c in todo}
    before = sum(1 for r in load_results(out) if key_of(r) in keys) if resume else 0
    if through == "hil":
        from hil.campaign_case import run_case as runner
    else:
        runner = run_case
    bar = Progress(len(todo), already=before) if progress else None
    live = LiveReport(out, already=before)

    def on_result(row, rows, total):
        live(row, rows, total)
        if bar is not None:
            bar(row, rows, total)

    pool = make_pool(ray, workers, HIL_CPUS if through == "hil" else 1.0)
    try:
        rows = run_campaign(todo, out, pool, runner=runner, resume=resume, on_result=on_result)
    finally:
        pool.close()
    summary = live.finish(rows)
    sys.stdout.write(markdown(summary))
    failing = sorted((out / FAILING).glob("*.toml")) if (out / FAILING).is_dir() else []
    sys.stdout.write(f"\nreport: {out / 'report.md'} (JSON {out / 'report.json'}, JUnit {out / 'junit.xml'}); "
                     f"results {out / 'results.jsonl'}; {len(failing)} failing scenario files in {out / FAILING}\n")
    return 0 if all(t["ok"] for t in summary["targets"]) else 1


def _checked_fault_file(path: Path) -> str:
    """A fault file that reads (its errors now, not in every run); its absolute path, so a
    worker elsewhere in the same file system finds it."""
    from hil.faults import load_faults

    load_faults(path)
    return str(Path(path).resolve())


__all__ = ["run", "parse_list", "MAX_SCENARIOS"]
