"""Sonar point maps (:class:`PointMap`) and their files, CSV or ASCII PLY."""

from __future__ import annotations

from typing import Any

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .errors import SonarError

__all__ = ["POINT_COLUMNS", "PointMap", "write_points", "read_points"]

#: Columns of a point map, in file order (CSV header, PLY vertex properties).
POINT_COLUMNS: tuple[str, ...] = (
    "x_m", "y_m", "z_m", "range_m", "azimuth_deg", "elevation_deg", "strength_db", "time_s",
)


@dataclass(frozen=True, eq=False)
class PointMap:
    """Echo points; every attribute an array with one entry (row) per point.

    ``x_m, y_m, z_m, range_m, azimuth_deg, elevation_deg, strength_db, time_s``
    are the :data:`POINT_COLUMNS`; ``ping`` is the ping index,
    ``arrivals_s`` (N, M) the per-receiver round-trip times and
    ``residual_m`` the RMS misfit of the round-trip solve.
    """

    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    z_m: NDArray[np.float64]
    range_m: NDArray[np.float64]
    azimuth_deg: NDArray[np.float64]
    elevation_deg: NDArray[np.float64]
    strength_db: NDArray[np.float64]
    time_s: NDArray[np.float64]
    ping: NDArray[np.int64]
    arrivals_s: NDArray[np.float64]
    residual_m: NDArray[np.float64]

    @classmethod
    def empty(cls, n_sensors: int = 4) -> PointMap:
        z = np.zeros(0)
        return cls(z, z, z, z, z, z, z, z, np.zeros(0, dtype=np.int64), np.zeros((0, n_sensors)), z)

    @classmethod
    def concatenate(cls, maps: Sequence[PointMap], n_sensors: int = 4) -> PointMap:
        if not maps:
            return cls.empty(n_sensors)
        return cls(**{f: np.concatenate([getattr(m, f) for m in maps]) for f in cls.__dataclass_fields__})

    def __len__(self) -> int:
        return int(self.range_m.size)

    @property
    def xyz_m(self) -> NDArray[np.float64]:
        """(N, 3) positions in the array frame, metres."""
        return np.stack([self.x_m, self.y_m, self.z_m], axis=1)

    def columns(self) -> dict[str, NDArray[np.float64]]:
        """The :data:`POINT_COLUMNS` as a dict of arrays."""
        return {k: getattr(self, k) for k in POINT_COLUMNS}

    def records(self) -> list[dict]:
        """One dict per point: the columns, ``ping``, ``arrivals_s`` and ``residual_m``."""
        out = []
        for i in range(len(self)):
            r: dict[str, Any] = {k: float(getattr(self, k)[i]) for k in POINT_COLUMNS}
            r["ping"] = int(self.ping[i])
            r["arrivals_s"] = [float(v) for v in self.arrivals_s[i]]
            r["residual_m"] = float(self.residual_m[i])
            out.append(r)
        return out


def write_points(path: str | os.PathLike, points: PointMap, *, comment: str = "") -> str:
    """Write a point map as CSV (header :data:`POINT_COLUMNS`) or ASCII PLY, by extension; returns the format.

    The PLY has one vertex per point with ``x, y, z`` (the names point-cloud
    viewers take as the position; equal to ``x_m, y_m, z_m``) followed by the
    eight :data:`POINT_COLUMNS` as double properties.
    """
    p = os.fspath(path)
    ext = os.path.splitext(p)[1].lower()
    if ext not in (".csv", ".ply"):
        raise SonarError(f"points file {p!r}: unknown extension {ext or '(none)'!r}; use .csv or .ply")
    parent = os.path.dirname(os.path.abspath(p))
    if not os.path.isdir(parent):
        raise OSError(f"cannot write {p!r}: directory {parent!r} does not exist")
    cols = points.columns()
    data = np.stack([cols[k] for k in POINT_COLUMNS], axis=1) if len(points) else np.zeros((0, 8))
    fmt = ["%.6f"] * 7 + ["%.9f"]
    with open(p, "w", encoding="utf-8", newline="\n") as fh:
        if ext == ".csv":
            fh.write(",".join(POINT_COLUMNS) + "\n")
            for row in data:
                fh.write(",".join(f % v for f, v in zip(fmt, row, strict=True)) + "\n")
            return "csv"
        fh.write("ply\nformat ascii 1.0\n")
        fh.write("comment tetraloc sonar point map: array frame, metres; x y z = x_m y_m z_m\n")
        for line in comment.splitlines():
            fh.write(f"comment {line}\n")
        fh.write(f"element vertex {len(points)}\n")
        for name in ("x", "y", "z", *POINT_COLUMNS):
            fh.write(f"property double {name}\n")
        fh.write("end_header\n")
        for row in data:
            vals = [row[0], row[1], row[2], *row]
            fh.write(" ".join(f % v for f, v in zip(["%.6f"] * 3 + fmt, vals, strict=True)) + "\n")
    return "ply"


def read_points(path: str | os.PathLike) -> dict[str, NDArray[np.float64]]:
    """Read back a CSV or ASCII PLY point map written by :func:`write_points`: column name -> array."""
    p = os.fspath(path)
    with open(p, encoding="utf-8") as fh:
        text = fh.read().splitlines()
    if p.lower().endswith(".csv"):
        names = text[0].split(",")
        rows = [list(map(float, ln.split(","))) for ln in text[1:] if ln.strip()]
    else:
        if not text or text[0] != "ply" or "format ascii 1.0" not in text[1]:
            raise SonarError(f"{p!r} is not an ASCII PLY file")
        names = [ln.split()[2] for ln in text if ln.startswith("property ")]
        end = text.index("end_header")
        rows = [list(map(float, ln.split())) for ln in text[end + 1:] if ln.strip()]
    arr = np.array(rows, dtype=np.float64).reshape(-1, len(names))
    return {nm: arr[:, i] for i, nm in enumerate(names)}
