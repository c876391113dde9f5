"""Mission protocol state machines, driven with explicit times through real
MAVLink 2 packing (no sockets, no sleeps)."""
from __future__ import annotations

import math
from typing import Any, Callable

import pytest

from safetaxi.wire.mavlink import dialect
from safetaxi.wire.mavlink.clearance import (
    ClearanceCodec, ClearanceError, ClearanceHold, GeoReference, IntersectionSlot, MapBounds, Waypoint,
)
from safetaxi.wire.mavlink.dialect import mavlink
from safetaxi.wire.mavlink.mission_transfer import (
    REQUEST_WINDOW, MissionDownloader, MissionReceiver, MissionUploader, TransferState,
)

from .helpers import Wire
from .test_clearance import NOW, clearance

SOC_IDS = (250, dialect.COMP_MISSIONPLANNER)
AC_IDS = (2, dialect.COMP_ONBOARD_COMPUTER)
GCS_IDS = (255, 190)
CODEC = ClearanceCodec(GeoReference(40.4237, -86.9212, 180.0), MapBounds(-60, 60, -40, 40))


def fields(msg: Any) -> dict:
    d = msg.to_dict()
    d.pop("target_system"), d.pop("target_component")
    return {k: ("NaN" if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


class Net:
    """Two parties exchanging messages in steps of ``dt`` seconds of the
    caller's clock; ``drop(direction, msg)`` loses a message on the wire."""

    def __init__(self, client: Any, client_ids, server: Any, server_ids,
                 drop: Callable[[str, Any], bool] = lambda d, m: False, dt: float = 0.05) -> None:
        self.client, self.server = client, server
        self.ids = {"c": client_ids, "s": server_ids}
        self.drop, self.dt = drop, dt
        self.wire = Wire()
        self.t = 0.0
        self.log: list[tuple[str, str]] = []

    def _deliver(self, direction: str, msgs: list[Any]) -> list[Any]:
        src, dst = ("c", self.server) if direction == "c->s" else ("s", self.client)
        out: list[Any] = []
        for m in msgs:
            rx = self.wire.carry(self.ids[src], m)
            self.log.append((direction, rx.get_type()))
            if self.drop(direction, rx):
                continue
            out += dst.handle(rx, self.t)
        return out

    def run(self, first: list[Any], until: Callable[[], bool], max_steps: int = 2000) -> None:
        to_s, to_c = list(first), []
        for _ in range(max_steps):
            next_c = self._deliver("c->s", to_s)
            next_s = self._deliver("s->c", to_c)
            self.t += self.dt
            to_c = next_c + self.server.poll(self.t)
            to_s = next_s + self.client.poll(self.t)
            if until() and not to_s and not to_c:
                return
        raise AssertionError(f"did not finish in {max_steps} steps; log tail {self.log[-10:]}")


def once(pred: Callable[[str, Any], bool]) -> Callable[[str, Any], bool]:
    """A drop filter that loses the first message matching ``pred`` only."""
    state = {"dropped": 0}

    def drop(direction: str, msg: Any) -> bool:
        if state["dropped"] == 0 and pred(direction, msg):
            state["dropped"] = 1
            return True
        return False
    drop.state = state  # type: ignore[attr-defined]
    return drop


def make_receiver(**kw) -> MissionReceiver:
    return MissionReceiver(own_system=AC_IDS[0], own_component=AC_IDS[1],
                           validator=lambda items: CODEC.decode(items, now=NOW), timeout=0.5, **kw)


def upload(receiver: MissionReceiver, drop=lambda d, m: False, items=None):
    items = CODEC.encode(clearance(), now=NOW) if items is None else items
    up = MissionUploader(items, target_system=AC_IDS[0], target_component=AC_IDS[1], timeout=0.5)
    net = Net(up, SOC_IDS, receiver, AC_IDS, drop)
    net.run(up.start(net.t), until=lambda: up.state in (TransferState.DONE, TransferState.FAILED)
            and not receiver.receiving)
    return up, net, items


def test_clean_upload_delivers_the_clearance():
    rx = make_receiver()
    up, net, items = upload(rx)
    assert up.done and up.result == mavlink.MAV_MISSION_ACCEPTED
    assert rx.uploads_accepted == 1 and rx.re_requests == 0
    assert rx.accepted_payload == CODEC.decode(CODEC.encode(clearance(), now=NOW), now=NOW)
    assert [fields(a) for a in rx.mission] == [fields(b) for b in
                                                [Wire().carry(SOC_IDS, i) for i in items]]
    types = [t for _d, t in net.log]
    assert types[0] == "MISSION_COUNT" and types[-1] == "MISSION_ACK"
    assert types.count("MISSION_REQUEST_INT") == len(items) == types.count("MISSION_ITEM_INT")
    assert net.t < 2.0


def test_lost_item_is_re_requested():
    rx = make_receiver()
    drop = once(lambda d, m: d == "c->s" and m.get_type() == "MISSION_ITEM_INT" and m.seq == 3)
    up, net, items = upload(rx, drop)
    assert drop.state["dropped"] == 1
    assert up.done and rx.uploads_accepted == 1
    assert rx.re_requests >= 1
    assert [m.seq for m in rx.mission] == list(range(len(items)))
    assert [t for d, t in net.log if d == "s->c"].count("MISSION_REQUEST_INT") == len(items) + 1
    assert rx.accepted_payload.clearance_id == 4711


def test_lost_count_is_resent_by_the_uploader():
    rx = make_receiver()
    drop = once(lambda d, m: m.get_type() == "MISSION_COUNT")
    up, net, _ = upload(rx, drop)
    assert up.done and [t for _d, t in net.log].count("MISSION_COUNT") == 2


def test_lost_request_and_lost_final_ack_recover():
    rx = make_receiver()
    drop = once(lambda d, m: m.get_type() == "MISSION_REQUEST_INT" and m.seq == 5)
    up, _, _ = upload(rx, drop)
    assert up.done
    rx2 = make_receiver()
    drop_ack = once(lambda d, m: m.get_type() == "MISSION_ACK")
    up2, net2, _ = upload(rx2, drop_ack)
    # the uploader re-sent its last item; the receiver repeated its ACK
    assert up2.done and rx2.uploads_accepted == 1
    assert [t for d, t in net2.log if d == "s->c"].count("MISSION_ACK") == 2


def test_item_out_of_order_triggers_immediate_re_request():
    rx = make_receiver()
    wire = Wire()
    items = CODEC.encode(clearance(), now=NOW)
    out = rx.handle(wire.carry(SOC_IDS, mavlink.MAVLink_mission_count_message(2, 191, len(items))), 0.0)
    assert out[0].get_type() == "MISSION_REQUEST_INT" and out[0].seq == 0
    out = rx.handle(wire.carry(SOC_IDS, items[1]), 0.1)  # item 0 lost
    assert out[0].seq == 0 and rx.re_requests == 1


def in_trail_clearance(n: int = 80, holds: int = 94):
    """A follower's clearance along a shared segment: a hold every block (0.25 m), each with
    its waypoint -- the size of chain-0's a3 (258 items)."""
    wps = tuple(Waypoint(-7.0 + 0.2 * i, 0.0, 1.0 + 0.4 * i) for i in range(n))
    hs = tuple(ClearanceHold(j, -7.0 + 0.15 * j, 0.0, 1.0 + 0.3 * j, 1) for j in range(holds))
    return clearance(waypoints=wps, slots=(IntersectionSlot(1, 5.0, 9.0), IntersectionSlot(2, 20.0, 30.0)),
                     holds=hs, amends=None)


def delayed_upload(receiver: MissionReceiver, items, delay_s: float, lose=lambda d, m: False,
                   dt: float = 0.01, t_max: float = 200.0):
    """An upload over a link delaying every message ``delay_s`` each way (FIFO), the two
    parties polled every ``dt``; ``lose(direction, msg)`` loses a message. Returns the
    uploader and the time it finished."""
    up = MissionUploader(items, target_system=AC_IDS[0], target_component=AC_IDS[1], timeout=1.0)
    wire, t = Wire(), 0.0
    flight: list[tuple[float, str, Any]] = [(delay_s, "s->c", m) for m in up.start(0.0)]
    while t < t_max:
        t = round(t + dt, 6)
        due, flight = [f for f in flight if f[0] <= t + 1e-9], [f for f in flight if f[0] > t + 1e-9]
        out: list[tuple[str, Any]] = []
        for _at, direction, m in due:
            src, dst, back = (SOC_IDS, receiver, "c->s") if direction == "s->c" else (AC_IDS, up, "s->c")
            rx = wire.carry(src, m)
            if not lose(direction, rx):
                out += [(back, r) for r in dst.handle(rx, t)]
        out += [("s->c", m) for m in up.poll(t)] + [("c->s", m) for m in receiver.poll(t)]
        flight += [(t + delay_s, d, m) for d, m in out]
        if up.state in (TransferState.DONE, TransferState.FAILED) and not receiver.receiving and not flight:
            return up, t
    raise AssertionError(f"upload not finished after {t_max} s: {up.state}")


def test_a_long_clearance_over_a_slow_link_takes_round_trips_of_a_window_not_of_an_item():
    items = CODEC.encode(in_trail_clearance(), now=NOW)
    assert len(items) == 258
    rx = make_receiver()
    up, t = delayed_upload(rx, items, 0.2)
    assert up.done and rx.uploads_accepted == 1 and rx.re_requests == 0
    assert rx.accepted_payload == CODEC.decode(CODEC.encode(in_trail_clearance(), now=NOW), now=NOW)
    # one item per 0.4 s round trip would be 103 s; a window of REQUEST_WINDOW makes it
    # ceil(258 / 16) = 17 round trips and the COUNT's
    rounds = math.ceil(len(items) / REQUEST_WINDOW) + 1
    assert t <= rounds * 0.4 + 0.2, t
    assert up.items_sent == len(items)  # every item asked for once


def test_items_lost_inside_a_window_are_re_requested_and_the_rest_kept():
    items = CODEC.encode(in_trail_clearance(), now=NOW)
    lost = {5, 6, 40, 41, 42, 257}
    seen: set[int] = set()

    def lose(direction, msg):
        if direction == "s->c" and msg.get_type() == "MISSION_ITEM_INT" and msg.seq in lost - seen:
            seen.add(msg.seq)
            return True
        return False

    rx = make_receiver()
    up, t = delayed_upload(rx, items, 0.2, lose)
    assert seen == lost
    assert up.done and rx.uploads_accepted == 1
    assert [m.seq for m in rx.mission] == list(range(len(items)))
    assert [fields(a) for a in rx.mission] == [fields(Wire().carry(SOC_IDS, i)) for i in items]
    assert t < 15.0, t


def test_a_window_of_one_is_the_one_item_per_round_trip_protocol():
    items = CODEC.encode(in_trail_clearance(n=10, holds=10), now=NOW)
    rx = make_receiver(window=1)
    up, t = delayed_upload(rx, items, 0.2)
    assert up.done and rx.uploads_accepted == 1
    assert t >= 0.4 * len(items)
    with pytest.raises(ValueError, match="window"):
        make_receiver(window=0)


def test_invalid_clearance_is_nacked_and_previous_mission_kept():
    rx = make_receiver()
    upload(rx)
    before = [fields(m) for m in rx.mission]
    bad = CODEC.encode(clearance(), now=NOW)
    bad[3].x = 950_000_000  # latitude 95 deg
    up, _, _ = upload(rx, items=bad)
    assert up.failed and up.result == mavlink.MAV_MISSION_INVALID
    assert "receiver rejected the mission: MAV_MISSION_INVALID" in up.error
    assert "item 3" in rx.last_error and "latitude" in rx.last_error
    assert [fields(m) for m in rx.mission] == before and rx.uploads_rejected == 1


def test_uploader_gives_up_after_retries_without_wall_time():
    items = CODEC.encode(clearance(), now=NOW)
    up = MissionUploader(items, target_system=2, target_component=191, timeout=1.0, max_retries=3)
    assert [m.get_type() for m in up.start(10.0)] == ["MISSION_COUNT"]
    assert up.poll(10.9) == []
    for t in (11.0, 12.0, 13.0):
        assert [m.get_type() for m in up.poll(t)] == ["MISSION_COUNT"]
    out = up.poll(14.0)
    assert up.failed and "timed out after 3 retries" in up.error
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == mavlink.MAV_MISSION_OPERATION_CANCELLED


def test_an_ack_of_the_replaced_upload_is_not_taken_for_the_new_one():
    """The receiver rejected an upload just before the one replacing it arrived: that ACK, before
    any request of the new upload, must not fail it (MISSION_ACK does not say which upload)."""
    rx = make_receiver()
    items = CODEC.encode(clearance(), now=NOW)
    up = MissionUploader(items, target_system=AC_IDS[0], target_component=AC_IDS[1], timeout=0.5)
    net = Net(up, SOC_IDS, rx, AC_IDS)
    stale = net.wire.carry(AC_IDS, mavlink.MAVLink_mission_ack_message(*SOC_IDS, mavlink.MAV_MISSION_INVALID))
    first = up.start(net.t)
    assert up.handle(stale, net.t) == [] and up.acks_ignored == 1 and not up.failed
    net.run(first, until=lambda: up.state in (TransferState.DONE, TransferState.FAILED) and not rx.receiving)
    assert up.done and rx.uploads_accepted == 1
    assert rx.accepted_payload == CODEC.decode(items, now=NOW)


def test_a_refused_count_fails_the_upload_with_the_receivers_answer():
    """A receiver that refuses the count answers each COUNT at once: the answer to the retry is
    taken (one timeout later), not a timeout after every retry."""
    rx = make_receiver(max_items=3)
    items = CODEC.encode(clearance(), now=NOW)
    up = MissionUploader(items, target_system=AC_IDS[0], target_component=AC_IDS[1], timeout=0.5)
    net = Net(up, SOC_IDS, rx, AC_IDS)
    net.run(up.start(net.t), until=lambda: up.state in (TransferState.DONE, TransferState.FAILED))
    assert up.failed and up.result not in (None, mavlink.MAV_MISSION_ACCEPTED), up.error
    assert up.acks_ignored == 1 and up.retries == 1 and net.t < 1.0


def test_receiver_times_out_a_silent_uploader():
    rx = make_receiver(max_retries=2)
    wire = Wire()
    rx.handle(wire.carry(SOC_IDS, mavlink.MAVLink_mission_count_message(2, 191, 5)), 0.0)
    # every item requested and not received is requested again (the window's requests may all be lost)
    assert [m.seq for m in rx.poll(0.5)] == [0, 1, 2, 3, 4]
    assert [m.seq for m in rx.poll(1.0)] == [0, 1, 2, 3, 4]
    out = rx.poll(1.5)
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert not rx.receiving and "timed out waiting for item 0 of 5" in rx.last_error


def test_receiver_ignores_other_targets_and_denies_a_second_uploader():
    rx = make_receiver()
    wire = Wire()
    assert rx.handle(wire.carry(SOC_IDS, mavlink.MAVLink_mission_count_message(3, 191, 5)), 0.0) == []
    rx.handle(wire.carry(SOC_IDS, mavlink.MAVLink_mission_count_message(2, 191, 5)), 0.0)
    out = rx.handle(wire.carry(GCS_IDS, mavlink.MAVLink_mission_count_message(2, 0, 5)), 0.1)
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == mavlink.MAV_MISSION_DENIED
    fence = rx.handle(wire.carry(GCS_IDS, mavlink.MAVLink_mission_request_list_message(
        2, 191, mavlink.MAV_MISSION_TYPE_FENCE)), 0.2)
    assert fence[0].type == mavlink.MAV_MISSION_UNSUPPORTED
    clear = rx.handle(wire.carry(GCS_IDS, mavlink.MAVLink_mission_clear_all_message(2, 191)), 0.3)
    assert clear[0].type == mavlink.MAV_MISSION_DENIED


@pytest.mark.parametrize("lose", [None, "item", "count", "request"])
def test_gcs_downloads_the_cleared_route(lose):
    rx = make_receiver()
    _, _, items = upload(rx)
    preds = {
        None: lambda d, m: False,
        "item": lambda d, m: m.get_type() == "MISSION_ITEM_INT" and m.seq == 4,
        "count": lambda d, m: m.get_type() == "MISSION_COUNT",
        "request": lambda d, m: m.get_type() == "MISSION_REQUEST_INT" and m.seq == 2,
    }
    dl = MissionDownloader(target_system=AC_IDS[0], target_component=AC_IDS[1], timeout=0.5)
    net = Net(dl, GCS_IDS, rx, AC_IDS, once(preds[lose]))
    net.run(dl.start(0.0), until=lambda: dl.state is not TransferState.IN_PROGRESS)
    assert dl.done and dl.count == len(items)
    assert all((m.target_system, m.target_component) == GCS_IDS for m in dl.items)
    assert [fields(m) for m in dl.items] == [fields(m) for m in [Wire().carry(AC_IDS, i) for i in rx.mission]]
    assert CODEC.decode(dl.items, now=NOW) == rx.accepted_payload
    assert net.log[-1] == ("c->s", "MISSION_ACK")


def test_download_request_out_of_range():
    rx = make_receiver()
    out = rx.handle(Wire().carry(GCS_IDS, mavlink.MAVLink_mission_request_int_message(2, 191, 0)), 0.0)
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == mavlink.MAV_MISSION_INVALID_SEQUENCE


def test_validator_error_type_sets_ack_result():
    def validator(items):
        raise ClearanceError(1, "frame", mavlink.MAV_MISSION_UNSUPPORTED_FRAME)
    rx = MissionReceiver(own_system=2, own_component=191, validator=validator)
    up, _, _ = upload(rx)
    assert up.failed and up.result == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
