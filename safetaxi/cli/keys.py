"""``safetaxi key``: signing key files for both ends of every link.

The key file formats (``safetaxi.wire.mavlink.signing.load_key``) and who else takes them:

* a passphrase (one line, 8+ characters): the key is SHA-256 of it, MAVProxy's own
  derivation. MAVProxy takes it as ``signing key PASSPHRASE`` or as a line
  ``DEVICE PASSPHRASE`` of ``~/.mavproxy/signing.keys``, and puts it on an
  ArduPilot board with ``signing setup PASSPHRASE``. MAVProxy splits its
  command line and that file on white space and encodes ASCII: such a
  passphrase must be ASCII without spaces (``safetaxi key new`` writes one);
* 32 raw bytes or 64 hex characters: the key itself, as ArduPilot stores it and
  SETUP_SIGNING carries it. MAVProxy has no way to enter one; the autopilot gets
  it with ``safetaxi key setup-fc``.

:func:`new_passphrase_file` writes a fresh random passphrase (mode 600);
:func:`describe` says what a file is and how MAVProxy and ArduPilot take it;
:func:`setup_fc` sends SETUP_SIGNING to the autopilot over the companion's FC
link (what MAVProxy's ``signing setup`` does) and checks the autopilot's
heartbeat is then signed with the key.
"""
from __future__ import annotations

import hashlib
import os
import secrets
import time
from pathlib import Path

from safetaxi.wire.mavlink.signing import (KEY_LEN, SigningPolicy, key_from_passphrase, load_key,
                                           unix_to_signing_timestamp)

#: URL-safe base64 of 24 random bytes: 32 ASCII characters, never 64 hex digits
PASSPHRASE_BYTES = 24


def new_passphrase_file(path: Path) -> str:
    """Write a random MAVProxy-compatible passphrase to ``path`` (mode 600; refuses to overwrite)."""
    passphrase = secrets.token_urlsafe(PASSPHRASE_BYTES)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(passphrase + "\n")
    return passphrase


def passphrase_of(path: Path) -> str | None:
    """The passphrase a key file holds, or None for a raw or hex key."""
    data = Path(path).read_bytes()
    if len(data) == KEY_LEN:
        return None
    line = data.decode("utf-8").strip()
    if len(line) == 2 * KEY_LEN and all(c in "0123456789abcdefABCDEF" for c in line):
        return None
    return line


def describe(path: Path, device: str = "udpin:0.0.0.0:14550") -> str:
    """What the key file is, its key in hex, and how MAVProxy and ArduPilot take it."""
    key = load_key(path)
    passphrase = passphrase_of(path)
    lines = [f"{path}: key {key.hex()}"]
    if passphrase is None:
        lines += ["format: the key itself (raw or hex), as ArduPilot stores it",
                  "ArduPilot: safetaxi key setup-fc --config <companion config>",
                  "MAVProxy: cannot enter a raw key; use a passphrase file (safetaxi key new) on every end"]
    elif not passphrase.isascii() or any(c.isspace() for c in passphrase):
        lines += ["format: passphrase (key = SHA-256 of it)",
                  "MAVProxy: cannot take it (it splits on spaces and encodes ASCII): use safetaxi key new"]
    else:
        lines += ["format: passphrase (key = SHA-256 of it, MAVProxy's derivation)",
                  f"MAVProxy: signing key {passphrase}",
                  f"MAVProxy ~/.mavproxy/signing.keys: {device} {passphrase}",
                  f"ArduPilot via MAVProxy: signing setup {passphrase}   (or safetaxi key setup-fc)"]
    assert passphrase is None or key == key_from_passphrase(passphrase)
    return "\n".join(lines)


def setup_fc(url: str, system_id: int, key: bytes, *, current_key: bytes | None = None,
             timeout_s: float = 10.0, source_component: int = 191) -> str:
    """SETUP_SIGNING(key, now) to the autopilot (``system_id``, component 1) on link ``url``,
    signed with ``current_key`` when the autopilot signs already (it accepts no unsigned one then);
    then wait for a HEARTBEAT of it signed with ``key``. Returns what happened; ``RuntimeError``
    when no such heartbeat came within ``timeout_s``."""
    from safetaxi.wire.mavlink.dialect import COMP_AUTOPILOT, mavlink
    from safetaxi.wire.mavlink.url import parse_link_url

    conn = parse_link_url(url).open(source_system=system_id, source_component=source_component)
    try:
        if current_key is not None:
            SigningPolicy(current_key, link_name="setup-fc").attach(conn)
        conn.mav.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                        mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        conn.mav.setup_signing_send(system_id, COMP_AUTOPILOT, list(key), unix_to_signing_timestamp(time.time()))
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() != system_id or m.get_srcComponent() != COMP_AUTOPILOT:
                continue
            raw = bytes(m.get_msgbuf())
            if raw[2] & mavlink.MAVLINK_IFLAG_SIGNED and hashlib.sha256(key + raw[:-6]).digest()[:6] == raw[-6:]:
                return f"autopilot {system_id} signs with the new key"
        raise RuntimeError(f"no HEARTBEAT of autopilot {system_id} signed with the new key within {timeout_s:g} s "
                           "(is its signing already on with another key? give --current-key)")
    finally:
        conn.close()


__all__ = ["new_passphrase_file", "passphrase_of", "describe", "setup_fc"]
