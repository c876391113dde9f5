"""MAVLink routing in the real companion process (lockstep rig with a ground station on its
``[links] gcs``): one system -- the autopilot's packets reach the SOC and the GCS re-signed for
their links; the GCS's command to the autopilot reaches it and the ACK comes back to the GCS
only; a GCS's own packets never go to the SOC; unsigned ones go nowhere; taxi commands to the
companion from a GCS: HOLD obeyed, RESUME denied. And the routing rules themselves, pure."""
from __future__ import annotations

import hashlib

import pytest

from hil.rigs.companion_rig import KEY, Peer, Rig, fc_heartbeat
from safetaxi.wire.mavlink.dialect import hold_command, mavlink, resume_command
from safetaxi.wire.mavlink.routing import RoutingTable, resign

AIRCRAFT = Rig.AIRCRAFT
GCS_SYS = 255


def _signed_by(msg, key: bytes) -> bool:
    raw = bytes(msg.get_msgbuf())
    return bool(raw[2] & mavlink.MAVLINK_IFLAG_SIGNED) and hashlib.sha256(key + raw[:-6]).digest()[:6] == raw[-6:]


def test_the_companion_routes_between_fc_soc_and_a_gcs(tmp_path):
    gcs = Peer("gcs", GCS_SYS, mavlink.MAV_COMP_ID_MISSIONPLANNER)
    rig = None
    try:
        rig = Rig(tmp_path, overrides={"links": {"gcs": [f"udpout:127.0.0.1:{gcs.port}"]}})
        rig.start()
        rig.tick(60, before=gcs.drain)
        gcs.drain()
        # the autopilot's heartbeat (component 1 of the aircraft's system) at the SOC and the GCS,
        # signed for each link (their policies verified it; so does this)
        for peer in (rig.soc, gcs):
            hbs = [m for m in peer.of("HEARTBEAT") if (m.get_srcSystem(), m.get_srcComponent()) == (AIRCRAFT, 1)]
            assert hbs and all(_signed_by(m, KEY) for m in hbs), peer.name
            assert hbs[-1].type == fc_heartbeat().type
        # the GCS's command to the autopilot reaches it, its ACK comes back to the GCS only
        fc_n, soc_n, gcs_n = len(rig.fc.got), len(rig.soc.got), len(gcs.got)
        gcs.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
        gcs.send(mavlink.MAVLink_command_long_message(AIRCRAFT, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0))
        rig.tick(2)
        cmds = [m for m in rig.fc.got[fc_n:] if m.get_type() == "COMMAND_LONG"]
        assert len(cmds) == 1 and cmds[0].get_srcSystem() == GCS_SYS and cmds[0].param2 == 4
        rig.fc.send(mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_DO_SET_MODE, 0, 0, 0, GCS_SYS,
                                                        mavlink.MAV_COMP_ID_MISSIONPLANNER))
        rig.tick(2, before=gcs.drain)
        gcs.drain()
        assert [m.command for m in gcs.got[gcs_n:] if m.get_type() == "COMMAND_ACK"] == [mavlink.MAV_CMD_DO_SET_MODE]
        assert not [m for m in rig.soc.got[soc_n:] if m.get_type() == "COMMAND_ACK"]
        # a GCS's own packets reach the autopilot, never the SOC (it tells aircraft apart by system id)
        assert any(m.get_srcSystem() == GCS_SYS for m in rig.fc.got[fc_n:] if m.get_type() == "HEARTBEAT")
        assert not any(m.get_srcSystem() == GCS_SYS for m in rig.soc.got[soc_n:])
        # unsigned: rejected by the companion, routed nowhere
        fc_n = len(rig.fc.got)
        gcs.send_unsigned(mavlink.MAVLink_command_long_message(AIRCRAFT, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        rig.tick(2)
        assert not [m for m in rig.fc.got[fc_n:] if m.get_type() == "COMMAND_LONG"]
        # taxi commands to the companion itself: a GCS may stop it, not resume it
        gcs_n = len(gcs.got)
        gcs.send(hold_command(AIRCRAFT))
        gcs.send(resume_command(AIRCRAFT))
        rig.tick(2, before=gcs.drain)
        gcs.drain()
        acks = [m.result for m in gcs.got[gcs_n:] if m.get_type() == "COMMAND_ACK"]
        assert acks[:2] == [mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED], acks
    finally:
        if rig is not None:
            rig.close()
        gcs.close()


def test_routing_rules():
    rt = RoutingTable(3, 191)
    for link in ("fc", "soc", "gcs0"):
        rt.add_link(link, only_system=3 if link == "soc" else None)

    class M:
        def __init__(self, src, target=None):
            self.src = src
            if target is not None:
                self.target_system, self.target_component = target

        def get_srcSystem(self):
            return self.src[0]

        def get_srcComponent(self):
            return self.src[1]

    assert rt.route("fc", M((3, 1))) == (True, ["soc", "gcs0"])  # broadcast: everywhere else, and here
    assert rt.route("gcs0", M((255, 190))) == (True, ["fc"])  # a GCS's broadcast: not onto the SOC link
    assert rt.route("gcs0", M((255, 190), (3, 1))) == (False, ["fc"])  # to the autopilot only
    assert rt.route("fc", M((3, 1), (255, 190))) == (False, ["gcs0"])  # its answer, to that GCS only
    assert rt.route("soc", M((250, 190), (3, 191))) == (True, [])  # to us
    assert rt.route("soc", M((250, 190), (3, 0))) == (True, ["fc"])  # to every component of ours
    assert rt.route("fc", M((3, 1), (7, 1))) == (False, [])  # to someone never heard: nowhere
    assert rt.route("soc", M((3, 191))) == (False, [])  # our own packet looped back


def test_resign_keeps_the_packet_and_signs_it_for_the_new_link():
    key_a, key_b = hashlib.sha256(b"a").digest(), hashlib.sha256(b"b").digest()
    mav = mavlink.MAVLink(None, 3, 1)
    mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id, mav.signing.timestamp = key_a, True, 2, 5
    raw = bytes(mavlink.MAVLink_heartbeat_message(10, 3, 0, 0, 3, 3).pack(mav))
    out = resign(raw, key_b, 7, 123456)
    assert out[:-13] == raw[:-13] and out[-13] == 7 and int.from_bytes(out[-12:-6], "little") == 123456
    assert hashlib.sha256(key_b + out[:-6]).digest()[:6] == out[-6:]
    plain = bytes(mavlink.MAVLink_heartbeat_message(10, 3, 0, 0, 3, 3).pack(mavlink.MAVLink(None, 3, 1)))
    signed = resign(plain, key_b, 1, 9)
    assert len(signed) == len(plain) + 13 and signed[2] & mavlink.MAVLINK_IFLAG_SIGNED
    with pytest.raises(ValueError):
        resign(bytes(mavlink.MAVLink_heartbeat_message(10, 3, 0, 0, 3, 3).pack(mavlink.MAVLink(None, 3, 1),
                                                                            force_mavlink1=True)), key_b, 1, 1)
    with pytest.raises(ValueError):
        resign(raw[:-1], key_b, 1, 1)
