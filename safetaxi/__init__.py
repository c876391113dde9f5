"""SAFE-TAXI: what every program shares.

* :mod:`safetaxi.core` -- the algorithms of the paper, free of I/O;
* :mod:`safetaxi.wire` -- one codec per wire protocol, used by both of its ends
  (PPM packets, QTM RT frames, the lockstep clock channel, the MAVLink dialect,
  signing, link URLs, the clearance codec and the mission protocol);
* :mod:`safetaxi.files` -- file formats (TOML configurations, scenario files, the
  MCAP flight log, accounts, run results);
* :mod:`safetaxi.clock`, :mod:`safetaxi.constants`, :mod:`safetaxi.threads`.

These import no program. The programs -- :mod:`companion` (one per aircraft) and
:mod:`soc` (the operation center) -- import them and never each other; the HIL
harness :mod:`hil` runs the programs as processes and imports only this layer.
On top sit the tools that drive everything: :mod:`safetaxi.cli` (the ``safetaxi``
command) and :mod:`safetaxi.bench` (the committed benchmarks).

Frames and units everywhere: ENU, metres, radians (heading from +x/East,
counter-clockwise positive), seconds.
"""
