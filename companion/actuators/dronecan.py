"""DroneCAN backend: python-can bus + the ``dronecan`` package's message encoding.

URLs::

    dronecan:virtual:CHANNEL?node=N            python-can "virtual" bus (one process)
    dronecan:udp_multicast:239.74.163.2?node=N python-can udp_multicast (a network
                                               namespace with a multicast route on lo)
    dronecan:socketcan:can0?node=N             real CAN (SocketCAN; not on this machine)

i.e. ``dronecan:<python-can interface>:<channel>?options`` (parsed and checked by
:mod:`safetaxi.wire.actuator_url`). Options: ``node``
(our node id 1..127, required), ``esc`` (ESC index of the motor, default 0),
``actuator`` (actuator id of the rudder servo, default 0), ``priority``
(CAN transfer priority 0 (highest)..31, default 16), ``bitrate`` (passed to
python-can for real interfaces), ``fd`` (0/1, CAN FD frames; default 0).
``bus=`` (an open python-can bus) may be injected instead; it is then *not*
shut down by :meth:`close`.

Each :meth:`~companion.actuators.base.ActuatorBus.send` broadcasts two
messages (DroneCAN message transfers from our node id, extended 29-bit ids):

* ``uavcan.equipment.esc.RawCommand``: ``cmd`` has ``esc + 1`` elements, the
  motor's element ``round(throttle * 8191)`` (int14, 0 = stop, 8191 = full),
  the others 0;
* ``uavcan.equipment.actuator.ArrayCommand``: one ``Command`` with
  ``actuator_id``, ``command_type = COMMAND_TYPE_UNITLESS`` and
  ``command_value = rudder`` (-1..1, +1 = full left; float16 on the wire,
  so ~1e-3 resolution).

Transfer ids count per data type modulo 32. ESCs and servos time out on
their own (ArduPilot's CAN ESCs: ~a few hundred ms): send at the control rate.
``send_safe()`` sends cmd 0 (stop) and rudder 0. Encoding uses the
``dronecan`` package's DSDL types and ``Transfer.to_frames`` only (no
``dronecan.node`` and no threads), so it is deterministic.
"""
from __future__ import annotations

from typing import Any

from companion.actuators.base import ActuatorBus, ActuatorError
from safetaxi.wire.actuator_url import DroneCanNode, DroneCanUrl, parse_actuator_url

__all__ = ["DroneCanActuators", "ESC_MAX"]

ESC_MAX = 8191  # int14 full scale of RawCommand.cmd


class DroneCanActuators(ActuatorBus):
    """Throttle as ESC RawCommand, rudder as actuator ArrayCommand on a python-can bus."""

    scheme = "dronecan"

    def __init__(
        self,
        bus: Any,
        node_id: int,
        *,
        esc_index: int = 0,
        actuator_id: int = 0,
        priority: int = 16,
        canfd: bool = False,
        owns_bus: bool = False,
    ) -> None:
        super().__init__()
        import dronecan  # noqa: F401  (fails early when the package is missing)

        n = DroneCanNode(node_id, esc_index, actuator_id, priority)
        self.bus = bus
        self.node_id = int(n.node_id)
        self.esc_index = int(n.esc_index)
        self.actuator_id = int(n.actuator_id)
        self.priority = int(n.priority)
        self.canfd = bool(canfd)
        self._owns_bus = owns_bus
        self._tid: dict[str, int] = {}
        self.frames_sent = 0

    @classmethod
    def from_url(cls, url: "str | DroneCanUrl", *, bus: Any = None) -> "DroneCanActuators":
        o = parse_actuator_url(url) if isinstance(url, str) else url
        if not isinstance(o, DroneCanUrl):
            raise ValueError(f"actuator URL {str(url)!r}: not a dronecan: URL")
        owns = bus is None
        if bus is None:
            import can

            kw: dict[str, Any] = {}
            if o.bitrate is not None:
                kw["bitrate"] = o.bitrate
            if o.fd:
                kw["fd"] = True
            try:
                bus = can.Bus(interface=o.interface, channel=o.channel, **kw)
            except Exception as e:  # python-can raises CanError / ImportError / OSError
                raise ValueError(f"actuator URL {o.url!r}: cannot open python-can bus: {e}") from e
        n = o.node
        return cls(bus, n.node_id, esc_index=n.esc_index, actuator_id=n.actuator_id, priority=n.priority,
                   canfd=o.fd, owns_bus=owns)

    # ------------------------------------------------------------ messages
    def messages(self, throttle: float, rudder: float) -> tuple[Any, Any]:
        """The two DSDL message objects for a (clamped) command."""
        import dronecan

        cmd = [0] * (self.esc_index + 1)
        cmd[self.esc_index] = int(round(throttle * ESC_MAX))
        esc = dronecan.uavcan.equipment.esc.RawCommand(cmd=cmd)
        act_t = dronecan.uavcan.equipment.actuator
        act = act_t.ArrayCommand(commands=[act_t.Command(
            actuator_id=self.actuator_id, command_type=0,  # COMMAND_TYPE_UNITLESS
            command_value=float(rudder))])
        return esc, act

    def _frames(self, key: str, payload: Any) -> list[Any]:
        from dronecan.transport import Transfer

        tid = self._tid.get(key, 0)
        self._tid[key] = (tid + 1) % 32
        tr = Transfer(transfer_id=tid, source_node_id=self.node_id, payload=payload,
                      transfer_priority=self.priority, canfd=self.canfd)
        return tr.to_frames()

    def _send(self, throttle: float, rudder: float) -> None:
        import can

        esc, act = self.messages(throttle, rudder)
        frames = self._frames("esc", esc) + self._frames("actuator", act)
        try:
            for f in frames:
                self.bus.send(can.Message(arbitration_id=f.message_id, is_extended_id=True,
                                          data=bytes(f.bytes), is_fd=self.canfd))
                self.frames_sent += 1
        except (can.CanError, OSError) as e:
            raise ActuatorError(f"DroneCAN send failed: {e}") from e

    def _close(self) -> None:
        if self._owns_bus:
            try:
                self.bus.shutdown()
            except Exception:
                pass
