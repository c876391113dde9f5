"""Fault files and the injector, without a run: parse errors name the file and
the key in one line; the draws are seeded and have the declared statistics;
the delay line never reorders."""
from __future__ import annotations

import math
import statistics

import pytest

from hil.emulators.delay_line import DelayLine
from hil.faults import FaultInjector, FormatError, check_targets, load_faults, parse_faults

AIRCRAFT = ["nv1", "nv2"]
BODIES = AIRCRAFT + ["cart1"]


def _one(table: str, tmp_path, top: str = "") -> FormatError:
    p = tmp_path / "bad.toml"
    p.write_text(top + "[[fault]]\n" + table)
    with pytest.raises(FormatError) as exc:
        check_targets(load_faults(p), AIRCRAFT, BODIES)
    msg = str(exc.value)
    assert len(msg.splitlines()) == 1 and msg.startswith(str(p)), msg
    return exc.value


@pytest.mark.parametrize("table, key", [
    ('kind = "mocap_noise"\nt0 = 0\nt1 = 1\nsigma_mm = "2"\n', "sigma_mm: must be a finite number"),
    ('kind = "mocap_noise"\nt0 = 0\nt1 = 1\nsigma_mm = -1.0\n', "sigma_mm: -1 must be in [0"),
    ('kind = "mocap_latency"\nt0 = 0\nt1 = 1\n', "latency_s: missing"),
    ('kind = "mocap_latency"\nt0 = 0\nt1 = 1\nlatency_s = 0.0\n', "latency_s: 0 must be in (0"),
    ('kind = "mocap_frame_drop"\nt0 = 0\nt1 = 1\ndrop = 1.5\n', "drop: 1.5 must be in (0, 1]"),
    ('kind = "link_delay"\nt0 = 0\nt1 = 1\nlink = "wifi"\ndelay_s = 0.1\n', "link: 'wifi'"),
    ('kind = "link_delay"\nt0 = 2\nt1 = 1\nlink = "fc"\ndelay_s = 0.1\n', "t1: 1 must be after t0 2"),
    ('kind = "companion_kill"\naircraft = "nv1"\nt = 1.0\n', "restart_after_s: missing"),
    ('kind = "companion_kill"\nt = 1.0\nrestart_after_s = 1.0\n', "aircraft: name the one companion"),
    ('kind = "companion_kill"\naircraft = "nv7"\nt = 1.0\nrestart_after_s = 1.0\n', "aircraft: 'nv7' is not"),
    ('kind = "gust"\nt0 = 0\nt1 = 1\ngust_mps = 1.0\n', "direction_rad: missing"),
    ('kind = "gust"\nt0 = 0\nt1 = 1\ngust_mps = 1.0\ndirection_rad = 0\nspeed = 3\n', "unknown key(s) ['speed']"),
    ('kind = "obstacle"\nid = "x"\nposition = [1.0]\nradius = 0.2\nt0 = 1\n', "position: must be [east, north]"),
    ('kind = "obstacle"\nid = "cart1"\nposition = [1, 2]\nradius = 0.2\nt0 = 1\n', "id: 'cart1' is already"),
    ('kind = "mocap_dropout"\nbody = "ghost"\nt0 = 0\nt1 = 1\n', "body: 'ghost' is not a body"),
    ('kind = "operator"\naction = "hold"\nt = 1\nexpect = ["stops_within:soon"]\n', "expect: 'stops_within:soon'"),
    ('kind = "operator"\naction = "hold"\nt = 1\nexpect = ["tracked"]\n', "'tracked' is for obstacle"),
    ('kind = "operator"\naction = "hold"\nt = 1\nexpect = ["flies"]\n', "expect: 'flies' is not one of"),
])
def test_malformed_fault_names_file_fault_and_key(table, key, tmp_path):
    e = _one(table, tmp_path)
    assert "fault[0]" in str(e) and key in str(e), str(e)


def test_malformed_top_level(tmp_path):
    e = _one('kind = "operator"\naction = "hold"\nt = 1\n', tmp_path, top="max_time = -5\n")
    assert "max_time: -5 must be in (0" in str(e)
    p = tmp_path / "syntax.toml"
    p.write_text("[[fault]\n")
    with pytest.raises(FormatError, match="TOML syntax error"):
        load_faults(p)


def test_noise_is_seeded_and_has_the_declared_sigma():
    ff = parse_faults({"fault": [{"kind": "mocap_noise", "body": "nv1", "t0": 0.0, "t1": 100.0,
                                  "sigma_mm": 2.0, "sigma_rad": 0.01}]})
    ident = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def draws(seed: int):
        inj = FaultInjector(ff.faults, seed=seed)
        return [inj.mocap_noise("nv1", 0.01 * k, (1000.0, -500.0, 0.0), ident) for k in range(4000)]

    a, b, c = draws(1), draws(1), draws(2)
    assert a == b and a != c
    dx = [p[0] - 1000.0 for p, _r in a]
    yaw = [math.atan2(r[1][0], r[0][0]) for _p, r in a]
    assert abs(statistics.mean(dx)) < 0.15 and 1.9 < statistics.stdev(dx) < 2.1
    assert 0.0095 < statistics.stdev(yaw) < 0.0105
    for _p, r in a[:50]:  # still a rotation
        det = (r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
               + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]))
        assert abs(det - 1.0) < 1e-12
    inj = FaultInjector(ff.faults, seed=1)
    assert inj.mocap_noise("nv2", 1.0, (1.0, 2.0, 3.0), ident) == ((1.0, 2.0, 3.0), ident)  # other body
    assert inj.mocap_noise("nv1", 100.0, (1.0, 2.0, 3.0), ident) == ((1.0, 2.0, 3.0), ident)  # after t1


def test_gust_profile():
    ff = parse_faults({"fault": [{"kind": "gust", "steady_mps": 0.5, "gust_mps": 1.5,
                                  "direction_rad": math.pi / 2, "t0": 8.0, "t1": 12.0}]})
    inj = FaultInjector(ff.faults)
    for t, w in ((0.0, 0.5), (8.0, 0.5), (10.0, 2.0), (12.0, 0.5), (30.0, 0.5)):
        wx, wy = inj.wind("nv1", t)
        assert abs(wx) < 1e-12 and wy == pytest.approx(w), (t, wx, wy)
    assert 0.5 < inj.wind("nv1", 9.0)[1] < 2.0


def test_one_random_stream_per_fault():
    loss = {"kind": "link_loss", "aircraft": "nv1", "link": "soc", "loss": 0.5, "t0": 0.0, "t1": 100.0}
    drop = {"kind": "mocap_frame_drop", "drop": 0.5, "t0": 0.0, "t1": 100.0}
    alone = FaultInjector(parse_faults({"fault": [loss]}).faults, seed=3)
    both = FaultInjector(parse_faults({"fault": [loss, drop]}).faults, seed=3)
    seq_alone, seq_both = [], []
    for k in range(200):
        seq_alone.append(alone.link_drop("nv1", "soc", k * 0.01))
        both.frame_dropped(k * 0.01)
        seq_both.append(both.link_drop("nv1", "soc", k * 0.01))
    assert seq_alone == seq_both and 60 < sum(seq_alone) < 140


def test_delay_line_keeps_order_when_the_delay_ends():
    d = DelayLine()
    d.push(0.0, 0.5, "a")
    d.push(0.1, 0.5, "b")
    d.push(0.2, 0.0, "c")  # the delay ended: c may not overtake a and b
    assert d.pop_due(0.2) == []
    assert d.pop_due(0.5) == ["a"]
    assert d.pop_due(0.6) == ["b", "c"]
    d.push(1.0, 0.0, "d")
    assert d.pop_due(1.0) == ["d"] and len(d) == 0 and d.delayed == 3


def test_an_obstacle_fault_body_is_a_body_for_the_other_faults():
    ff = parse_faults({"fault": [
        {"kind": "obstacle", "id": "walker", "position": [1.0, 2.0], "radius": 0.2, "t0": 1.0},
        {"kind": "mocap_dropout", "body": "walker", "t0": 2.0, "t1": 3.0}]})
    check_targets(ff, AIRCRAFT, BODIES)
    assert math.isinf(ff.faults[0].t1) and ff.faults[0].params["velocity"] == (0.0, 0.0)
