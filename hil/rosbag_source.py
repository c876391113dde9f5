"""Read a ROS 2 rosbag2 MCAP recording of ``geometry_msgs/msg/PoseStamped`` as a mocap source.

The lab records its Qualisys rigid bodies as PoseStamped topics (e.g.
``/cub1/pose``, ``frame_id`` "qualisys", metres, quaternion x, y, z, w). This
module turns such a bag into the timestamped 6D poses the QTM emulator
(:class:`hil.emulators.qtm_server.QtmServer`) publishes:

* body name from the topic: ``/cub1/pose`` -> ``cub1`` (a trailing ``pose``
  component is dropped; ``/tracker`` -> ``tracker``), overridable with
  ``bodies={topic: name}``;
* position metres -> QTM millimetres;
* quaternion (ROS field order x, y, z, w, scalar last) -> rotation matrix
  ``R[row][col]`` (body -> world), normalised; a non-finite or zero
  quaternion, or a non-finite position, gives ``None`` (occluded, as QTM
  streams an untracked body);
* time: the MCAP **log time** (the recorder's receive time) by default, or
  ``time_source="header"`` for ``header.stamp``. Nothing is resampled or
  reordered-away, so the recording's real jitter and dropouts are preserved.

:meth:`RosbagPoses.frames` groups the samples into QTM camera frames (all
bodies seen within ``tolerance_s`` of each other form one frame; a body absent
from a frame is occluded) with a QTM timestamp in microseconds since the first
sample and a strictly increasing frame number derived from time at the nominal
rate (so a dropout also shows as a jump in frame numbers, as in QTM).

Decoding uses ``mcap`` + ``mcap-ros2-support`` (CDR with the ros2msg schema
stored in the bag; no ROS installation needed).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Optional

import numpy as np

__all__ = [
    "POSE_STAMPED",
    "PoseSample",
    "ReplayFrame",
    "RosbagPoses",
    "body_from_topic",
    "quaternion_to_matrix",
    "read_rosbag_poses",
]

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


def body_from_topic(topic: str) -> str:
    """Rigid-body name from a pose topic: ``/cub1/pose`` -> ``cub1``."""
    parts = [p for p in topic.strip().split("/") if p]
    if not parts:
        raise ValueError(f"cannot derive a body name from topic {topic!r}")
    if len(parts) > 1 and parts[-1].lower() in ("pose", "pose_stamped", "mocap_pose"):
        parts = parts[:-1]
    return "/".join(parts)


def quaternion_to_matrix(x: float, y: float, z: float, w: float) -> Optional[np.ndarray]:
    """Unit quaternion (scalar last) -> 3x3 rotation (body -> world); ``None`` if invalid."""
    q = np.array([x, y, z, w], dtype=float)
    if not np.all(np.isfinite(q)):
        return None
    n = float(np.linalg.norm(q))
    if not n > 1e-9:
        return None
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True)
class PoseSample:
    """One recorded pose of one body."""

    body: str
    topic: str
    t_ns: int  # the chosen time (log time by default), ns since the Unix epoch
    log_time_ns: int
    stamp_ns: int  # header.stamp
    position_mm: Optional[np.ndarray]  # (3,), None if not finite
    rotation: Optional[np.ndarray]  # (3, 3), None if the quaternion is invalid
    frame_id: str = ""

    @property
    def pose(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """``(position_mm, rotation)`` for :meth:`QtmServer.publish`, ``None`` if occluded."""
        if self.position_mm is None or self.rotation is None:
            return None
        return (self.position_mm, self.rotation)


@dataclass(frozen=True)
class ReplayFrame:
    """One QTM camera frame to publish."""

    frame_number: int
    timestamp_us: int  # since the first sample of the recording
    t: float  # same, seconds (exact, from ns)
    poses: dict  # body -> (position_mm, rotation) or None (occluded)


@dataclass
class RosbagPoses:
    """PoseStamped samples of one bag, in time order (see module docstring)."""

    path: str
    bodies: list[str]
    samples: list[PoseSample]
    topics: dict[str, str] = field(default_factory=dict)  # topic -> body
    time_source: str = "log"

    @property
    def t0_ns(self) -> int:
        if not self.samples:
            raise ValueError(f"{self.path}: no pose samples")
        return self.samples[0].t_ns

    @property
    def duration_s(self) -> float:
        return (self.samples[-1].t_ns - self.t0_ns) / 1e9 if self.samples else 0.0

    def of_body(self, body: str) -> list[PoseSample]:
        return [s for s in self.samples if s.body == body]

    def times_s(self, body: str) -> np.ndarray:
        """Sample times (s since the first sample of the bag) of ``body``."""
        t0 = self.t0_ns
        return np.array([(s.t_ns - t0) / 1e9 for s in self.of_body(body)])

    def gaps(self, body: str, longer_than_s: float = 0.05) -> list[tuple[float, float]]:
        """``(t_start_s, gap_s)`` of every interval between valid samples longer than given."""
        t0 = self.t0_ns
        ts = [(s.t_ns - t0) / 1e9 for s in self.of_body(body) if s.pose is not None]
        return [(a, b - a) for a, b in zip(ts, ts[1:]) if b - a > longer_than_s]

    def horizontal_speed(self, body: str) -> tuple[np.ndarray, np.ndarray]:
        """``(t_mid_s, |v_xy| m/s)`` by finite differences of consecutive valid samples."""
        t0 = self.t0_ns
        valid = [s for s in self.of_body(body) if s.pose is not None]
        t = np.array([(s.t_ns - t0) / 1e9 for s in valid])
        xy = np.array([s.position_mm[:2] / 1000.0 for s in valid]).reshape(-1, 2)
        if len(t) < 2:
            return np.zeros(0), np.zeros(0)
        dt = np.diff(t)
        v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / dt
        return 0.5 * (t[1:] + t[:-1]), v

    def nominal_rate_hz(self) -> float:
        """Median sample rate over all bodies (100 Hz if it cannot be estimated)."""
        rates = []
        for b in self.bodies:
            ts = self.times_s(b)
            if len(ts) > 2:
                d = np.median(np.diff(ts))
                if d > 0:
                    rates.append(1.0 / d)
        return float(np.median(rates)) if rates else 100.0

    def frames(self, *, tolerance_s: Optional[float] = None,
               rate_hz: Optional[float] = None) -> list[ReplayFrame]:
        """Group samples into QTM frames (see module docstring).

        ``tolerance_s``: samples of different bodies within this of a frame's
        first sample join that frame (default: 0.4 of the nominal period).
        ``rate_hz``: the nominal rate used for frame numbers (default: estimated).
        """
        if not self.samples:
            return []
        rate = float(rate_hz) if rate_hz else self.nominal_rate_hz()
        tol_ns = int(round((0.4 / rate if tolerance_s is None else tolerance_s) * 1e9))
        t0 = self.t0_ns
        groups: list[list[PoseSample]] = []
        for s in self.samples:
            g = groups[-1] if groups else None
            if (g is not None and s.t_ns - g[0].t_ns <= tol_ns
                    and all(o.body != s.body for o in g)):
                g.append(s)
            else:
                groups.append([s])
        out: list[ReplayFrame] = []
        last_fn = 0
        for g in groups:
            dt_ns = g[0].t_ns - t0
            fn = max(last_fn + 1, int(round(dt_ns / 1e9 * rate)) + 1)
            last_fn = fn
            poses = {b: None for b in self.bodies}
            for s in g:
                poses[s.body] = s.pose
            out.append(ReplayFrame(fn, int(round(dt_ns / 1e3)), dt_ns / 1e9, poses))
        return out


def _stamp_ns(header) -> int:
    st = getattr(header, "stamp", None)
    if st is None:
        return 0
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def read_rosbag_poses(
    path: str | Path,
    topics: Optional[Iterable[str]] = None,
    *,
    bodies: Optional[Mapping[str, str]] = None,
    time_source: str = "log",
    start_s: float = 0.0,
    end_s: Optional[float] = None,
) -> RosbagPoses:
    """Read the PoseStamped topics of a rosbag2 MCAP (see module docstring).

    ``topics``: which topics (default: every PoseStamped channel). ``bodies``:
    topic -> body-name overrides. ``start_s``/``end_s``: a window relative to
    the first pose sample (half-open), on the chosen time.
    """
    if time_source not in ("log", "header"):
        raise ValueError(f"time_source must be 'log' or 'header', got {time_source!r}")
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = str(path)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        if summary is None:
            raise ValueError(f"{path}: MCAP file has no summary section")
        pose_topics = sorted({
            ch.topic for ch in summary.channels.values()
            if ch.schema_id in summary.schemas
            and summary.schemas[ch.schema_id].name == POSE_STAMPED
        })
        if topics is None:
            wanted = pose_topics
        else:
            wanted = list(dict.fromkeys(topics))
            bad = [t for t in wanted if t not in pose_topics]
            if bad:
                raise ValueError(f"{path}: not PoseStamped topics in this bag: {bad} "
                                 f"(PoseStamped topics: {pose_topics})")
        if not wanted:
            raise ValueError(f"{path}: no {POSE_STAMPED} topic in this bag")
        names = {t: (bodies or {}).get(t) or body_from_topic(t) for t in wanted}
        if len(set(names.values())) != len(names):
            raise ValueError(f"{path}: topics map to duplicate body names: {names}")
        samples: list[PoseSample] = []
        for _schema, channel, message, msg in reader.iter_decoded_messages(
                topics=wanted, log_time_order=True):
            p, o = msg.pose.position, msg.pose.orientation
            pos = np.array([p.x, p.y, p.z], dtype=float) * 1000.0
            stamp = _stamp_ns(msg.header)
            t_ns = int(message.log_time) if time_source == "log" else stamp
            samples.append(PoseSample(
                body=names[channel.topic], topic=channel.topic, t_ns=t_ns,
                log_time_ns=int(message.log_time), stamp_ns=stamp,
                position_mm=pos if np.all(np.isfinite(pos)) else None,
                rotation=quaternion_to_matrix(o.x, o.y, o.z, o.w),
                frame_id=str(getattr(msg.header, "frame_id", "")),
            ))
    # stable sort: header stamps may be out of log order
    samples.sort(key=lambda s: s.t_ns)
    if samples and (start_s > 0 or end_s is not None):
        t0 = samples[0].t_ns
        lo = t0 + int(round(start_s * 1e9))
        hi = None if end_s is None else t0 + int(round(end_s * 1e9))
        samples = [s for s in samples if s.t_ns >= lo and (hi is None or s.t_ns < hi)]
    return RosbagPoses(path, list(names.values()), samples, names, time_source)
