"""A campaign as JUnit XML (the de facto schema CI systems read: ``testsuites`` / ``testsuite``
/ ``testcase`` with ``failure`` or ``error``): one test case per run, a failing run
(:func:`safetaxi.campaign.run.failing`) a failure with its reason, a crashed run an error."""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Iterable

from .run import Case, failing

JUNIT = "junit.xml"


def reason(row: dict[str, Any]) -> str:
    """Why a run fails, in one line."""
    parts = []
    if row.get("diverged"):
        parts.append(f"HIL {row['outcome']}, simulate {row['sim']['outcome']}")
    elif row["outcome"] not in ("completed", "refused"):
        parts.append(row["outcome"])
    if row.get("faults_ok") is False:
        parts += [f"{f['fault']}: {c['expect']}: {c['detail']}" for f in row.get("faults") or []
                  for c in f["checks"] if not c["ok"]]
    parts += [f"{s['aircraft']} stuck: {s['reason']}" for s in row.get("stuck") or []]
    parts += [f"{i.get('kind', 'incident')} {' / '.join(i.get('bodies', []))} at t={i.get('t')}"
              for i in row.get("incidents") or []]
    if row.get("recording"):
        parts.append(f"recording {row['recording']}")
    return "; ".join(parts) or "failed"


def write_junit(rows: Iterable[dict[str, Any]], path: Path) -> None:
    rows = list(rows)
    suite = ET.Element("testsuite", name="safetaxi campaign", tests=str(len(rows)))
    failures = errors = 0
    wall = 0.0
    for r in rows:
        case = Case(r["family"], r["seed"], r["method"], r.get("separation"), r.get("through", "sim"),
                    r.get("fault_file"))
        t = r.get("wall_s") or 0.0
        wall += t
        tc = ET.SubElement(suite, "testcase", classname=f"campaign.{r['family']}", name=case.name, time=f"{t:.3f}")
        if r["outcome"] == "error":
            errors += 1
            ET.SubElement(tc, "error", message=str(r.get("error", "error")))
        elif failing(r):
            failures += 1
            msg = reason(r)
            ET.SubElement(tc, "failure", message=msg).text = msg
    suite.set("failures", str(failures))
    suite.set("errors", str(errors))
    suite.set("time", f"{wall:.3f}")
    root = ET.Element("testsuites")
    root.append(suite)
    tmp = path.with_suffix(".xml.tmp")
    ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
    os.replace(tmp, path)  # a reader never sees half a file


__all__ = ["write_junit", "reason", "JUNIT"]
