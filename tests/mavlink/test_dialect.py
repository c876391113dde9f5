"""Dialect set-up and the taxi command set."""
from __future__ import annotations

import os

import pytest

from safetaxi.wire.mavlink import dialect
from safetaxi.wire.mavlink.dialect import TaxiCommand, classify_command, mavlink, mavutil

from .helpers import Wire


def test_mavlink2_ardupilotmega():
    assert os.environ.get("MAVLINK20")
    assert mavlink.WIRE_PROTOCOL_VERSION == "2.0"
    assert mavutil.mavlink is mavlink
    assert mavlink.__name__ == "pymavlink.dialects.v20.ardupilotmega"
    assert (dialect.COMP_ONBOARD_COMPUTER, dialect.COMP_MISSIONPLANNER) == (191, 190)
    assert dialect.CMD_CLEARANCE_REQUEST == 3001 and dialect.CMD_PAUSE_CONTINUE == 193
    assert dialect.message_name(76) == "COMMAND_LONG" and dialect.message_id("heartbeat") == 0


def _wire(msg):
    return Wire().carry((250, 190), msg)


def test_builders_and_classifier_agree():
    assert classify_command(_wire(dialect.hold_command(2))).kind is TaxiCommand.HOLD
    assert classify_command(_wire(dialect.resume_command(2))).kind is TaxiCommand.RESUME
    abort = _wire(dialect.abort_command(2))
    assert (abort.command, abort.param1, abort.param2) == (400, 0.0, 21196.0)
    assert classify_command(abort).kind is TaxiCommand.ABORT
    req = _wire(dialect.clearance_request_command(2, soc_system=250))
    assert (req.target_system, req.target_component, req.command) == (250, 190, 3001)
    c = classify_command(req)
    assert c.kind is TaxiCommand.CLEARANCE_REQUEST and c.aircraft_id == 2


def test_command_int_and_aliases():
    ci = mavlink.MAVLink_command_int_message(2, 191, 0, 193, 0, 0, 1.0, 0, 0, 0, 0, 0, 0)
    assert classify_command(_wire(ci)).kind is TaxiCommand.RESUME
    term = mavlink.MAVLink_command_long_message(2, 191, 185, 0, 1.0, 0, 0, 0, 0, 0, 0)
    assert classify_command(_wire(term)).kind is TaxiCommand.ABORT


@pytest.mark.parametrize("command, p1", [(193, 0.5), (193, 2.0), (400, 1.0), (185, 0.0),
                                         (3001, 0.0), (3001, 300.0), (3001, 2.5), (16, 0.0),
                                         (193, float("nan"))])
def test_invalid_or_foreign_commands_are_not_taxi_commands(command, p1):
    msg = mavlink.MAVLink_command_long_message(2, 191, command, 0, p1, 0, 0, 0, 0, 0, 0)
    assert classify_command(_wire(msg)) is None
    assert classify_command(_wire(mavlink.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 3))) is None


def test_clearance_ack_fields():
    ok = _wire(dialect.clearance_ack(mavlink.MAV_RESULT_ACCEPTED, target_system=2, target_component=191,
                                     validity_s=600))
    assert (ok.command, ok.result, ok.progress, ok.result_param2) == (3001, 0, 255, 600)
    assert (ok.target_system, ok.target_component) == (2, 191)
    busy = _wire(dialect.clearance_ack(mavlink.MAV_RESULT_TEMPORARILY_REJECTED, target_system=2,
                                       target_component=191,
                                       reason=mavlink.MAV_ARM_AUTH_DENIED_REASON_AIRSPACE_IN_USE))
    assert (busy.result, busy.result_param2) == (1, 4)
    with pytest.raises(ValueError, match="not a MAVLink system id"):
        dialect.clearance_request_command(0, soc_system=250)
