"""Config parsing and validation: one FormatError naming file, key and problem."""
from __future__ import annotations

import hashlib
import math
from pathlib import Path

import pytest

from companion.config import FormatError, load_config

KEY = hashlib.sha256(b"config test").digest()

BASE = """
[aircraft]
id = "nv1"
system_id = 1
length = 0.5
radius = 0.25

[links]
fc = "udpout:127.0.0.1:14551"
soc = "udpout:127.0.0.1:14560"
mocap = "qtm://127.0.0.1:22223?body=nv1"
actuators = "ppm:/dev/ttyACM0?baud=57600"

[signing]
key_file = "nv1.key"
state_file = "state/nv1-signing.json"

[geo]
lat = 40.4237
lon = -86.9212
alt = 180.0

[log]
dir = "log"
"""


def write(tmp: Path, text: str, key: bool = True) -> Path:
    if key:
        (tmp / "nv1.key").write_text(KEY.hex())
        (tmp / "nv1.key").chmod(0o600)
    p = tmp / "nv1.toml"
    p.write_text(text)
    return p


def test_minimal_config_defaults(tmp_path):
    cfg = load_config(write(tmp_path, BASE))
    assert cfg.aircraft.system_id == 1 and cfg.aircraft.length == 0.5
    assert cfg.links.fc.scheme == "udpout" and cfg.links.soc.port == 14560
    assert cfg.links.mocap.body == "nv1" and cfg.links.mocap.port == 22223
    assert cfg.signing.key == KEY
    assert cfg.signing.state_file == tmp_path / "state/nv1-signing.json"  # relative to the file
    assert cfg.log.dir == tmp_path / "log"
    assert cfg.clock.source == "monotonic" and not cfg.clock.lockstep
    assert cfg.failsafe.mocap_timeout_s == 0.3 and cfg.failsafe.fc_timeout_s == 1.5
    assert cfg.failsafe.soc_timeout_s == 3.0
    assert cfg.controller.params.dt == 0.1 and cfg.controller.params.horizon == 15
    assert cfg.telemetry.rate_hz >= 5
    assert math.isclose(cfg.calibration.rudder_travel_rad, math.pi / 6)
    assert cfg.map is None and cfg.obstacles == {}


def test_full_config(tmp_path):
    text = BASE + """
[map]
east_min = -5.0
east_max = 5.0
north_min = -6.0
north_max = 6.0

[clock]
source = "lockstep://127.0.0.1:17000"

[controller]
horizon = 12
d_safe = 0.4
q = [10, 10, 5, 5]
capacity = 4

[failsafe]
fc_timeout_s = 2.5

[obstacles]
nv2 = 0.25
box = 0.3

[calibration]
rudder_sign = -1
"""
    cfg = load_config(write(tmp_path, text))
    assert cfg.clock.lockstep and cfg.clock.lockstep_port == 17000
    assert cfg.controller.params.horizon == 12 and cfg.controller.params.d_safe == 0.4
    assert cfg.controller.params.q == (10.0, 10.0, 5.0, 5.0) and cfg.controller.capacity == 4
    assert cfg.failsafe.fc_timeout_s == 2.5
    assert cfg.obstacles == {"nv2": 0.25, "box": 0.3}
    assert cfg.calibration.rudder_sign == -1
    assert cfg.map.contains(4.9, -5.9) and not cfg.map.contains(5.1, 0)


@pytest.mark.parametrize("old, new, key, problem", [
    ('system_id = 1', 'system_id = 0', "aircraft.system_id", "out of range"),
    ('system_id = 1', 'system_id = "one"', "aircraft.system_id", "must be a number"),
    ('system_id = 1', 'system_id = 1.5', "aircraft.system_id", "integer"),
    ('length = 0.5', 'length = -1', "aircraft.length", "out of range"),
    ('length = 0.5\n', '', "aircraft.length", "missing"),
    ('soc = "udpout:127.0.0.1:14560"', 'soc = "udpout:0.0.0.0:14560"', "links.soc", "wildcard"),
    ('soc = "udpout:127.0.0.1:14560"', 'soc = "pigeon:1"', "links.soc", "unsupported scheme"),
    ('fc = "udpout:127.0.0.1:14551"', 'fc = "serial:/dev/ttyACM1"', "links.fc", "baud"),
    ('mocap = "qtm://127.0.0.1:22223?body=nv1"', 'mocap = "qtm://127.0.0.1:22223"', "links.mocap", "body"),
    ('actuators = "ppm:/dev/ttyACM0?baud=57600"', 'actuators = "pwm:/dev/x"', "links.actuators", "unsupported"),
    ('actuators = "ppm:/dev/ttyACM0?baud=57600"', 'actuators = "ppm:/dev/ttyACM0?baud=fast"', "links.actuators",
     "baud"),
    ('lat = 40.4237', 'lat = 91.0', "geo.lat", "out of range"),
    ('[log]', '[logs]', "logs", "unknown section"),
    ('radius = 0.25', 'radius = 0.25\nradus = 1', "aircraft.radus", "unknown key"),
    ('dir = "log"', 'dir = ""', "log.dir", "empty path"),
])
def test_errors_name_file_key_problem(tmp_path, old, new, key, problem):
    assert old in BASE
    p = write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(FormatError) as err:
        load_config(p)
    msg = str(err.value)
    assert str(p) in msg and key in msg and problem in msg, msg
    assert "\n" not in msg


def test_bad_clock_and_controller(tmp_path):
    for extra, key in [('[clock]\nsource = "sim"\n', "clock.source"),
                       ('[clock]\nsource = "lockstep://127.0.0.1"\n', "clock.source"),
                       ('[controller]\nq = [1, 2]\n', "controller.q"),
                       ('[controller]\nv_max = -1\n', "controller.v_max"),
                       ('[controller]\nhorizn = 3\n', "controller.horizn"),
                       ('[telemetry]\nrate_hz = 2\n', "telemetry.rate_hz"),
                       ('[obstacles]\nnv1 = 0.3\n', "obstacles.nv1"),
                       ('[calibration]\nrudder_sign = 2\n', "calibration.rudder_sign")]:
        with pytest.raises(FormatError, match=key.replace(".", r"\.")):
            load_config(write(tmp_path, BASE + extra))


def test_missing_file_syntax_error_and_key_problems(tmp_path):
    with pytest.raises(FormatError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    with pytest.raises(FormatError, match="TOML syntax error"):
        load_config(write(tmp_path, BASE + "\n[oops\n"))
    with pytest.raises(FormatError, match=r"signing\.key_file.*does not exist"):
        load_config(write(tmp_path, BASE.replace("nv1.key", "missing.key")))
    (tmp_path / "nv1.key").write_text("short")
    with pytest.raises(FormatError, match=r"signing\.key_file.*too short"):
        load_config(write(tmp_path, BASE, key=False))
    with pytest.raises(FormatError, match=r"links: missing section"):
        load_config(write(tmp_path, BASE.split("[links]")[0]))


def test_deploy_examples_are_valid():
    deploy = Path(__file__).resolve().parents[2] / "deploy"
    files = sorted(deploy.glob("nv*.toml"))
    assert files
    for f in files:
        cfg = load_config(f, load_keys=False)
        assert cfg.aircraft.id == f.stem
        # each example reports the boxes, not the other aircraft (they report themselves)
        assert set(cfg.aircraft.peers) == {n for n in cfg.obstacles if n.startswith("nv")}


def test_peers_and_obstacle_rate(tmp_path):
    peers = BASE.replace("radius = 0.25", 'radius = 0.25\npeers = ["nv2"]', 1)
    cfg = load_config(write(tmp_path, peers + "[obstacles]\nnv2 = 0.25\nbox = 0.3\n"
                                              "[telemetry]\nobstacle_hz = 4.0\n"))
    assert cfg.aircraft.peers == ("nv2",) and cfg.telemetry.obstacle_hz == 4.0
    assert load_config(write(tmp_path, BASE)).telemetry.obstacle_hz == 2.0  # the default
    for text, key, problem in [
            (peers, "aircraft.peers", "not a tracked body"),  # a typo must not hide an aircraft
            (BASE.replace("radius = 0.25", 'radius = 0.25\npeers = "nv2"', 1), "aircraft.peers", "list"),
            (BASE.replace("radius = 0.25", 'radius = 0.25\npeers = ["nv2", "nv2"]', 1) + "[obstacles]\nnv2 = 0.2\n",
             "aircraft.peers", "twice"),
            (BASE + "[telemetry]\nobstacle_hz = 0\n", "telemetry.obstacle_hz", "out of range")]:
        with pytest.raises(FormatError) as err:
            load_config(write(tmp_path, text))
        assert key in str(err.value) and problem in str(err.value), str(err.value)


def test_obstacles_with_one_adsb_address_are_refused(tmp_path):
    from safetaxi.wire.mavlink.telemetry import adsb_icao

    seen: dict[int, str] = {}
    for i in range(100000):  # a 24-bit hash collides within a few thousand names
        name = f"b{i}"
        other = seen.setdefault(adsb_icao(name), name)
        if other != name:
            break
    else:
        raise AssertionError("no collision found")
    text = BASE + f"[obstacles]\n{other} = 0.2\n{name} = 0.2\n"
    with pytest.raises(FormatError, match=rf"obstacles\.{name}.*same ADS-B address as '{other}'"):
        load_config(write(tmp_path, text))
    # as a peer it is not reported, so it needs no address of its own
    ok = text.replace("radius = 0.25", f'radius = 0.25\npeers = ["{name}"]', 1)
    assert load_config(write(tmp_path, ok)).aircraft.peers == (name,)
