"""The scripted operator (the harness's SOC stand-in) against a signed pymavlink peer taking its
uploads with the real mission receiver over UDP: an amendment the aircraft refuses leaves it the
clearance it has -- on board again for the operator, amended again only ``AMEND_RETRY_S`` later,
as the SOC does -- and the next amendment goes up; one whose MISSION_ACKs are all lost is on
board once the aircraft's telemetry names it."""
from __future__ import annotations

import select
import time

from hil.operator import AMEND_RETRY_S, ScriptedOperator
from safetaxi.wire.mavlink.clearance import TaxiClearance, Waypoint
from tests.soc.helpers import GEO, FakeCompanion, key_of

SYSID = 7


def _clearance(cid: int, epoch: float, amends: int | None = None) -> TaxiClearance:
    return TaxiClearance(SYSID, cid, epoch, (Waypoint(0.0, 0.0, 1.0), Waypoint(4.0, 0.0, 12.0 + cid)),
                         amends=amends)


def _operator_and_peer():
    epoch = time.time()
    op = ScriptedOperator("a7", SYSID, key_of(SYSID), GEO, time_offset=epoch)
    peer = FakeCompanion(op.port, SYSID)
    now = [epoch]

    def run_until(cond, seconds: float = 5.0) -> bool:
        """Steps both sides, the operator on its own clock in 20 ms steps (at most ``seconds``)."""
        for _ in range(int(seconds / 0.02)):
            now[0] += 0.02
            op.step(now[0])
            peer.pump()
            if cond():
                return True
            # the clock moves on once what either side sent is in (or none came: a timeout)
            select.select([op.fileno(), peer.conn.port], [], [], 0.01)
        return False

    peer.telemetry(0.0, 0.0)  # the operator learns the aircraft's address
    assert run_until(lambda: op.heartbeats_seen > 0)
    first = _clearance(1, epoch)
    op.set_clearance(first)
    assert run_until(lambda: op.on_board)
    assert peer.clearance.clearance_id == 1
    return op, peer, run_until, epoch


def test_a_refused_amendment_leaves_the_clearance_on_board_and_is_tried_again_later():
    op, peer, run_until, epoch = _operator_and_peer()
    first = op.clearance
    try:
        refused = []
        peer.receiver.validator = lambda items: refused.append(len(items)) or (_ for _ in ()).throw(
            ValueError("refused by the test"))
        op.amend(_clearance(2, epoch, amends=1))
        assert run_until(lambda: op.uploader is None)
        # refused: the aircraft keeps clearance 1, and so does the operator's view of it
        assert refused and peer.clearance.clearance_id == 1
        assert op.on_board and op.clearance is first
        assert op.stats.uploads_failed == 1
        assert abs(op.amend_after - (op.t + AMEND_RETRY_S)) < 0.05
        peer.receiver.validator = peer._validate
        op.amend(_clearance(2, epoch, amends=1))
        assert run_until(lambda: op.on_board and op.clearance.clearance_id == 2)
        assert peer.clearance.clearance_id == 2 and peer.clearance.amends == 1
    finally:
        peer.close()
        op.close()


def test_an_amendment_whose_acks_are_lost_is_on_board_once_the_telemetry_names_it():
    op, peer, run_until, epoch = _operator_and_peer()
    first = op.clearance
    try:
        peer.drop_acks = True
        op.amend(_clearance(2, epoch, amends=1))
        assert run_until(lambda: op.uploader is None, 15.0)  # its retries time out
        assert peer.clearance.clearance_id == 2  # taken: only the ACKs were lost
        assert op.clearance is first and op.stats.uploads_failed == 1
        peer.telemetry(0.0, 0.0)  # names clearance 2 as the one held
        assert run_until(lambda: op.clearance.clearance_id == 2)
        assert op.on_board
        # the next amendment amends 2, the one on board, and is taken
        peer.drop_acks = False
        op.amend(_clearance(3, epoch, amends=2))
        assert run_until(lambda: op.on_board and op.clearance.clearance_id == 3)
        assert peer.clearance.amends == 2
    finally:
        peer.close()
        op.close()
