"""Array geometry: sensor positions, the regular tetrahedron of the paper, and its symmetries.

Conventions (docs/conventions.md section 2): right-handed array frame in metres, origin at the
array centroid for the default tetrahedron, whose vertices are the paper's
Table 1 points a, b, c (face abc flat) and d (up). Channels 0..3 feed a, b, c, d
unless a channel map says otherwise.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validate import check_speed
from ..errors import InputError

__all__ = [
    "ArrayGeometry",
    "GeometryError",
    "regular_tetrahedron",
    "load_array",
    "tetrahedral_rotations",
    "vertex_up_rotation",
    "VERTEX_NAMES",
]

#: Names of the four vertices of the paper's tetrahedron, in channel order.
VERTEX_NAMES = ("a", "b", "c", "d")

# Relative tolerance on the six edge lengths for an array to count as a regular
# tetrahedron (measured arrays are never exact; 1 % of the edge is a few mm on a
# 0.5 m array, well inside what the simplex method's own error is).
_REGULAR_RTOL = 0.01


class GeometryError(InputError):
    """An array description that no solver can use; the message says why and how to fix it."""


def _unit_tetrahedron(circumradius_m: float) -> NDArray[np.float64]:
    """The paper's Table 1 vertices a, b, c, d for circumradius ``R`` (docs/conventions.md section 2.2)."""
    R = float(circumradius_m)
    s2, s6 = math.sqrt(2.0), math.sqrt(6.0)
    return np.array(
        [
            [0.0, 2.0 * s2 * R / 3.0, -R / 3.0],
            [s6 * R / 3.0, -s2 * R / 3.0, -R / 3.0],
            [-s6 * R / 3.0, -s2 * R / 3.0, -R / 3.0],
            [0.0, 0.0, R],
        ]
    )


@dataclass(frozen=True, eq=False)
class ArrayGeometry:
    """Positions of the receivers of an array.

    Parameters
    ----------
    positions_m : array_like, shape (M, 3)
        Sensor positions in metres in the array frame (x, y, z right-handed).
        M >= 3; the sensors must be distinct and not all on one line. A
        three-dimensional solve also needs them not all in one plane.
    channels : sequence of int, optional
        ``channels[k]`` is the capture channel (0-based) that feeds sensor k.
        Default: sensor k is fed by channel k.
    name : str, optional
        A label for messages and reports.

    Notes
    -----
    The positions are stored as a read-only float64 array. Solvers work with the
    positions relative to their centroid, :attr:`centred_m`; a geometry whose
    origin is elsewhere is accepted and gives the same directions.
    """

    positions_m: NDArray[np.float64]
    channels: tuple[int, ...] = field(default=())
    name: str = ""

    def __post_init__(self) -> None:
        try:
            pos = np.array(self.positions_m, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise GeometryError(
                f"positions_m must be numbers in metres, shape (M, 3); could not read it: {exc}"
            ) from None
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise GeometryError(
                f"positions_m must have shape (M, 3) (one x, y, z row per sensor, metres); "
                f"got shape {pos.shape}"
            )
        m = pos.shape[0]
        if m < 3:
            raise GeometryError(
                f"an array needs at least 3 sensors (4 for a 3-D direction); got {m}"
            )
        if not np.all(np.isfinite(pos)):
            bad = sorted({int(i) for i in np.argwhere(~np.isfinite(pos))[:, 0]})
            raise GeometryError(f"positions_m of sensor(s) {bad} are not finite numbers: {pos[bad]}")
        centred = pos - pos.mean(axis=0)
        scale = float(np.max(np.linalg.norm(centred, axis=1)))
        dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
        i, j = np.triu_indices(m, 1)
        close = dist[i, j] <= 1e-9 * max(scale, 1e-300)
        if scale == 0.0 or np.any(close):
            pairs = [(int(a), int(b)) for a, b in zip(i[close], j[close], strict=True)]
            raise GeometryError(
                f"sensors {pairs or 'all'} are at the same position; every sensor needs its own place"
            )
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv[1] <= 1e-9 * sv[0]:
            raise GeometryError(
                "all sensors lie on one line; no direction can be found from a colinear array "
                "(move at least one sensor off the line)"
            )
        if self.channels:
            ch = tuple(int(c) for c in self.channels)
            if len(ch) != m:
                raise GeometryError(
                    f"channels maps {len(ch)} capture channels but the array has {m} sensors; "
                    "give one channel index per sensor"
                )
            if len(set(ch)) != m or min(ch) < 0:
                raise GeometryError(
                    f"channels must be distinct non-negative channel indices; got {list(ch)}"
                )
        else:
            ch = tuple(range(m))
        pos.setflags(write=False)
        object.__setattr__(self, "positions_m", pos)
        object.__setattr__(self, "channels", ch)
        object.__setattr__(self, "_sv", sv)

    # -- derived quantities -------------------------------------------------
    @property
    def n_sensors(self) -> int:
        """Number of sensors M."""
        return int(self.positions_m.shape[0])

    @property
    def centroid_m(self) -> NDArray[np.float64]:
        """Centroid of the sensor positions, metres, shape (3,)."""
        return self.positions_m.mean(axis=0)

    @property
    def centred_m(self) -> NDArray[np.float64]:
        """Sensor positions relative to their centroid, metres, shape (M, 3)."""
        return self.positions_m - self.centroid_m

    @property
    def is_coplanar(self) -> bool:
        """True when all sensors lie in one plane (no 3-D direction without a hint)."""
        sv = self._sv  # type: ignore[attr-defined]
        return bool(sv.shape[0] < 3 or sv[2] <= 1e-9 * sv[0])

    @property
    def aperture_m(self) -> float:
        """Largest distance between two sensors, metres."""
        p = self.positions_m
        return float(np.max(np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)))

    def max_transit_s(self, speed_m_s: float) -> float:
        """Longest transit time across the array, ``aperture_m / speed_m_s``, in seconds."""
        speed_m_s = check_speed(speed_m_s)
        return self.aperture_m / speed_m_s

    @property
    def is_regular_tetrahedron(self) -> bool:
        """True for four sensors whose six edges agree within 1 %."""
        if self.n_sensors != 4:
            return False
        p = self.positions_m
        i, j = np.triu_indices(4, 1)
        e = np.linalg.norm(p[i] - p[j], axis=1)
        return bool((e.max() - e.min()) <= _REGULAR_RTOL * e.mean())

    @property
    def edge_m(self) -> float:
        """Mean edge length of a tetrahedral array, metres."""
        self.require_tetrahedron()
        p = self.positions_m
        i, j = np.triu_indices(4, 1)
        return float(np.linalg.norm(p[i] - p[j], axis=1).mean())

    @property
    def circumradius_m(self) -> float:
        """RMS distance of the sensors from their centroid, metres (R of a regular tetrahedron)."""
        return float(np.sqrt(np.mean(np.sum(self.centred_m**2, axis=1))))

    # -- checks ---------------------------------------------------------------
    def require_3d(self) -> None:
        """Raise :class:`GeometryError` unless the array can give a 3-D direction."""
        if self.n_sensors < 4 or self.is_coplanar:
            raise GeometryError(
                f"a 3-D direction needs at least 4 sensors not all in one plane; this array has "
                f"{self.n_sensors} sensor(s)"
                + (" in one plane" if self.n_sensors >= 4 else "")
                + "; use solve_degraded() for the two mirror solutions"
            )

    def require_tetrahedron(self) -> None:
        """Raise :class:`GeometryError` unless the array is a regular tetrahedron (within 1 %)."""
        if not self.is_regular_tetrahedron:
            p = self.positions_m
            if self.n_sensors == 4:
                i, j = np.triu_indices(4, 1)
                e = np.linalg.norm(p[i] - p[j], axis=1)
                detail = f"its edges are {np.round(e, 6).tolist()} m"
            else:
                detail = f"it has {self.n_sensors} sensors"
            raise GeometryError(
                "the simplex method needs a regular tetrahedron (four sensors, six equal edges "
                f"within {_REGULAR_RTOL:.0%}); {detail}. Use method='farfield' or 'exact' for "
                "other arrays"
            )

    # -- construction ---------------------------------------------------------
    def rotated(self, rotation: ArrayLike) -> ArrayGeometry:
        """The same array turned by a 3x3 rotation matrix about its centroid."""
        q = np.asarray(rotation, dtype=np.float64)
        if q.shape != (3, 3) or not np.allclose(q @ q.T, np.eye(3), atol=1e-9):
            raise GeometryError(f"rotation must be a 3x3 orthonormal matrix; got {q!r}")
        c = self.centroid_m
        return ArrayGeometry((self.positions_m - c) @ q.T + c, self.channels, self.name)

    def subset(self, sensors: Sequence[int]) -> ArrayGeometry:
        """The array made of some of the sensors (e.g. a face for the degraded mode)."""
        idx = [int(k) for k in sensors]
        return ArrayGeometry(self.positions_m[idx], tuple(self.channels[k] for k in idx), self.name)

    def to_dict(self) -> dict:
        """JSON-ready description: ``{"positions_m": [...], "channels": [...]}``."""
        d: dict = {"positions_m": self.positions_m.tolist(), "channels": list(self.channels)}
        if self.name:
            d["name"] = self.name
        return d

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "array description") -> ArrayGeometry:
        """Build from a mapping with ``positions_m`` and optional ``channels`` and ``name``."""
        if not isinstance(d, dict) or "positions_m" not in d:
            keys = sorted(d) if isinstance(d, dict) else type(d).__name__
            raise GeometryError(
                f'{source}: expected an object with "positions_m": [[x, y, z], ...] in metres '
                f"(and optionally \"channels\"); found {keys}"
            )
        unknown = set(d) - {"positions_m", "channels", "name"}
        if unknown:
            raise GeometryError(
                f"{source}: unknown key(s) {sorted(unknown)}; allowed: positions_m, channels, name"
            )
        try:
            return cls(d["positions_m"], tuple(d.get("channels") or ()), str(d.get("name", "")))
        except GeometryError as exc:
            raise GeometryError(f"{source}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise GeometryError(f"{source}: {exc}") from None

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> ArrayGeometry:
        """Load ``{"positions_m": [[x, y, z], ...], "channels": [...]}`` from a JSON file."""
        path = os.fspath(path)
        try:
            with open(path, encoding="utf-8") as fh:
                d = json.load(fh)
        except FileNotFoundError:
            raise GeometryError(
                f"array file {path!r} does not exist; give a JSON file or a preset such as "
                "'tetra:0.5'"
            ) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise GeometryError(f"array file {path!r} could not be read: {exc}") from None
        except json.JSONDecodeError as exc:
            raise GeometryError(f"array file {path!r} is not valid JSON: {exc}") from None
        return cls.from_dict(d, source=f"array file {path!r}")


def regular_tetrahedron(edge_m: float = 0.5, *, name: str = "") -> ArrayGeometry:
    """The paper's Table 1 array: a regular tetrahedron with face abc flat and d up.

    Parameters
    ----------
    edge_m : float > 0
        Edge length in metres. The circumradius is ``R = sqrt(6)/4 * edge_m``.
    name : str, optional
        Label for reports (default ``"tetra:<edge_m>"``).

    Returns
    -------
    ArrayGeometry
        Four sensors a, b, c, d on channels 0..3, centroid at the origin.

    Examples
    --------
    >>> g = regular_tetrahedron(0.5)
    >>> round(g.circumradius_m, 6), round(g.edge_m, 6)
    (0.306186, 0.5)
    """
    try:
        e = float(edge_m)
    except (TypeError, ValueError):
        raise GeometryError(f"edge length must be a number in metres; got {edge_m!r}") from None
    if not math.isfinite(e) or e <= 0:
        raise GeometryError(f"edge length must be a finite positive number of metres; got {edge_m!r}")
    return ArrayGeometry(_unit_tetrahedron(math.sqrt(6.0) / 4.0 * e), (), name or f"tetra:{e:g}")


def load_array(spec: str | os.PathLike | ArrayGeometry) -> ArrayGeometry:
    """An array from a preset (``"tetra:0.5"``: regular tetrahedron, edge in metres) or a JSON file.

    Raises
    ------
    GeometryError
        With a message that names the bad value and what is accepted.
    """
    if isinstance(spec, ArrayGeometry):
        return spec
    s = os.fspath(spec)
    if s.startswith("tetra:") or s == "tetra":
        edge = s.partition(":")[2]
        if not edge.strip():
            raise GeometryError(
                f"array preset {s!r} needs its edge length: write 'tetra:EDGE_M' with the edge in "
                "metres, e.g. 'tetra:0.5'"
            )
        try:
            e = float(edge)
        except ValueError:
            raise GeometryError(
                f"array preset {s!r}: the edge after 'tetra:' must be a length in metres, "
                "e.g. 'tetra:0.5'"
            ) from None
        return regular_tetrahedron(e)
    if not os.path.exists(s) and not s.lower().endswith(".json"):
        raise GeometryError(
            f"array {s!r} is neither a preset ('tetra:EDGE_M', e.g. 'tetra:0.5') nor an existing "
            "JSON file"
        )
    return ArrayGeometry.from_json(s)


# -- symmetries -----------------------------------------------------------------
def _axis_rotation(axis: NDArray[np.float64], angle: float) -> NDArray[np.float64]:
    """Rotation matrix by ``angle`` radians about ``axis`` (right-hand rule)."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def tetrahedral_rotations(
    geometry: ArrayGeometry | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """The 12 rotations that map a regular tetrahedral array onto itself.

    Parameters
    ----------
    geometry : ArrayGeometry, optional
        A regular tetrahedron (default: :func:`regular_tetrahedron` of edge 0.5 m).

    Returns
    -------
    rotations : ndarray, shape (12, 3, 3)
        Rotation matrices about the array centroid: the identity, +-120 degrees
        about each of the four vertex axes, and 180 degrees about each of the
        three axes through the midpoints of opposite edges.
    permutations : ndarray of int, shape (12, 4)
        ``rotations[i] @ s_k == s_{permutations[i, k]}`` (positions about the
        centroid): where each rotation sends each sensor.
    """
    g = regular_tetrahedron() if geometry is None else geometry
    g.require_tetrahedron()
    s = g.centred_m
    rots = [np.eye(3)]
    for k in range(4):
        rots += [_axis_rotation(s[k], 2 * math.pi / 3), _axis_rotation(s[k], -2 * math.pi / 3)]
    for i, j in ((0, 1), (0, 2), (0, 3)):
        rest = [k for k in range(4) if k not in (i, j)]
        axis = (s[i] + s[j]) / 2.0 - (s[rest[0]] + s[rest[1]]) / 2.0
        rots.append(_axis_rotation(axis, math.pi))
    rotations = np.array(rots)
    perms = np.empty((12, 4), dtype=np.intp)
    for n, q in enumerate(rotations):
        moved = s @ q.T
        d = np.linalg.norm(moved[:, None, :] - s[None, :, :], axis=-1)
        perms[n] = np.argmin(d, axis=1)
    return rotations, perms


def _kabsch(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation Q (det +1) minimising sum |Q x_i - y_i|^2 for centred point sets."""
    h = x.T @ y
    u, _, vt = np.linalg.svd(h)
    dfix = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, dfix]) @ u.T


def vertex_up_rotation(
    geometry: ArrayGeometry, vertex: int
) -> tuple[NDArray[np.float64], tuple[int, int, int, int]]:
    """The rotation that takes the array frame to the frame in which ``vertex`` is up.

    In that frame the array is the default tetrahedron of :func:`regular_tetrahedron`
    (docs/method.md section 2.5): sensor ``vertex`` sits at d = (0, 0, R) and the opposite
    face lies flat.

    Returns
    -------
    rotation : ndarray, shape (3, 3)
        ``rotation @ x`` maps an array-frame vector into the vertex-up frame.
    roles : tuple of 4 int
        The sensors that play a, b, c and d in the vertex-up frame (``roles[3] == vertex``).
    """
    geometry.require_tetrahedron()
    if vertex not in range(4):
        raise InputError(f"vertex must be 0, 1, 2 or 3 (a, b, c, d); got {vertex!r}")
    s = geometry.centred_m
    target = _unit_tetrahedron(geometry.circumradius_m)
    best: tuple[float, NDArray[np.float64], tuple[int, ...]] | None = None
    others = [k for k in range(4) if k != vertex]
    for order in itertools.permutations(others):
        roles = (*order, vertex)
        q = _kabsch(s[list(roles)], target)
        err = float(np.sum((s[list(roles)] @ q.T - target) ** 2))
        if best is None or err < best[0]:
            best = (err, q, roles)
    assert best is not None
    return best[1], best[2]  # type: ignore[return-value]
