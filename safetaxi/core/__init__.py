"""SAFE-TAXI algorithms, free of I/O.

The centralized half (conflict resolution, minimum-snap references) runs in the
SOC; the local half (D-CBF MPC) runs on each aircraft's companion computer; the
closed-loop simulator and the HIL harness call the same functions.

Frames and units everywhere: ENU, metres, radians (heading from +x/East,
counter-clockwise positive), seconds.
"""
