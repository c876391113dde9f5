"""Wire protocols, one codec each, used by both ends of the wire.

* :mod:`.ppm` -- the Arduino PPM converter's serial packets (TAERM);
* :mod:`.qtm_frame` -- QTM RT protocol packets (6D / 6DRes frames, XML parameters);
* :mod:`.lockstep` -- the lockstep clock channel (TICK / DONE), its follower and its driver;
* :mod:`.mavlink` -- the MAVLink dialect and taxi-state codes, link URLs, signing,
  the clearance codec and the mission protocol.
"""
