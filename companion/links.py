"""The companion's MAVLink links (pymavlink).

* :class:`MavLink` -- one pymavlink connection (``fc``, ``soc`` or ``gcsN``) opened from a config URL
  (``safetaxi.wire.mavlink.url``) as system ``system_id``, component
  ``MAV_COMP_ID_ONBOARD_COMPUTER`` (191), with MAVLink 2 signing attached
  through :class:`safetaxi.wire.mavlink.signing.SigningPolicy` before the first
  packet is read: every outgoing packet is signed; unsigned, wrongly signed,
  replayed and MAVLink 1 packets are rejected by the policy, counted in
  ``policy.stats`` and logged (logger ``safetaxi.wire.mavlink.signing``); on the
  FC link the FC's unsigned HEARTBEAT (and a SiK radio's RADIO_STATUS) are the
  only exceptions (``fc_link_whitelist``), on the SOC link there are none.
  :meth:`MavLink.receive` drains the socket without blocking and never raises:
  garbage becomes BAD_DATA (counted in ``bad_data``) and any error of the
  parser or the socket is caught, counted and logged.
* :class:`FcStatus` -- what the FC's heartbeat says (armed, mode, signed?).

What goes out on them is built by :mod:`safetaxi.wire.mavlink.telemetry`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Iterable


from safetaxi.wire.mavlink.dialect import COMP_AUTOPILOT, COMP_ONBOARD_COMPUTER, mavlink
from safetaxi.wire.mavlink.signing import SigningPolicy, SigningStateStore, UnsignedAllow
from safetaxi.wire.mavlink.url import LinkUrl

log = logging.getLogger("companion.links")

MAX_MESSAGES_PER_DRAIN = 2000


class MavLink:
    """One MAVLink link of the companion (``name`` = ``"fc"`` or ``"soc"``)."""

    def __init__(self, name: str, url: LinkUrl, *, system_id: int, key: bytes,
                 state_store: SigningStateStore | None, whitelist: Iterable[UnsignedAllow] = (),
                 link_id: int = 1) -> None:
        self.name = name
        self.url = url
        self.system_id = int(system_id)
        self.policy = SigningPolicy(key, link_name=name, state_store=state_store,
                                    unsigned_whitelist=whitelist, link_id=link_id)
        self.conn: Any = None
        self.bad_data = 0
        self.errors = 0
        self.received = 0
        self.sent = 0
        self.send_errors = 0
        self.truncated = 0  # datagrams that ended inside a packet (UDP)

    def open(self) -> None:
        self.conn = self.url.open(source_system=self.system_id, source_component=COMP_ONBOARD_COMPUTER)
        self.conn.first_byte = False  # never let the first packet re-select the wire version
        self.conn.mav.robust_parsing = True
        self.policy.attach(self.conn)

    def fileno(self) -> int | None:
        port = getattr(self.conn, "port", None)
        try:
            return port.fileno() if port is not None else None
        except (OSError, ValueError, AttributeError):
            return None

    @property
    def datagrams(self) -> bool:
        return self.url.scheme in ("udpin", "udpout")

    def _reset_parser(self) -> None:
        mav = self.conn.mav
        if mav.buf_len() > 0:
            self.truncated += 1
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def _receive_datagrams(self) -> list[Any]:
        """UDP: every datagram is parsed on its own. A MAVLink packet never spans
        datagrams, so a truncated packet at the end of one (garbage) must not
        swallow the start of the next (a real command)."""
        out: list[Any] = []
        for _ in range(MAX_MESSAGES_PER_DRAIN):
            try:
                data = self.conn.recv()
            except Exception as exc:
                self.errors += 1
                if self.errors <= 10 or self.errors % 100 == 0:
                    log.warning("link %s: receive error (%d so far): %r", self.name, self.errors, exc)
                break
            if not data:
                break
            self._reset_parser()
            msgs: list[Any] = []
            try:
                m = self.conn.mav.parse_char(data)
                while m is not None:
                    msgs.append(m)
                    m = self.conn.mav.parse_char(b"")
            except Exception as exc:  # a parser error must not stop the program
                self.errors += 1
                if self.errors <= 10 or self.errors % 100 == 0:
                    log.warning("link %s: parse error (%d so far): %r", self.name, self.errors, exc)
            self._reset_parser()
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.bad_data += 1
                    continue
                try:
                    self.conn.post_message(m)
                except Exception:
                    pass
                self.received += 1
                out.append(m)
        return out

    def receive(self) -> list[Any]:
        """Every message waiting (BAD_DATA filtered out and counted); never raises."""
        out: list[Any] = []
        if self.conn is None:
            return out
        if self.datagrams:
            return self._receive_datagrams()
        for _ in range(MAX_MESSAGES_PER_DRAIN):
            try:
                msg = self.conn.recv_msg()
            except Exception as exc:  # a parser or socket error must not stop the program
                self.errors += 1
                if self.errors <= 10 or self.errors % 100 == 0:
                    log.warning("link %s: receive error (%d so far): %r", self.name, self.errors, exc)
                try:  # drop whatever the parser held
                    self.conn.mav.buf = bytearray()
                    self.conn.mav.buf_index = 0
                except Exception:
                    pass
                continue
            if msg is None:
                break
            if msg.get_type() == "BAD_DATA":
                self.bad_data += 1
                continue
            self.received += 1
            out.append(msg)
        return out

    def send(self, msg: Any) -> bool:
        if self.conn is None:
            return False
        try:
            self.conn.mav.send(msg)
            self.sent += 1
            return True
        except Exception as exc:  # e.g. ECONNREFUSED on a udpout whose peer is down
            self.send_errors += 1
            if self.send_errors <= 10 or self.send_errors % 100 == 0:
                log.warning("link %s: send %s failed (%d so far): %r", self.name,
                            msg.get_type(), self.send_errors, exc)
            return False

    def write(self, data: bytes) -> bool:
        """Raw bytes (a routed packet, already signed for this link); never raises."""
        if self.conn is None:
            return False
        try:
            self.conn.write(data)
            self.sent += 1
            return True
        except Exception as exc:
            self.send_errors += 1
            if self.send_errors <= 10 or self.send_errors % 100 == 0:
                log.warning("link %s: forward failed (%d so far): %r", self.name, self.send_errors, exc)
            return False

    def maybe_persist(self, now: float) -> None:
        try:
            self.policy.maybe_persist(now)
        except Exception as exc:
            log.error("link %s: cannot persist signing state: %s", self.name, exc)

    def close(self) -> None:
        try:
            self.policy.close()
        except Exception as exc:
            log.error("link %s: cannot persist signing state: %s", self.name, exc)
        if self.conn is not None:
            try:
                self.conn.close()
            except Exception:
                pass
            self.conn = None


@dataclass
class FcStatus:
    """The flight controller as its HEARTBEAT shows it."""

    system_id: int
    last_heartbeat: float | None = None
    signed: bool | None = None
    armed: bool | None = None
    mode: int | None = None
    autopilot: int | None = None
    heartbeats: int = 0
    changes: list[str] = field(default_factory=list)

    def on_heartbeat(self, msg: Any, now: float) -> bool:
        """Feed a HEARTBEAT; True if it was the FC's (system_id, component 1)."""
        if msg.get_srcSystem() != self.system_id or msg.get_srcComponent() != COMP_AUTOPILOT:
            return False
        if int(msg.type) in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
            return False
        armed = bool(int(msg.base_mode) & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        signed = bool(getattr(msg, "_signed", False))
        if armed != self.armed and self.armed is not None:
            self.changes.append("FC armed" if armed else "FC disarmed")
        if self.mode is not None and int(msg.custom_mode) != self.mode:
            self.changes.append(f"FC mode {int(msg.custom_mode)}")
        if signed != self.signed:
            if not signed:
                self.changes.append("FC heartbeat unsigned")
        self.armed, self.mode, self.signed = armed, int(msg.custom_mode), signed
        self.autopilot = int(msg.autopilot)
        self.last_heartbeat = now
        self.heartbeats += 1
        return True


__all__ = ["MavLink", "FcStatus"]
