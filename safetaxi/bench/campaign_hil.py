"""``safetaxi bench campaign-hil``: a sample of a campaign's scenarios through the HIL harness
(lockstep: the real companion processes, the FMU plants, the emulators, the scripted SOC on the
core's traffic), each outcome compared with ``simulate``'s for the same scenario.

The sample is the first ``per_family`` seeds of each family in the campaign's
``results.jsonl`` (``safetaxi campaign``): those rows are the simulation's outcomes. Each
scenario is written out as a scenario file and run with ``hil.harness.run_scenario``, one after
the other (a HIL run uses every core). Results go to ``hil.jsonl`` as they arrive (``resume``
keeps them); the report (``hil_report.md``, ``hil_report.json``): per family the runs, how many
outcomes agree, and each disagreement with both outcomes and the HIL run's explanation (stuck
aircraft and their last words, incidents).
"""
from __future__ import annotations

import json
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from safetaxi.campaign.families import FAMILIES, document
from safetaxi.campaign.run import RESULTS, load_results
from safetaxi.files.toml_write import dumps_toml

HIL_RESULTS = "hil.jsonl"
METHOD = "safetaxi"


def _sample(out_dir: Path, per_family: int) -> list[dict[str, Any]]:
    rows = [r for r in load_results(out_dir) if r["method"] == METHOD and r["family"] in FAMILIES]
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in sorted(rows, key=lambda r: (r["family"], r["seed"])):
        if len(by[r["family"]]) < per_family:
            by[r["family"]].append(r)
    return [r for fam in sorted(by) for r in by[fam]]


def run(out_dir: Path, per_family: int, *, resume: bool = False) -> dict[str, Any]:
    from hil.harness import run_scenario

    if not (out_dir / RESULTS).is_file():
        raise ValueError(f"{out_dir / RESULTS}: no campaign results (run safetaxi campaign --out {out_dir} first)")
    sample = _sample(out_dir, per_family)
    path = out_dir / HIL_RESULTS
    done = {}
    if resume and path.is_file():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
                done[(r["family"], r["seed"])] = r
            except (json.JSONDecodeError, KeyError):
                continue
    elif path.exists():
        path.unlink()
    with open(path, "a") as sink, tempfile.TemporaryDirectory(prefix="safetaxi-campaign-hil-") as tmp:
        for sim in sample:
            key = (sim["family"], sim["seed"])
            if key in done:
                continue
            scenario = Path(tmp) / f"{key[0]}-{key[1]}.toml"
            scenario.write_text(dumps_toml(document(*key, sim.get("separation")), header=f"campaign {key[0]}, seed {key[1]}"))
            w0 = time.monotonic()
            try:
                r = run_scenario(scenario, METHOD).to_json()
                row = {"family": key[0], "seed": key[1], "sim": sim["outcome"], "hil": r["outcome"],
                       "comp_time_s": {"sim": sim.get("comp_time_s"), "hil": r.get("comp_time_s")},
                       "stuck": r.get("stuck", []), "incidents": r.get("incidents", []),
                       "replans": r.get("replans"), "wall_s": round(time.monotonic() - w0, 1)}
            except Exception as exc:  # a run that failed is a result too
                row = {"family": key[0], "seed": key[1], "sim": sim["outcome"], "hil": "error",
                       "error": f"{type(exc).__name__}: {exc}", "wall_s": round(time.monotonic() - w0, 1)}
            sink.write(json.dumps(row) + "\n")
            sink.flush()
            done[key] = row
    rows = [done[(r["family"], r["seed"])] for r in sample if (r["family"], r["seed"]) in done]
    report = summarize(rows)
    (out_dir / "hil_report.json").write_text(json.dumps(report, indent=1))
    (out_dir / "hil_report.md").write_text(report["text"])
    return report


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per family the runs and how many agree; the disagreements; the wall time of the runs
    (a resumed sample counts the runs it kept); where both completed, how far the HIL
    completion time is from simulate's."""
    fams: dict[str, dict[str, Any]] = {}
    for r in rows:
        f = fams.setdefault(r["family"], {"runs": 0, "agree": 0, "disagreements": []})
        f["runs"] += 1
        if r["sim"] == r["hil"]:
            f["agree"] += 1
        else:
            f["disagreements"].append({k: r.get(k) for k in ("seed", "sim", "hil", "stuck", "incidents", "error")})
    total = sum(f["runs"] for f in fams.values())
    agree = sum(f["agree"] for f in fams.values())
    wall_s = sum(r.get("wall_s") or 0.0 for r in rows)
    dt = sorted(abs(r["comp_time_s"]["hil"] - r["comp_time_s"]["sim"]) for r in rows
                if r["sim"] == r["hil"] == "completed" and None not in (r["comp_time_s"]["hil"], r["comp_time_s"]["sim"]))
    timing = (f"; where both completed ({len(dt)}), HIL's completion time is within "
              f"{statistics.median(dt):.2f} s of simulate's at the median and {dt[-1]:.2f} s at most") if dt else ""
    lines = ["# A campaign through HIL (lockstep) against simulate", "",
             f"{total} scenarios, {agree} with the same outcome ({agree / max(total, 1):.1%}){timing}; "
             f"{wall_s / 60:.1f} min of HIL runs", "", "| family | runs | same outcome |", "|---|---|---|"]
    lines += [f"| {fam} | {f['runs']} | {f['agree']} |" for fam, f in sorted(fams.items())]
    for fam, f in sorted(fams.items()):
        for d in f["disagreements"]:
            lines.append(f"- {fam} seed {d['seed']}: simulate {d['sim']}, HIL {d['hil']}: "
                         + (d.get("error") or "; ".join(f"{s['aircraft']}: {s['reason']}" for s in d.get("stuck") or [])
                            or json.dumps(d.get("incidents"))))
    return {"families": fams, "runs": total, "same_outcome": agree, "wall_s": round(wall_s, 1),
            "completion_time_delta_s": {"median": statistics.median(dt), "max": dt[-1]} if dt else None,
            "text": "\n".join(lines) + "\n"}


__all__ = ["run", "summarize", "HIL_RESULTS"]
