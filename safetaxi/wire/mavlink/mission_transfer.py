"""MAVLink mission protocol state machines, pure: no sockets, no wall clock.

Each machine consumes received pymavlink messages together with the caller's
time (seconds, any monotonic clock: wall time on the aircraft, simulation time
in lockstep HIL and tests) and returns the messages to send, which the caller
writes with ``conn.mav.send(msg)``. Timeouts are checked only in ``poll(now)``.

* :class:`MissionUploader` -- the sending side (the SOC uploading a clearance):
  ``MISSION_COUNT`` -> answers each ``MISSION_REQUEST_INT(seq)`` with
  ``MISSION_ITEM_INT(seq)`` -> done on ``MISSION_ACK``. On timeout it re-sends
  ``MISSION_COUNT`` (no request seen yet) or the last item sent (it may have
  been lost together with the request for the next); it fails after
  ``max_retries`` timeouts in a row, sending ``MISSION_ACK`` with
  ``MAV_MISSION_OPERATION_CANCELLED``. A ``MISSION_ACK`` before any request,
  to the first ``MISSION_COUNT``, is not taken: it may answer the upload this
  one replaced (the receiver validated and answered that one just before our
  count arrived); a receiver that refuses the count refuses it again after the
  retry, and that answer is taken.
* :class:`MissionReceiver` -- the receiving side (the companion):
  on ``MISSION_COUNT`` it requests the items with ``MISSION_REQUEST_INT``, up to
  ``window`` of them outstanding at once (one per round trip would make a
  clearance of a few hundred items take minutes over a link of a few hundred ms;
  the sender answers each request as it comes, as the protocol has it), keeps
  items that arrive ahead of a lost one, re-requests the missing ones on timeout
  or when a later item shows one lost, validates the
  complete mission with a caller-supplied function and replies ``MISSION_ACK``
  (``ACCEPTED`` or the error). It also serves downloads of the stored mission
  (``MISSION_REQUEST_LIST`` -> ``MISSION_COUNT``, ``MISSION_REQUEST_INT`` ->
  item), so a stock GCS can read the cleared route back.
* :class:`MissionDownloader` -- the client of a download (the SOC reading the
  route back to check it, or a test).

``MISSION_CLEAR_ALL`` is answered ``MAV_MISSION_DENIED``: a clearance is
withdrawn with HOLD / ABORT (see :mod:`.dialect`), not by deleting it.
Only ``MISSION_ITEM_INT`` is spoken; a deprecated ``MISSION_REQUEST`` is
answered with ``MISSION_ITEM_INT`` too (ArduPilot and PX4 accept that).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from .dialect import mavlink

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
ACCEPTED = mavlink.MAV_MISSION_ACCEPTED
#: items a receiver has requested and not yet received, at most
REQUEST_WINDOW = 16


def result_name(result: int | None) -> str:
    if result is None:
        return "none"
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(int(result))
    return entry.name if entry is not None else str(result)


class TransferState(enum.Enum):
    IDLE = "idle"
    IN_PROGRESS = "in_progress"
    DONE = "done"
    FAILED = "failed"


def _src(msg: Any) -> tuple[int, int]:
    return int(msg.get_srcSystem()), int(msg.get_srcComponent())


def _addressed_to(msg: Any, system: int | None, component: int | None) -> bool:
    """True if ``msg`` targets (system, component); None = do not check;
    component 0 (MAV_COMP_ID_ALL) in the message matches any component."""
    if system is not None and int(getattr(msg, "target_system", system)) != system:
        return False
    if component is not None:
        tc = int(getattr(msg, "target_component", component))
        if tc not in (0, component):
            return False
    return True


def retarget(item: Any, target_system: int, target_component: int, seq: int | None = None,
             mission_type: int | None = None) -> Any:
    """A copy of a MISSION_ITEM_INT addressed to (target_system, target_component)."""
    return mavlink.MAVLink_mission_item_int_message(
        target_system, target_component, int(item.seq if seq is None else seq), int(item.frame),
        int(item.command), int(item.current), int(item.autocontinue), float(item.param1),
        float(item.param2), float(item.param3), float(item.param4), int(item.x), int(item.y),
        float(item.z), int(item.mission_type if mission_type is None else mission_type),
    )


def _ack(ts: int, tc: int, result: int, mission_type: int) -> Any:
    return mavlink.MAVLink_mission_ack_message(ts, tc, int(result), mission_type)


# ================================================================ uploader
class MissionUploader:
    """Upload ``items`` to (target_system, target_component).

    ``start(now)`` returns the ``MISSION_COUNT``; feed every received message
    to ``handle(msg, now)`` and call ``poll(now)`` regularly. ``state`` ends
    in DONE (``result`` = ACCEPTED) or FAILED (``result`` = the receiver's
    error or None on timeout, ``error`` = text).
    """

    def __init__(self, items: Sequence[Any], *, target_system: int, target_component: int,
                 mission_type: int = MISSION, timeout: float = 1.0, max_retries: int = 5) -> None:
        if timeout <= 0 or max_retries < 0:
            raise ValueError("timeout must be > 0 and max_retries >= 0")
        self.items = [retarget(it, target_system, target_component, seq=i, mission_type=mission_type)
                      for i, it in enumerate(items)]
        self.target = (int(target_system), int(target_component))
        self.mission_type = mission_type
        self.timeout = float(timeout)
        self.max_retries = max_retries
        self.state = TransferState.IDLE
        self.result: int | None = None
        self.error: str | None = None
        self.retries = 0
        self.items_sent = 0  # including re-sends
        self._deadline = 0.0
        self._last_sent: int | None = None  # seq of the last item sent
        self._requested: set[int] = set()
        self.acks_ignored = 0  # ACKs that came before any request, to the first COUNT

    @property
    def done(self) -> bool:
        return self.state is TransferState.DONE

    @property
    def failed(self) -> bool:
        return self.state is TransferState.FAILED

    @property
    def all_requested(self) -> bool:
        """The receiver asked for every item: it may have taken the mission even if no ACK came."""
        return len(self._requested) == len(self.items)

    def _count(self) -> Any:
        return mavlink.MAVLink_mission_count_message(*self.target, len(self.items), self.mission_type)

    def start(self, now: float) -> list[Any]:
        if self.state is not TransferState.IDLE:
            raise RuntimeError(f"upload already {self.state.value}")
        self.state = TransferState.IN_PROGRESS
        self._deadline = now + self.timeout
        return [self._count()]

    def _fail(self, error: str, result: int | None = None) -> None:
        self.state = TransferState.FAILED
        self.error, self.result = error, result

    def handle(self, msg: Any, now: float) -> list[Any]:
        if self.state is not TransferState.IN_PROGRESS or msg is None:
            return []
        if _src(msg) != self.target:
            return []
        mtype = msg.get_type()
        if mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if int(msg.mission_type) != self.mission_type:
                return []
            seq = int(msg.seq)
            if not 0 <= seq < len(self.items):
                return []  # the spec says: ignore requests out of range
            if seq not in self._requested:
                self.retries = 0  # progress
            self._requested.add(seq)
            self._last_sent = seq
            self._deadline = now + self.timeout
            self.items_sent += 1
            return [self.items[seq]]
        if mtype == "MISSION_ACK":
            if int(msg.mission_type) != self.mission_type:
                return []
            if self._last_sent is None and self.retries == 0 and self.items:
                # nothing requested yet, on the first COUNT: the ACK may answer the upload this one
                # replaced (MISSION_ACK does not say which; on a link that keeps the order it was
                # sent before our COUNT arrived); a refusal of ours comes again after the retry
                self.acks_ignored += 1
                return []
            if int(msg.type) == ACCEPTED:
                if len(self._requested) < len(self.items):
                    self._fail(f"receiver acknowledged after requesting only {len(self._requested)} "
                               f"of {len(self.items)} items", ACCEPTED)
                else:
                    self.state, self.result = TransferState.DONE, ACCEPTED
            else:
                self._fail(f"receiver rejected the mission: {result_name(msg.type)}", int(msg.type))
            return []
        return []

    def poll(self, now: float) -> list[Any]:
        if self.state is not TransferState.IN_PROGRESS or now < self._deadline:
            return []
        self.retries += 1
        if self.retries > self.max_retries:
            self._fail(f"timed out after {self.max_retries} retries "
                       f"({len(self._requested)}/{len(self.items)} items requested)")
            return [_ack(*self.target, mavlink.MAV_MISSION_OPERATION_CANCELLED, self.mission_type)]
        self._deadline = now + self.timeout
        if self._last_sent is None:
            return [self._count()]
        self.items_sent += 1
        return [self.items[self._last_sent]]


# ================================================================ receiver
@dataclass
class _Upload:
    peer: tuple[int, int]
    count: int
    items: list[Any]
    expected: int  # the first item not yet received
    deadline: float
    retries: int = 0
    requested: int = 0  # items 0..requested-1 have been requested
    ahead: dict[int, Any] = field(default_factory=dict)  # received after a missing one, by seq
    gap_requested: int = -1  # the missing item last re-requested because a later one came


class MissionReceiver:
    """The mission-holding side: accepts uploads, serves downloads.

    ``validator(items)`` is called with the complete list of received
    ``MISSION_ITEM_INT``; it returns a value kept as ``accepted_payload``
    (e.g. the decoded clearance) or raises to reject the mission. The ACK
    carries ``exc.mission_result`` if the exception has one, else
    ``MAV_MISSION_INVALID``; ``last_error`` keeps ``str(exc)``. A rejected
    upload leaves the stored mission unchanged. ``on_accept(items, payload)``
    is called after an accepted upload.
    """

    def __init__(self, *, own_system: int, own_component: int,
                 validator: Callable[[list[Any]], Any] | None = None,
                 on_accept: Callable[[list[Any], Any], None] | None = None,
                 timeout: float = 1.0, max_retries: int = 5, max_items: int = 1000,
                 window: int = REQUEST_WINDOW) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = int(window)
        self.own = (int(own_system), int(own_component))
        self.validator = validator
        self.on_accept = on_accept
        self.timeout = float(timeout)
        self.max_retries = max_retries
        self.max_items = max_items
        self.mission: list[Any] = []
        self.accepted_payload: Any = None
        self.last_result: int | None = None
        self.last_error: str | None = None
        self.uploads_accepted = 0
        self.uploads_rejected = 0
        self.re_requests = 0
        self._upload: _Upload | None = None
        self._last_ack: tuple[tuple[int, int], int, int] | None = None  # peer, last seq, result

    @property
    def receiving(self) -> bool:
        return self._upload is not None

    @property
    def deadline(self) -> float | None:
        """When :meth:`poll` acts next without input (an upload's re-request), or None."""
        return None if self._upload is None else self._upload.deadline

    def set_mission(self, items: Sequence[Any], payload: Any = None) -> None:
        self.mission = [retarget(it, 0, 0, seq=i, mission_type=MISSION) for i, it in enumerate(items)]
        self.accepted_payload = payload

    def _request(self, up: _Upload, seq: int) -> Any:
        return mavlink.MAVLink_mission_request_int_message(*up.peer, seq, MISSION)

    def _top_up(self, up: _Upload) -> list[Any]:
        """Requests for the items after the last requested, up to ``window`` ahead of the first missing."""
        end = min(up.expected + self.window, up.count)
        out = [self._request(up, seq) for seq in range(up.requested, end)]
        up.requested = max(up.requested, end)
        return out

    def _missing(self, up: _Upload) -> list[Any]:
        """Requests again for every item requested and not received."""
        return [self._request(up, seq) for seq in range(up.expected, up.requested) if seq not in up.ahead]

    def handle(self, msg: Any, now: float) -> list[Any]:
        if msg is None:
            return []
        mtype = msg.get_type()
        if mtype not in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_REQUEST_LIST",
                         "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK",
                         "MISSION_CLEAR_ALL"):
            return []
        if not _addressed_to(msg, self.own[0], self.own[1]):
            return []
        peer = _src(msg)
        mission_type = int(getattr(msg, "mission_type", MISSION))
        if mission_type != MISSION:
            if mtype in ("MISSION_COUNT", "MISSION_REQUEST_LIST"):
                return [_ack(*peer, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
            return []
        if mtype == "MISSION_CLEAR_ALL":
            # a clearance is withdrawn with HOLD / ABORT commands, never by deleting it
            return [_ack(*peer, mavlink.MAV_MISSION_DENIED, MISSION)]
        if mtype == "MISSION_COUNT":
            return self._on_count(msg, peer, now)
        if mtype == "MISSION_ITEM_INT":
            return self._on_item(msg, peer, now)
        if mtype == "MISSION_ACK":
            up = self._upload
            if up is not None and up.peer == peer and int(msg.type) == mavlink.MAV_MISSION_OPERATION_CANCELLED:
                self._upload = None
                self.last_error = "upload cancelled by the sender"
            return []  # otherwise: the end of a download we served; nothing to do
        if mtype == "MISSION_REQUEST_LIST":
            return [mavlink.MAVLink_mission_count_message(*peer, len(self.mission), MISSION)]
        # MISSION_REQUEST_INT / MISSION_REQUEST: a download
        seq = int(msg.seq)
        if not 0 <= seq < len(self.mission):
            return [_ack(*peer, mavlink.MAV_MISSION_INVALID_SEQUENCE, MISSION)]
        return [retarget(self.mission[seq], *peer)]

    def _on_count(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        up = self._upload
        if up is not None and up.peer != peer and now < up.deadline:
            return [_ack(*peer, mavlink.MAV_MISSION_DENIED, MISSION)]  # busy with someone else
        count = int(msg.count)
        if count > self.max_items:
            self._upload = None
            return [_ack(*peer, mavlink.MAV_MISSION_NO_SPACE, MISSION)]
        # a repeated COUNT from the same peer (our request was lost) restarts cleanly
        self._upload = _Upload(peer, count, [], 0, now + self.timeout)
        self._last_ack = None
        if count == 0:
            return self._finish(now)
        return self._top_up(self._upload)

    def _on_item(self, msg: Any, peer: tuple[int, int], now: float) -> list[Any]:
        up = self._upload
        seq = int(msg.seq)
        if up is None or up.peer != peer:
            last = self._last_ack
            if up is None and last is not None and last[0] == peer and seq == last[1]:
                return [_ack(*peer, last[2], MISSION)]  # our final ACK was lost: repeat it
            return []
        if seq < up.expected or seq >= up.count or seq in up.ahead:
            return []  # a duplicate of an item we already have, or none of this mission
        up.deadline = now + self.timeout
        up.retries = 0
        if seq > up.expected:
            # ahead of the first missing one: kept; the missing one was lost (the link keeps the
            # order), so it is requested again, once per gap (the timeout covers that one's loss)
            up.ahead[seq] = msg
            if up.gap_requested == up.expected:
                return []
            up.gap_requested = up.expected
            self.re_requests += 1
            return [self._request(up, up.expected)]
        up.items.append(msg)
        up.expected += 1
        while up.expected in up.ahead:
            up.items.append(up.ahead.pop(up.expected))
            up.expected += 1
        if up.expected == up.count:
            return self._finish(now)
        return self._top_up(up)

    def _finish(self, now: float) -> list[Any]:
        up = self._upload
        assert up is not None
        self._upload = None
        items = [retarget(it, 0, 0, seq=i, mission_type=MISSION) for i, it in enumerate(up.items)]
        try:
            payload = self.validator(items) if self.validator is not None else None
        except Exception as exc:  # the validator's verdict, whatever its type
            result = int(getattr(exc, "mission_result", mavlink.MAV_MISSION_INVALID))
            if result == ACCEPTED:
                result = mavlink.MAV_MISSION_INVALID
            self.last_result, self.last_error = result, str(exc)
            self.uploads_rejected += 1
        else:
            self.mission, self.accepted_payload = items, payload
            self.last_result, self.last_error = ACCEPTED, None
            self.uploads_accepted += 1
            if self.on_accept is not None:
                self.on_accept(items, payload)
        self._last_ack = (up.peer, up.count - 1, self.last_result)
        return [_ack(*up.peer, self.last_result, MISSION)]

    def poll(self, now: float) -> list[Any]:
        up = self._upload
        if up is None or now < up.deadline:
            return []
        up.retries += 1
        if up.retries > self.max_retries:
            self._upload = None
            self.last_result = mavlink.MAV_MISSION_OPERATION_CANCELLED
            self.last_error = (f"upload from {up.peer[0]}/{up.peer[1]} timed out waiting for item "
                               f"{up.expected} of {up.count}")
            self.uploads_rejected += 1
            return [_ack(*up.peer, mavlink.MAV_MISSION_OPERATION_CANCELLED, MISSION)]
        up.deadline = now + self.timeout
        again = self._missing(up)
        self.re_requests += len(again)
        return again


# ============================================================== downloader
class MissionDownloader:
    """Read the mission of (target_system, target_component)."""

    def __init__(self, *, target_system: int, target_component: int, timeout: float = 1.0,
                 max_retries: int = 5) -> None:
        self.target = (int(target_system), int(target_component))
        self.timeout = float(timeout)
        self.max_retries = max_retries
        self.state = TransferState.IDLE
        self.items: list[Any] = []
        self.count: int | None = None
        self.error: str | None = None
        self.retries = 0
        self._deadline = 0.0

    @property
    def done(self) -> bool:
        return self.state is TransferState.DONE

    @property
    def failed(self) -> bool:
        return self.state is TransferState.FAILED

    def _next(self) -> Any:
        if self.count is None:
            return mavlink.MAVLink_mission_request_list_message(*self.target, MISSION)
        return mavlink.MAVLink_mission_request_int_message(*self.target, len(self.items), MISSION)

    def start(self, now: float) -> list[Any]:
        if self.state is not TransferState.IDLE:
            raise RuntimeError(f"download already {self.state.value}")
        self.state = TransferState.IN_PROGRESS
        self._deadline = now + self.timeout
        return [self._next()]

    def _progress(self, now: float) -> list[Any]:
        self.retries = 0
        self._deadline = now + self.timeout
        if self.count is not None and len(self.items) == self.count:
            self.state = TransferState.DONE
            return [_ack(*self.target, ACCEPTED, MISSION)]
        return [self._next()]

    def handle(self, msg: Any, now: float) -> list[Any]:
        if self.state is not TransferState.IN_PROGRESS or msg is None or _src(msg) != self.target:
            return []
        mtype = msg.get_type()
        if int(getattr(msg, "mission_type", MISSION)) != MISSION:
            return []
        if mtype == "MISSION_COUNT":
            if self.count is None:
                self.count = int(msg.count)
                return self._progress(now)
            return []
        if mtype == "MISSION_ITEM_INT":
            if self.count is None or int(msg.seq) != len(self.items):
                return []
            self.items.append(msg)
            return self._progress(now)
        if mtype == "MISSION_ACK" and int(msg.type) != ACCEPTED:
            self.state = TransferState.FAILED
            self.error = f"vehicle refused the download: {result_name(msg.type)}"
        return []

    def poll(self, now: float) -> list[Any]:
        if self.state is not TransferState.IN_PROGRESS or now < self._deadline:
            return []
        self.retries += 1
        if self.retries > self.max_retries:
            self.state = TransferState.FAILED
            self.error = f"timed out after {self.max_retries} retries"
            return [_ack(*self.target, mavlink.MAV_MISSION_OPERATION_CANCELLED, MISSION)]
        self._deadline = now + self.timeout
        return [self._next()]


__all__ = [
    "TransferState", "MissionUploader", "MissionReceiver", "MissionDownloader", "retarget",
    "result_name", "REQUEST_WINDOW",
]
