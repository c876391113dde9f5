"""The key tables of ``docs/formats.md``, from a schema (:mod:`safetaxi.files.toml_schema`)."""
from __future__ import annotations

import typing
from dataclasses import is_dataclass
from pathlib import Path

from .toml_schema import NAME_MAX, Slot, interval, unwrap_optional, variants, walk
from .toml_write import plain_value, toml_literal


def _type_text(s: Slot) -> str:
    tp, _ = unwrap_optional(s.type)
    meta = s.meta
    if "parse" in meta:
        return "[strings]" if typing.get_origin(tp) is tuple else "string"
    if is_dataclass(tp):
        return "table"
    if typing.get_origin(tp) is tuple and all(is_dataclass(a) for a in variants(typing.get_args(tp)[0])):
        return "array of tables"
    if tp is bool:
        return "boolean"
    if tp is int:
        return "integer"
    if tp is float:
        return "number"
    if tp is str:
        return "name" if meta.get("name") else "string"
    if tp is Path:
        return "path"
    if typing.get_origin(tp) is dict:
        return "table: name = number"
    args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            inner = Slot(s.field, s.path, args[0])
            elem = _type_text(inner)
            return f"[{elem}, ...]" if elem.startswith("[") else f"[{elem}s]"
        if meta.get("point"):
            return "[east, north]"
        return f"[{len(args)} numbers]"
    return tp.__name__ if isinstance(tp, type) else str(tp)


def _bounds_text(s: Slot) -> str:
    meta = s.meta
    out = [interval(meta)] if interval(meta) else []
    if "choices" in meta:
        out.append("one of " + ", ".join(str(c) for c in meta["choices"]))
    if "min_len" in meta or "max_len" in meta:
        out.append(f"{meta.get('min_len', 0)}..{meta['max_len'] if 'max_len' in meta else 'any'} entries")
    if meta.get("unique"):
        out.append("no repeats")
    if meta.get("name"):
        out.append(f"1..{NAME_MAX} characters")
    return "; ".join(out)


def _default_text(s: Slot) -> str:
    if s.required or s.meta.get("min_len", 0) > 0:
        return "required"
    tp, _ = unwrap_optional(s.type)
    if "parse" not in s.meta and is_dataclass(tp) and s.default() is not None:
        return "(defaults)"
    d = s.default()
    if d is None or d == {} or d == ():
        return "none"
    plain = plain_value(s.type, s.meta, d, True)
    return "`" + toml_literal(plain) + "`"


def key_table(cls: type, exclude: tuple[str, ...] = (), prefix: str = "") -> str:
    """A markdown table of every key of a schema: key, type, default, bounds, unit, meaning
    (what ``docs/formats.md`` shows, generated from the schema)."""
    rows = ["| key | type | default | bounds | unit | meaning |", "|---|---|---|---|---|---|"]
    for key, s in walk(cls, exclude, prefix, tables=True):
        tp, _ = unwrap_optional(s.type)
        if "parse" not in s.meta and (is_dataclass(tp) or typing.get_origin(tp) is tuple
                                      and all(is_dataclass(a) for a in variants(typing.get_args(tp)[0]))):
            if not s.meta.get("doc") and s.required is False and _default_text(s) == "(defaults)":
                continue  # a table of defaults says nothing of its own
            key = f"[[{key}]]" if typing.get_origin(tp) is tuple else f"[{key}]"
        else:
            key = f"`{key}`"
        cells = [key, _type_text(s), _default_text(s), _bounds_text(s), s.meta.get("unit", ""),
                 s.meta.get("doc", "")]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows)


__all__ = ["key_table"]
