"""The real companion driving the ArduPilot Rover emulator by RC override (``mavlink-rc:``), in
lockstep: with ``SYSID_MYGCS`` set to the aircraft (the lab's setting) its overrides move the
servo outputs and it taxis; with ArduPilot's default 255 the autopilot drops them silently, the
companion sees no effect on the SERVO_OUTPUT_RAW it reads back and fails safe within a second
of its first refused command."""
from __future__ import annotations

import pytest

from hil.emulators.flight_controller import MODE_MANUAL, FlightControllerEmulator
from hil.rigs.companion_rig import KEY, Rig, start_taxiing
from safetaxi.wire.mavlink.clearance import TaxiClearance, Waypoint

AIRCRAFT = Rig.AIRCRAFT
TRIM = 1500


class RcRig(Rig):
    """The rig with the autopilot emulator as its FC peer, stepped at every tick's time."""

    emu: FlightControllerEmulator

    def tick(self, n: int = 1, before=None) -> None:
        for _ in range(n):
            def both() -> None:
                self.emu.step(self.now())
                self._watch()
                if before is not None:
                    before()
            super().tick(1, both)

    def _watch(self) -> None:
        for m in self.emu.got[self._seen:]:
            if m.get_type() == "RC_CHANNELS_OVERRIDE" and m.chan3_raw not in (0, 65535) and m.chan3_raw > TRIM \
                    and self.first_move is None:
                self.first_move = self.emu.now
        self._seen = len(self.emu.got)


@pytest.mark.parametrize("mygcs, refused", [(AIRCRAFT, False), (255, True)], ids=["SYSID_MYGCS=aircraft",
                                                                                   "SYSID_MYGCS=255"])
def test_rc_override_taken_or_refused_and_noticed(tmp_path, mygcs, refused):
    emu = FlightControllerEmulator(system_id=AIRCRAFT, key=KEY, mode=MODE_MANUAL, armed=True,
                                   params={"SYSID_MYGCS": float(mygcs)}, keep_messages=True)
    rig = None
    try:
        rig = RcRig(tmp_path, overrides={"links": {"actuators": "mavlink-rc:", "fc": f"udpout:127.0.0.1:{emu.port}"}})
        rig.emu, rig.first_move, rig._seen = emu, None, 0
        rig.fc_alive = False  # the emulator is the autopilot
        rig.start()
        rig.tick(50)
        assert rig.state() == 1.0, (rig.soc.nvf("state")[-3:], rig.stderr_text())
        epoch = rig.now()
        start_taxiing(rig, TaxiClearance(AIRCRAFT, 2, epoch, (Waypoint(0, 0, 0.5), Waypoint(4.0, 0, 12.0),
                                                                Waypoint(4.0, 3.0, 21.0))))
        assert rig.tick_until(lambda: rig.first_move is not None, 50), "the companion never commanded motion"
        if refused:
            assert rig.tick_until(lambda: rig.state() == 6.0, 75), rig.soc.nvf("state")[-5:]
            # failsafe within 1 s of the first refused command (+ one 0.1 s state report, one tick)
            assert rig.now() - rig.first_move <= 1.0 + 0.1 + 0.02, rig.now() - rig.first_move
            print(f"\nfailsafe reported {rig.now() - rig.first_move:.2f} s after the first refused command")
            assert emu.stats.rc_refused["sysid"] > 0 and emu.outputs() == (TRIM, TRIM)
            assert any("refuses the RC override" in t for t in rig.soc.texts()), rig.soc.texts()[-5:]
        else:
            rig.tick(75)
            assert rig.state() == 3.0, (rig.soc.nvf("state")[-5:], rig.soc.texts()[-5:])
            assert emu.stats.rc_refused["sysid"] == 0 and emu.outputs()[0] > TRIM
            assert emu.stats.commands and emu.rates_hz["SERVO_OUTPUT_RAW"] == 10.0  # asked by the companion
            assert emu.origin is not None  # the EKF origin, from SET_GPS_GLOBAL_ORIGIN
    finally:
        if rig is not None:
            rig.close()
        emu.close()
