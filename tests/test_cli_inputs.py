"""Bad input into the command line never reaches a traceback (issue 13, break 10): exit 2 and one
line naming the file, the key and the problem; the work a file may ask for is bounded."""
from __future__ import annotations

import copy
import sqlite3
import time
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from safetaxi.cli.main import app
from safetaxi.files.toml_write import dumps_toml
from safetaxi.paths import FIXTURES
from tests.soc.helpers import write_config

PAPER = tomllib.loads((FIXTURES / "scenarios" / "paper_intersection.toml").read_text())


def invoke(*args: str):
    return CliRunner().invoke(app, list(args))


def one_line_error(result, *fragments: str) -> None:
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])


def scenario(tmp_path: Path, change) -> Path:
    doc = copy.deepcopy(PAPER)
    change(doc)
    path = tmp_path / "s.toml"
    path.write_text(dumps_toml(doc))
    return path


def _aircraft(n: int):
    def change(doc):
        base = doc["aircraft"][0]
        doc["aircraft"] = [{**base, "id": f"a{i}", "waypoints": [[-4.0 - 0.01 * i, 10.0 * i], [0.0, 10.0 * i + 0.5]]}
                           for i in range(n)]
    return change


@pytest.mark.parametrize("change, fragments", [
    (lambda d: d["aircraft"][0].update(waypoints=[[1e12, 0.0], [0.0, 0.0]]), ("aircraft[0].waypoints[0]", "10000")),
    (lambda d: d["controller"].update(horizon=100_000), ("controller.horizon", "[1, 200]")),
    (lambda d: d["scenario"].update(max_time=86_400.0), ("scenario.max_time", "solver steps")),
    (lambda d: d["aircraft"][0].update(id="nv1\u202egnp.exe"), ("aircraft[0].id", "bidirectional")),
    (lambda d: d["aircraft"][0].update(id="nv\U0001f6e91"), ("aircraft[0].id", "U+1F6E9")),
    (lambda d: d["aircraft"][1].update(id="nv1"), ("aircraft[1].id", "duplicate")),
    (_aircraft(101), ("aircraft", "at most 100")),
])
def test_simulate_refuses_with_one_line(tmp_path, change, fragments):
    one_line_error(invoke("simulate", str(scenario(tmp_path, change)), "--method", "naive"), *fragments)


def test_a_10000_aircraft_scenario_is_refused_at_once(tmp_path):
    path = scenario(tmp_path, _aircraft(10_000))
    t0 = time.perf_counter()
    result = invoke("simulate", str(path), "--method", "naive")
    one_line_error(result, "aircraft", "10000 entries", "at most 100")
    assert time.perf_counter() - t0 < 10.0


def test_export_audit_refuses_bad_files(tmp_path):
    junk = tmp_path / "junk.sqlite"
    junk.write_text("not a database\n" * 100)
    one_line_error(invoke("soc", "export-audit", "--db", str(junk)), "junk.sqlite", "not a SOC audit database")
    one_line_error(invoke("soc", "export-audit", "--db", str(tmp_path)), "no audit database", "directory")
    db = tmp_path / "audit.sqlite"
    from soc.db import AuditLog

    AuditLog(db).append("system", details={"event": "x"})
    one_line_error(invoke("soc", "export-audit", "--db", str(db), "--out", str(tmp_path)), "cannot write")
    other = tmp_path / "other.sqlite"
    sqlite3.connect(str(other)).execute("CREATE TABLE t (x)").connection.close()
    one_line_error(invoke("soc", "export-audit", "--db", str(other)), "not a SOC audit database")
    ok = invoke("soc", "export-audit", "--db", str(db), "--format", "json")
    assert ok.exit_code == 0 and '"event": "x"' in ok.stdout


def test_soc_config_duplicate_system_id_is_refused(tmp_path):
    path = write_config(tmp_path)
    text = path.read_text()
    path.write_text(text.replace("system_id = 2\n", "system_id = 1\n", 1))
    assert text.count("system_id = 1\n") == 1 and path.read_text().count("system_id = 1\n") == 2
    one_line_error(invoke("soc", "--config", str(path)), "aircraft[1].system_id", "duplicate system id 1")
