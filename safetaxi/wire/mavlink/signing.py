"""MAVLink 2 signing policy on top of pymavlink's ``setup_signing``.

What it adds to pymavlink 2.4.50
--------------------------------
* **Keys** from a key file (:func:`load_key`), with clear errors.
* **Timestamps that never go backwards across restarts.** The last signing
  timestamp of each link is persisted in a small JSON state file
  (:class:`SigningStateStore`, atomic replace + fsync). What is persisted is a
  *reservation*: current timestamp + ``reserve_s`` (default 60 s). On start the
  link's own timestamp is ``max(wall clock, reservation + 1)``, and a new
  reservation is written whenever the live timestamp comes within half of the
  margin of it (checked on every send and receive) -- so a crash at any moment
  cannot make us re-use a timestamp, even with a wrong wall clock.
* **Replay rejection across restarts.** pymavlink rejects a signed packet
  whose timestamp is not newer than the last one of its
  ``(link id, sysid, compid)`` stream, but that table lives in memory: after a
  restart a captured packet less than one minute old would be accepted as a
  "new stream". The per-stream timestamps are persisted too and restored into
  ``mav.signing.stream_timestamps`` before the first packet is parsed, so
  pymavlink's own replay check rejects pre-restart packets. They are saved
  synchronously after every accepted state-changing message
  (:data:`PERSIST_ON_ACCEPT`: commands, mission uploads, mode and parameter
  changes), and otherwise by :meth:`SigningPolicy.maybe_persist` every
  ``persist_interval_s``. Residual hole, stated: telemetry received in the
  last ``persist_interval_s`` before a crash could be replayed once after it;
  no command can.
* **Forged packets cannot poison the replay table.** pymavlink records a
  stream's timestamp *before* checking the signature, so one forged packet
  with a far-future timestamp would make every later genuine packet of that
  stream look like a replay. The policy checks the HMAC first and only then
  hands the packet to pymavlink's check.
* **An unsigned-message whitelist** (:class:`UnsignedAllow`): every unsigned
  packet is rejected except those matching a rule given per link. A rule
  names a telemetry message and optionally its source system / component;
  rules naming a state-changing message (:data:`dialect.COMMAND_MESSAGES`)
  are refused at construction. Suggested whitelists:

  - flight-controller link, :func:`fc_link_whitelist`: only ``RADIO_STATUS``
    from a SiK radio (51/68), which the radio itself generates and cannot
    sign -- what ArduPilot itself accepts unsigned once signing is on. An
    unsigned ``HEARTBEAT`` is refused like any other unsigned packet: if it
    were let through, anyone on the link could make the companion believe the
    FC armed, disarmed or changed mode. An FC whose signing is not set up
    (fresh parameters, swapped board) then shows as rejected unsigned
    heartbeats (counted, reported to the SOC) and as a lost FC link.
  - SOC link: empty -- everything from the SOC must be signed.

* **MAVLink 1** packets carry no signature. They are always rejected (reason
  ``mavlink1``) unless a whitelist rule explicitly allows MAVLink 1 for that
  telemetry message; a state-changing message over MAVLink 1 is rejected
  whatever the rules (a downgrade attack).
* **Counters and log records** per rejection reason (:class:`SigningStats`):
  ``unsigned``, ``bad_signature``, ``replay`` (old timestamp on a known stream
  or a new stream more than a minute behind us), ``mavlink1``,
  ``unknown_message`` (a message id outside our dialect: pymavlink returns those
  before any signature check). Each rejection is logged on logger
  ``safetaxi.wire.mavlink.signing`` (WARNING for the first 10 of each reason, then
  every 100th, DEBUG otherwise, so a flood cannot flood the log).

A rejected packet reaches the caller as pymavlink ``BAD_DATA`` ("Invalid
signature"); ``recv_match(type=...)`` hides it.

Key file formats (:func:`load_key`)
-----------------------------------
1. exactly 32 bytes: the raw key;
2. otherwise UTF-8 text holding one line (surrounding whitespace ignored):
   a. 64 hexadecimal characters: the key in hex;
   b. any other line of at least 8 characters: a passphrase; the key is
      ``SHA-256(passphrase as UTF-8)``, as MAVProxy's ``signing setup
      <passphrase>`` derives it, so the same passphrase works in MAVProxy.
An all-zero key is refused (SETUP_SIGNING uses it to mean "signing off").
"""
from __future__ import annotations

import enum
import hashlib
import hmac
import json
import logging
import os
import stat
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from . import dialect
from .dialect import COMMAND_MESSAGES, mavlink, message_id, message_name

log = logging.getLogger("safetaxi.wire.mavlink.signing")

KEY_LEN = 32
#: MAVLink signing timestamps count 10 us units since 2015-01-01 00:00 UTC.
SIGNING_EPOCH_UNIX = 1420070400
TICKS_PER_SECOND = 100_000
#: pymavlink accepts a new stream at most this far (ticks) behind our own timestamp.
NEW_STREAM_WINDOW_TICKS = 6000 * 1000

#: Accepting one of these makes the policy save the replay state at once.
PERSIST_ON_ACCEPT: frozenset[str] = frozenset(
    {
        "COMMAND_LONG", "COMMAND_INT", "COMMAND_CANCEL", "SET_MODE", "SETUP_SIGNING",
        "PARAM_SET", "PARAM_EXT_SET", "MISSION_COUNT", "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT", "MISSION_WRITE_PARTIAL_LIST", "SET_GPS_GLOBAL_ORIGIN",
        "SET_HOME_POSITION", "LOG_ERASE",
    }
)


def unix_to_signing_timestamp(unix_s: float) -> int:
    """Wall-clock seconds -> MAVLink signing timestamp (10 us since 2015)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX) * TICKS_PER_SECOND))


# --------------------------------------------------------------------- keys
class KeyFileError(ValueError):
    """The signing key file is missing, unreadable or malformed."""


def key_from_passphrase(passphrase: str) -> bytes:
    """MAVProxy's derivation: SHA-256 of the passphrase (UTF-8)."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(data: bytes, source: str = "key") -> bytes:
    """Turn key-file content into the 32-byte key (formats: module text)."""
    if len(data) == KEY_LEN:
        key = bytes(data)
    else:
        if not data:
            raise KeyFileError(f"{source}: empty (need 32 raw bytes, 64 hex chars or a passphrase)")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise KeyFileError(
                f"{source}: {len(data)} bytes of binary data; a raw key must be exactly "
                f"{KEY_LEN} bytes, otherwise the file must be UTF-8 text"
            ) from None
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        if not lines:
            raise KeyFileError(f"{source}: only whitespace (need 64 hex chars or a passphrase)")
        if len(lines) > 1:
            raise KeyFileError(f"{source}: {len(lines)} non-empty lines; the key file must hold one line")
        line = lines[0]
        if len(line) == 2 * KEY_LEN and all(c in "0123456789abcdefABCDEF" for c in line):
            key = bytes.fromhex(line)
        elif len(line) < 8:
            raise KeyFileError(f"{source}: passphrase of {len(line)} characters is too short (minimum 8)")
        else:
            key = key_from_passphrase(line)
    if key == bytes(KEY_LEN):
        raise KeyFileError(f"{source}: the all-zero key means 'signing disabled' and is refused")
    return key


def load_key(path: str | os.PathLike[str]) -> bytes:
    """Read a signing key file; :class:`KeyFileError` on any problem."""
    p = Path(path)
    try:
        data = p.read_bytes()
        mode = p.stat().st_mode
    except FileNotFoundError:
        raise KeyFileError(f"signing key file {str(p)!r} does not exist") from None
    except IsADirectoryError:
        raise KeyFileError(f"signing key file {str(p)!r} is a directory") from None
    except OSError as exc:
        raise KeyFileError(f"signing key file {str(p)!r} cannot be read: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("signing key file %s is readable by group/others (mode %o); chmod 600 it",
                    p, stat.S_IMODE(mode))
    return parse_key(data, f"signing key file {str(p)!r}")


# -------------------------------------------------------------- state file
class SigningStateError(RuntimeError):
    """The signing state file exists but cannot be used (refusing to start
    with no replay protection is safer than silently starting from zero)."""


StreamKey = tuple[int, int, int]  # (link id, sysid, compid) as pymavlink keys them


@dataclass
class LinkState:
    #: our own signing timestamp may not reach this before it is re-reserved
    reserved_timestamp: int = 0
    #: last accepted timestamp per incoming stream
    streams: dict[StreamKey, int] = field(default_factory=dict)


class SigningStateStore:
    """A small JSON file with one :class:`LinkState` per link name.

    Writes go to a temporary file in the same directory, are fsync'd, then
    atomically replace the old file, and the directory is fsync'd.
    """

    VERSION = 1

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()

    def _read_all(self) -> dict[str, Any]:
        try:
            raw = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return {"version": self.VERSION, "links": {}}
        except OSError as exc:
            raise SigningStateError(f"signing state file {str(self.path)!r}: {exc.strerror}") from None
        try:
            doc = json.loads(raw)
            if doc.get("version") != self.VERSION or not isinstance(doc.get("links"), dict):
                raise ValueError("unknown version or layout")
        except (ValueError, AttributeError) as exc:
            raise SigningStateError(f"signing state file {str(self.path)!r} is corrupt: {exc}") from None
        return doc

    def load(self, link: str) -> LinkState:
        with self._lock:
            entry = self._read_all()["links"].get(link)
        return self._state(link, entry)

    def check(self) -> None:
        """:class:`SigningStateError` if the file exists but cannot be used (what start-up would refuse)."""
        with self._lock:
            links = self._read_all()["links"]
        for link, entry in links.items():
            self._state(link, entry)

    def _state(self, link: str, entry: Any) -> LinkState:
        if entry is None:
            return LinkState()
        try:
            streams = {
                (int(s[0]), int(s[1]), int(s[2])): int(s[3]) for s in entry.get("streams", [])
            }
            return LinkState(int(entry["reserved_timestamp"]), streams)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise SigningStateError(
                f"signing state file {str(self.path)!r}: bad entry for link {link!r}: {exc}"
            ) from None

    def save(self, link: str, state: LinkState) -> None:
        with self._lock:
            doc = self._read_all()
            doc["links"][link] = {
                "reserved_timestamp": int(state.reserved_timestamp),
                "streams": [[k[0], k[1], k[2], int(v)] for k, v in sorted(state.streams.items())],
            }
            self._atomic_write(json.dumps(doc, indent=1, sort_keys=True).encode("utf-8"))

    def _atomic_write(self, data: bytes) -> None:
        directory = self.path.parent
        directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix="." + self.path.name + ".", dir=directory)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        try:
            dfd = os.open(directory, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(dfd)
        except OSError:
            pass
        finally:
            os.close(dfd)


# ---------------------------------------------------------------- policy
class RejectReason(str, enum.Enum):
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    REPLAY = "replay"
    MAVLINK1 = "mavlink1"
    UNKNOWN_MESSAGE = "unknown_message"


@dataclass
class Rejection:
    reason: RejectReason
    message: str
    msg_id: int
    src_system: int
    src_component: int
    mavlink_version: int
    detail: str = ""


@dataclass
class SigningStats:
    rejected: dict[RejectReason, int] = field(default_factory=lambda: {r: 0 for r in RejectReason})
    accepted_signed: int = 0
    #: unsigned packets let through by the whitelist, per message name
    accepted_unsigned: dict[str, int] = field(default_factory=dict)
    last_rejection: Rejection | None = None

    def count(self, reason: RejectReason | str) -> int:
        return self.rejected[RejectReason(reason)]

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, Any]:
        return {
            "rejected": {r.value: n for r, n in self.rejected.items()},
            "accepted_signed": self.accepted_signed,
            "accepted_unsigned": dict(self.accepted_unsigned),
        }


@dataclass(frozen=True)
class UnsignedAllow:
    """Let an unsigned message through: ``message`` from ``src_system`` /
    ``src_component`` (``None`` = any). ``allow_mavlink1`` also admits it as
    a MAVLink 1 packet. State-changing messages cannot be whitelisted."""

    message: str
    src_system: int | None = None
    src_component: int | None = None
    allow_mavlink1: bool = False

    def __post_init__(self) -> None:
        name = self.message.upper()
        message_id(name)  # ValueError if not in the dialect
        if name in COMMAND_MESSAGES:
            raise ValueError(f"{name} changes the receiver's state and may never be accepted unsigned")
        object.__setattr__(self, "message", name)

    def matches(self, name: str, src_system: int, src_component: int) -> bool:
        return (
            name == self.message
            and (self.src_system is None or self.src_system == src_system)
            and (self.src_component is None or self.src_component == src_component)
        )


def fc_link_whitelist(fc_system_id: int) -> tuple[UnsignedAllow, ...]:
    """Suggested whitelist for the flight-controller link (see module text)."""
    return (
        UnsignedAllow("RADIO_STATUS", dialect.SIK_RADIO_SYSTEM_ID, dialect.COMP_TELEMETRY_RADIO,
                      allow_mavlink1=True),
    )


#: Suggested whitelist for the SOC link: nothing unsigned.
SOC_LINK_WHITELIST: tuple[UnsignedAllow, ...] = ()


@dataclass(frozen=True)
class _PacketInfo:
    version: int
    signed: bool
    msg_id: int
    src_system: int
    src_component: int
    link_id: int = 0
    timestamp: int = 0

    @classmethod
    def parse(cls, buf: bytes | bytearray) -> "_PacketInfo":
        if buf[0] == mavlink.PROTOCOL_MARKER_V1:
            return cls(1, False, buf[5], buf[3], buf[4])
        signed = bool(buf[2] & mavlink.MAVLINK_IFLAG_SIGNED)
        msg_id = buf[7] | (buf[8] << 8) | (buf[9] << 16)
        link_id = ts = 0
        if signed and len(buf) >= 13:
            link_id = buf[-13]
            ts = int.from_bytes(bytes(buf[-12:-6]), "little")
        return cls(2, signed, msg_id, buf[5], buf[6], link_id, ts)


class SigningPolicy:
    """Signing for one link (e.g. ``"fc"`` or ``"soc"``) of one program.

    ``policy.attach(conn)`` once, right after opening the pymavlink
    connection and before receiving; then call :meth:`maybe_persist` from the
    main loop with the program's clock (seconds) and :meth:`close` (or
    :meth:`persist`) on shutdown.
    """

    def __init__(
        self,
        key: bytes,
        *,
        link_name: str,
        state_store: SigningStateStore | None = None,
        unsigned_whitelist: Iterable[UnsignedAllow] = (),
        link_id: int = 1,
        reserve_s: float = 60.0,
        persist_interval_s: float = 5.0,
        persist_phase_s: float = 0.0,
        persist_on_accept: Iterable[str] = PERSIST_ON_ACCEPT,
        warn_first: int = 10,
        warn_every: int = 100,
    ) -> None:
        if len(key) != KEY_LEN:
            raise ValueError(f"signing key must be {KEY_LEN} bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link id {link_id} out of range 0..255")
        if reserve_s <= 0:
            raise ValueError("reserve_s must be > 0")
        self.key = bytes(key)
        self.link_name = link_name
        self.store = state_store
        self.whitelist = tuple(unsigned_whitelist)
        for rule in self.whitelist:
            if not isinstance(rule, UnsignedAllow):
                raise TypeError(f"whitelist entries must be UnsignedAllow, got {rule!r}")
        self.link_id = link_id
        self.reserve_ticks = int(reserve_s * TICKS_PER_SECOND)
        self.persist_interval_s = persist_interval_s
        # A program with many links (the SOC) gives each its own phase so their periodic,
        # fsynced saves do not all fall into the same tick.
        self.persist_phase_s = persist_phase_s % persist_interval_s if persist_interval_s > 0 else 0.0
        self.persist_on_accept = frozenset(n.upper() for n in persist_on_accept)
        self.stats = SigningStats()
        self._warn_first, self._warn_every = warn_first, warn_every
        self._mav: Any = None
        self._reserved = 0
        self._current: _PacketInfo | None = None
        self._reason: tuple[RejectReason, str] | None = None
        self._dirty = False
        self._last_persist: float | None = None

    # ----------------------------------------------------------- set-up
    def attach(self, conn: Any, *, now_unix: float | None = None) -> None:
        """Enable signing on a pymavlink connection (``mavutil.mavfile``)
        through ``conn.setup_signing`` and restore the persisted state."""
        state = self.store.load(self.link_name) if self.store else LinkState()
        wall = unix_to_signing_timestamp(time.time() if now_unix is None else now_unix)
        initial = max(wall, state.reserved_timestamp + 1 if state.reserved_timestamp else 0)
        conn.setup_signing(
            self.key,
            sign_outgoing=True,
            allow_unsigned_callback=self._allow_unsigned,
            initial_timestamp=initial,
            link_id=self.link_id,
        )
        self._install(conn.mav, state)

    def attach_mav(self, mav: Any, *, now_unix: float | None = None) -> None:
        """Same as :meth:`attach` for a bare ``MAVLink`` object (no mavfile)."""
        state = self.store.load(self.link_name) if self.store else LinkState()
        wall = unix_to_signing_timestamp(time.time() if now_unix is None else now_unix)
        mav.signing.secret_key = self.key
        mav.signing.sign_outgoing = True
        mav.signing.allow_unsigned_callback = self._allow_unsigned
        mav.signing.link_id = self.link_id
        mav.signing.timestamp = max(wall, state.reserved_timestamp + 1 if state.reserved_timestamp else 0)
        self._install(mav, state)

    def _install(self, mav: Any, state: LinkState) -> None:
        if self._mav is not None:
            raise RuntimeError("this SigningPolicy is already attached to a connection")
        self._mav = mav
        streams = mav.signing.stream_timestamps
        for k, ts in state.streams.items():
            streams[k] = max(ts, streams.get(k, 0))
        orig_check = mav.check_signature
        orig_decode = mav.decode
        orig_send = mav.send

        def check_signature(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
            # verify first: pymavlink would store a forged packet's timestamp
            digest = hashlib.sha256(self.key + bytes(msgbuf[:-6])).digest()[:6]
            if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
                self._reason = (RejectReason.BAD_SIGNATURE, "signature does not match our key")
                return False
            if orig_check(msgbuf, src_system, src_component):
                return True
            info = _PacketInfo.parse(msgbuf)
            last = mav.signing.stream_timestamps.get((info.link_id, src_system, src_component))
            if last is not None:
                detail = f"timestamp {info.timestamp} <= last {last} of stream link {info.link_id}"
            else:
                detail = f"new stream timestamp {info.timestamp} is > 60 s behind ours"
            self._reason = (RejectReason.REPLAY, detail)
            return False

        def decode(msgbuf: bytearray) -> Any:
            info = _PacketInfo.parse(msgbuf)
            self._current, self._reason = info, None
            try:
                msg = orig_decode(msgbuf)
            except mavlink.MAVError:
                if self._reason is not None:
                    self._record(self._reason[0], info, self._reason[1])
                raise
            finally:
                self._current = None
            if isinstance(msg, mavlink.MAVLink_unknown):
                self._record(RejectReason.UNKNOWN_MESSAGE, info, "message id not in our dialect")
                mav.signing.reject_count += 1
                raise mavlink.MAVError("Invalid signature")
            if info.signed:
                self.stats.accepted_signed += 1
                self._dirty = True
                if msg.get_type() in self.persist_on_accept:
                    self.persist()
                else:
                    self._check_reservation()
            else:
                name = msg.get_type()
                self.stats.accepted_unsigned[name] = self.stats.accepted_unsigned.get(name, 0) + 1
            return msg

        def send(mavmsg: Any, force_mavlink1: bool = False) -> None:
            self._check_reservation()
            orig_send(mavmsg, force_mavlink1=force_mavlink1)

        mav.check_signature = check_signature
        mav.decode = decode
        mav.send = send
        self.persist()  # reserve the first window before anything is sent

    # ------------------------------------------------------- callbacks
    def _allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        info = self._current
        if info is None:
            return False
        if info.signed:
            return False  # a signature that failed is never rescued; reason already set
        name = message_name(msg_id)
        rule = next((r for r in self.whitelist
                     if r.matches(name, info.src_system, info.src_component)), None)
        if info.version == 1:
            if name in COMMAND_MESSAGES:
                self._reason = (RejectReason.MAVLINK1, "state-changing message over MAVLink 1")
                return False
            if rule is None or not rule.allow_mavlink1:
                self._reason = (RejectReason.MAVLINK1, "MAVLink 1 cannot be signed")
                return False
            return True
        if rule is None:
            self._reason = (RejectReason.UNSIGNED, "unsigned and not whitelisted")
            return False
        return True

    def _record(self, reason: RejectReason, info: _PacketInfo, detail: str) -> None:
        n = self.stats.rejected[reason] + 1
        self.stats.rejected[reason] = n
        rej = Rejection(reason, message_name(info.msg_id), info.msg_id, info.src_system,
                        info.src_component, info.version, detail)
        self.stats.last_rejection = rej
        level = logging.WARNING if (n <= self._warn_first or n % self._warn_every == 0) else logging.DEBUG
        log.log(
            level,
            "link %s: rejected %s from %d/%d (MAVLink %d): %s: %s [%d so far]",
            self.link_name, rej.message, rej.src_system, rej.src_component, rej.mavlink_version,
            reason.value, detail, n,
            extra={"mavlink_rejection": reason.value, "mavlink_link": self.link_name},
        )

    # ----------------------------------------------------- persistence
    @property
    def timestamp(self) -> int:
        """Our current outgoing signing timestamp."""
        return int(self._mav.signing.timestamp) if self._mav is not None else 0

    @property
    def reserved_timestamp(self) -> int:
        return self._reserved

    def _check_reservation(self) -> None:
        if self._mav is not None and self._mav.signing.timestamp + self.reserve_ticks // 2 >= self._reserved:
            self.persist()

    def persist(self, now: float | None = None) -> None:
        """Save the reservation and the stream timestamps now."""
        if self._mav is None:
            return
        self._reserved = int(self._mav.signing.timestamp) + self.reserve_ticks
        if self.store is not None:
            self.store.save(
                self.link_name,
                LinkState(self._reserved, dict(self._mav.signing.stream_timestamps)),
            )
        self._dirty = False
        if now is not None:
            self._last_persist = now

    def maybe_persist(self, now: float) -> bool:
        """Call from the main loop (``now`` in the program's clock, seconds):
        saves when new packets were accepted and ``persist_interval_s`` has
        passed, or when the reservation runs low. Returns whether it saved."""
        if self._mav is None:
            return False
        if self._mav.signing.timestamp + self.reserve_ticks // 2 >= self._reserved:
            self.persist(now)
            return True
        if self._dirty and (self._last_persist is None or now - self._last_persist >= self.persist_interval_s):
            self.persist(now)
            return True
        if self._last_persist is None:  # the first periodic save: persist_interval_s - persist_phase_s from now
            self._last_persist = now - self.persist_phase_s
        return False

    def advance_clock(self, unix_s: float) -> None:
        """Let the outgoing timestamp follow the wall clock (never backwards)."""
        if self._mav is not None:
            self._mav.signing.timestamp = max(self._mav.signing.timestamp, unix_to_signing_timestamp(unix_s))
            self._check_reservation()

    def sign_forwarded(self, raw: bytes) -> bytes:
        """A packet another link accepted, signed for this one (``routing.resign``) with this
        link's key, link id and next timestamp, as the packets it sends itself."""
        if self._mav is None:
            raise RuntimeError("this SigningPolicy is not attached to a connection")
        from .routing import resign

        s = self._mav.signing
        out = resign(raw, self.key, s.link_id, s.timestamp)
        s.timestamp += 1
        self._check_reservation()
        return out

    def close(self) -> None:
        self.persist()


__all__ = [
    "KEY_LEN", "SIGNING_EPOCH_UNIX", "TICKS_PER_SECOND", "PERSIST_ON_ACCEPT",
    "unix_to_signing_timestamp", "KeyFileError", "key_from_passphrase", "parse_key", "load_key",
    "SigningStateError", "LinkState", "SigningStateStore", "RejectReason", "Rejection",
    "SigningStats", "UnsignedAllow", "fc_link_whitelist", "SOC_LINK_WHITELIST", "SigningPolicy",
]
