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

Disk full (or any write error): :meth:`AuditLog.append` does not raise. The
row is kept in memory (at most :data:`PENDING_MAX`, oldest first; beyond that
they are counted in ``lost``), ``failure`` says why (the console shows it as an
``audit_write_failed`` alert, the log says it once), and every later append
and :meth:`AuditLog.retry` tries again, writing the kept rows first, in order.
A failed transaction is rolled back by SQLite, so no committed row is lost.

Table ``audit``: ``id`` (increasing), ``time`` (Unix s, float), ``operator``
(account name, ``""`` for the system), ``kind`` (one of :data:`KINDS`),
``aircraft`` (its id, ``""`` if none), ``details`` (JSON object text).
"""
from __future__ import annotations

import collections
import csv
import io
import json
import logging
import math
import os
import sqlite3
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Iterable

PENDING_MAX = 10_000  # rows kept in memory while the database cannot be written
log = logging.getLogger("soc.audit")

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
        self.pending: collections.deque = collections.deque()  # rows not yet written (disk full)
        self.failure: str | None = None  # why the last write failed; None when writing works
        self.lost = 0  # rows dropped beyond PENDING_MAX

    def append(self, kind: str, *, operator: str = "", aircraft: str = "",
               details: dict[str, Any] | None = None, t: float | None = None) -> AuditRow:
        if kind not in KINDS:
            raise ValueError(f"unknown audit kind {kind!r} (one of {', '.join(KINDS)})")
        when = float(self.clock() if t is None else t)
        det = _json_safe(details or {})
        text = json.dumps(det, sort_keys=True, separators=(",", ":"))
        with self._lock:
            self.pending.append((when, operator or "", kind, aircraft or "", text, det))
            row = self._write_pending() or AuditRow(0, when, operator or "", kind, aircraft or "", det)
        for fn in list(self.listeners):
            try:
                fn(row)
            except Exception:
                pass
        return row

    def _write_pending(self) -> AuditRow | None:
        """Write the kept rows in one transaction (lock held); the last one written, or None."""
        if not self.pending:
            return None
        if len(self.pending) > PENDING_MAX:
            self.lost += len(self.pending) - PENDING_MAX
            for _ in range(len(self.pending) - PENDING_MAX):
                self.pending.popleft()
        rows = list(self.pending)
        try:
            self._conn.execute("BEGIN IMMEDIATE")
            ids = [int(self._conn.execute(
                "INSERT INTO audit(time, operator, kind, aircraft, details) VALUES (?, ?, ?, ?, ?)",
                r[:5]).lastrowid) for r in rows]
            self._conn.execute("COMMIT")
        except sqlite3.Error as exc:
            try:
                self._conn.execute("ROLLBACK")
            except sqlite3.Error:
                pass
            if self.failure is None:
                log.error("audit trail %s cannot be written (%s): keeping rows in memory", self.path, exc)
            self.failure = f"{type(exc).__name__}: {exc}"
            return None
        self.pending.clear()
        if self.failure is not None:
            log.warning("audit trail %s writable again: %d kept row(s) written", self.path, len(rows))
            self.failure = None
        w, op, kind, ac, _text, det = rows[-1]
        return AuditRow(ids[-1], w, op, kind, ac, det)

    def retry(self) -> bool:
        """Try to write the kept rows now; True when none are left."""
        with self._lock:
            self._write_pending()
            return not self.pending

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


class AuditFileError(ValueError):
    """An audit database that cannot be read, or an export that cannot be written."""


def read_rows(db_path: str | os.PathLike[str]) -> list[AuditRow]:
    p = Path(db_path)
    if not p.is_file():
        raise AuditFileError(f"no audit database at {str(p)!r}" + (" (a directory)" if p.is_dir() else ""))
    try:
        conn = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro", uri=True, timeout=10.0)
        try:
            out = conn.execute("SELECT id, time, operator, kind, aircraft, details FROM audit ORDER BY id").fetchall()
        finally:
            conn.close()
    except sqlite3.Error as exc:
        raise AuditFileError(f"{str(p)!r} is not a SOC audit database ({exc})") from None
    return [_row(r) for r in out]


def export_audit(db_path: str | os.PathLike[str], fmt: str, out: str | os.PathLike[str] | IO[str] | None) -> int:
    """Write the whole audit trail as CSV or JSON to ``out`` (a path, a text
    file object, or ``None``/``"-"`` for stdout). Returns the number of rows.

    CSV: a header row ``id,time,time_utc,operator,kind,aircraft,details``
    (details as JSON text); a cell that a spreadsheet would run as a formula
    (first character ``= + - @``, tab or carriage return) is written with a
    leading ``'`` (:func:`csv_cell`, OWASP's advice on CSV injection). JSON: one array of objects with the same keys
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
        try:
            Path(out).write_text(text, encoding="utf-8")
        except OSError as exc:
            raise AuditFileError(f"cannot write {str(out)!r}: {exc.strerror or exc}") from None
    return len(rows)


_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_cell(text: str) -> str:
    """A text cell that a spreadsheet shows as text, never runs as a formula."""
    return "'" + text if text.startswith(_FORMULA_START) else text


def format_rows(rows: list[AuditRow], fmt: str) -> str:
    if fmt == "json":
        return json.dumps([r.as_dict() for r in rows], indent=1) + "\n"
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        d = r.as_dict()
        w.writerow([d["id"], repr(d["time"]), d["time_utc"], csv_cell(d["operator"]), d["kind"],
                    csv_cell(d["aircraft"]), csv_cell(json.dumps(d["details"], sort_keys=True, separators=(",", ":")))])
    return buf.getvalue()


__all__ = ["KINDS", "PENDING_MAX", "AuditFileError", "csv_cell", "AuditRow", "AuditLog", "connect", "read_rows", "export_audit", "format_rows", "iso_utc"]
