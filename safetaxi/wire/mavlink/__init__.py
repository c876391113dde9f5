"""MAVLink foundations shared by the companion program and the SOC.

* :mod:`.dialect` -- pymavlink with MAVLink 2, component ids, the taxi command set;
* :mod:`.url` -- MAVSDK-style link URLs -> pymavlink connection strings;
* :mod:`.signing` -- MAVLink 2 signing policy (keys, persisted timestamps, whitelist, stats);
* :mod:`.clearance` -- the taxi clearance <-> mission items codec;
* :mod:`.mission_transfer` -- pure mission-protocol state machines.

Everything here is pure logic over pymavlink message objects except
:meth:`.url.LinkUrl.open` and :meth:`.signing.SigningPolicy.attach`, which
touch a real connection.
"""
from . import dialect  # noqa: F401  (sets MAVLINK20 before anything imports pymavlink)
