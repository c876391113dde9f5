"""Audit trail: WAL + append-only, kill -9 durability, export."""
from __future__ import annotations

import csv
import io
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from soc.db import AuditFileError, AuditLog, connect, export_audit, read_rows

ROOT = Path(__file__).resolve().parents[2]

WRITER = r"""
import sys
from soc.db import AuditLog
log = AuditLog(sys.argv[1])
i = 0
while True:
    i += 1
    row = log.append("command", operator="op", aircraft="nv1", details={"n": i})
    print(row.id, flush=True)
"""


def test_wal_full_and_append_only(tmp_path):
    log = AuditLog(tmp_path / "a.sqlite")
    log.append("login", operator="alice", details={"ok": True})
    conn = connect(tmp_path / "a.sqlite")
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        conn.execute("UPDATE audit SET operator = 'mallory'")
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        conn.execute("DELETE FROM audit")
    with pytest.raises(ValueError):
        log.append("nonsense")
    assert [r.operator for r in log.rows()] == ["alice"]
    log.close()


def test_kill_9_loses_no_committed_row(tmp_path):
    db = tmp_path / "audit.sqlite"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(db)], stdout=subprocess.PIPE, env=env)
    committed: list[int] = []
    deadline = time.monotonic() + 30
    try:
        assert p.stdout is not None
        while len(committed) < 200 and time.monotonic() < deadline:
            line = p.stdout.readline()
            if not line:
                break
            committed.append(int(line))
        # kill while it is writing (it never stops on its own)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
    assert p.returncode == -signal.SIGKILL
    assert len(committed) >= 200, "writer too slow or died"
    ids = {r.id for r in read_rows(db)}
    missing = [i for i in committed if i not in ids]
    assert not missing, f"{len(missing)} committed rows lost, e.g. {missing[:5]}"
    # the database is intact and still appendable after the crash
    log = AuditLog(db)
    assert log.append("system", details={"after": "crash"}).id > max(committed)
    assert sqlite3.connect(str(db)).execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    log.close()


def test_export_csv_json(tmp_path):
    db = tmp_path / "a.sqlite"
    log = AuditLog(db)
    log.append("request", aircraft="nv1", details={"system_id": 1})
    log.append("decision", operator="alice", aircraft="nv1", details={"decision": "approve", "note": 'a,"b"'})
    log.close()
    out = tmp_path / "audit.csv"
    assert export_audit(db, "csv", out) == 2
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert [r["kind"] for r in rows] == ["request", "decision"]
    assert rows[1]["operator"] == "alice" and json.loads(rows[1]["details"])["note"] == 'a,"b"'
    assert rows[0]["time_utc"].endswith("Z")
    buf = io.StringIO()
    assert export_audit(db, "json", buf) == 2
    doc = json.loads(buf.getvalue())
    assert doc[1]["details"]["decision"] == "approve" and doc[0]["aircraft"] == "nv1"
    with pytest.raises(ValueError):
        export_audit(db, "xml", buf)
    with pytest.raises(AuditFileError, match="no audit database"):
        export_audit(tmp_path / "none.sqlite", "csv", buf)
