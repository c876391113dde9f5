"""Writing TOML: a schema object (:mod:`safetaxi.files.toml_schema`) as TOML data and text.

``dumps(config)`` writes what the reader reads back equal (keys at their
default left out unless ``omit_defaults=False``; the tag of a variant always
written). The text is in the project's style: ``[table]``, ``[[array of
tables]]``, inline arrays, basic strings (tomli-w would do, but it puts short
arrays of tables inline and every list on lines of its own, unlike every TOML
file of the project).
"""
from __future__ import annotations

import math
import re
import typing
from dataclasses import is_dataclass
from pathlib import Path
from typing import Any, Mapping

from .toml_schema import CONTROL, ELEMENT_META, slots, unwrap_optional


def plain_value(tp: Any, meta: Mapping[str, Any], v: Any, omit_defaults: bool) -> Any:
    """A value as TOML data (None: leave the key out)."""
    if v is None:
        return None
    sub = {m: x for m, x in meta.items() if m not in ELEMENT_META}
    tp, _ = unwrap_optional(tp)
    if isinstance(v, tuple):
        args = typing.get_args(tp)
        variable = len(args) == 2 and args[1] is Ellipsis
        return [plain_value(args[0] if variable else args[i], sub, x, omit_defaults) for i, x in enumerate(v)]
    if "parse" in meta:
        return meta.get("format", str)(v)
    if isinstance(v, Path):
        return str(v)
    if is_dataclass(v) and not isinstance(v, type):
        tag = meta.get("tag")
        out = _dump_dataclass(type(v), v, tuple(meta.get("exclude", ())), omit_defaults)
        if tag is not None:
            out = {tag: getattr(v, tag), **{k: x for k, x in out.items() if k != tag}}
        return out
    if isinstance(v, dict):
        vt = typing.get_args(tp)[1] if typing.get_args(tp) else Any
        return {k: plain_value(vt, sub, x, omit_defaults) for k, x in v.items()}
    return v


def _dump_dataclass(cls: type, obj: Any, exclude: tuple[str, ...], omit_defaults: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for s in slots(cls, exclude):
        value = getattr(obj, s.name)
        if omit_defaults and not s.required and value == s.default():
            continue
        if not s.path:
            _merge(out, plain_value(s.type, s.meta, value, omit_defaults) or {})
            continue
        plain = plain_value(s.type, s.meta, value, omit_defaults)
        if plain is None or (plain == {} and not s.required):
            continue
        where = out
        for part in s.path[:-1]:
            where = where.setdefault(part, {})
        if isinstance(where.get(s.path[-1]), dict) and isinstance(plain, dict):
            _merge(where[s.path[-1]], plain)
        else:
            where[s.path[-1]] = plain
    return out


def _merge(into: dict[str, Any], more: Mapping[str, Any]) -> None:
    for k, v in more.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            _merge(into[k], v)
        else:
            into[k] = v


def to_toml(obj: Any, *, omit_defaults: bool = True) -> dict[str, Any]:
    """A schema object as TOML data (dicts, lists, scalars); keys at their default are left out."""
    return _dump_dataclass(type(obj), obj, (), omit_defaults)


def dumps(obj: Any, *, header: str = "", omit_defaults: bool = True) -> str:
    """A schema object as TOML text (``header``: comment lines put first)."""
    return dumps_toml(to_toml(obj, omit_defaults=omit_defaults), header=header)


def dumps_toml(doc: Mapping[str, Any], *, header: str = "") -> str:
    """TOML text of a document of dicts, lists and scalars, in the project's style: ``[table]``,
    ``[[array of tables]]``, inline arrays; ``header``: comment lines put first."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    if lines:
        lines.append("")
    _toml_table(lines, "", doc, False)
    return "\n".join(lines).strip("\n") + "\n"


def _is_tables(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _toml_table(lines: list[str], name: str, table: Mapping[str, Any], array: bool) -> None:
    scalars = [(k, v) for k, v in table.items() if not isinstance(v, Mapping) and not _is_tables(v)]
    tables = [(k, v) for k, v in table.items() if isinstance(v, Mapping) or _is_tables(v)]
    if name and (array or scalars or not tables):
        if lines and lines[-1]:
            lines.append("")
        lines.append(f"[[{name}]]" if array else f"[{name}]")
    lines += [f"{_toml_key(k)} = {toml_literal(v)}" for k, v in scalars]
    for k, v in tables:
        full = f"{name}.{_toml_key(k)}" if name else _toml_key(k)
        for t in (v if isinstance(v, list) else [v]):
            _toml_table(lines, full, t, isinstance(v, list))


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\t": "\\t", "\r": "\\r", "\b": "\\b", "\f": "\\f"}


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _toml_string(k)


def _toml_string(s: str) -> str:
    return '"' + "".join(_ESCAPES.get(c, f"\\u{ord(c):04x}" if CONTROL.match(c) else c) for c in s) + '"'


def toml_literal(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_literal(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_toml_key(k)} = {toml_literal(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def merged(doc: Mapping[str, Any], overrides: Mapping[str, Mapping[str, Any]] | None) -> dict[str, Any]:
    """``doc`` with ``{section: {key: value}}`` put over it (a copy)."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in doc.items()}
    for sect, values in (overrides or {}).items():
        out.setdefault(sect, {}).update(values)
    return out


__all__ = ["to_toml", "dumps", "dumps_toml", "merged", "toml_literal", "plain_value"]
