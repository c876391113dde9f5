"""The one TOML reader and writer (safetaxi.files.toml_schema), on a schema of its own."""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Union

import pytest

from safetaxi.files.toml_schema import Format, FormatError, read_toml, walk
from safetaxi.files.toml_write import dumps, to_toml


@dataclass(frozen=True)
class Point:
    id: str = field(metadata={"name": True})
    at: tuple[float, float] = field(metadata={"point": True, "ge": -10, "le": 10})


@dataclass(frozen=True)
class Inner:
    n: int = field(default=3, metadata={"ge": 1, "le": 5})
    x: float = field(default=0.5, metadata={"gt": 0, "lt": 1})


@dataclass(frozen=True)
class Table:
    inner: Inner = field(default_factory=Inner, metadata={"toml": ""})
    level: str = field(default="info", metadata={"choices": ("info", "debug"), "lower": True})
    extra: int = 0


@dataclass(frozen=True, kw_only=True)
class Red:
    kind: str = "red"
    depth: float = field(metadata={"ge": 0, "le": 1})


@dataclass(frozen=True, kw_only=True)
class Blue:
    kind: str = "blue"
    note: str = field(default="", metadata={"text": True})


@dataclass(frozen=True, kw_only=True)
class Doc:
    name: str = field(metadata={"name": True})
    ok: bool = False
    path: Path = field(default=Path("x"), metadata={})
    table: Table = field(default_factory=Table)
    points: tuple[Point, ...] = field(default=(), metadata={"min_len": 1})
    names: tuple[str, ...] = field(default=(), metadata={"name": True, "unique": True})
    weights: tuple[float, float] = field(default=(1.0, 2.0), metadata={"ge": 0})
    sizes: dict[str, float] = field(default_factory=dict, metadata={"gt": 0, "le": 100})
    port: int = field(default=1, metadata={"toml": "net.port", "ge": 1, "le": 65535})
    host: str = field(default="h", metadata={"toml": "net.host"})
    colours: tuple[Union[Red, Blue], ...] = field(default=(), metadata={"toml": "colour", "tag": "kind"})
    hidden: int = field(default=7, metadata={"toml": None})


def _problems(d: Any) -> Iterator[tuple[str, str]]:
    if d.ok and not d.names:
        yield "names", "needed when ok"


DOC = Format(Doc, {Doc: _problems})
BASE = {"name": "a", "points": [{"id": "p", "at": [1, 2]}]}


def parse(**changes: Any) -> Doc:
    return DOC.parse({**BASE, **changes}, "f.toml")


def error(**changes: Any) -> FormatError:
    with pytest.raises(FormatError) as exc:
        parse(**changes)
    assert "\n" not in str(exc.value) and str(exc.value).startswith("f.toml: ")
    return exc.value


def test_defaults_types_and_paths():
    d = parse()
    assert d.table == Table() and d.weights == (1.0, 2.0) and d.port == 1 and d.hidden == 7
    assert d.points == (Point("p", (1.0, 2.0)),) and isinstance(d.points[0].at[0], float)
    d = parse(path="sub/file", table={"n": 5, "level": "DEBUG"}, net={"port": 80})
    assert d.path == Path("sub/file") and d.table.inner.n == 5 and d.table.level == "debug" and d.port == 80
    assert DOC.parse({**BASE, "path": "y"}, "dir/f.toml").path == Path("dir/y")
    assert DOC.parse({**BASE, "path": "/abs"}, "dir/f.toml").path == Path("/abs")


@pytest.mark.parametrize("changes, key, problem", [
    ({"name": 3}, "name", "must be a string, got an integer 3"),
    ({"name": " a"}, "name", "must not start or end with a space"),
    ({"name": ""}, "name", "must not be empty"),
    ({"name": "a\u202eb"}, "name", "bidirectional control"),
    ({"name": "a\x07"}, "name", "control character"),
    ({"name": "x" * 65}, "name", "longer than 64"),
    ({"ok": 1}, "ok", "must be true or false, got 1"),
    ({"table": {"n": 0}}, "table.n", "0 must be in [1, 5] (out of range: must be >= 1)"),
    ({"table": {"n": 1.5}}, "table.n", "must be an integer, got 1.5"),
    ({"table": {"n": "2"}}, "table.n", "must be a finite number written without quotes, got the string '2'"),
    ({"table": {"x": 1}}, "table.x", "1 must be in (0, 1) (out of range: must be < 1)"),
    ({"table": {"x": math.nan}}, "table.x", "must be a finite number, got nan"),
    ({"table": {"x": "big"}}, "table.x", "must be a number, got 'big'"),
    ({"table": {"level": "loud"}}, "table.level", "'loud' is not one of info, debug"),
    ({"table": {"nn": 1}}, "table.nn", "unknown key(s) ['nn'] (known: n, x, level, extra)"),
    ({"table": 3}, "table", "must be a table"),
    ({"points": []}, "points", "at least one [[points]] is required"),
    ({"points": [{"id": "p"}]}, "points[0].at", "missing (required)"),
    ({"points": [{"id": "p", "at": [1]}]}, "points[0].at", "must be [east, north] ([x, y]: a list of 2 numbers)"),
    ({"points": [{"id": "p", "at": [1, 11]}]}, "points[0].at[1]", "11 must be in [-10, 10]"),
    ({"names": "a"}, "names", "must be a list, got a string 'a'"),
    ({"names": ["a", "a"]}, "names", "lists 'a' twice"),
    ({"weights": [1.0]}, "weights", "must be a list of 2 numbers, got [1.0]"),
    ({"weights": [1.0, -1]}, "weights[1]", "-1 must be in [0, inf)"),
    ({"sizes": {"box": 0}}, "sizes.box", "0 must be in (0, 100]"),
    ({"sizes": {" box": 1}}, "sizes. box", "must not start or end with a space"),
    ({"net": {"port": 0}}, "net.port", "0 must be in [1, 65535]"),
    ({"net": {"hots": "x"}}, "net.hots", "unknown key(s) ['hots']"),
    ({"net": []}, "net", "must be a table [net]"),
    ({"colour": [{"depth": 1}]}, "colour[0].kind", "missing (required)"),
    ({"colour": [{"kind": "green"}]}, "colour[0].kind", "'green' is not one of red, blue"),
    ({"colour": [{"kind": "blue", "depth": 1}]}, "colour[0].depth", "unknown key(s) ['depth']"),
    ({"colour": [{"kind": "red", "depth": 2}]}, "colour[0].depth", "2 must be in [0, 1]"),
    ({"hidden": 1}, "hidden", "unknown section (unknown key(s) ['hidden'] at the top level"),
    ({"ok": True}, "names", "needed when ok"),
])
def test_errors_name_file_key_value_and_problem(changes, key, problem):
    e = error(**changes)
    assert e.key == key and problem in e.problem, str(e)


def test_missing_required_and_sections():
    with pytest.raises(FormatError, match=r"^f\.toml: name: missing \(required\)$"):
        DOC.parse({"points": BASE["points"]}, "f.toml")
    with pytest.raises(FormatError, match=r"points: at least one"):
        DOC.parse({"name": "a"}, "f.toml")
    d = parse(colour=[{"kind": "red", "depth": 0.5}, {"kind": "blue", "note": "two\nlines"}])
    assert d.colours == (Red(depth=0.5), Blue(note="two\nlines"))


def test_writer_round_trip():
    d = parse(ok=True, names=["a", "b"], path="/p", table={"n": 2, "extra": 4}, sizes={"box": 0.3},
              net={"port": 99}, weights=[0.0, 3.5], colour=[{"kind": "red", "depth": 0.5}, {"kind": "blue"}])
    text = dumps(d, header="made by a test\n\nsecond line")
    assert text.startswith("# made by a test\n#\n# second line\n\n")
    again = DOC.parse(tomllib.loads(text), "f.toml")
    assert again == d
    full = to_toml(d, omit_defaults=False)
    assert full["net"] == {"port": 99, "host": "h"} and "hidden" not in full and full["table"]["level"] == "info"
    assert to_toml(parse()) == {"name": "a", "points": [{"id": "p", "at": [1.0, 2.0]}]}
    assert to_toml(d)["colour"][1] == {"kind": "blue"}  # the tag is always written


def test_file_problems(tmp_path):
    with pytest.raises(FormatError, match="does not exist"):
        read_toml(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("[x\n")
    with pytest.raises(FormatError, match="TOML syntax error"):
        read_toml(tmp_path / "bad.toml")
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe")
    with pytest.raises(FormatError, match="not UTF-8"):
        read_toml(tmp_path / "bin.toml")
    with pytest.raises(FormatError, match="is a directory"):
        read_toml(tmp_path)


def test_keys_are_escaped_in_messages():
    e = error(sizes={"a\u202eb": 1.0})
    assert "\u202e" not in str(e) and "\\u202e" in str(e)


def test_walk_lists_every_leaf_key():
    keys = [k for k, _s in walk(Doc)]
    assert keys == ["name", "ok", "path", "table.n", "table.x", "table.level", "table.extra", "points[].id",
                    "points[].at", "names", "weights", "sizes", "net.port", "net.host", "colour[].kind",
                    "colour[].depth", "colour[].kind", "colour[].note"]
