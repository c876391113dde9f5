"""Recordings (``safetaxi hil run --record``) and their replay (``safetaxi hil replay``).

* the golden recording of the paper scenario (fixtures/recordings/, made by the
  harness) replays through the exact companion within tolerance;
* a copy with one mocap body shifted is reported as diverging for that aircraft
  at the first control step after the shift, and not before it;
* broken files (not MCAP, truncated, a foreign MCAP, signatures that do not
  verify) give exit 2 with one line on stderr, before any companion starts;
* the recording of a short run has every documented channel and is readable
  by mcap's own reader;
* ``safetaxi hil replay-lab`` replays the lab's rosbag2 recording.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("mcap")
pytest.importorskip("qtm_rt")

from mcap.reader import make_reader  # noqa: E402
from mcap.writer import Writer  # noqa: E402

from tests.files.mcap_check import check_mcap
from hil.recording import CHANNELS, DIRECTIONS, LINKS, META_RESULT, META_RUN, read_metadata  # noqa: E402
from hil.replay import TOLERANCE_US, hil_replay, load_recording, replay  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "fixtures" / "recordings" / "paper_intersection.mcap"
SCENARIO = ROOT / "fixtures" / "scenarios" / "paper_intersection.toml"
LAB = ROOT.parent / "shared" / "recordings" / "cubs2_cub_stabilize_2025_11_13_flight_first30s.mcap"  # ../shared


def _copy_recording(src: Path, dst: Path, *, until_s: float | None = None, message=None, run=None) -> None:
    """Rewrite a recording: messages up to scenario time ``until_s``, each through
    ``message(topic, t_scn, obj) -> obj``, the run metadata through ``run(dict) -> dict``."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        meta = read_metadata(r, META_RUN)
        t_epoch_ns = (meta["t0_us"] + meta["epoch_k"] * meta["tick_us"]) * 1000
        w = Writer(g)
        w.start(profile="", library="test")
        w.add_metadata(META_RUN, {"json": json.dumps(run(meta) if run else meta)})
        schemas, channels = {}, {}
        for schema, ch, m in r.iter_messages(log_time_order=False):
            t_scn = (m.log_time - t_epoch_ns) / 1e9
            if until_s is not None and t_scn > until_s:
                continue
            if ch.id not in channels:
                sid = 0
                if schema is not None:
                    if schema.id not in schemas:
                        schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                    sid = schemas[schema.id]
                channels[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
            data = m.data
            if message is not None:
                data = json.dumps(message(ch.topic, t_scn, json.loads(data))).encode()
            w.add_message(channels[ch.id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()


# ---------------------------------------------------------------- golden replay
@pytest.mark.skipif(not GOLDEN.is_file(), reason="golden recording missing")
def test_golden_recording_replays_within_tolerance():
    rec = load_recording(GOLDEN)
    assert rec.result is not None and rec.result.outcome == "completed"
    report = replay(rec)
    assert report["ok"], json.dumps(report["aircraft"], indent=1)
    assert report["inputs"]["mavlink_undelivered"] == 0
    assert report["inputs"]["mavlink_sent"] == report["inputs"]["mavlink_packets"] > 0
    for aid, a in report["aircraft"].items():
        assert a["first_divergence"] is None
        assert a["compared"] == a["packets_recorded"] == a["packets_replayed"] >= 250  # 10 Hz over ~30 s
        assert a["max_abs_dev_us"] <= TOLERANCE_US
        # the comparison is not of idle outputs: the recorded throttle and rudder really vary
        throttles = {v[0] for _t, v in rec.ppm[aid]}
        rudders = {v[3] for _t, v in rec.ppm[aid]}
        assert len(throttles) > 20 and len(rudders) > 20, aid
    assert set(report["companion_exit_codes"].values()) == {0}


@pytest.mark.skipif(not GOLDEN.is_file(), reason="golden recording missing")
def test_shifted_mocap_body_diverges_where_it_was_shifted(tmp_path):
    t_shift, shift_mm = 6.05, 100.0  # nv1 taxis at ~0.35 m/s then; 0.1 m north of its true track

    def shift(topic, t_scn, obj):
        if topic == "/mocap/qtm" and t_scn >= t_shift - 1e-9 and obj["bodies"].get("nv1") is not None:
            obj["bodies"]["nv1"]["position_mm"][1] += shift_mm
        return obj

    perturbed = tmp_path / "shifted.mcap"
    _copy_recording(GOLDEN, perturbed, until_s=t_shift + 1.5, message=shift)
    report = replay(load_recording(perturbed))
    assert not report["ok"]
    first = report["aircraft"]["nv1"]["first_divergence"]
    assert first is not None and "channel" in first, report["aircraft"]["nv1"]
    # the companion sees the shifted frame at its next control step (the 0.1 s grid): 6.1 s
    assert t_shift <= first["t_scenario_s"] <= t_shift + 0.25, first
    assert abs(first["recorded_us"] - first["replayed_us"]) > TOLERANCE_US
    for aid, a in report["aircraft"].items():  # nothing diverges before the shift
        f = a["first_divergence"]
        assert f is None or f["t_scenario_s"] >= t_shift, (aid, f)
    assert report["aircraft"]["nv1"]["compared"] > 60  # the packets before the shift matched


# ---------------------------------------------------------------- bad files
def _run_cli(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "safetaxi.cli", "hil", "replay", str(path)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_not_an_mcap_file_is_exit_2_with_one_line(tmp_path):
    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not a recording\n")
    p = _run_cli(bad)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert "not an MCAP file" in p.stderr


@pytest.mark.skipif(not GOLDEN.is_file(), reason="golden recording missing")
def test_truncated_recording_is_exit_2(tmp_path, capsys):
    data = GOLDEN.read_bytes()
    for n in (len(data) // 2, len(data) - 100, 20):
        cut = tmp_path / f"cut{n}.mcap"
        cut.write_bytes(data[:n])
        assert hil_replay(str(cut)) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and str(cut) in err, err
        assert "truncated" in err or "damaged" in err


@pytest.mark.skipif(not LAB.is_file(), reason="lab recording not available")
def test_foreign_mcap_is_exit_2(capsys):
    assert hil_replay(str(LAB)) == 2
    assert "not a SAFE-TAXI HIL recording" in capsys.readouterr().err


@pytest.mark.skipif(not GOLDEN.is_file(), reason="golden recording missing")
def test_signatures_that_do_not_verify_are_exit_2(tmp_path, capsys):
    """Another seed -> other HIL test keys: the recorded signed packets do not verify."""
    other = tmp_path / "other_seed.mcap"
    _copy_recording(GOLDEN, other, until_s=1.0,
                    run=lambda m: {**m, "scenario_text": m["scenario_text"].replace("seed = 0", "seed = 7")})
    assert hil_replay(str(other)) == 2
    assert "does not verify" in capsys.readouterr().err


def test_negative_tolerance_is_exit_2(capsys):
    assert hil_replay(str(GOLDEN), tolerance_us=-1) == 2
    assert "--tolerance-us" in capsys.readouterr().err


# ---------------------------------------------------------------- --record
def test_record_of_a_short_run_has_every_documented_channel(tmp_path):
    from hil.harness import run_scenario

    scenario = tmp_path / "short.toml"
    scenario.write_text(SCENARIO.read_text().replace("max_time = 60.0", "max_time = 1.0"))
    faults = tmp_path / "faults.toml"
    faults.write_text('[[fault]]\nkind = "mocap_dropout"\nbody = "nv1"\nt0 = 0.2\nt1 = 0.5\n')
    out = tmp_path / "short.mcap"
    result = run_scenario(scenario, faults=str(faults), record=out)
    assert result.outcome == "timeout"

    with open(out, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        run = read_metadata(r, META_RUN)
        res = read_metadata(r, META_RESULT)
        messages: dict[str, list] = {}
        schema_of: dict[str, str] = {}
        for schema, ch, m in r.iter_messages():
            messages.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data)))
            schema_of[ch.topic] = schema.name if schema is not None else ""
    ids = [a["id"] for a in run["aircraft"]]
    assert ids == ["nv1", "nv2", "nv3", "nv4"] and run["scenario_text"] == scenario.read_text()
    assert res["outcome"] == "timeout" and res["hil"]["trace_sha256"] == result.hil.trace_sha256
    expected = set()
    for pattern in CHANNELS:
        for aid in ids if "{id}" in pattern else [None]:
            for link in LINKS if "{link}" in pattern else [None]:
                for d in DIRECTIONS if "{direction}" in pattern else [None]:
                    expected.add(pattern.format(id=aid, link=link, direction=d))
    missing = expected - set(messages)
    assert not missing, sorted(missing)
    for aid in ids:  # the companions' flight logs, merged under their prefix
        for topic in ("mocap", "controller", "actuators", "events", "mavlink/soc/in", "mavlink/soc/out"):
            assert messages.get(f"/{aid}/{topic}"), f"/{aid}/{topic}"
    # times are the lockstep clock: every harness message on the 10 ms tick grid
    tick_ns = run["tick_us"] * 1000
    for topic in expected:
        assert all((t - run["t0_us"] * 1000) % tick_ns == 0 for t, _ in messages[topic]), topic
    # Foxglove well-known schemas where they fit
    assert schema_of["/mocap/tf"] == schema_of["/plant/tf"] == "foxglove.FrameTransforms"
    assert schema_of["/log"] == "foxglove.Log" and schema_of["/nv1/poses"] == "foxglove.PosesInFrame"
    tf = messages["/mocap/tf"][-1][1]["transforms"]
    assert {x["child_frame_id"] for x in tf} >= {f"mocap/{a}" for a in ids}
    # the dropout is in the frames as published, and in the fault timeline
    hidden = [d for t, d in messages["/mocap/qtm"] if d["bodies"]["nv1"] is None]
    assert 25 <= len(hidden) <= 35  # 0.3 s at 100 Hz
    assert [d["phase"] for _t, d in messages["/faults"]] == ["start", "end"]
    # both directions of both peers, with signed packets and decoded fields
    soc_in = [d for _t, d in messages["/mavlink/nv1/soc/to_companion"]]
    assert {"HEARTBEAT", "MISSION_COUNT"} <= {d["type"] for d in soc_in} and all(d["signed"] for d in soc_in)
    soc_out = {d["type"] for _t, d in messages["/mavlink/nv1/soc/from_companion"]}
    assert {"HEARTBEAT", "MISSION_REQUEST_INT", "COMMAND_LONG"} <= soc_out
    assert {d["type"] for _t, d in messages["/mavlink/nv1/fc/from_companion"]} >= {"HEARTBEAT", "ODOMETRY"}
    # every PPM packet the companion wrote: one per 0.1 s control step at least
    assert len(messages["/ppm/nv1/packets"]) >= 40
    # Foxglove-native: every channel with a JSON Schema every message validates against, one time
    # base (Unix ns), read alike by two readers; the 3D scene has everything it should
    by_topic = check_mcap(out)
    kinds = {(e["id"].split("/")[0], dict((kv["key"], kv["value"]) for kv in e["metadata"]).get("kind"))
             for topic in by_topic if topic.endswith("/scene") for u in by_topic[topic] for e in u["entities"]}
    assert {("map", "taxiway"), ("route", "route"), ("zone", "conflict_zone"), ("aircraft", "aircraft"),
            ("horizon", "mpc_horizon"), ("obstacle", "obstacle")} <= kinds, kinds
    assert len({topic for topic in by_topic if topic.endswith("/scene")}) == 1 + len(ids)  # /scene, /<id>/scene
    first_events = [t for t, d in messages["/nv1/events"] if "started" in d["message"]]
    assert first_events and first_events[0] >= run["t0_us"] * 1000  # the start event on the run's clock


# ---------------------------------------------------------------- lab recording
@pytest.mark.skipif(not LAB.is_file(), reason="lab recording not available")
def test_replay_lab_subcommand(capsys):
    from hil.replay_lab import hil_replay_lab

    assert hil_replay_lab(str(LAB), as_json=True) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["frames_received"] == s["frames_published"] > 2000 and s["nonfinite_outputs"] == 0
