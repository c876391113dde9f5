"""docs/formats.md holds the key tables of every TOML format as the schemas make them, and its
examples read. ``python -m tests.test_formats_doc`` rewrites the tables after a schema changed."""
from __future__ import annotations

import re
import sys
import tomllib
import typing
from pathlib import Path

from hil.faults import FaultFileTable, FaultTable, _FaultTable
from safetaxi.files.companion_config import CompanionConfig
from safetaxi.files.scenario_file import ScenarioFile
from safetaxi.files.soc_config import SOC, SocConfig
from safetaxi.files.toml_doc import key_table
from safetaxi.files.toml_schema import walk
from soc.layout import AirportFile

DOC = Path(__file__).resolve().parents[1] / "docs" / "formats.md"
_BLOCK = re.compile(r"(<!-- schema: (?P<name>[^>]+?) -->\n)(?P<body>.*?)(<!-- /schema -->)", re.S)
_KIND_COMMON = ("kind", "expect", "note")


def _kinds() -> str:
    parts = []
    for cls in typing.get_args(FaultTable):
        doc = " ".join((cls.__doc__ or "").split())
        parts.append(f"### `kind = \"{cls.kind}\"`\n\n{doc}\n\n" + key_table(cls, _KIND_COMMON, "fault[]"))
    return "\n\n".join(parts)


TABLES = {
    "companion": lambda: key_table(CompanionConfig),
    "soc": lambda: key_table(SocConfig),
    "scenario": lambda: key_table(ScenarioFile),
    "airport": lambda: key_table(AirportFile),
    "faults": lambda: key_table(FaultFileTable, ("fault",)),
    "fault": lambda: key_table(_FaultTable, prefix="fault[]"),
    "fault kinds": _kinds,
}
SCHEMAS = [CompanionConfig, SocConfig, ScenarioFile, AirportFile, FaultFileTable]


def generated(text: str) -> str:
    def fill(m: re.Match) -> str:
        return m.group(1) + TABLES[m.group("name")]() + "\n" + m.group(4)

    return _BLOCK.sub(fill, text)


def test_key_tables_are_the_schemas():
    text = DOC.read_text(encoding="utf-8")
    assert {m.group("name") for m in _BLOCK.finditer(text)} == set(TABLES)
    assert generated(text) == text, "docs/formats.md is behind the schemas: run python -m tests.test_formats_doc"


def test_every_schema_key_is_in_the_doc():
    text = DOC.read_text(encoding="utf-8")
    for schema in SCHEMAS:
        for key, _slot in walk(schema):
            assert f"`{key}`" in text, key


def test_the_soc_example_reads():
    text = DOC.read_text(encoding="utf-8")
    section = text.split("## SOC config", 1)[1].split("\n## ", 1)[0]
    example = section.split("```toml\n", 1)[1].split("```", 1)[0]
    cfg = SOC.parse(tomllib.loads(example), DOC)  # paths relative to docs/
    assert cfg.map.kind == "scenario" and cfg.map.path.is_file() and len(cfg.gcs) == 1


if __name__ == "__main__":
    DOC.write_text(generated(DOC.read_text(encoding="utf-8")), encoding="utf-8")
    sys.exit(0)
