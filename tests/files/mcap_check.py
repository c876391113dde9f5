"""Checks every MCAP file the programs write must pass (used by the recording and flight-log tests):
every channel has a JSON Schema and JSON messages, every message validates against its channel's
schema (``jsonschema``, Draft 2020-12), every log time is Unix time in ns, and two readers agree --
``mcap``'s indexed reader (through the summary) and the streaming reader of
``safetaxi.files.flightlog.read_messages`` (record by record, CRCs checked)."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from safetaxi.files.flightlog import read_messages

UNIX_2020_NS = 1_577_836_800 * 10**9
UNIX_2100_NS = 4_102_444_800 * 10**9


def check_mcap(path: Path) -> dict[str, list[dict]]:
    """Assert the checks above; the messages by topic, decoded."""
    validators: dict[int, Draft202012Validator] = {}
    by_topic: dict[str, list[dict]] = {}
    indexed: Counter = Counter()
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None, f"{path}: no summary (not closed?)"
        for schema, ch, m in reader.iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema", f"{ch.topic}: no JSON Schema"
            assert ch.message_encoding == "json", ch.topic
            v = validators.get(schema.id)
            if v is None:
                doc = json.loads(schema.data)
                Draft202012Validator.check_schema(doc)
                v = validators[schema.id] = Draft202012Validator(doc)
            obj = json.loads(m.data)
            errors = sorted(v.iter_errors(obj), key=str)
            assert not errors, f"{ch.topic} ({schema.name}) at {m.log_time}: {errors[0].message}"
            assert UNIX_2020_NS <= m.log_time <= UNIX_2100_NS, f"{ch.topic}: log time {m.log_time} is not Unix ns"
            by_topic.setdefault(ch.topic, []).append(obj)
            indexed[(ch.topic, m.log_time, bytes(m.data))] += 1
    streamed = Counter((ch.topic, m.log_time, bytes(m.data)) for _s, ch, m in read_messages(path))
    assert streamed == indexed, f"{path}: the two readers disagree"
    return by_topic
