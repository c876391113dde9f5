"""The SOC's audit trail: an embedded SQLite database in WAL mode, append-only.

Durability
----------
``journal_mode = WAL`` and ``synchronous = FULL``. In WAL mode a transaction is
committed once its frames are written to the ``-wal`` file; with ``NORMAL``
that write reaches the operating system but is fsync'd only at checkpoints,
so a killed *process* (kill -9, crash) never loses a committed row (the OS has
the bytes) but a *power loss* or kernel crash may lose the last commits.
``FULL`` fsyncs the WAL on every commit, so a committed row also survives a
power cut of the field laptop. The cost is one fsync per commit; the audit
trail records requests, plans, decisions, commands, acknowledgements, alerts
and logins (tens per minute, never telemetry), so we pay it: an operator's
approval that the aircraft acted on must never vanish from the record.

Append-only: triggers refuse every UPDATE and DELETE of ``audit``; the Python
API has no way to change a row. Each :meth:`AuditLog.append` is its own
transaction, committed before it returns.

Table ``audit``: ``id`` (increasing), ``time`` (Unix s, float), ``operator``
(account name, ``""`` for the system), ``kind`` (one of :data:`KINDS`),
``aircraft`` (its id, ``""`` if none), ``details`` (JSON object text).
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import sqlite3
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterable

KINDS = ("request", "plan", "decision", "command", "ack", "alert", "login", "logout",
         "refused", "upload", "system")

SCHEMA = f"""
CREATE TABLE IF NOT EXISTS audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    operator TEXT NOT NULL DEFAULT '',
    kind TEXT NOT NULL CHECK (kind IN ({", ".join(repr(k) for k in KINDS)})),
    aircraft TEXT NOT NULL DEFAULT '',
    details TEXT NOT NULL DEFAULT '{{}}' CHECK (json_valid(details))
);
CREATE INDEX IF NOT EXISTS audit_time ON audit(time);
CREATE INDEX IF NOT EXISTS audit_kind ON audit(kind);
CREATE TRIGGER IF NOT EXISTS audit_no_update BEFORE UPDATE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit trail is append-only'); END;
CREATE TRIGGER IF NOT EXISTS audit_no_delete BEFORE DELETE ON audit
BEGIN SELECT RAISE(ABORT, 'the audit trail is append-only'); END;
"""

COLUMNS = ("id", "time", "time_utc", "operator", "kind", "aircraft", "details")


@dataclass(frozen=True)
class AuditRow:
    id: int
    time: float
    operator: str
    kind: str
    aircraft: str
    details: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.id, "time": self.time, "time_utc": iso_utc(self.time),
                "operator": self.operator, "kind": self.kind, "aircraft": self.aircraft,
                "details": self.details}


def iso_utc(t: float) -> str:
    ms = int(round(t * 1000))
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ms // 1000)) + f".{ms % 1000:03d}Z"


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _json_safe(obj.tolist())
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    return str(obj)


def connect(path: str | os.PathLike[str]) -> sqlite3.Connection:
    """Open (creating if needed) the audit database with the durability settings."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(str(p), isolation_level=None, check_same_thread=False, timeout=10.0)
    mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
    if str(mode).lower() != "wal":
        raise RuntimeError(f"{p}: cannot switch SQLite to WAL mode (got {mode!r})")
    conn.execute("PRAGMA synchronous=FULL")
    conn.execute("PRAGMA foreign_keys=ON")
    conn.executescript(SCHEMA)
    return conn


class AuditLog:
    """Append-only audit trail; thread-safe (one lock around the connection)."""

    def __init__(self, path: str | os.PathLike[str], clock: Any = time.time) -> None:
        self.path = Path(path)
        self.clock = clock
        self._conn = connect(self.path)
        self._lock = threading.Lock()
        self.listeners: list[Any] = []  # callables(AuditRow), e.g. the console

    def append(self, kind: str, *, operator: str = "", aircraft: str = "",
               details: dict[str, Any] | None = None, t: float | None = None) -> AuditRow:
        if kind not in KINDS:
            raise ValueError(f"unknown audit kind {kind!r} (one of {', '.join(KINDS)})")
        when = float(self.clock() if t is None else t)
        det = _json_safe(details or {})
        text = json.dumps(det, sort_keys=True, separators=(",", ":"))
        with self._lock:
            cur = self._conn.execute(
                "INSERT INTO audit(time, operator, kind, aircraft, details) VALUES (?, ?, ?, ?, ?)",
                (when, operator or "", kind, aircraft or "", text))
            row = AuditRow(int(cur.lastrowid), when, operator or "", kind, aircraft or "", det)
        for fn in list(self.listeners):
            try:
                fn(row)
            except Exception:
                pass
        return row

    def rows(self, *, since_id: int = 0, limit: int | None = None, kind: str | None = None,
             newest_first: bool = False) -> list[AuditRow]:
        q = "SELECT id, time, operator, kind, aircraft, details FROM audit WHERE id > ?"
        args: list[Any] = [since_id]
        if kind is not None:
            q += " AND kind = ?"
            args.append(kind)
        q += " ORDER BY id DESC" if newest_first else " ORDER BY id"
        if limit is not None:
            q += " LIMIT ?"
            args.append(int(limit))
        with self._lock:
            out = self._conn.execute(q, args).fetchall()
        return [_row(r) for r in out]

    def max_json_int(self, kind: str, field_name: str) -> int | None:
        with self._lock:
            v = self._conn.execute(
                "SELECT max(CAST(json_extract(details, ?) AS INTEGER)) FROM audit WHERE kind = ?",
                (f"$.{field_name}", kind)).fetchone()[0]
        return None if v is None else int(v)

    def close(self) -> None:
        with self._lock:
            try:
                self._conn.close()
            except sqlite3.Error:
                pass


def _row(r: Iterable[Any]) -> AuditRow:
    i, t, op, kind, ac, det = r
    try:
        details = json.loads(det)
    except ValueError:
        details = {"raw": det}
    return AuditRow(int(i), float(t), op, kind, ac, details)


def read_rows(db_path: str | os.PathLike[str]) -> list[AuditRow]:
    p = Path(db_path)
    if not p.is_file():
        raise FileNotFoundError(f"no audit database at {str(p)!r}")
    conn = sqlite3.connect(str(p), timeout=10.0)
    try:
        out = conn.execute("SELECT id, time, operator, kind, aircraft, details FROM audit ORDER BY id").fetchall()
    finally:
        conn.close()
    return [_row(r) for r in out]


def export_audit(db_path: str | os.PathLike[str], fmt: str, out: str | os.PathLike[str] | IO[str] | None) -> int:
    """Write the whole audit trail as CSV or JSON to ``out`` (a path, a text
    file object, or ``None``/``"-"`` for stdout). Returns the number of rows.

    CSV: a header row ``id,time,time_utc,operator,kind,aircraft,details``
    (details as JSON text). JSON: one array of objects with the same keys
    (details as an object).
    """
    if fmt not in ("csv", "json"):
        raise ValueError(f"format must be 'csv' or 'json', got {fmt!r}")
    rows = read_rows(db_path)
    text = format_rows(rows, fmt)
    if out is None or out == "-":
        sys.stdout.write(text)
    elif hasattr(out, "write"):
        out.write(text)  # type: ignore[union-attr]
    else:
        Path(out).write_text(text, encoding="utf-8")
    return len(rows)


def format_rows(rows: list[AuditRow], fmt: str) -> str:
    if fmt == "json":
        return json.dumps([r.as_dict() for r in rows], indent=1) + "\n"
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        d = r.as_dict()
        w.writerow([d["id"], repr(d["time"]), d["time_utc"], d["operator"], d["kind"], d["aircraft"],
                    json.dumps(d["details"], sort_keys=True, separators=(",", ":"))])
    return buf.getvalue()


__all__ = ["KINDS", "AuditRow", "AuditLog", "connect", "read_rows", "export_audit", "format_rows", "iso_utc"]
