"""Array poses for a moving sonar: a CSV of ``time_s,x_m,y_m,z_m,qw,qx,qy,qz`` and the pose at each ping.

The quaternion (w, x, y, z), scalar first, rotates the array frame into the
world frame and (x, y, z) is the array frame's origin in the world
(docs/conventions.md section 6): a point p of the array frame is at
``position + R(q) p``. Between two rows the position is interpolated linearly
and the orientation by spherical linear interpolation; a ping outside the
rows' time span (more than ``slack_s`` beyond either end) is an error.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import SonarError

__all__ = ["POSE_COLUMNS", "Poses", "load_poses", "quaternion_matrix"]

#: Header of a poses file.
POSE_COLUMNS: tuple[str, ...] = ("time_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz")


def quaternion_matrix(q: ArrayLike) -> NDArray[np.float64]:
    """The rotation matrix of a unit quaternion (w, x, y, z) (normalised first)."""
    v = np.asarray(q, dtype=np.float64).reshape(4)
    nv = float(np.linalg.norm(v))
    if not (math.isfinite(nv) and nv > 0):
        raise SonarError(f"a pose quaternion must be four finite numbers, not all zero; got {v.tolist()}")
    w, x, y, z = v / nv
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True, eq=False)
class Poses:
    """Timed poses: ``time_s`` (P,), ``position_m`` (P, 3) and unit ``quaternion`` (P, 4), sorted by time."""

    time_s: NDArray[np.float64]
    position_m: NDArray[np.float64]
    quaternion: NDArray[np.float64]
    slack_s: float = 1e-3

    def __post_init__(self) -> None:
        t = np.asarray(self.time_s, dtype=np.float64).reshape(-1)
        p = np.asarray(self.position_m, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(self.quaternion, dtype=np.float64).reshape(-1, 4)
        if not (t.size == p.shape[0] == q.shape[0]) or t.size == 0:
            raise SonarError(f"poses need one time, position and quaternion per row; got {t.size}, "
                             f"{p.shape[0]}, {q.shape[0]}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise SonarError("poses must be finite numbers (a NaN or inf is in the table)")
        nq = np.linalg.norm(q, axis=1)
        if np.any(np.abs(nq - 1.0) > 1e-3):
            i = int(np.argmax(np.abs(nq - 1.0)))
            raise SonarError(f"pose quaternion at time {t[i]:g} s has norm {nq[i]:.6g}; give a unit quaternion "
                             "(qw, qx, qy, qz) rotating the array frame into the world frame")
        o = np.argsort(t, kind="stable")
        if np.any(np.diff(t[o]) <= 0):
            raise SonarError("pose times must be distinct; two rows have the same time_s")
        object.__setattr__(self, "time_s", t[o])
        object.__setattr__(self, "position_m", p[o])
        object.__setattr__(self, "quaternion", q[o] / nq[o, None])

    def at(self, t_s: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(R, position) at time ``t_s``: rotation array -> world and the array origin in the world."""
        t = self.time_s
        if t_s < t[0] - self.slack_s or t_s > t[-1] + self.slack_s:
            raise SonarError(f"no pose for the ping at {t_s:g} s: the poses cover {t[0]:g} .. {t[-1]:g} s; give "
                             "a pose for every ping (--poses)")
        if t.size == 1 or t_s <= t[0]:
            return quaternion_matrix(self.quaternion[0]), self.position_m[0].copy()
        if t_s >= t[-1]:
            return quaternion_matrix(self.quaternion[-1]), self.position_m[-1].copy()
        j = int(np.searchsorted(t, t_s, "right"))
        a = (t_s - t[j - 1]) / (t[j] - t[j - 1])
        pos = (1 - a) * self.position_m[j - 1] + a * self.position_m[j]
        return quaternion_matrix(_slerp(self.quaternion[j - 1], self.quaternion[j], a)), pos


def _slerp(q0, q1, a: float) -> NDArray[np.float64]:
    d = float(q0 @ q1)
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(min(1.0, d))
    return (math.sin((1 - a) * th) * q0 + math.sin(a * th) * q1) / math.sin(th)


def load_poses(path: str | os.PathLike) -> Poses:
    """Read a poses CSV (header :data:`POSE_COLUMNS`, in any column order)."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise SonarError(f"poses file {p!r} does not exist")
    with open(p, encoding="utf-8") as fh:
        lines = [ln.strip() for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise SonarError(f"poses file {p!r} is empty; it needs a header {','.join(POSE_COLUMNS)} and one row a ping")
    head = [h.strip() for h in lines[0].split(",")]
    missing = [c for c in POSE_COLUMNS if c not in head]
    if missing:
        raise SonarError(f"poses file {p!r} lacks column(s) {', '.join(missing)}; the header must name "
                         f"{','.join(POSE_COLUMNS)}")
    rows = []
    for k, ln in enumerate(lines[1:], start=2):
        parts = ln.split(",")
        try:
            rows.append([float(parts[head.index(c)]) for c in POSE_COLUMNS])
        except (ValueError, IndexError):
            raise SonarError(f"poses file {p!r} line {k}: {ln!r} is not {len(head)} numbers") from None
    if not rows:
        raise SonarError(f"poses file {p!r} has a header but no pose")
    a = np.array(rows)
    return Poses(a[:, 0], a[:, 1:4], a[:, 4:8])
