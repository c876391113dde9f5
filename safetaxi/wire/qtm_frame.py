"""Pure codec for the Qualisys QTM RT protocol's packets (little-endian; no I/O).

Used by the HIL QTM server emulator (:mod:`hil.emulators.qtm_server`) to build
what a real QTM sends, and usable by the companion to decode recorded packets.
The field layout follows QTM's RT protocol and matches how Qualisys' Python SDK
``qtm-rt`` 3.1.0 parses it (``qtm_rt/packet.py``, ``qtm_rt/receiver.py``).

Packet framing (both directions)::

    uint32 size   (whole packet, header included)
    uint32 type   (PacketType)
    payload       (size - 8 bytes)

Command, error and XML payloads are ASCII text terminated by one NUL byte; an
event payload is one byte (Event); a "no more data" packet has no payload.

Data packet payload::

    int64  timestamp     microseconds (qtm-rt unpacks it as signed "<q"; QTM's
                         docs call it a 64-bit integer; values here are >= 0)
    uint32 frame number
    uint32 component count
    components...

Each component::

    uint32 component size (this 8-byte header included)
    uint32 component type (ComponentType)
    component data

6D (type 5) and 6D-with-residual (type 11) component data::

    int32 body count, int16 2D drop rate, int16 2D out-of-sync rate
    per body: float32 x, y, z            position, millimetres, QTM global frame
              float32 m[9]               rotation matrix, see below
              float32 residual           (6DRes only), millimetres

Rotation matrix order. QTM sends the nine elements in *column-major* order:
``m = [R00, R10, R20, R01, R11, R21, R02, R12, R22]``, where ``R`` (rows =
global axes, columns = body axes) maps body coordinates into QTM's global
frame (``p_global = R @ p_body + t``). ``qtm-rt`` hands these nine floats over
untouched as ``RT6DBodyRotation.matrix``; Qualisys' own drone SDK (qfly)
rebuilds the matrix as ``[[m0, m3, m6], [m1, m4, m7], [m2, m5, m8]]``, i.e.
``R = np.array(matrix).reshape(3, 3).T`` (equivalently ``reshape((3, 3),
order="F")``). Use :func:`rotation_from_qtm` / :func:`rotation_to_qtm`.

Occlusion: a body that is not tracked in a frame is still listed (the body
count is the number of bodies defined in the 6D settings, in their XML order)
and all its floats (position, matrix, residual) are NaN.
"""
from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from typing import Iterable, Mapping, Optional, Sequence, Union
from xml.sax.saxutils import escape

DEFAULT_PORT = 22223  # QTM's little-endian RT port (22222 is the legacy/big-endian base port)
DEFAULT_VERSION = "1.25"
MIN_VERSION = (1, 8)  # qtm-rt supports 1.8 and later
MAX_VERSION = (1, 26)


class PacketType(enum.IntEnum):
    ERROR = 0
    COMMAND = 1
    XML = 2
    DATA = 3
    NO_MORE_DATA = 4
    C3D_FILE = 5
    EVENT = 6
    DISCOVER = 7
    QTM_FILE = 8
    NONE = 9


class ComponentType(enum.IntEnum):
    C3D = 1
    C3D_NO_LABELS = 2
    ANALOG = 3
    FORCE = 4
    C6D = 5
    C6D_EULER = 6
    C2D = 7
    C2D_LIN = 8
    C3D_RES = 9
    C3D_NO_LABELS_RES = 10
    C6D_RES = 11
    C6D_EULER_RES = 12
    ANALOG_SINGLE = 13
    IMAGE = 14
    FORCE_SINGLE = 15
    GAZE_VECTOR = 16
    TIMECODE = 17
    SKELETON = 18
    EYE_TRACKER = 19


class Event(enum.IntEnum):
    CONNECTED = 1
    CONNECTION_CLOSED = 2
    CAPTURE_STARTED = 3
    CAPTURE_STOPPED = 4
    CALIBRATION_STARTED = 6
    CALIBRATION_STOPPED = 7
    RT_FROM_FILE_STARTED = 8
    RT_FROM_FILE_STOPPED = 9
    WAITING_FOR_TRIGGER = 10
    CAMERA_SETTINGS_CHANGED = 11
    QTM_SHUTTING_DOWN = 12
    CAPTURE_SAVED = 13


#: Component names as used in "streamframes"/"getcurrentframe" commands -> type.
#: Only the 6D components are produced by this codec / the emulator.
COMPONENT_NAMES = {"6d": ComponentType.C6D, "6dres": ComponentType.C6D_RES}
#: Names the protocol knows but the emulator does not produce.
KNOWN_UNSUPPORTED_COMPONENTS = frozenset(
    {
        "2d", "2dlin", "3d", "3dres", "3dnolabels", "3dnolabelsres", "analog",
        "analogsingle", "force", "forcesingle", "6deuler", "6deulerres",
        "gazevector", "eyetracker", "image", "timecode", "skeleton", "skeleton:global",
    }
)

WELCOME_MESSAGE = "QTM RT Interface connected"

HEADER = struct.Struct("<II")
DATA_HEADER = struct.Struct("<qII")
COMPONENT_HEADER = struct.Struct("<II")
SIXD_HEADER = struct.Struct("<ihh")
SIXD_BODY = struct.Struct("<3f9f")
SIXD_RES_BODY = struct.Struct("<3f9ff")

MAX_PACKET_SIZE = 16 * 1024 * 1024  # sanity bound for the streaming reader

NAN = float("nan")

Position = Sequence[float]
Rotation = Union[Sequence[Sequence[float]], Sequence[float]]


# ------------------------------------------------------------------ framing
def encode_packet(packet_type: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), int(packet_type)) + payload


def _text(s: str) -> bytes:
    return s.encode("utf-8") + b"\0"


def encode_command(text: str) -> bytes:
    """A command packet (client -> server commands and server -> client replies)."""
    return encode_packet(PacketType.COMMAND, _text(text))


def encode_error(text: str) -> bytes:
    return encode_packet(PacketType.ERROR, _text(text))


def encode_xml(text: str) -> bytes:
    return encode_packet(PacketType.XML, _text(text))


def encode_event(event: int) -> bytes:
    return encode_packet(PacketType.EVENT, bytes([int(event)]))


def encode_no_more_data() -> bytes:
    return encode_packet(PacketType.NO_MORE_DATA)


def decode_text(payload: bytes) -> str:
    """Text of a command/error/XML payload (strips the NUL terminator)."""
    return payload.split(b"\0", 1)[0].decode("utf-8", errors="replace")


class PacketReader:
    """Streaming splitter of a byte stream into ``(type, payload)`` packets.

    ``feed`` raises ``ValueError`` on an impossible header (size < 8 or above
    ``MAX_PACKET_SIZE``): TCP cannot be resynchronised after that, the caller
    should report an error and drop the connection.
    """

    def __init__(self, max_size: int = MAX_PACKET_SIZE) -> None:
        self._buf = bytearray()
        self._max = max_size

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buf += data
        out: list[tuple[int, bytes]] = []
        while len(self._buf) >= HEADER.size:
            size, ptype = HEADER.unpack_from(self._buf, 0)
            if size < HEADER.size or size > self._max:
                raise ValueError(f"bad packet size {size}")
            if len(self._buf) < size:
                break
            out.append((ptype, bytes(self._buf[HEADER.size:size])))
            del self._buf[:size]
        return out


# ------------------------------------------------------------------ rotations
def rotation_to_qtm(rotation: Rotation) -> tuple[float, ...]:
    """3x3 matrix ``R[row][col]`` -> QTM's 9 wire floats (column-major).

    A flat 9-sequence is taken as already in QTM wire order (as found in
    ``qtm_rt``'s ``RT6DBodyRotation.matrix``) and passed through.
    """
    rows = [list(r) for r in rotation] if _is_nested(rotation) else None
    if rows is None:
        flat = tuple(float(x) for x in rotation)  # type: ignore[union-attr]
        if len(flat) != 9:
            raise ValueError(f"rotation must be 3x3 or 9 floats, got {len(flat)} values")
        return flat
    if len(rows) != 3 or any(len(r) != 3 for r in rows):
        raise ValueError("rotation must be a 3x3 matrix")
    return tuple(float(rows[r][c]) for c in range(3) for r in range(3))


def rotation_from_qtm(matrix9: Sequence[float]) -> tuple[tuple[float, float, float], ...]:
    """QTM's 9 wire floats (column-major) -> 3x3 matrix as row tuples ``R[row][col]``."""
    m = tuple(float(x) for x in matrix9)
    if len(m) != 9:
        raise ValueError(f"expected 9 floats, got {len(m)}")
    return tuple(tuple(m[c * 3 + r] for c in range(3)) for r in range(3))  # type: ignore[return-value]


def _is_nested(x: object) -> bool:
    try:
        first = x[0]  # type: ignore[index]
    except (TypeError, IndexError, KeyError):
        return False
    try:
        len(first)  # type: ignore[arg-type]
    except TypeError:
        return False
    return True


# ------------------------------------------------------------------ 6D bodies
@dataclass(frozen=True)
class Body6D:
    """One body in a 6D component: position (mm), 9 wire floats, residual (mm)."""

    position: tuple[float, float, float]
    matrix: tuple[float, ...]  # QTM wire order (column-major)
    residual: float = 0.0

    @property
    def occluded(self) -> bool:
        return any(math.isnan(v) for v in self.position)

    @property
    def rotation(self) -> tuple[tuple[float, float, float], ...]:
        return rotation_from_qtm(self.matrix)


OCCLUDED = Body6D((NAN, NAN, NAN), (NAN,) * 9, NAN)

#: A pose as given to the emulator: ``(position_mm, rotation)`` or
#: ``(position_mm, rotation, residual_mm)``, or ``None`` for occluded.
PoseInput = Optional[Sequence]


def body_from_pose(pose: PoseInput) -> Body6D:
    """Convert ``None`` / ``(pos_mm, R)`` / ``(pos_mm, R, residual)`` to a :class:`Body6D`."""
    if pose is None:
        return OCCLUDED
    if isinstance(pose, Body6D):
        return pose
    if len(pose) not in (2, 3):
        raise ValueError("pose must be (position_mm, rotation[, residual]) or None")
    pos = tuple(float(v) for v in pose[0])
    if len(pos) != 3:
        raise ValueError(f"position must have 3 elements, got {len(pos)}")
    residual = float(pose[2]) if len(pose) == 3 else 0.0
    return Body6D(pos, rotation_to_qtm(pose[1]), residual)  # type: ignore[arg-type]


def bodies_from_poses(body_names: Sequence[str], poses: Mapping[str, PoseInput]) -> list[Body6D]:
    """Bodies in ``body_names`` order; a body missing from ``poses`` is occluded."""
    unknown = set(poses) - set(body_names)
    if unknown:
        raise ValueError(f"unknown body name(s): {sorted(unknown)}; defined: {list(body_names)}")
    return [body_from_pose(poses.get(name)) for name in body_names]


def encode_6d_component(
    bodies: Sequence[Body6D],
    *,
    residual: bool = False,
    drop_rate: int = 0,
    out_of_sync_rate: int = 0,
) -> bytes:
    """A complete 6D (or 6DRes when ``residual``) component, header included."""
    ctype = ComponentType.C6D_RES if residual else ComponentType.C6D
    parts = [SIXD_HEADER.pack(len(bodies), drop_rate, out_of_sync_rate)]
    for b in bodies:
        if residual:
            parts.append(SIXD_RES_BODY.pack(*b.position, *b.matrix, b.residual))
        else:
            parts.append(SIXD_BODY.pack(*b.position, *b.matrix))
    data = b"".join(parts)
    return COMPONENT_HEADER.pack(COMPONENT_HEADER.size + len(data), ctype) + data


def encode_data_packet(timestamp_us: int, frame_number: int, components: Iterable[bytes]) -> bytes:
    """A complete data packet (type 3) from encoded components."""
    comps = list(components)
    ts = int(timestamp_us)
    fn = int(frame_number)
    if not 0 <= ts < 2**63:
        raise ValueError(f"timestamp_us {ts} out of range 0..2^63-1")
    if not 0 <= fn < 2**32:
        raise ValueError(f"frame_number {fn} out of range for uint32")
    payload = DATA_HEADER.pack(ts, fn, len(comps)) + b"".join(comps)
    return encode_packet(PacketType.DATA, payload)


def encode_6d_frame(
    timestamp_us: int,
    frame_number: int,
    bodies: Sequence[Body6D],
    components: Sequence[int] = (ComponentType.C6D,),
) -> bytes:
    """A data packet with the requested 6D components (types 5 and/or 11), in the given order."""
    comps = []
    for c in components:
        if c == ComponentType.C6D:
            comps.append(encode_6d_component(bodies, residual=False))
        elif c == ComponentType.C6D_RES:
            comps.append(encode_6d_component(bodies, residual=True))
        else:
            raise ValueError(f"component type {c} is not produced by this codec")
    return encode_data_packet(timestamp_us, frame_number, comps)


@dataclass(frozen=True)
class DataFrame:
    timestamp_us: int
    frame_number: int
    components: dict  # ComponentType -> list[Body6D] (6D kinds) or raw bytes (others)


def decode_data_payload(payload: bytes) -> DataFrame:
    """Decode a data packet's payload (after the 8-byte packet header)."""
    ts, fn, count = DATA_HEADER.unpack_from(payload, 0)
    pos = DATA_HEADER.size
    comps: dict = {}
    for _ in range(count):
        csize, ctype = COMPONENT_HEADER.unpack_from(payload, pos)
        if csize < COMPONENT_HEADER.size or pos + csize > len(payload):
            raise ValueError(f"bad component size {csize}")
        body = payload[pos + COMPONENT_HEADER.size : pos + csize]
        if ctype in (ComponentType.C6D, ComponentType.C6D_RES):
            n, _drop, _oos = SIXD_HEADER.unpack_from(body, 0)
            st = SIXD_RES_BODY if ctype == ComponentType.C6D_RES else SIXD_BODY
            bodies = []
            for i in range(n):
                vals = st.unpack_from(body, SIXD_HEADER.size + i * st.size)
                res = vals[12] if ctype == ComponentType.C6D_RES else 0.0
                bodies.append(Body6D(tuple(vals[0:3]), tuple(vals[3:12]), res))  # type: ignore[arg-type]
            comps[ComponentType(ctype)] = bodies
        else:
            comps[ctype] = body
        pos += csize
    return DataFrame(ts, fn, comps)


# ------------------------------------------------------------------ XML
def parameters_xml(
    body_names: Sequence[str],
    *,
    frequency_hz: float = 100.0,
    include_general: bool = False,
    include_6d: bool = True,
    version: str = DEFAULT_VERSION,
) -> str:
    """A QTM-style parameters document.

    Layout as QTM (RT protocol 1.21+) returns it: root ``QTM_Parameters_Ver_x.yy``
    with a ``The_6D`` child holding one ``Body`` element per rigid body, whose
    ``Name`` is the body name. Clients find the names with
    ``ET.fromstring(xml).findall("*/Body/Name")``; the order of the bodies is
    the order of the bodies in every 6D component.
    """
    parts = [f"<QTM_Parameters_Ver_{version}>"]
    if include_general:
        parts.append(
            "<General>"
            f"<Frequency>{frequency_hz:g}</Frequency>"
            "<Capture_Time>3600</Capture_Time>"
            "<Start_On_External_Trigger>False</Start_On_External_Trigger>"
            "<Camera_System><Type>Emulated</Type></Camera_System>"
            "</General>"
        )
    if include_6d:
        parts.append("<The_6D>")
        parts.append(f"<Bodies>{len(body_names)}</Bodies>")
        for i, name in enumerate(body_names):
            r, g, b = (37 * i) % 256, (101 * i + 80) % 256, (53 * i + 160) % 256
            parts.append(
                "<Body>"
                f"<Name>{escape(name)}</Name>"
                "<Enabled>true</Enabled>"
                f'<Color R="{r}" G="{g}" B="{b}"/>'
                "<MaximumResidual>10</MaximumResidual>"
                "<MinimumMarkersInBody>3</MinimumMarkersInBody>"
                "<Points></Points>"
                "</Body>"
            )
        parts.append("</The_6D>")
    parts.append(f"</QTM_Parameters_Ver_{version}>")
    return "".join(parts)
