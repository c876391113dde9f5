"""safetaxi.files.flightlog: write, rotate, read back (CRC-validated), survive a kill."""
from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from safetaxi.clock import ManualClock
from safetaxi.files.flightlog import FOXGLOVE_SCHEMAS, FlightLog, read_messages

T0 = 1_700_000_000.0  # the Unix time of clock time 0 (the log's unix_offset)
ANY = {"title": "test.Any", "type": "object"}


def read_all(path):
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        assert r.get_summary() is not None
        return [(s, c, m) for s, c, m in r.iter_messages(log_time_order=False)]


def test_write_rotate_read_back(tmp_path):
    clock = ManualClock(0.0)
    log = FlightLog(tmp_path, max_bytes=20_000, clock=clock, name="cub1", unix_offset=T0)
    log.register_schema("test.Any", ANY)
    sent = []
    for k in range(1500):
        t = k * 0.01
        clock.set(t)
        obj = {"k": k, "state": np.array([t, 2 * t, math.nan, 0.5]), "ok": np.bool_(k % 2)}
        log.log("/state", obj, schema="test.Any")  # time from the clock
        sent.append(("/state", k))
        if k % 10 == 0:
            log.log_poses("/poses", [(t, 1.0, 0.3), (2.0, 1.0, 0.5, -1.0)], t)
            log.log_location("/location", 40.4 + k * 1e-7, -86.9, 180.0, t)
            sent += [("/poses", k), ("/location", k)]
        if k % 100 == 0:
            log.log_text("/events", f"event {k}", "warning", t)
            sent.append(("/events", k))
    log.close()
    log.close()  # idempotent
    files = sorted(os.listdir(tmp_path))
    assert files == [os.path.basename(p) for p in log.files]
    assert len(files) >= 3 and files[0] == "cub1-0000.mcap" and files[1] == "cub1-0001.mcap"
    assert log.rotations == len(files) - 1
    got = []
    for p in log.files:
        assert os.path.getsize(p) <= 20_000 + 4096  # rotation bounds the size (one chunk of slack)
        for schema, ch, m in read_all(p):
            obj = json.loads(m.data)
            if ch.topic == "/state":
                assert obj["state"][2] is None  # NaN -> null
                assert m.log_time == m.publish_time == round((obj["k"] * 0.01 + T0) * 1e9)
                got.append(("/state", obj["k"]))
                assert schema.name == "test.Any" and ch.message_encoding == "json"
            elif ch.topic == "/poses":
                assert schema.name == "foxglove.PosesInFrame" and schema.encoding == "jsonschema"
                assert json.loads(schema.data) == FOXGLOVE_SCHEMAS["foxglove.PosesInFrame"]
                assert obj["frame_id"] == "map" and len(obj["poses"]) == 2
                q = obj["poses"][0]["orientation"]
                assert q["z"] == pytest.approx(math.sin(0.15)) and q["w"] == pytest.approx(math.cos(0.15))
                assert obj["poses"][1]["position"]["z"] == 0.5
                ts = obj["timestamp"]
                k = round((ts["sec"] - T0 + ts["nsec"] / 1e9) / 0.01)
                assert set(ts) == {"sec", "nsec"}
                got.append(("/poses", k))
            elif ch.topic == "/location":
                assert schema.name == "foxglove.LocationFix"
                assert set(obj) >= {"timestamp", "frame_id", "latitude", "longitude", "altitude",
                                    "position_covariance", "position_covariance_type"}
                assert len(obj["position_covariance"]) == 9
                got.append(("/location", round((obj["latitude"] - 40.4) / 1e-7)))
            elif ch.topic == "/events":
                assert schema.name == "foxglove.Log" and obj["level"] == 3
                got.append(("/events", int(obj["message"].split()[1])))
    assert sorted(got) == sorted(sent)
    assert log.messages_written == len(sent)
    # a second log in the same directory continues the numbering
    log2 = FlightLog(tmp_path, max_bytes=20_000, name="cub1")
    log2.register_schema("test.Any", ANY)
    log2.log("/x", {"a": 1}, T0, schema="test.Any")
    log2.close()
    assert os.path.basename(log2.files[0]) == f"cub1-{len(files):04d}.mcap"
    assert [json.loads(m.data) for _, _, m in read_all(log2.files[0])] == [{"a": 1}]


def test_flush_every_second_and_kill(tmp_path):
    log = FlightLog(tmp_path, max_bytes=10_000_000, name="k", unix_offset=T0)
    log.register_schema("test.Any", ANY)
    n = 0
    for k in range(350):  # 3.49 s at 100 Hz
        log.log("/raw", {"k": k}, k * 0.01, schema="test.Any")
        n += 1
    assert log.flushes == 3  # at t = 1.0, 2.0, 3.0
    # simulate a kill: copy the file as it is on disk now, without close()
    killed = tmp_path / "killed.mcap"
    shutil.copy(log.path, killed)
    # mcap's own readers need the footer: they fail on this file (what we found)
    with open(killed, "rb") as f:
        with pytest.raises(McapError):
            list(make_reader(f, validate_crcs=True).iter_messages())
    # read_messages reads every chunk flushed so far (CRC-validated): all up to t = 3.0
    ks = [json.loads(m.data)["k"] for _, _, m in read_messages(killed)]
    assert ks == list(range(301))
    # and a file truncated anywhere still reads as a prefix, never raises
    data = killed.read_bytes()
    for cut in range(8, len(data), 7):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        got = [json.loads(m.data)["k"] for _, _, m in read_messages(tmp_path / "cut.mcap")]
        assert got == list(range(len(got)))
    # an explicit flush / maybe_flush, then close loses nothing
    assert not log.maybe_flush(3.5)
    assert log.maybe_flush(4.0)
    log.close()
    ks = [json.loads(m.data)["k"] for _, _, m in read_all(log.files[0])]
    assert ks == list(range(350))
    assert [json.loads(m.data)["k"] for _, _, m in read_messages(log.files[0])] == list(range(350))


def test_mavlink_helper_and_errors(tmp_path):
    from safetaxi.wire.mavlink.dialect import mavlink

    mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=191)
    msg = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
    raw = msg.pack(mav)
    log = FlightLog(tmp_path, name="m")
    log.log_mavlink("/mavlink/soc/out", msg, T0, direction="out")
    with pytest.raises(ValueError, match="no schema"):
        log.log("/x", {}, T0)  # every topic has a schema
    with pytest.raises(ValueError, match="Unix time scale"):
        log.log("/status", {}, 12.5)  # a clock not on the Unix scale (monotonic, an unset lockstep clock)
    with pytest.raises(ValueError):
        log.log("/x", {}, None)  # no clock, no time
    with pytest.raises(ValueError):
        log.log("/x", {}, float("nan"))
    with pytest.raises(ValueError):
        log.log("", {}, 1.0)
    log.close()
    with pytest.raises(ValueError):
        log.log("/x", {}, 2.0)
    ((_, ch, m),) = read_all(log.files[0])
    obj = json.loads(m.data)
    assert obj["type"] == "HEARTBEAT" and obj["dir"] == "out" and m.log_time == int(T0 * 1e9)
    assert bytes.fromhex(obj["hex"]) == raw
    assert obj["fields"]["type"] == 18
    with pytest.raises(ValueError):
        FlightLog(tmp_path, name="bad/name")
