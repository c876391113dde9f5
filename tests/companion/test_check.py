"""``companion --check`` runs exactly what start-up validates: a config the program would refuse
exits 2 at --check with the reason, and the program itself refuses it with the same line."""
from __future__ import annotations

import hashlib
import subprocess
import sys

import pytest

from companion.__main__ import main
from safetaxi.paths import program_env

from .test_config import BASE, write

KEY = hashlib.sha256(b"config test").digest()
PPM = 'actuators = "ppm:/dev/ttyACM0?baud=57600"'
FC = 'fc = "udpout:127.0.0.1:14551"\n'


@pytest.mark.parametrize("old, new, key, reason", [
    # the actuator URL: what the backends refused only when opening it
    (PPM, 'actuators = "mavlink-rc:?rudder=3"', "links.actuators", "both RC channel 3"),
    (PPM, 'actuators = "mavlink-rc:?rudder_sign=2"', "links.actuators", "rudder_sign"),
    (PPM, 'actuators = "mavlink-rc:?throttle=0"', "links.actuators", "outside 1..18"),
    (PPM, 'actuators = "mavlink-rc:?throttle=19"', "links.actuators", "outside 1..18"),
    (PPM, 'actuators = "mavlink-rc:?servo_rudder=17"', "links.actuators", "outside 1..16"),
    (PPM, 'actuators = "mavlink-rc:?sysid=1"', "links.actuators", "unknown option 'sysid'"),
    (PPM, 'actuators = "mavlink-rc:"', "links.actuators", "needs a flight controller link"),
    # two links on one endpoint: start-up could not open them both
    (FC, FC + 'gcs = ["udpout:127.0.0.1:14551"]\n', "links.gcs[0]", "same endpoint as links.fc"),
    # directories start-up must create
    ('dir = "log"', 'dir = "nv1.key/log"', "log.dir", "is not a directory"),
    (PPM, 'actuators = "dronecan:virtual:x?node=200"', "links.actuators", "node id 200"),
    (PPM, 'actuators = "dronecan:virtual:x?node=1&esc=25"', "links.actuators", "ESC index"),
    (PPM, 'actuators = "dronecan:nosuchiface:x?node=1"', "links.actuators", "python-can interface"),
    (PPM, 'actuators = "ppm:ttyACM0?baud=57600"', "links.actuators", "absolute device path"),
    (PPM, 'actuators = "ppm:/dev/ttyACM0?mode=2500"', "links.actuators", "mode 2500"),
    (PPM, 'actuators = "null:x"', "links.actuators", "no arguments"),
    # what the runtime's parts refused when built
    ("radius = 0.25", "radius = 0.25\naccel = 0", "aircraft.accel", "out of range"),
    ('dir = "log"', 'dir = "log"\nlevel = "verbose"', "log.level", "'verbose' is not one of"),
    ("lat = 40.4237", "lat = 90.0", "geo.lat", "out of range"),
])
def test_check_refuses_what_start_up_refuses(tmp_path, capsys, old, new, key, reason):
    assert old in BASE
    text = BASE.replace(old, new, 1)
    if "flight controller" in reason:
        text = text.replace(FC, "", 1)
    cfg = write(tmp_path, text)
    assert main(["--config", str(cfg), "--check"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(cfg) in err[0] and key in err[0] and reason in err[0], err
    assert main(["--config", str(cfg)]) == 2  # the program refuses it the same way, before opening anything
    assert capsys.readouterr().err.strip().splitlines() == err


def test_check_refuses_a_corrupt_signing_state_file(tmp_path, capsys):
    cfg = write(tmp_path, BASE)
    (tmp_path / "state").mkdir()
    (tmp_path / "state" / "nv1-signing.json").write_text('{"version": 1, "links": {"soc": {"streams": 3}}}')
    assert main(["--config", str(cfg), "--check"]) == 2
    err = capsys.readouterr().err
    assert "signing.state_file" in err and "bad entry for link 'soc'" in err, err


def test_check_accepts_what_start_up_accepts(tmp_path, capsys):
    for actuators in ("ppm:/dev/ttyACM0?baud=57600&mode=1000", "mavlink-rc:?rudder=4&rudder_sign=1",
                      "dronecan:virtual:taxi?node=42&esc=3", "null:"):
        cfg = write(tmp_path, BASE.replace(PPM, f'actuators = "{actuators}"', 1))
        assert main(["--config", str(cfg), "--check"]) == 0, capsys.readouterr().err
        assert "OK" in capsys.readouterr().out


def test_check_as_a_process_exits_2_with_one_line(tmp_path):
    cfg = write(tmp_path, BASE.replace(PPM, 'actuators = "mavlink-rc:?rudder=3"', 1))
    p = subprocess.run([sys.executable, "-m", "companion", "--config", str(cfg), "--check"], env=program_env(),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "links.actuators" in lines[0] and "both RC channel 3" in lines[0], p.stderr
