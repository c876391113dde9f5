"""Well-known constants, in one place: what the programs, the harness and the tests agree on.

Times are integer microseconds where they go on the wire (the lockstep channel),
positions geodetic degrees and metres.
"""
from __future__ import annotations

#: Simulation start of every lockstep run, on the Unix time scale (2023-11-14 22:13:20 UTC):
#: fixed, so a run is reproducible and a clearance's absolute slot times mean the same in
#: every run (the lockstep channel carries Unix-scale times, ``safetaxi.wire.lockstep``).
SIM_START_US = 1_700_000_000_000_000

#: The HIL harness's lockstep tick: 100 Hz, the plants' step, one QTM frame at the default
#: camera rate, and a tenth of the companions' 0.1 s control period.
HIL_TICK_US = 10_000

#: The process-test rig's tick (``hil.rigs.companion_rig``): 50 Hz, one mocap frame each;
#: twice the harness's, so a process test covers a second in 50 round trips.
RIG_TICK_US = 20_000

#: The routing modes of :func:`safetaxi.core.taxi_routing.plan_routes`, as a scenario's
#: ``[scenario] routing`` names them.
ROUTING_MODES = ("shortest", "conflict_aware")

#: The SOC's MAVLink system id unless configured otherwise (its clearance service is
#: component 190, MAV_COMP_ID_MISSIONPLANNER): the companion's ``[links] soc_system_id``
#: and the SOC's ``[soc] system_id`` default to it.
SOC_SYSTEM_ID = 250

#: The geodetic origin (lat deg, lon deg, ellipsoidal height m) of the ENU frame of the HIL
#: runs and the examples: Purdue University Airport (KLAF), where the paper's lab is.
LAB_ORIGIN = (40.4237, -86.9212, 180.0)

#: The largest |east| or |north| (m) of any point in a file (scenario, airport, map box):
#: an airport's size, so a typo (a missing decimal point) is an error, not a 100 km route.
COORD_MAX_M = 10_000.0

#: The greatest taxi speed (m/s) any file may give (an aircraft's speed, the controller's
#: v_max): a reported speed above it is physically impossible for these aircraft and refused.
TAXI_SPEED_MAX_M_S = 10.0

#: The most aircraft of one scenario, airport layout or SOC (the paper has 4, the SOC
#: benchmark 50): bounds the planner's and the simulator's work per run.
MAX_AIRCRAFT = 100

#: The most work one simulated run may be: aircraft x control steps (max_time / dt) x MPC
#: horizon. The paper scenario is 4 x 600 x 15 = 36,000; this bound (~1,000 x that) keeps a
#: run of the 2-core machine under about half an hour, so a typo cannot ask for days.
MAX_RUN_WORK = 30_000_000
