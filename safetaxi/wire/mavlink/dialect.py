"""The one place that imports pymavlink, with MAVLink 2 on, and our command set.

Every other module of :mod:`safetaxi.wire.mavlink` (and the SOC) imports the
dialect from here, so the whole program agrees on the wire version and on
what each command means.

Dialect
-------
``ardupilotmega`` (a superset of ``common``), MAVLink 2 (``MAVLINK20=1`` is
set with :func:`os.environ.setdefault` *before* pymavlink is imported; if
something imported pymavlink earlier as MAVLink 1, the dialect is re-selected
so that ``mavutil.mavlink`` is the v2.0 module).

Component ids
-------------
* the companion program: ``MAV_COMP_ID_ONBOARD_COMPUTER`` (191);
* the SOC's clearance service: ``MAV_COMP_ID_MISSIONPLANNER`` (190);
* the flight controller: ``MAV_COMP_ID_AUTOPILOT1`` (1).

Taxi commands (all standard MAVLink commands a stock GCS can send)
------------------------------------------------------------------
CLEARANCE REQUEST (companion -> SOC)
    ``COMMAND_LONG`` ``MAV_CMD_ARM_AUTHORIZATION_REQUEST`` (3001),
    ``param1`` = the requesting aircraft's system id, other params 0, sent to
    the SOC's system id, component 190. The SOC answers with ``COMMAND_ACK``
    (``command`` = 3001):

    * ``MAV_RESULT_ACCEPTED``: a clearance is granted and will be uploaded as
      a mission (see :mod:`safetaxi.wire.mavlink.clearance`); ``result_param2`` =
      how long the grant is valid, seconds; ``progress`` = the same, capped
      at 255 (the MAVLink text says the validity goes in ``progress``, a
      uint8; ``result_param2`` carries longer values).
    * ``MAV_RESULT_TEMPORARILY_REJECTED``: ask again later;
      ``result_param2`` = a ``MAV_ARM_AUTH_DENIED_REASON`` (e.g. 4
      AIRSPACE_IN_USE: the intersection is busy).
    * ``MAV_RESULT_DENIED``: refused; ``result_param2`` = a
      ``MAV_ARM_AUTH_DENIED_REASON``.

HOLD / RESUME (SOC or GCS -> companion)
    ``MAV_CMD_DO_PAUSE_CONTINUE`` (193): ``param1`` = 0 HOLD (stop at the
    current position, keep the clearance), ``param1`` = 1 RESUME (continue
    the cleared route). Any other ``param1`` is invalid (MAVLink says so).
    This is what MAVProxy sends for ``pause`` / ``resume`` and QGC for its
    Pause action on vehicles that support it.

ABORT (SOC or GCS -> companion)
    ``MAV_CMD_COMPONENT_ARM_DISARM`` (400) with ``param1`` = 0 (disarm);
    ``param2`` = 21196 (force) in what we send. Meaning for taxiing: stop
    now, throttle to idle, the clearance is void; nothing resumes until the
    aircraft is re-armed *and* holds a new clearance. We chose disarm over
    ``MAV_CMD_DO_SET_MODE`` (its custom modes differ between autopilots, so a
    stock GCS cannot express "abort" portably with it) and over
    ``MAV_CMD_NAV_RETURN_TO_LAUNCH`` (driving back through traffic without a
    clearance is the opposite of safe on a taxiway). Every stock GCS has a
    disarm (MAVProxy ``disarm`` / ``disarm force``, QGC's disarm and
    emergency stop). ``MAV_CMD_DO_FLIGHTTERMINATION`` (185) with
    ``param1`` = 1 is accepted as ABORT too.

RELEASE (SOC -> companion)
    ``MAV_CMD_USER_3`` (31012): ``param1`` = a clearance id, ``param2`` = the
    index of one of its holds (the clearance's ``MAV_CMD_USER_3`` mission
    items, :mod:`safetaxi.wire.mavlink.clearance`): the aircraft ahead of it
    there has passed its gate, the aircraft may go on past the hold. The
    companion answers ``ACCEPTED`` for a hold of the clearance it holds and
    ``DENIED`` otherwise; a release never moves an aircraft that is not
    cleared, approved and taxiing.

:func:`classify_command` maps a received ``COMMAND_LONG`` / ``COMMAND_INT``
onto these meanings; the ``*_command`` builders make the messages.

Taxi states (companion -> SOC, telemetry ``NAMED_VALUE_FLOAT`` ``state``)
-----------------------------------------------------------------------
The value is the code of :class:`TaxiState` (``waiting_for_mocap`` 0, ``ready``
1, ``cleared`` 2, ``taxiing`` 3, ``holding`` 4, ``arrived`` 5, ``failsafe`` 6);
:func:`state_name` decodes it for every observer (the SOC, the harness). What
each state means is the companion's state machine (``companion/taxi.py``).
"""
from __future__ import annotations

import enum
import math
import os
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
# mavutil loads $MAVLINK_DIALECT on import, "all" when unset (50 ms more than ours, and then
# replaced by ours below)
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")

from pymavlink import mavutil  # noqa: E402

if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "1.0") != "2.0":
    # pymavlink was imported before us without MAVLINK20: force the v2 dialect.
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect or "ardupilotmega")

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

if mavutil.mavlink is not mavlink:  # another dialect was chosen elsewhere
    mavutil.set_dialect("ardupilotmega")
assert mavutil.mavlink is mavlink and mavlink.WIRE_PROTOCOL_VERSION == "2.0"

MAVError = mavlink.MAVError

# --- component ids --------------------------------------------------------
COMP_AUTOPILOT = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
COMP_ONBOARD_COMPUTER = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
COMP_MISSIONPLANNER = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190
COMP_PATHPLANNER = mavlink.MAV_COMP_ID_PATHPLANNER  # 195
COMP_TELEMETRY_RADIO = mavlink.MAV_COMP_ID_TELEMETRY_RADIO  # 68
COMP_ALL = mavlink.MAV_COMP_ID_ALL  # 0
#: SiK radios report RADIO_STATUS as system '3' (51), component 'D' (68).
SIK_RADIO_SYSTEM_ID = ord("3")

# --- commands -------------------------------------------------------------
CMD_CLEARANCE_REQUEST = mavlink.MAV_CMD_ARM_AUTHORIZATION_REQUEST  # 3001
CMD_PAUSE_CONTINUE = mavlink.MAV_CMD_DO_PAUSE_CONTINUE  # 193
CMD_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM  # 400
CMD_FLIGHT_TERMINATION = mavlink.MAV_CMD_DO_FLIGHTTERMINATION  # 185
#: the release of a clearance's hold (param1 clearance id, param2 hold index): the number of
#: the mission item that carries the hold in the clearance (:mod:`.clearance`)
CMD_RELEASE = mavlink.MAV_CMD_USER_3  # 31012
FORCE_DISARM_MAGIC = 21196.0

assert CMD_CLEARANCE_REQUEST == 3001 and CMD_PAUSE_CONTINUE == 193
assert COMP_ONBOARD_COMPUTER == 191 and COMP_MISSIONPLANNER == 190

#: Messages that change the receiver's state. They are never accepted
#: unsigned (no whitelist may name them) and never over MAVLink 1; accepting
#: one makes the signing policy persist its replay state at once.
COMMAND_MESSAGES: frozenset[str] = frozenset(
    {
        "COMMAND_LONG", "COMMAND_INT", "COMMAND_CANCEL", "SET_MODE", "SETUP_SIGNING",
        "PARAM_SET", "PARAM_EXT_SET", "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT",
        "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_WRITE_PARTIAL_LIST",
        "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
        "SET_ATTITUDE_TARGET", "RC_CHANNELS_OVERRIDE", "MANUAL_CONTROL",
        "SET_GPS_GLOBAL_ORIGIN", "SET_HOME_POSITION", "FILE_TRANSFER_PROTOCOL",
        "LOG_ERASE", "MISSION_ACK", "MISSION_REQUEST_INT", "MISSION_REQUEST",
        "MISSION_REQUEST_LIST", "COMMAND_ACK",
    }
)


def message_name(msg_id: int) -> str:
    """Name of a message id in our dialect (``"UNKNOWN_<id>"`` if it has none)."""
    cls = mavlink.mavlink_map.get(msg_id)
    return cls.msgname if cls is not None else f"UNKNOWN_{msg_id}"


def message_id(name: str) -> int:
    """Id of a message name in our dialect; ``ValueError`` if unknown."""
    const = getattr(mavlink, "MAVLINK_MSG_ID_" + name.upper(), None)
    if const is None:
        raise ValueError(f"unknown MAVLink message name {name!r}")
    return int(const)


class TaxiState(str, enum.Enum):
    WAITING_FOR_MOCAP = "waiting_for_mocap"
    READY = "ready"
    CLEARED = "cleared"
    TAXIING = "taxiing"
    HOLDING = "holding"
    ARRIVED = "arrived"
    FAILSAFE = "failsafe"

    @property
    def code(self) -> int:
        """The telemetry value (``NAMED_VALUE_FLOAT state``)."""
        return _STATE_CODES[self]


_STATE_CODES = {s: i for i, s in enumerate(TaxiState)}
#: state names by telemetry code
STATE_NAMES = tuple(s.value for s in TaxiState)


def state_name(code: int | None) -> str:
    """The name of a telemetry state code; ``"unknown"`` for none or a code out of range."""
    if code is None or not 0 <= code < len(STATE_NAMES):
        return "unknown"
    return STATE_NAMES[code]


class TaxiCommand(enum.Enum):
    CLEARANCE_REQUEST = "clearance_request"
    HOLD = "hold"
    RESUME = "resume"
    ABORT = "abort"
    RELEASE = "release"


@dataclass(frozen=True)
class ClassifiedCommand:
    kind: TaxiCommand
    #: for CLEARANCE_REQUEST: the requesting aircraft's system id
    aircraft_id: int | None = None
    #: for RELEASE: the clearance and the index of its hold
    clearance_id: int | None = None
    hold: int | None = None


def _params(msg: Any) -> tuple[float, float]:
    return float(msg.param1), float(msg.param2)


def classify_command(msg: Any) -> ClassifiedCommand | None:
    """What a received COMMAND_LONG / COMMAND_INT means to the taxi logic.

    Returns ``None`` for anything that is not one of our taxi commands or has
    invalid parameters (e.g. DO_PAUSE_CONTINUE with param1 = 0.5, or an ARM
    request): the caller answers those with ``MAV_RESULT_DENIED`` /
    ``UNSUPPORTED``.
    """
    if msg is None or msg.get_type() not in ("COMMAND_LONG", "COMMAND_INT"):
        return None
    p1, p2 = _params(msg)
    if not (math.isfinite(p1) and math.isfinite(p2)):
        return None
    cmd = int(msg.command)
    if cmd == CMD_PAUSE_CONTINUE:
        if p1 == 0.0:
            return ClassifiedCommand(TaxiCommand.HOLD)
        if p1 == 1.0:
            return ClassifiedCommand(TaxiCommand.RESUME)
        return None
    if cmd == CMD_ARM_DISARM:
        return ClassifiedCommand(TaxiCommand.ABORT) if p1 == 0.0 else None
    if cmd == CMD_FLIGHT_TERMINATION:
        return ClassifiedCommand(TaxiCommand.ABORT) if p1 == 1.0 else None
    if cmd == CMD_CLEARANCE_REQUEST:
        if p1 != int(p1) or not 1 <= p1 <= 255:
            return None
        return ClassifiedCommand(TaxiCommand.CLEARANCE_REQUEST, aircraft_id=int(p1))
    if cmd == CMD_RELEASE:
        if p1 != int(p1) or p2 != int(p2) or not (0 <= p1 <= 2**24 - 1 and 0 <= p2 <= 2**24 - 1):
            return None
        return ClassifiedCommand(TaxiCommand.RELEASE, clearance_id=int(p1), hold=int(p2))
    return None


def _command_long(target_system: int, target_component: int, command: int,
                  p1: float = 0.0, p2: float = 0.0) -> Any:
    return mavlink.MAVLink_command_long_message(
        target_system, target_component, command, 0, p1, p2, 0.0, 0.0, 0.0, 0.0, 0.0
    )


def clearance_request_command(aircraft_id: int, soc_system: int,
                              soc_component: int = COMP_MISSIONPLANNER) -> Any:
    """COMMAND_LONG ARM_AUTHORIZATION_REQUEST(param1 = aircraft_id) to the SOC."""
    if not 1 <= int(aircraft_id) <= 255:
        raise ValueError(f"aircraft id {aircraft_id} is not a MAVLink system id (1..255)")
    return _command_long(soc_system, soc_component, CMD_CLEARANCE_REQUEST, float(aircraft_id))


def release_command(target_system: int, clearance_id: int, hold: int,
                    target_component: int = COMP_ONBOARD_COMPUTER) -> Any:
    """COMMAND_LONG USER_3: hold ``hold`` of clearance ``clearance_id`` is released (its leader
    is past the gate)."""
    return _command_long(target_system, target_component, CMD_RELEASE, float(clearance_id), float(hold))


def hold_command(target_system: int, target_component: int = COMP_ONBOARD_COMPUTER) -> Any:
    """COMMAND_LONG DO_PAUSE_CONTINUE(param1 = 0): hold."""
    return _command_long(target_system, target_component, CMD_PAUSE_CONTINUE, 0.0)


def resume_command(target_system: int, target_component: int = COMP_ONBOARD_COMPUTER) -> Any:
    """COMMAND_LONG DO_PAUSE_CONTINUE(param1 = 1): resume."""
    return _command_long(target_system, target_component, CMD_PAUSE_CONTINUE, 1.0)


def abort_command(target_system: int, target_component: int = COMP_ONBOARD_COMPUTER) -> Any:
    """COMMAND_LONG COMPONENT_ARM_DISARM(param1 = 0, param2 = 21196): abort."""
    return _command_long(target_system, target_component, CMD_ARM_DISARM, 0.0, FORCE_DISARM_MAGIC)


def clearance_ack(result: int, *, target_system: int, target_component: int,
                  validity_s: int = 0, reason: int | None = None) -> Any:
    """COMMAND_ACK for a clearance request (see the module text for the fields)."""
    if result == mavlink.MAV_RESULT_ACCEPTED:
        if validity_s < 0:
            raise ValueError(f"validity {validity_s} s must be >= 0")
        progress, param2 = min(int(validity_s), 255), int(validity_s)
    else:
        progress = 0
        param2 = int(mavlink.MAV_ARM_AUTH_DENIED_REASON_GENERIC if reason is None else reason)
    return mavlink.MAVLink_command_ack_message(
        CMD_CLEARANCE_REQUEST, int(result), progress, param2, target_system, target_component
    )


__all__ = [
    "mavlink", "mavutil", "MAVError", "COMP_AUTOPILOT", "COMP_ONBOARD_COMPUTER",
    "COMP_MISSIONPLANNER", "COMP_PATHPLANNER", "COMP_TELEMETRY_RADIO", "COMP_ALL",
    "SIK_RADIO_SYSTEM_ID", "CMD_CLEARANCE_REQUEST", "CMD_PAUSE_CONTINUE", "CMD_ARM_DISARM",
    "CMD_FLIGHT_TERMINATION", "CMD_RELEASE", "FORCE_DISARM_MAGIC", "COMMAND_MESSAGES", "message_name",
    "message_id", "TaxiCommand", "ClassifiedCommand", "classify_command",
    "clearance_request_command", "release_command", "hold_command", "resume_command", "abort_command",
    "clearance_ack",
]
