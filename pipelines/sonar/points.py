"""Sonar point maps (:class:`PointMap`) and their files, CSV or ASCII PLY."""

from __future__ import annotations

from typing import Any

import os
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from .errors import SonarError

__all__ = ["POINT_COLUMNS", "POINT_KINDS", "PointMap", "write_points", "read_points"]

#: Numeric columns of a point map, in file order (CSV header, PLY vertex properties after x y z).
POINT_COLUMNS: tuple[str, ...] = (
    "x_m", "y_m", "z_m", "range_m", "azimuth_deg", "elevation_deg", "strength_db", "time_s",
    "ping", "dir_x", "dir_y", "dir_z", "residual_m",
)
#: What an echo point is: a flat surface's specular reflection point, a point reflector, or a
#: higher-order echo (a path over two or more found surfaces). Codes 0, 1, 2 in PLY files.
POINT_KINDS: tuple[str, ...] = ("surface", "point", "multipath")


@dataclass(frozen=True, eq=False)
class PointMap:
    """Echo points; every attribute an array with one entry (row) per point.

    ``x_m, y_m, z_m`` are the reflection point (array frame, or the world
    frame once a pose is applied); ``range_m``, ``azimuth_deg`` and
    ``elevation_deg`` are seen from the transmitter in the array frame;
    ``dir_x, dir_y, dir_z`` the unit direction from the transmitter to the
    point in the frame of ``x_m..z_m`` (for a specular echo the surface's
    normal); ``ping`` is the ping index, ``arrivals_s`` (N, M) the
    per-receiver round-trip times and ``residual_m`` the RMS misfit of the
    round-trip solve. ``kind`` is one of :data:`POINT_KINDS`; ``surfaces``
    (N, 2) the ``id`` of the surface points a multipath echo went over (the
    first two; -1 where none); ``id`` numbers the points of one result.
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
    dir_x: NDArray[np.float64] | None = None
    dir_y: NDArray[np.float64] | None = None
    dir_z: NDArray[np.float64] | None = None
    kind: NDArray[np.str_] | None = None
    surfaces: NDArray[np.int64] | None = None
    id: NDArray[np.int64] | None = None

    def __post_init__(self) -> None:
        n = int(np.asarray(self.range_m).size)
        if self.dir_x is None or self.dir_y is None or self.dir_z is None:
            v = np.stack([self.x_m, self.y_m, self.z_m], axis=1) if n else np.zeros((0, 3))
            r = np.maximum(np.linalg.norm(v, axis=1), 1e-300)
            object.__setattr__(self, "dir_x", v[:, 0] / r)
            object.__setattr__(self, "dir_y", v[:, 1] / r)
            object.__setattr__(self, "dir_z", v[:, 2] / r)
        if self.kind is None:
            object.__setattr__(self, "kind", np.full(n, "point", dtype="<U9"))
        if self.surfaces is None:
            object.__setattr__(self, "surfaces", np.full((n, 2), -1, dtype=np.int64))
        if self.id is None:
            object.__setattr__(self, "id", np.arange(n, dtype=np.int64))

    @classmethod
    def empty(cls, n_sensors: int = 4) -> PointMap:
        z = np.zeros(0)
        return cls(z, z, z, z, z, z, z, z, np.zeros(0, dtype=np.int64), np.zeros((0, n_sensors)), z)

    @classmethod
    def concatenate(cls, maps: Sequence[PointMap], n_sensors: int = 4) -> PointMap:
        """One map of several; ``id`` renumbered 0..N-1 and ``surfaces`` following it."""
        if not maps:
            return cls.empty(n_sensors)
        sur, off = [], 0
        for m in maps:
            s = np.asarray(m.surfaces).copy()
            if s.size:
                ids = np.asarray(m.id)
                pos = np.searchsorted(ids, s) if np.all(np.diff(ids) > 0) else np.zeros_like(s)
                ok = (s >= 0) & (pos < ids.size)
                ok &= ids[np.minimum(pos, ids.size - 1)] == s
                s = np.where(ok, off + pos, -1)
            sur.append(s.reshape(-1, 2))
            off += len(m)
        fields = {f: np.concatenate([getattr(m, f) for m in maps]) for f in cls.__dataclass_fields__
                  if f not in ("surfaces", "id")}
        return cls(**fields, surfaces=np.concatenate(sur).astype(np.int64), id=np.arange(off, dtype=np.int64))

    def __len__(self) -> int:
        return int(self.range_m.size)

    @property
    def xyz_m(self) -> NDArray[np.float64]:
        """(N, 3) positions, metres."""
        return np.stack([self.x_m, self.y_m, self.z_m], axis=1)

    @property
    def directions(self) -> NDArray[np.float64]:
        """(N, 3) unit echo directions (transmitter -> point)."""
        return np.stack([self.dir_x, self.dir_y, self.dir_z], axis=1)  # type: ignore[list-item]

    def select(self, mask) -> PointMap:
        """The points where ``mask`` is True (ids and surface references kept as they are)."""
        mk = np.asarray(mask, dtype=bool)
        return PointMap(**{f: np.asarray(getattr(self, f))[mk] for f in self.__dataclass_fields__})

    def surface_map(self) -> PointMap:
        """The map without multipath echoes (what planes and plots use by default)."""
        return self.select(np.asarray(self.kind) != "multipath")

    def transformed(self, rotation: NDArray[np.float64], translation: NDArray[np.float64]) -> PointMap:
        """Positions and directions mapped by ``x -> R x + t`` (array frame -> world frame)."""
        R = np.asarray(rotation, dtype=np.float64)
        t = np.asarray(translation, dtype=np.float64)
        xyz = self.xyz_m @ R.T + t
        d = self.directions @ R.T
        return replace(self, x_m=xyz[:, 0], y_m=xyz[:, 1], z_m=xyz[:, 2], dir_x=d[:, 0], dir_y=d[:, 1],
                       dir_z=d[:, 2])

    def columns(self) -> dict[str, NDArray[np.float64]]:
        """The :data:`POINT_COLUMNS` as a dict of arrays."""
        return {k: np.asarray(getattr(self, k), dtype=np.float64) for k in POINT_COLUMNS}

    def records(self) -> list[dict]:
        """One dict per point: the columns, ``id``, ``kind``, ``surfaces``, ``arrivals_s``."""
        out = []
        for i in range(len(self)):
            r: dict[str, Any] = {k: float(getattr(self, k)[i]) for k in POINT_COLUMNS}
            r["ping"] = int(self.ping[i])
            r["id"] = int(self.id[i])  # type: ignore[index]
            r["kind"] = str(self.kind[i])  # type: ignore[index]
            r["surfaces"] = [int(v) for v in self.surfaces[i] if v >= 0]  # type: ignore[index]
            r["arrivals_s"] = [float(v) for v in self.arrivals_s[i]]
            out.append(r)
        return out


def _surfaces_text(row) -> str:
    return "+".join(str(int(v)) for v in row if v >= 0)


def write_points(path: str | os.PathLike, points: PointMap, *, comment: str = "") -> str:
    """Write a point map as CSV or ASCII PLY, by extension; returns the format.

    CSV: header ``id``, the :data:`POINT_COLUMNS`, ``kind`` and ``surfaces``
    (the ids of the surface points of a multipath echo, joined by ``+``).
    PLY: one vertex per point with ``x, y, z`` (float: the names point-cloud
    tools take as the position) and ``nx, ny, nz`` (the echo direction, the
    surface normal of a specular echo), then the :data:`POINT_COLUMNS` (double;
    ``ping`` as int), ``id`` (int), ``kind`` (uchar, index into
    :data:`POINT_KINDS`) and ``surface_a``, ``surface_b`` (int, -1 if none):
    scalar properties a viewer can colour by (strength_db, ping).
    """
    p = os.fspath(path)
    ext = os.path.splitext(p)[1].lower()
    if ext not in (".csv", ".ply"):
        raise SonarError(f"points file {p!r}: unknown extension {ext or '(none)'!r}; use .csv or .ply")
    parent = os.path.dirname(os.path.abspath(p))
    if not os.path.isdir(parent):
        raise OSError(f"cannot write {p!r}: directory {parent!r} does not exist")
    cols = points.columns()
    n = len(points)
    data = np.stack([cols[k] for k in POINT_COLUMNS], axis=1) if n else np.zeros((0, len(POINT_COLUMNS)))
    fmt = {k: "%.6f" for k in POINT_COLUMNS}
    fmt.update(time_s="%.9f", ping="%d", residual_m="%.3e")
    fmts = [fmt[k] for k in POINT_COLUMNS]
    kinds = np.asarray(points.kind)
    ids = np.asarray(points.id)
    sur = np.asarray(points.surfaces).reshape(-1, 2)
    with open(p, "w", encoding="utf-8", newline="\n") as fh:
        if ext == ".csv":
            fh.write(",".join(["id", *POINT_COLUMNS, "kind", "surfaces"]) + "\n")
            for i, row in enumerate(data):
                vals = [f % v for f, v in zip(fmts, row, strict=True)]
                fh.write(",".join([str(int(ids[i])), *vals, str(kinds[i]), _surfaces_text(sur[i])]) + "\n")
            return "csv"
        fh.write("ply\nformat ascii 1.0\n")
        fh.write("comment tetraloc sonar point map, metres; x y z = x_m y_m z_m, nx ny nz = echo direction\n")
        fh.write("comment kind: " + ", ".join(f"{i} {k}" for i, k in enumerate(POINT_KINDS)) + "\n")
        for line in comment.splitlines():
            fh.write(f"comment {line}\n")
        fh.write(f"element vertex {n}\n")
        for name in ("x", "y", "z", "nx", "ny", "nz"):
            fh.write(f"property float {name}\n")
        for name in POINT_COLUMNS:
            fh.write(f"property {'int' if name == 'ping' else 'double'} {name}\n")
        fh.write("property int id\nproperty uchar kind\nproperty int surface_a\nproperty int surface_b\n")
        fh.write("end_header\n")
        code = {k: i for i, k in enumerate(POINT_KINDS)}
        for i, row in enumerate(data):
            head = [f"{row[0]:.6f}", f"{row[1]:.6f}", f"{row[2]:.6f}", f"{row[9]:.6f}", f"{row[10]:.6f}",
                    f"{row[11]:.6f}"]
            vals = [f % v for f, v in zip(fmts, row, strict=True)]
            tail = [str(int(ids[i])), str(code.get(str(kinds[i]), 1)), str(int(sur[i, 0])), str(int(sur[i, 1]))]
            fh.write(" ".join(head + vals + tail) + "\n")
    return "ply"


def read_points(path: str | os.PathLike) -> dict[str, NDArray]:
    """Read back a CSV or ASCII PLY point map written by :func:`write_points`: column name -> array.

    Numeric columns as float64; the CSV's ``kind`` and ``surfaces`` as strings.
    """
    p = os.fspath(path)
    with open(p, encoding="utf-8") as fh:
        text = fh.read().splitlines()
    if p.lower().endswith(".csv"):
        names = text[0].split(",")
        rows = [ln.split(",") for ln in text[1:] if ln.strip()]
        out: dict[str, NDArray] = {}
        for i, nm in enumerate(names):
            col = [r[i] for r in rows]
            out[nm] = np.array(col, dtype=str) if nm in ("kind", "surfaces") else np.array(col, dtype=np.float64)
        return out
    if not text or text[0] != "ply" or "format ascii 1.0" not in text[1]:
        raise SonarError(f"{p!r} is not an ASCII PLY file")
    names = [ln.split()[2] for ln in text if ln.startswith("property ")]
    end = text.index("end_header")
    vals = [list(map(float, ln.split())) for ln in text[end + 1:] if ln.strip()]
    arr = np.array(vals, dtype=np.float64).reshape(-1, len(names))
    return {nm: arr[:, i] for i, nm in enumerate(names)}
