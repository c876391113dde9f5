"""Key files in the formats MAVProxy and ArduPilot use, on both ends of a link.

* a passphrase file: our key is MAVProxy's own derivation of it (its signing module's code),
  and ``safetaxi key show`` prints the lines MAVProxy takes (the MAVProxy-through-the-companion
  test of ``test_stock_tools`` signs with exactly such a ``signing.keys`` line);
* a raw (32 bytes) or hex key file, which MAVProxy cannot enter: ``safetaxi key setup-fc`` puts
  it on the autopilot with SETUP_SIGNING, as MAVProxy's ``signing setup`` does; the autopilot
  emulator then signs with it and refuses what is unsigned, and the all-zero key turns it off."""
from __future__ import annotations

import hashlib
import threading
import time

import pytest
from typer.testing import CliRunner

from hil.emulators.flight_controller import FlightControllerEmulator
from safetaxi.cli.keys import describe, new_passphrase_file, passphrase_of, setup_fc
from safetaxi.cli.main import app
from safetaxi.wire.mavlink.dialect import mavlink
from safetaxi.wire.mavlink.signing import load_key
from safetaxi.wire.mavlink.url import parse_link_url


def test_a_passphrase_file_is_mavproxys_key(tmp_path):
    from MAVProxy.modules.mavproxy_signing import SigningModule

    path = tmp_path / "nv1.key"
    passphrase = new_passphrase_file(path)
    assert passphrase_of(path) == passphrase and passphrase.isascii() and " " not in passphrase
    assert load_key(path) == SigningModule.passphrase_to_key(None, passphrase)  # MAVProxy's own code
    text = describe(path, "udpin:0.0.0.0:14550")
    assert f"signing key {passphrase}" in text and f"udpin:0.0.0.0:14550 {passphrase}" in text
    with pytest.raises(FileExistsError):
        new_passphrase_file(path)
    spaced = tmp_path / "spaced.key"
    spaced.write_text("two words here\n")
    assert "cannot take it" in describe(spaced)
    r = CliRunner().invoke(app, ["key", "show", str(tmp_path / "missing.key")])
    assert r.exit_code == 2 and "does not exist" in r.output


@pytest.mark.parametrize("form", ["raw", "hex"])
def test_setup_fc_puts_a_raw_or_hex_key_on_the_autopilot(tmp_path, form):
    key = hashlib.sha256(f"setup-fc {form}".encode()).digest()
    path = tmp_path / "nv1.key"
    path.write_bytes(key) if form == "raw" else path.write_text(key.hex() + "\n")
    assert load_key(path) == key and "ArduPilot: safetaxi key setup-fc" in describe(path)
    fc = FlightControllerEmulator("udpin://127.0.0.1:0", system_id=5, key=None)  # signing not set up
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            fc.step(time.monotonic())
            time.sleep(0.005)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        url = f"udpout:127.0.0.1:{fc.port}"
        assert "signs with the new key" in setup_fc(url, 5, load_key(path), timeout_s=10)
        assert fc.signing and fc.policy.key == key
        # now an unsigned command is refused, a signed one answered
        plain = parse_link_url(url).open(source_system=5, source_component=191)
        plain.mav.command_long_send(5, 1, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 0, 0, 0, 0, 0, 0, 0)
        plain.close()
        assert _wait(lambda: fc.policy.stats.total_rejected >= 1)
        assert fc.stats.commands[mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES] == 0
        # the all-zero key (sent signed with the current one) turns signing off
        with pytest.raises(RuntimeError, match="no HEARTBEAT"):
            setup_fc(url, 5, bytes(32), current_key=key, timeout_s=1.5)
        assert not fc.signing
    finally:
        stop.set()
        th.join(5)
        fc.close()


def _wait(cond, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < end:
        time.sleep(0.01)
    return bool(cond())
