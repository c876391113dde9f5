"""One reader for every TOML file of the project, driven by typed dataclasses (the schemas).

A format is a frozen dataclass whose fields are the file's keys: a nested
dataclass is a table, a tuple of dataclasses an array of tables. Each field's
annotation is its type, its default the one default (no default: required)
and its ``metadata`` the rest, as a plain dict so that ``safetaxi.core``
states its bounds without importing this module:

=================  ==============================================================
``ge gt le lt``    bounds of a number (of each number of a list or table of numbers)
``choices``        the allowed values (``lower``: compared in lower case)
``min_len``        least entries of a list / array of tables (``max_len``: most)
``unique``         no entry twice in a list
``name``           an identifier: 1..64 printable characters, no surrounding space
``text``           free text (newlines and tabs allowed)
``point``          an ``[east, north]`` pair (the message says so)
``parse``          the value is written as text: ``parse(str) -> value`` (its
                   ``ValueError`` is the problem); ``format(value) -> str`` writes
                   it back (default ``str``); an empty string is ``None`` when the
                   field is optional; ``what``: what the text is, for the message
                   when the value is no string
``toml``           where the value lives, dotted, relative to the enclosing
                   table (``"soc.system_id"``, a rename ``"lat"``); ``""``: a
                   nested dataclass whose keys sit in the enclosing table itself;
                   ``None``: not in the file (derived, e.g. a loaded key)
``exclude``        of a nested dataclass: its fields that are not in the file
``tag``            of a tuple of a union of dataclasses: the key choosing the
                   variant (each variant's field of that name has its value as
                   default)
``unit`` ``doc``   for ``docs/formats.md``
=================  ==============================================================

Strings never hold control characters (but newlines and tabs in ``text``) nor
bidirectional controls (Trojan-source text). An identifier (``name``) holds only
letters, digits, spaces and the punctuation of :data:`NAME_PUNCTUATION`: no
symbol (emoji), no combining mark, no zero-width or other format character,
so that what the console and the logs show is what the id is. Unknown keys and sections are
errors; so is every problem, as one :class:`FormatError` naming the file, the
dotted key (``links.soc``, ``aircraft[2].waypoints[1]``) and what is wrong
with which value. Cross-field checks are the format's ``checks``: per
dataclass type (its MRO is searched), a function of the values read for it
(before the dataclass is built, so a ``__post_init__`` check of its own does
not pre-empt them) yielding ``(key relative to the table, problem)``.

Why home-made: the candidates on the package index do not fit both ends.
msgspec (fast, C) and pydantic want their own constraint objects in the
annotations, which ``safetaxi.core`` may not import, and report
``Expected `int` >= 1 - at `$.aircraft.system_id``` without the value and in
their own words (which our tests and users rely on); pydantic also costs
~0.2 s of import and megabytes on the companion computer; cattrs converts but
does not bound. This walker is standard library only (``dataclasses``,
``typing``, ``tomllib``; ~40 ms of import with them, and the companion's
whole config reader is no slower than the hand-made one it replaces) and
says file, key, value and problem in one line. The same schema objects are written by
:mod:`safetaxi.files.toml_write` (``dumps(config)``) and described by
:mod:`safetaxi.files.toml_doc` (the key tables of ``docs/formats.md``).
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
import tomllib
import types
import typing
import unicodedata
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Generic, Iterable, Iterator, Mapping, TypeVar

T = TypeVar("T")
Check = Callable[[Any], Iterable[tuple[str, str]]]

NAME_MAX = 64  # characters of an identifier
NAME_PUNCTUATION = " _-.:/()#+,'*"  # the punctuation an identifier may hold (besides letters and digits)
TEXT_MAX = 10_000  # characters of any other string
_BIDI = re.compile("[\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]")
CONTROL = re.compile("[\x00-\x1f\x7f-\x9f]")
_TEXT_CONTROL = re.compile("[\x00-\x08\x0b-\x1f\x7f-\x9f]")
_UNSAFE = re.compile(f"{CONTROL.pattern}|{_BIDI.pattern}")  # escaped where a key is shown
_NUMBER_TEXT = re.compile(r"^\s*[+-]?(\d[\d_]*(\.\d*)?|\.\d+)([eE][+-]?\d+)?\s*$")


class FormatError(ValueError):
    """A bad file: ``file``, ``key`` (dotted, ``None`` for the file as a whole) and ``problem``."""

    def __init__(self, file: str | os.PathLike[str], key: str | None, problem: str) -> None:
        self.file, self.key, self.problem = str(file), key or None, problem
        shown = _escaped(key) if key else ""  # a key from the file may hold what a terminal acts on
        super().__init__(f"{self.file}: {shown}: {problem}" if key else f"{self.file}: {problem}")


def _escaped(text: str) -> str:
    return _UNSAFE.sub(lambda m: f"\\u{ord(m.group()):04x}", text)


def join(key: str, sub: str | int) -> str:
    """``join("aircraft", 2) == "aircraft[2]"``, ``join("links", "soc") == "links.soc"``."""
    if isinstance(sub, int):
        return f"{key}[{sub}]"
    if not sub:
        return key
    if sub.startswith("["):
        return key + sub
    return f"{key}.{sub}" if key else sub


def number_text(v: Any) -> str:
    """A number as the messages and docs show it (``-1``, ``0.5``, ``1e-06``)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    return f"{v:.12g}"


def interval(meta: Mapping[str, Any]) -> str:
    """The bounds of a field as an interval, ``(0, 1]``; ``""`` for none."""
    lo = ("[", meta["ge"]) if "ge" in meta else ("(", meta["gt"]) if "gt" in meta else None
    hi = (meta["le"], "]") if "le" in meta else (meta["lt"], ")") if "lt" in meta else None
    if lo is None and hi is None:
        return ""
    left = f"{lo[0]}{number_text(lo[1])}" if lo else "(-inf"
    right = f"{number_text(hi[0])}{hi[1]}" if hi else "inf)"
    return f"{left}, {right}"


# ---------------------------------------------------------------- layout
@dataclass(frozen=True)
class Slot:
    """One field of a schema dataclass as the file sees it."""

    field: dataclasses.Field
    path: tuple[str, ...]  # () = a nested dataclass whose keys sit in the enclosing table
    type: Any

    @property
    def name(self) -> str:
        return self.field.name

    @property
    def meta(self) -> Mapping[str, Any]:
        return self.field.metadata

    @property
    def required(self) -> bool:
        return self.field.default is MISSING and self.field.default_factory is MISSING

    def default(self) -> Any:
        if self.field.default is not MISSING:
            return self.field.default
        return self.field.default_factory()  # type: ignore[misc]


@lru_cache(maxsize=None)
def slots(cls: type, exclude: tuple[str, ...] = ()) -> tuple[Slot, ...]:
    """The fields of ``cls`` that are in the file, in order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in fields(cls):
        where = f.metadata.get("toml", f.name)
        if where is None or f.name in exclude or not f.init:
            continue
        out.append(Slot(f, tuple(where.split(".")) if where else (), hints[f.name]))
    return tuple(out)


def unwrap_optional(tp: Any) -> tuple[Any, bool]:
    """``X | None`` -> (X, True); anything else -> (tp, False)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) < len(typing.get_args(tp)):
            return (args[0] if len(args) == 1 else typing.Union[tuple(args)]), True
    return tp, False


def variants(tp: Any) -> tuple[type, ...]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return tuple(typing.get_args(tp))
    return (tp,)


def excluded(slot: Slot) -> tuple[str, ...]:
    return tuple(slot.meta.get("exclude", ()))


def level_names(items: Iterable[tuple[Slot, tuple[str, ...]]]) -> list[str]:
    """The keys one table holds, given its slots with their paths below it."""
    names: list[str] = []
    for s, p in items:
        sub = [p[0]] if p else level_names((c, c.path) for c in slots(unwrap_optional(s.type)[0], excluded(s)))
        names += [n for n in sub if n not in names]
    return names


# ---------------------------------------------------------------- reading
@dataclass
class _Ctx:
    file: str
    base: Path
    checks: Mapping[type, Check]

    def fail(self, key: str, problem: str) -> FormatError:
        return FormatError(self.file, key, problem)


def _type_name(v: Any) -> str:
    return {dict: "a table", list: "a list", str: "a string", bool: "a boolean", int: "an integer",
            float: "a number"}.get(type(v), type(v).__name__)


def _check_unknown(ctx: _Ctx, table: Mapping[str, Any], known: Iterable[str], key: str) -> None:
    known = list(known)
    bad = [k for k in table if k not in known]
    if not bad:
        return
    listed = ", ".join(known) or "none"
    if key:
        raise ctx.fail(join(key, bad[0]), f"unknown key(s) {bad} (known: {listed})")
    raise ctx.fail(bad[0], f"unknown section (unknown key(s) {bad} at the top level; known: {listed})")


def _read_level(ctx: _Ctx, items: list[tuple[Slot, tuple[str, ...]]], table: Mapping[str, Any], key: str, *,
                extra: Iterable[str] = (), strict: bool = True) -> dict[str, Any]:
    """Read the slots that live in ``table`` (their paths relative to it) -> {field name: value}."""
    if strict:
        _check_unknown(ctx, table, level_names(items) + [e for e in extra], key)
    out: dict[str, Any] = {}
    groups: dict[str, list[tuple[Slot, tuple[str, ...]]]] = {}
    for s, p in items:
        if not p:  # a nested dataclass spread over this table
            out[s.name] = _read_dataclass(ctx, s.type, table, key, excluded(s), strict=False)
        else:
            groups.setdefault(p[0], []).append((s, p[1:]))
    for name, sub in groups.items():
        k = join(key, name)
        whole = [s for s, p in sub if not p]
        deeper = [(s, p) for s, p in sub if p]
        if not deeper:
            out[whole[0].name] = _read_slot(ctx, whole[0], table, name, k)
            continue
        # a table several fields read from (dotted paths)
        if name not in table:
            if any(s.required for s, _ in deeper) or any(s.required for s in whole):
                raise ctx.fail(k, f"missing section [{k}]")
            sub_table: Mapping[str, Any] = {}
        else:
            sub_table = table[name]
            if not isinstance(sub_table, dict):
                raise ctx.fail(k, f"must be a table [{k}], got {_type_name(sub_table)} {sub_table!r}")
        inner = [p[0] for _s, p in deeper]
        for s in whole:  # a dataclass sharing its table with further keys
            out[s.name] = _read_dataclass(ctx, s.type, sub_table, k, excluded(s), extra=inner)
        out.update(_read_level(ctx, deeper, sub_table, k, strict=not whole))
    return out


def _read_dataclass(ctx: _Ctx, cls: type, table: Mapping[str, Any], key: str, exclude: tuple[str, ...] = (), *,
                    extra: Iterable[str] = (), strict: bool = True) -> Any:
    values = _read_level(ctx, [(s, s.path) for s in slots(cls, exclude)], table, key, extra=extra, strict=strict)
    seen = types.SimpleNamespace(**values)
    for klass in cls.__mro__:
        check = ctx.checks.get(klass)
        if check is not None:
            for sub, problem in check(seen):
                raise ctx.fail(join(key, sub), problem)
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:  # the dataclass's own check
        raise ctx.fail(key, str(exc)) from None


def _read_slot(ctx: _Ctx, s: Slot, table: Mapping[str, Any], name: str, key: str) -> Any:
    tp, _ = unwrap_optional(s.type)
    if name not in table:
        if s.meta.get("min_len") and _is_sequence(tp):
            raise ctx.fail(key, _too_few(tp, s.meta["min_len"], key, 0))
        if not s.required:
            return s.default()
        if is_dataclass(tp):
            raise ctx.fail(key, f"missing section [{key}]")
        raise ctx.fail(key, "missing (required)")
    return _value(ctx, s.type, s.meta, table[name], key)


def _is_sequence(tp: Any) -> bool:
    return typing.get_origin(tp) is tuple


def _too_few(tp: Any, n: int, key: str, got: int) -> str:
    words = {1: "one", 2: "two", 3: "three"}.get(n, str(n))
    args = typing.get_args(tp)
    if args and all(is_dataclass(a) for a in variants(args[0])):
        return f"at least {words} [[{key.rsplit('.', 1)[-1]}]] is required"
    return f"needs at least {words} entries, got {got}"


def _text(ctx: _Ctx, v: Any, key: str, meta: Mapping[str, Any], what: str = "a string") -> str:
    if not isinstance(v, str):
        raise ctx.fail(key, f"must be {what}, got {_type_name(v)} {v!r}")
    if _BIDI.search(v):
        raise ctx.fail(key, f"holds a bidirectional control character: {v!r}")
    if (_TEXT_CONTROL if meta.get("text") else CONTROL).search(v):
        raise ctx.fail(key, f"holds a control character: {v!r}")
    if meta.get("name"):
        if not v.strip():
            raise ctx.fail(key, "must not be empty")
        if v != v.strip():
            raise ctx.fail(key, f"must not start or end with a space, got {v!r}")
        if len(v) > NAME_MAX:
            raise ctx.fail(key, f"longer than {NAME_MAX} characters: {v!r}")
        bad = next((c for c in v if unicodedata.category(c)[0] not in "LN" and c not in NAME_PUNCTUATION), None)
        if bad is not None:
            raise ctx.fail(key, f"holds {bad!r} (U+{ord(bad):04X}): an identifier holds letters, digits, "
                                f"spaces and {NAME_PUNCTUATION.strip()} only")
    elif len(v) > TEXT_MAX:
        raise ctx.fail(key, f"longer than {TEXT_MAX} characters")
    return v


def identifier(file: str | os.PathLike[str], key: str, v: Any) -> str:
    """``v`` checked as an identifier (the ``name`` rules) outside a TOML file (a GeoJSON ``ref``)."""
    return _text(_Ctx(str(file), Path("."), {}), v, key, {"name": True})


def _number(ctx: _Ctx, tp: type, meta: Mapping[str, Any], v: Any, key: str) -> Any:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        if isinstance(v, str) and _NUMBER_TEXT.match(v):
            raise ctx.fail(key, f"must be a finite number written without quotes, got the string {v!r}")
        raise ctx.fail(key, f"must be a number{' (an integer)' if tp is int else ''}, got {v!r}")
    if tp is int and not isinstance(v, int):
        raise ctx.fail(key, f"must be an integer, got {v!r}")
    if not math.isfinite(v):
        raise ctx.fail(key, f"must be a finite number, got {v!r}")
    v = int(v) if tp is int else float(v)
    for op, bad, word in (("ge", v < meta.get("ge", -math.inf), ">="), ("gt", "gt" in meta and v <= meta["gt"], ">"),
                          ("le", v > meta.get("le", math.inf), "<="), ("lt", "lt" in meta and v >= meta["lt"], "<")):
        if bad:
            raise ctx.fail(key, f"{number_text(v)} must be in {interval(meta)} "
                                f"(out of range: must be {word} {number_text(meta[op])})")
    return v


def _choice(ctx: _Ctx, meta: Mapping[str, Any], v: Any, key: str) -> Any:
    choices = meta.get("choices")
    if choices is None:
        return v
    if meta.get("lower") and isinstance(v, str):
        v = v.lower()
    if v not in choices:
        raise ctx.fail(key, f"{v!r} is not one of {', '.join(str(c) for c in choices)}")
    return v


ELEMENT_META = ("min_len", "max_len", "unique", "toml", "exclude", "doc")


def _value(ctx: _Ctx, tp: Any, meta: Mapping[str, Any], v: Any, key: str) -> Any:
    tp, optional = unwrap_optional(tp)
    origin = typing.get_origin(tp)
    if origin is tuple:  # (a ``parse`` applies to each entry)
        return _sequence(ctx, tp, meta, v, key)
    if "parse" in meta:
        text = _text(ctx, v, key, meta, meta.get("what", "a string")).strip()
        if optional and not text:
            return None
        try:
            return meta["parse"](text)
        except ValueError as exc:
            raise ctx.fail(key, str(exc)) from None
    if tp is bool:
        if not isinstance(v, bool):
            raise ctx.fail(key, f"must be true or false, got {v!r}")
        return v
    if tp in (int, float):
        return _choice(ctx, meta, _number(ctx, tp, meta, v, key), key)
    if tp is str:
        return _choice(ctx, meta, _text(ctx, v, key, meta), key)
    if tp is Path:
        text = _text(ctx, v, key, meta, "a path (a string)").strip()
        if not text:
            raise ctx.fail(key, "empty path")
        p = Path(os.path.expanduser(text))
        return p if p.is_absolute() else ctx.base / p
    if "tag" in meta or (is_dataclass(tp) and isinstance(tp, type)):
        return _table(ctx, tp, meta, v, key)
    if origin is dict:
        if not isinstance(v, dict):
            raise ctx.fail(key, f"must be a table, got {_type_name(v)} {v!r}")
        _len_ok(ctx, meta, v, key)
        _, vt = typing.get_args(tp)
        sub = {m: x for m, x in meta.items() if m not in ELEMENT_META}
        return {_text(ctx, k, join(key, k), {"name": True}): _value(ctx, vt, sub, x, join(key, k))
                for k, x in v.items()}
    raise TypeError(f"{key}: no reader for type {tp!r}")


def _table(ctx: _Ctx, tp: Any, meta: Mapping[str, Any], v: Any, key: str) -> Any:
    if not isinstance(v, dict):
        raise ctx.fail(key, f"must be a table, got {_type_name(v)} {v!r}")
    tag = meta.get("tag")
    if tag is None:
        return _read_dataclass(ctx, tp, v, key, tuple(meta.get("exclude", ())))
    by_tag = {_tag_of(c, tag): c for c in variants(tp)}
    if tag not in v:
        raise ctx.fail(join(key, tag), "missing (required)")
    if not isinstance(v[tag], str) or v[tag] not in by_tag:
        raise ctx.fail(join(key, tag), f"{v[tag]!r} is not one of {', '.join(by_tag)}")
    return _read_dataclass(ctx, by_tag[v[tag]], v, key)


def _tag_of(cls: type, tag: str) -> str:
    return next(f.default for f in fields(cls) if f.name == tag)


def _len_ok(ctx: _Ctx, meta: Mapping[str, Any], v: Any, key: str, tp: Any = None) -> None:
    if len(v) < meta.get("min_len", 0):
        raise ctx.fail(key, _too_few(tp, meta["min_len"], key, len(v)))
    if len(v) > meta.get("max_len", math.inf):
        raise ctx.fail(key, f"has {len(v)} entries, at most {meta['max_len']} allowed")


def _sequence(ctx: _Ctx, tp: Any, meta: Mapping[str, Any], v: Any, key: str) -> tuple[Any, ...]:
    args = typing.get_args(tp)
    fixed = not (len(args) == 2 and args[1] is Ellipsis)
    sub = {m: x for m, x in meta.items() if m not in ELEMENT_META}
    if fixed:
        numbers = all(a in (int, float) for a in args)
        ok = isinstance(v, list) and len(v) == len(args)
        if numbers and ok:
            ok = all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        if not ok:
            if meta.get("point"):
                raise ctx.fail(key, f"must be [east, north] ([x, y]: a list of 2 numbers), got {v!r}")
            what = "numbers" if numbers else "entries"
            raise ctx.fail(key, f"must be a list of {len(args)} {what}, got {v!r}")
        return tuple(_value(ctx, a, sub, x, join(key, i)) for i, (a, x) in enumerate(zip(args, v)))
    if not isinstance(v, list):
        raise ctx.fail(key, f"must be a list, got {_type_name(v)} {v!r}")
    _len_ok(ctx, meta, v, key, tp)
    out = tuple(_value(ctx, args[0], sub, x, join(key, i)) for i, x in enumerate(v))
    if meta.get("unique"):
        for i, x in enumerate(out):
            if x in out[:i]:
                raise ctx.fail(key, f"lists {x!r} twice: {v!r}")
    return out


# ---------------------------------------------------------------- formats
@dataclass(frozen=True)
class Format(Generic[T]):
    """One file format: its schema dataclass and its cross-field checks."""

    schema: type[T]
    checks: Mapping[type, Check] = field(default_factory=dict)

    def parse(self, doc: Mapping[str, Any], file: str | os.PathLike[str] = "<file>",
              base: str | os.PathLike[str] | None = None) -> T:
        """A TOML document (a dict) -> the schema object; relative paths from ``base``
        (default: the file's directory). :class:`FormatError` on any problem."""
        ctx = _Ctx(str(file), Path(base) if base is not None else Path(file).parent, self.checks)
        if not isinstance(doc, Mapping):
            raise ctx.fail("", f"must be a TOML document (a table), got {_type_name(doc)}")
        return _read_dataclass(ctx, self.schema, doc, "")

    def load(self, path: str | os.PathLike[str]) -> T:
        return self.parse(read_toml(path), path)


def read_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A TOML file as a dict; an unreadable or invalid file raises :class:`FormatError` naming it."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise FormatError(p, None, "does not exist (no such file)") from None
    except IsADirectoryError:
        raise FormatError(p, None, "is a directory, not a file") from None
    except OSError as exc:
        raise FormatError(p, None, f"cannot read: {exc.strerror}") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise FormatError(p, None, "cannot read: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise FormatError(p, None, f"TOML syntax error (not valid TOML): {exc}") from None


def walk(cls: type, exclude: tuple[str, ...] = (), prefix: str = "", *,
         tables: bool = False) -> Iterator[tuple[str, Slot]]:
    """Every leaf key of a schema (dotted, ``[]`` for arrays of tables) with its slot:
    what ``docs/formats.md`` lists; ``tables``: the tables' own keys too, before theirs."""
    for s in slots(cls, exclude):
        key = join(prefix, ".".join(s.path)) if s.path else prefix
        tp, _ = unwrap_optional(s.type)
        args = typing.get_args(tp)
        if not s.path:
            yield from walk(tp, excluded(s), prefix, tables=tables)
        elif "parse" in s.meta:
            yield key, s
        elif is_dataclass(tp):
            if tables:
                yield key, s
            yield from walk(tp, excluded(s), key, tables=tables)
        elif typing.get_origin(tp) is tuple and args and all(is_dataclass(a) for a in variants(args[0])):
            if tables:
                yield key, s
            for variant in variants(args[0]):
                yield from walk(variant, (), key + "[]", tables=tables)
        else:
            yield key, s


__all__ = ["FormatError", "Format", "Slot", "slots", "walk", "join", "interval", "number_text", "read_toml",
           "unwrap_optional", "variants", "excluded", "ELEMENT_META", "CONTROL", "NAME_MAX", "NAME_PUNCTUATION", "TEXT_MAX"]
