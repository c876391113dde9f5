"""Route geometry and ETA-based slots (SAFE-TAXI Sec. III-B inputs).

A route is the polyline through an aircraft's waypoints (ENU, m). The ETA at
arc length s assumes the aircraft leaves at rest (or at ``v0``), accelerates at
``accel`` (m/s^2) to its operating speed and holds it; from rest:

    eta(s) = t0 + s / speed + speed / (2 accel)     (s >= speed^2 / (2 accel))
    eta(s) = t0 + sqrt(2 s / accel)                 (otherwise)

An intersection's conflict zone is the disc (center, radius); the slot
[T~in, T~out] is the ETA of the route's first entry into and first exit from it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np


@dataclass(frozen=True)
class Route:
    points: np.ndarray  # (K, 2)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError("a route needs at least two [x, y] waypoints")
        if np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= 1e-9):
            raise ValueError("consecutive waypoints must be distinct")
        object.__setattr__(self, "points", pts)

    @cached_property  # the points never change after construction
    def arclength(self) -> np.ndarray:
        """Cumulative arc length at each waypoint (K,)."""
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))])

    @cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        """The bounding box of the waypoints (x_min, y_min, x_max, y_max)."""
        lo, hi = self.points.min(axis=0), self.points.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @property
    def length(self) -> float:
        return float(self.arclength[-1])

    def point_at(self, s: float) -> np.ndarray:
        return self.points_on(np.array([float(s)]))[0]

    def points_on(self, s: np.ndarray) -> np.ndarray:
        """Positions at arc lengths s (clamped to the route) -> (len(s), 2), each on its segment
        from the segment's start (as :meth:`point_at`; :meth:`points_at` interpolates per axis)."""
        cum = self.arclength
        s = np.clip(np.asarray(s, dtype=float), 0.0, cum[-1])
        i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2)
        frac = (s - cum[i]) / (cum[i + 1] - cum[i])
        return self.points[i] + frac[:, None] * (self.points[i + 1] - self.points[i])

    def points_at(self, s: np.ndarray) -> np.ndarray:
        """Positions at arc lengths s (clamped to the route) -> (len(s), 2)."""
        cum = self.arclength
        s = np.clip(np.asarray(s, dtype=float), 0.0, cum[-1])
        return np.column_stack([np.interp(s, cum, self.points[:, 0]), np.interp(s, cum, self.points[:, 1])])

    def headings_at(self, s: np.ndarray) -> np.ndarray:
        """Tangent heading (rad, unwrapped) at arc lengths s, interpolated between segment midpoints."""
        cum = self.arclength
        d = np.diff(self.points, axis=0)
        seg_heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        mid = 0.5 * (cum[:-1] + cum[1:])
        return np.interp(np.asarray(s, dtype=float), mid, seg_heading)

    def project(self, p: np.ndarray) -> float:
        """Arc length of the closest point of the route to p."""
        best_d, best_s = np.inf, 0.0
        cum = self.arclength
        for i in range(len(self.points) - 1):
            a, b = self.points[i], self.points[i + 1]
            ab = b - a
            f = float(np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0.0, 1.0))
            d = float(np.linalg.norm(a + f * ab - p))
            if d < best_d:
                best_d, best_s = d, cum[i] + f * (cum[i + 1] - cum[i])
        return best_s

    def rounded(self, radius: float, step: float = 0.1) -> "Route":
        """The route with every corner replaced by a circular arc of ``radius`` (m), sampled every ``step``.

        A global planner's polyline has corners no taxiing aircraft can follow
        (its turn radius is at least L / tan(phi_max)); polynomials through the
        sharp corner also ring, and at low reference speeds that ringing swings
        the reference heading. Arcs are shrunk where segments are too short.
        """
        pts = self.points
        out = [pts[0]]
        xy = pts.tolist()  # the corners' geometry in floats: numpy's per-call cost is most of it
        for k in range(1, len(pts) - 1):
            (ax, ay), (bx, by), (cx, cy) = xy[k - 1], xy[k], xy[k + 1]
            ex, ey, fx, fy = bx - ax, by - ay, cx - bx, cy - by
            n1, n2 = math.sqrt(ex * ex + ey * ey), math.sqrt(fx * fx + fy * fy)
            u1x, u1y, u2x, u2y = ex / n1, ey / n1, fx / n2, fy / n2
            turn = float(np.arctan2(u1x * u2y - u1y * u2x, u1x * u2x + u1y * u2y))
            if abs(turn) < 1e-6:
                out.append(pts[k])
                continue
            half = float(np.tan(abs(turn) / 2))
            r = min(radius, 0.5 * min(n1, n2) / half)
            tangent = r * half
            start = np.array([bx - tangent * u1x, by - tangent * u1y])
            sign = 1.0 if turn > 0 else -1.0
            centre = start + r * np.array([sign * -u1y, sign * u1x])
            n_arc = max(2, int(math.ceil(r * abs(turn) / step)))
            ang = np.linspace(0.0, 1.0, n_arc + 1) * turn
            cos, sin = np.cos(ang), np.sin(ang)
            rot = np.stack([np.stack([cos, -sin], axis=-1), np.stack([sin, cos], axis=-1)], axis=1)  # (n, 2, 2)
            out.extend(centre + rot @ (start - centre))
        out.append(pts[-1])
        arr = np.array(out)
        gaps = np.diff(arr, axis=0)
        if np.all(np.sqrt(gaps[:, 0] * gaps[:, 0] + gaps[:, 1] * gaps[:, 1]) > 2e-6):
            return Route(arr)  # no point repeats the one before it (well clear of the test below)
        cleaned = [out[0]]
        for p in out[1:]:
            if np.linalg.norm(p - cleaned[-1]) > 1e-6:
                cleaned.append(p)
        return Route(np.array(cleaned))

    def between(self, s0: float, s1: float) -> "Route":
        """The part of the route from arc length s0 to s1."""
        cum = self.arclength
        inner = [p for p, s in zip(self.points, cum) if s0 + 1e-6 < s < s1 - 1e-6]
        return Route(np.array([self.point_at(s0), *inner, self.point_at(s1)]))

    def zone_crossing(self, center: np.ndarray, radius: float) -> tuple[float, float] | None:
        """Arc lengths (s_in, s_out) of the first entry into and exit from a disc, or None."""
        c = np.asarray(center, dtype=float)
        x0, y0, x1, y1 = self.bounds
        if c[0] < x0 - radius or c[0] > x1 + radius or c[1] < y0 - radius or c[1] > y1 + radius:
            return None  # the disc does not reach the route's box (most zones of a layout)
        cum = self.arclength
        a, d = self.points[:-1], np.diff(self.points, axis=0)
        ac = a - c
        # |a + f d - c|^2 = radius^2, f in [0, 1], for every segment at once; only the segments
        # that reach the disc are walked, in order
        qa = np.einsum("ij,ij->i", d, d)
        qb = 2.0 * np.einsum("ij,ij->i", d, ac)
        qc = np.einsum("ij,ij->i", ac, ac) - radius * radius
        disc = qb * qb - 4.0 * qa * qc
        if not np.any(disc >= 0):  # no segment's line reaches the disc: no root below
            return None
        s_in = 0.0 if qc[0] <= 0.0 else None
        # the segments with a root on the segment itself (f in [0, 1], as computed below): only
        # they can enter or leave the disc
        root = np.sqrt(np.maximum(disc, 0.0))
        f_lo, f_hi = (-qb - root) / (2 * qa), (-qb + root) / (2 * qa)
        on = (disc >= 0) & (((f_lo >= 0.0) & (f_lo <= 1.0)) | ((f_hi >= 0.0) & (f_hi <= 1.0)))
        for i in np.flatnonzero(on).tolist():
            root = math.sqrt(float(disc[i]))
            seg_len = cum[i + 1] - cum[i]
            for f in sorted(((-qb[i] - root) / (2 * qa[i]), (-qb[i] + root) / (2 * qa[i]))):
                if not 0.0 <= f <= 1.0:
                    continue
                s = cum[i] + f * seg_len
                inside_after = np.linalg.norm(a[i] + min(f + 1e-6, 1.0) * d[i] - c) < radius
                if s_in is None and inside_after:
                    s_in = s
                elif s_in is not None and not inside_after and s > s_in:
                    return s_in, s
        if s_in is not None:
            return s_in, float(cum[-1])
        return None


def eta(s: float | np.ndarray, speed: float, accel: float, t0: float = 0.0, v0: float = 0.0) -> np.ndarray:
    """ETA at arc length s, starting at speed ``v0`` (0: from rest; see module doc), accelerating
    at ``accel`` up to the operating ``speed``."""
    v0 = min(max(float(v0), 0.0), speed)
    s_acc = (speed * speed - v0 * v0) / (2 * accel)
    if isinstance(s, (float, int)):  # one arc length (the planner asks for thousands): the same
        # IEEE operations in plain floats, without numpy's per-call cost
        if s >= s_acc:
            return np.float64(t0 + ((speed - v0) / accel + (s - s_acc) / speed))
        return np.float64(t0 + (math.sqrt(v0 * v0 + 2 * accel * max(s, 0.0)) - v0) / accel)
    s = np.asarray(s, dtype=float)
    cruise = (speed - v0) / accel + (s - s_acc) / speed
    ramp = (np.sqrt(v0 * v0 + 2 * accel * np.maximum(s, 0.0)) - v0) / accel
    return t0 + np.where(s >= s_acc, cruise, ramp)
