"""A campaign's report: per family and method, outcomes, safety, efficiency against
wait-and-go, the solver; the targets checked; Markdown, JSON, JUnit XML (one test case per
run, :mod:`.junit`) and figures.

* resolvable: a scenario SAFE-TAXI did not refuse; a refusal another method completed anyway is
  a *false refusal* (counted: a planner that refuses the hard cases must not pass for safe);
* safety: runs with a collision, runs with any h < 0 incident (struck-while-stopped ones apart,
  counted on their own), min h over the family;
* efficiency, where SAFE-TAXI and wait-and-go both completed the same scenario: the median of
  the per-scenario ratios SAFE-TAXI / wait-and-go of completion time and of avg-acc-var;
* the solver: median, p99 and max of the per-run p99 solve times, and the fallbacks;
* through HIL (``--through hil``): how many runs had simulate's outcome, each divergence with
  both outcomes and the HIL run's explanation, how far the completion times are apart, the
  fault files' verdicts.

Rows of the same family, seed and method under different fault files are different runs; a
ratio compares SAFE-TAXI with wait-and-go under the same fault file.
"""
from __future__ import annotations

import json
import math
import os
import statistics
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .junit import JUNIT, write_junit

TARGETS = {"completion": 0.995, "time_ratio": 0.90, "acc_var_ratio": 0.60}


def _median(xs: list[float]) -> float | None:
    return float(np.median(xs)) if xs else None


def summarize(rows: Iterable[dict[str, Any]], wall_s: float | None = None, ran: int | None = None) -> dict[str, Any]:
    """The report's figures; ``wall_s`` and ``ran``: how long this run took and how many cases
    it ran (all of them unless it resumed an earlier one), for the throughput."""
    rows = list(rows)
    by = defaultdict(list)
    for r in rows:
        by[(r["family"], r["method"])].append(r)
    index = {(r["family"], r["seed"], r["method"], r.get("fault_file")): r for r in rows}
    families = sorted({r["family"] for r in rows})
    methods = sorted({r["method"] for r in rows}, key=lambda m: ("safetaxi", "wait-and-go", "naive").index(m)
                     if m in ("safetaxi", "wait-and-go", "naive") else 9)
    out: dict[str, Any] = {"families": {}, "cases": len(rows),
                           "separation": sorted({r.get("separation") or "default" for r in rows})}
    for fam in families:
        fam_out: dict[str, Any] = {}
        for m in methods:
            rs = by.get((fam, m), [])
            if not rs:
                continue
            outcomes = Counter(r["outcome"] for r in rs)
            refused = outcomes.get("refused", 0)
            hs = [r["min_cbf_h"] for r in rs if r.get("min_cbf_h") is not None]
            p99 = [r["solve_ms"]["p99"] for r in rs if r.get("solve_ms") and r["solve_ms"].get("p99") is not None]
            fb = Counter()
            for r in rs:
                fb.update(r.get("fallbacks") or {})
            stats = {
                "runs": len(rs), "outcomes": dict(sorted(outcomes.items())),
                "collisions": sum(1 for r in rs if r["outcome"] == "collision"),
                "runs_with_h_below_0": sum(1 for r in rs if r.get("incidents")),
                "runs_struck_while_stopped": sum(1 for r in rs if r.get("struck_while_stopped")),
                "min_h": min(hs) if hs else None,
                "completion_of_resolvable": outcomes.get("completed", 0) / max(len(rs) - refused, 1),
                "solver_p99_ms": {"median": _median(p99), "max": max(p99) if p99 else None},
                "fallbacks": dict(sorted(fb.items())),
                "wall_s_mean": _median([r["wall_s"] for r in rs if r.get("wall_s")]),
            }
            if m == "safetaxi":
                stats["false_refusals"] = sorted(
                    r["seed"] for r in rs if r["outcome"] == "refused" and any(
                        index.get((fam, r["seed"], o, r.get("fault_file")), {}).get("outcome") == "completed"
                        for o in methods if o != m))
                stats["replans_median"] = _median([r.get("replans", 0) for r in rs])
            if m != "wait-and-go" and (fam, "wait-and-go") in by:
                t_ratio, a_ratio = [], []
                for r in rs:
                    w = index.get((fam, r["seed"], "wait-and-go", r.get("fault_file")))
                    if w and r["outcome"] == w["outcome"] == "completed":
                        if r.get("comp_time_s") and w.get("comp_time_s"):
                            t_ratio.append(r["comp_time_s"] / w["comp_time_s"])
                        if r.get("avg_acc_var") is not None and w.get("avg_acc_var"):
                            a_ratio.append(r["avg_acc_var"] / w["avg_acc_var"])
                stats["vs_wait_and_go"] = {"both_completed": len(t_ratio), "time_ratio_median": _median(t_ratio),
                                           "acc_var_ratio_median": _median(a_ratio),
                                           "time_ratios": t_ratio, "acc_var_ratios": a_ratio}
            fam_out[m] = stats
        out["families"][fam] = fam_out
    out["targets"] = _targets(out["families"])
    hil_rows = [r for r in rows if r.get("through") == "hil"]
    if hil_rows:
        out["through_hil"] = through_hil(hil_rows)
        out["targets"].append({"family": "all", "target": "HIL: the same outcome as simulate, every fault expectation held",
                               "ok": out["through_hil"]["same_outcome"] == len(hil_rows)
                               and out["through_hil"]["faults_failed"] == 0,
                               "detail": f"{out['through_hil']['same_outcome']} of {len(hil_rows)} the same, "
                                         f"{out['through_hil']['faults_failed']} with failed expectations"})
    if wall_s:
        out["throughput_cases_per_min"] = round((len(rows) if ran is None else ran) / wall_s * 60.0, 1)
        out["wall_s"] = round(wall_s, 1)
    return out


def through_hil(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """HIL rows against simulate: per family the runs and how many had the same outcome; each
    divergence (and each run whose fault expectations failed) with both outcomes and the HIL
    run's explanation; where both completed, how far the completion times are apart."""
    fams: dict[str, dict[str, Any]] = {}
    faults_failed = 0
    for r in rows:
        f = fams.setdefault(r["family"], {"runs": 0, "agree": 0, "disagreements": []})
        f["runs"] += 1
        sim = (r.get("sim") or {}).get("outcome")
        f["agree"] += sim == r["outcome"]
        faults_failed += r.get("faults_ok") is False
        if sim != r["outcome"] or r.get("faults_ok") is False:
            f["disagreements"].append({"seed": r["seed"], "method": r["method"], "fault_file": r.get("fault_file"),
                                       "sim": sim,
                                       "hil": r["outcome"], "stuck": r.get("stuck") or [],
                                       "incidents": r.get("incidents") or [], "error": r.get("error"),
                                       "failed_expectations": [f"{x['fault']}: {c['expect']}: {c['detail']}"
                                                               for x in r.get("faults") or [] for c in x["checks"]
                                                               if not c["ok"]],
                                       "recording": r.get("recording")})
    dt = sorted(abs(r["comp_time_s"] - r["sim"]["comp_time_s"]) for r in rows
                if r["outcome"] == (r.get("sim") or {}).get("outcome") == "completed"
                and None not in (r.get("comp_time_s"), r["sim"].get("comp_time_s")))
    return {"families": fams, "runs": len(rows), "same_outcome": sum(f["agree"] for f in fams.values()),
            "faults_failed": faults_failed, "wall_s": round(sum(r.get("wall_s") or 0.0 for r in rows), 1),
            "completion_time_delta_s": {"median": statistics.median(dt), "max": dt[-1]} if dt else None}


def _targets(families: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    for fam, ms in families.items():
        s, w = ms.get("safetaxi"), ms.get("wait-and-go")
        if s:
            out.append({"family": fam, "target": "SAFE-TAXI: 0 collisions and min h >= 0",
                        "ok": s["collisions"] == 0 and s["runs_with_h_below_0"] == 0,
                        "detail": f"{s['collisions']} collisions, {s['runs_with_h_below_0']} runs with h < 0, min h {s['min_h']}"})
            out.append({"family": fam, "target": f"SAFE-TAXI completes >= {TARGETS['completion']:.1%} of resolvable",
                        "ok": s["completion_of_resolvable"] >= TARGETS["completion"] and not s["false_refusals"],
                        "detail": f"{s['completion_of_resolvable']:.1%}; refused {s['outcomes'].get('refused', 0)}, "
                                  f"false refusals {s['false_refusals']}"})
        if w:
            out.append({"family": fam, "target": "wait-and-go: 0 collisions", "ok": w["collisions"] == 0,
                        "detail": f"{w['collisions']} collisions"})
        if s and w:
            done_s = s["outcomes"].get("completed", 0)
            done_w = w["outcomes"].get("completed", 0)
            out.append({"family": fam, "target": "SAFE-TAXI completes never fewer than wait-and-go",
                        "ok": done_s >= done_w, "detail": f"{done_s} against {done_w}"})
            v = s.get("vs_wait_and_go", {})
            tr, ar = v.get("time_ratio_median"), v.get("acc_var_ratio_median")
            out.append({"family": fam, "target": f"median time <= {TARGETS['time_ratio']} and acc-var <= "
                                                 f"{TARGETS['acc_var_ratio']} of wait-and-go's",
                        "ok": tr is not None and ar is not None and tr <= TARGETS["time_ratio"] and ar <= TARGETS["acc_var_ratio"],
                        "detail": f"time x{_fmt(tr)}, acc-var x{_fmt(ar)} over {v.get('both_completed', 0)} scenarios"})
    return out


def _fmt(v: Any, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def markdown(summary: dict[str, Any]) -> str:
    lines = ["# Campaign report", "", f"Planner separation: {', '.join(summary['separation'])}.", ""]
    if "wall_s" in summary:
        lines += [f"{summary['cases']} runs in {summary['wall_s']} s: {summary['throughput_cases_per_min']} runs/minute.", ""]
    lines += ["| family | method | runs | completed | refused | deadlock | timeout | collision | runs h<0 | struck stopped "
              "| min h | completion of resolvable | time ratio | acc-var ratio | solver p99 ms (median / max) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for fam, ms in summary["families"].items():
        for m, s in ms.items():
            o = s["outcomes"]
            v = s.get("vs_wait_and_go", {})
            lines.append(
                f"| {fam} | {m} | {s['runs']} | {o.get('completed', 0)} | {o.get('refused', 0)} | {o.get('deadlock', 0)} "
                f"| {o.get('timeout', 0)} | {s['collisions']} | {s['runs_with_h_below_0']} | {s['runs_struck_while_stopped']} "
                f"| {_fmt(s['min_h'], '.4f')} | {s['completion_of_resolvable']:.1%} | {_fmt(v.get('time_ratio_median'))} "
                f"| {_fmt(v.get('acc_var_ratio_median'))} | {_fmt(s['solver_p99_ms']['median'], '.2f')} / "
                f"{_fmt(s['solver_p99_ms']['max'], '.2f')} |")
    if "through_hil" in summary:
        lines += _markdown_hil(summary["through_hil"])
    lines += ["", "## Targets", ""]
    for t in summary["targets"]:
        lines.append(f"- {'PASS' if t['ok'] else 'FAIL'} {t['family']}: {t['target']} ({t['detail']})")
    return "\n".join(lines) + "\n"


def _markdown_hil(h: dict[str, Any]) -> list[str]:
    d = h["completion_time_delta_s"]
    timing = (f"; where both completed, HIL's completion time is within {d['median']:.2f} s of simulate's at the "
              f"median and {d['max']:.2f} s at most") if d else ""
    lines = ["", "## Through HIL (lockstep) against simulate", "",
             f"{h['runs']} runs, {h['same_outcome']} with simulate's outcome ({h['same_outcome'] / max(h['runs'], 1):.1%})"
             f"{timing}; {h['faults_failed']} with failed fault expectations; {h['wall_s'] / 60:.1f} min of HIL runs.",
             "", "| family | runs | same outcome |", "|---|---|---|"]
    lines += [f"| {fam} | {f['runs']} | {f['agree']} |" for fam, f in sorted(h["families"].items())]
    for fam, f in sorted(h["families"].items()):
        for x in f["disagreements"]:
            why = x.get("error") or "; ".join([f"{s['aircraft']}: {s['reason']}" for s in x["stuck"]]
                                              + x["failed_expectations"]) or json.dumps(x["incidents"])
            lines.append(f"- {fam} seed {x['seed']} {x['method']}" + (f" ({Path(x['fault_file']).name})" if x["fault_file"] else "")
                         + f": simulate {x['sim']}, HIL {x['hil']}: {why}"
                         + (f" (recording {x['recording']})" if x.get("recording") else ""))
    return lines


def plots(summary: dict[str, Any], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fams = list(summary["families"])
    written = []
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(fams)), 4))
    kinds = ["completed", "refused", "deadlock", "timeout", "collision"]
    methods = sorted({m for ms in summary["families"].values() for m in ms})
    width = 0.8 / max(len(methods), 1)
    for k, m in enumerate(methods):
        bottom = np.zeros(len(fams))
        for kind, colour in zip(kinds, ["tab:green", "tab:gray", "tab:orange", "tab:purple", "tab:red"]):
            vals = np.array([summary["families"][f].get(m, {}).get("outcomes", {}).get(kind, 0) /
                             max(summary["families"][f].get(m, {}).get("runs", 1), 1) for f in fams])
            ax.bar(np.arange(len(fams)) + k * width, vals, width, bottom=bottom, color=colour,
                   label=kind if k == 0 else None, edgecolor="white", linewidth=0.5)
            bottom += vals
    ax.set_xticks(np.arange(len(fams)) + 0.4 - width / 2, [f"{f}" for f in fams], rotation=20)
    ax.set_ylabel("share of runs (bars: " + ", ".join(methods) + ")")
    ax.legend(fontsize=7, ncol=5)
    fig.tight_layout()
    p = out_dir / "outcomes.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, title in zip(axes, ("time_ratios", "acc_var_ratios"), ("completion time", "avg-acc-var")):
        data = [summary["families"][f].get("safetaxi", {}).get("vs_wait_and_go", {}).get(key, []) for f in fams]
        ax.boxplot([d if d else [math.nan] for d in data], tick_labels=fams)
        ax.axhline(TARGETS["time_ratio" if key == "time_ratios" else "acc_var_ratio"], color="tab:red", ls="--", lw=1)
        ax.set_title(f"SAFE-TAXI / wait-and-go: {title}")
        ax.tick_params(axis="x", rotation=20)
    fig.tight_layout()
    p = out_dir / "ratios.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


def write_report(rows: list[dict[str, Any]], out_dir: Path, wall_s: float | None = None,
                 ran: int | None = None, *, with_plots: bool = True) -> dict[str, Any]:
    summary = summarize(rows, wall_s, ran)
    _write(out_dir / "report.json", json.dumps(summary, indent=1))
    _write(out_dir / "report.md", markdown(summary))
    write_junit(rows, out_dir / JUNIT)
    if with_plots:
        summary["plots"] = [str(p) for p in plots(summary, out_dir)]
    return summary


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)  # a reader (or a kill) never sees half a report


class LiveReport:
    """The report rewritten as results arrive: Markdown and JSON at most every ``every_s``, the
    figures at most every ``plots_every_s`` (a summary of thousands of rows takes a while;
    rewriting it after every row would cost more than the runs)."""

    def __init__(self, out_dir: Path, *, already: int = 0, every_s: float = 10.0, plots_every_s: float = 120.0) -> None:
        self.out_dir, self.already = out_dir, already
        self.every_s, self.plots_every_s = every_s, plots_every_s
        self.t0 = time.monotonic()
        self._last = self._last_plots = -math.inf

    def __call__(self, row: dict[str, Any], rows: list[dict[str, Any]], total: int) -> None:
        now = time.monotonic()
        if now - self._last < self.every_s and len(rows) < total:
            return
        plots_now = now - self._last_plots >= self.plots_every_s
        self.finish(rows, with_plots=plots_now)
        self._last = now
        if plots_now:
            self._last_plots = now

    def finish(self, rows: list[dict[str, Any]], *, with_plots: bool = True) -> dict[str, Any]:
        return write_report(rows, self.out_dir, time.monotonic() - self.t0, ran=len(rows) - self.already,
                            with_plots=with_plots)


__all__ = ["summarize", "through_hil", "markdown", "plots", "write_report", "LiveReport", "TARGETS"]
