"""Array geometry: sensor positions, the regular tetrahedron of the paper, and its symmetries.

Conventions (docs/conventions.md section 2): right-handed array frame in metres, origin at the
array centroid for the default tetrahedron, whose vertices are the paper's
Table 1 points a, b, c (face abc flat) and d (up). Channels 0..3 feed a, b, c, d
unless a channel map says otherwise.

An array may be free field (the default) or have its capsules on the surface of a
rigid sphere (``rigid_sphere_radius_m``, docs/method.md section 12); the presets
``mic:em32`` and ``sphere-tetra:RADIUS`` are such arrays.

A measured array may carry per-sensor channel delay offsets (``delay_offsets_s``: cable,
converter), found by ``tetraloc calibrate`` (docs/method.md section 13), and a phase
calibration of coherent radio receivers (``phase_offsets_rad``, ``phase_cal_delays_s``,
``phase_cal_center_hz``: each channel's response to a common reference, docs/method.md
section 14.8), found by ``tetraloc calibrate --phase-cal``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from importlib.resources import files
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
    "sphere_tetrahedron",
    "em32_mic_array",
    "sphere_tolerance_m",
    "check_on_sphere",
    "SPHERE_RTOL",
    "SPHERE_ATOL_M",
    "MAX_DELAY_OFFSET_S",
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

#: Capsules of a rigid-sphere array must lie on the sphere within the larger of this
#: fraction of the radius and :data:`SPHERE_ATOL_M` (a capsule mounted in a sphere sits
#: a fraction of a millimetre proud of or below the surface; 1 % of a 4.2 cm sphere is 0.42 mm).
SPHERE_RTOL = 0.01
#: Absolute floor of the on-sphere tolerance, metres (0.5 mm).
SPHERE_ATOL_M = 0.0005

#: Largest channel delay offset an array description may give, seconds (10 ms). Cables and
#: converters delay a channel by microseconds to a few milliseconds; more than this is a
#: separate, unsynchronised device, whose channels must be aligned before they are located.
MAX_DELAY_OFFSET_S = 0.01


class GeometryError(InputError):
    """An array description that no solver can use; the message says why and how to fix it."""


def sphere_tolerance_m(radius_m: float) -> float:
    """How far (metres) a capsule may sit off a rigid sphere of ``radius_m``: max(1 % of it, 0.5 mm)."""
    return max(SPHERE_RTOL * float(radius_m), SPHERE_ATOL_M)


def _check_offsets(offsets_s: object, m: int) -> NDArray[np.float64]:
    """``delay_offsets_s`` as a read-only float64 array of ``m`` finite values within the sanity limit."""
    try:
        o = np.array(offsets_s, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise GeometryError(
            f"delay_offsets_s must be one number of seconds per sensor (the extra delay of each sensor's "
            f"channel); got {offsets_s!r}"
        ) from None
    if o.shape != (m,) or isinstance(offsets_s, (str, bytes)):
        raise GeometryError(
            f"delay_offsets_s has {o.size} value(s) but the array has {m} sensors; give one offset in seconds "
            f"per sensor, in sensor order (0 for a channel without one); got {offsets_s!r}"
        )
    bad = np.flatnonzero(~np.isfinite(o) | (np.abs(o) > MAX_DELAY_OFFSET_S))
    if bad.size:
        k = int(bad[0])
        raise GeometryError(
            f"delay_offsets_s[{k}] = {o[k]!r} s is not a channel delay offset: each must be a finite number of "
            f"seconds within +-{MAX_DELAY_OFFSET_S:g} s (cables and converters add microseconds to milliseconds; "
            "align the channels of separate devices first)"
        )
    o.setflags(write=False)
    return o


def _check_per_sensor(values: object, m: int, name: str, what: str, limit: float | None = None,
                      unit: str = "") -> NDArray[np.float64]:
    """``values`` as a read-only float64 array of ``m`` finite numbers (within +-``limit`` when given)."""
    try:
        v = np.array(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise GeometryError(f"{name} must be one number per sensor ({what}); got {values!r}") from None
    if v.shape != (m,) or isinstance(values, (str, bytes)):
        raise GeometryError(f"{name} has {v.size} value(s) but the array has {m} sensors; give one per sensor, in "
                            f"sensor order ({what}); got {values!r}")
    bad = np.flatnonzero(~np.isfinite(v) | (np.abs(v) > (np.inf if limit is None else limit)))
    if bad.size:
        k = int(bad[0])
        lim = "" if limit is None else f" within +-{limit:g}{unit}"
        raise GeometryError(f"{name}[{k}] = {v[k]:g} is not usable: each must be a finite number{lim} ({what})")
    v.setflags(write=False)
    return v


def _check_phase_cal(phase: object, delays: object, centre: object, m: int):
    """The phase calibration's three fields checked together (docs/method.md section 14.8)."""
    if phase is None:
        if delays is not None or centre is not None:
            raise GeometryError("phase_cal_delays_s and phase_cal_center_hz belong to a phase calibration: give "
                                "phase_offsets_rad (phase_offsets_deg in JSON) too, or neither")
        return None, None, None
    ph = _check_per_sensor(phase, m, "phase_offsets_rad", "each channel's phase relative to sensor a, radians")
    d = None if delays is None else _check_per_sensor(
        delays, m, "phase_cal_delays_s", "each channel's delay relative to sensor a measured by the phase "
        "calibration, seconds", MAX_DELAY_OFFSET_S, " s")
    fc = None
    if centre is not None:
        try:
            fc = float(centre)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            fc = math.nan
        if not (math.isfinite(fc) and fc > 0) or isinstance(centre, bool):
            raise GeometryError(f"phase_cal_center_hz must be the centre frequency the phase calibration was "
                                f"measured at, a positive number of Hz; got {centre!r}")
    return ph, d, fc


def _check_radius(radius_m: object, where: str = "rigid_sphere_radius_m") -> float:
    try:
        a = float(radius_m)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        a = math.nan
    if not math.isfinite(a) or a <= 0.0 or isinstance(radius_m, bool):
        raise GeometryError(
            f"{where} must be the sphere's radius, a finite positive number of metres (e.g. 0.042 for an "
            f"Eigenmike em32); leave it out (or null) for a free-field array; got {radius_m!r}"
        )
    return a


def check_on_sphere(
    positions_m: ArrayLike, radius_m: float, centre_m: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Check that every position lies on a sphere; return its centre and the capsules' unit directions.

    Parameters
    ----------
    positions_m : array_like, shape (M, 3)
        Capsule positions, metres.
    radius_m : float > 0
        Sphere radius, metres.
    centre_m : 3 floats, optional
        Sphere centre, metres; default the centroid of the positions.

    Returns
    -------
    centre : ndarray, shape (3,)
        The sphere's centre, metres.
    directions : ndarray, shape (M, 3)
        Unit vectors from the centre to each capsule.

    Raises
    ------
    GeometryError
        When a capsule is farther than :func:`sphere_tolerance_m` from the sphere
        (the message names the capsule, its distance from the centre and the radius).
    """
    a = _check_radius(radius_m, "the rigid-sphere radius")
    pos = np.asarray(positions_m, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3 or not np.all(np.isfinite(pos)):
        raise GeometryError(f"capsule positions must be finite (x, y, z) rows in metres; got shape {pos.shape}")
    if centre_m is None:
        centre = pos.mean(axis=0)
    else:
        centre = np.asarray(centre_m, dtype=np.float64).reshape(-1)
        if centre.shape != (3,) or not np.all(np.isfinite(centre)):
            raise GeometryError(f"the sphere's centre must be a finite (x, y, z) in metres; got {centre_m!r}")
    rel = pos - centre
    dist = np.linalg.norm(rel, axis=1)
    tol = sphere_tolerance_m(a)
    off = np.flatnonzero(np.abs(dist - a) > tol)
    if off.size:
        k = int(off[np.argmax(np.abs(dist[off] - a))])
        raise GeometryError(
            f"capsule {k} is {dist[k] * 1e3:.3f} mm from the sphere's centre "
            f"({np.round(centre, 6).tolist()} m, the capsules' centroid unless given) but the rigid sphere's "
            f"radius is {a * 1e3:.3f} mm; every capsule must lie on the sphere within {tol * 1e3:.2f} mm "
            "(1 % of the radius, at least 0.5 mm): check the positions and rigid_sphere_radius_m"
        )
    return centre, rel / dist[:, None]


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
    rigid_sphere_radius_m : float, optional
        The capsules sit on the surface of a rigid sphere of this radius (metres),
        whose scattering lengthens the delays (docs/method.md section 12). None
        (default): free field. Every position must lie on the sphere within
        :func:`sphere_tolerance_m` (1 % of the radius, at least 0.5 mm).
    sphere_centre_m : 3 floats, optional
        The sphere's centre, metres; default (None) the centroid of the positions.
        Only needed for a subset of a sphere's capsules, whose centroid is elsewhere.
    delay_offsets_s : sequence of float, optional
        The extra delay of each sensor's channel (cable, converter), seconds, one per
        sensor: the measured arrival is the acoustic arrival plus the offset. Only the
        differences between sensors matter (a common offset changes no direction);
        each must lie within :data:`MAX_DELAY_OFFSET_S`. The estimators of
        ``tetraloc.pipelines`` subtract them from the per-channel delays before the
        solve and widen their lag searches by them; :mod:`tetraloc.solver` functions
        take delays already corrected. None (default): no offsets. With a phase
        calibration, they are what remains after its equaliser (docs/method.md section 14.8).
    phase_offsets_rad : sequence of float, optional
        Phase calibration of coherent receivers: each sensor's channel phase ``phi_k`` at
        the calibration's centre frequency relative to sensor a, radians (one per sensor).
        The channel's response at baseband frequency f is modelled as
        ``exp(j (phi_k - 2 pi f d_k))``; the radio estimators divide each channel's
        spectrum by it. None (default): no phase calibration.
    phase_cal_delays_s : sequence of float, optional
        The phase calibration's ``d_k``: each channel's group delay relative to sensor a,
        seconds (within :data:`MAX_DELAY_OFFSET_S`); None when the reference did not
        measure it (a CW reference), then taken as 0. Kept apart from
        ``delay_offsets_s``: the equaliser removes it from the spectrum, with its
        carrier phase, so it is never subtracted from the delays as well.
    phase_cal_center_hz : float > 0, optional
        The centre (tuning) frequency the phase calibration was measured at, Hz.

    Notes
    -----
    The positions are stored as a read-only float64 array. Solvers work with the
    positions relative to their centroid, :attr:`centred_m`; a geometry whose
    origin is elsewhere is accepted and gives the same directions.
    """

    positions_m: NDArray[np.float64]
    channels: tuple[int, ...] = field(default=())
    name: str = ""
    rigid_sphere_radius_m: float | None = None
    sphere_centre_m: NDArray[np.float64] | None = None
    delay_offsets_s: NDArray[np.float64] | None = None
    phase_offsets_rad: NDArray[np.float64] | None = None
    phase_cal_delays_s: NDArray[np.float64] | None = None
    phase_cal_center_hz: float | None = None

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
        radius: float | None = None
        centre = None
        if self.rigid_sphere_radius_m is not None:
            radius = _check_radius(self.rigid_sphere_radius_m)
            centre, _ = check_on_sphere(pos, radius, self.sphere_centre_m)
            centre.setflags(write=False)
        elif self.sphere_centre_m is not None:
            raise GeometryError(
                "a sphere centre was given without rigid_sphere_radius_m; give the radius too, or neither "
                "for a free-field array"
            )
        offsets = None if self.delay_offsets_s is None else _check_offsets(self.delay_offsets_s, m)
        ph, pd, pc = _check_phase_cal(self.phase_offsets_rad, self.phase_cal_delays_s, self.phase_cal_center_hz, m)
        pos.setflags(write=False)
        object.__setattr__(self, "delay_offsets_s", offsets)
        object.__setattr__(self, "phase_offsets_rad", ph)
        object.__setattr__(self, "phase_cal_delays_s", pd)
        object.__setattr__(self, "phase_cal_center_hz", pc)
        object.__setattr__(self, "positions_m", pos)
        object.__setattr__(self, "channels", ch)
        object.__setattr__(self, "rigid_sphere_radius_m", radius)
        object.__setattr__(self, "sphere_centre_m", centre)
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
    def has_phase_cal(self) -> bool:
        """True when the array carries a phase calibration (:attr:`phase_offsets_rad` is set)."""
        return self.phase_offsets_rad is not None

    @property
    def is_rigid_sphere(self) -> bool:
        """True when the capsules sit on a rigid sphere (:attr:`rigid_sphere_radius_m` is set)."""
        return self.rigid_sphere_radius_m is not None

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
        centre = None if self.sphere_centre_m is None else (self.sphere_centre_m - c) @ q.T + c
        return ArrayGeometry((self.positions_m - c) @ q.T + c, self.channels, self.name,
                             self.rigid_sphere_radius_m, centre, self.delay_offsets_s, self.phase_offsets_rad,
                             self.phase_cal_delays_s, self.phase_cal_center_hz)

    def subset(self, sensors: Sequence[int]) -> ArrayGeometry:
        """The array made of some of the sensors (e.g. a face for the degraded mode)."""
        idx = [int(k) for k in sensors]
        offsets = None if self.delay_offsets_s is None else self.delay_offsets_s[idx]
        ph = None if self.phase_offsets_rad is None else self.phase_offsets_rad[idx]
        pd = None if self.phase_cal_delays_s is None else self.phase_cal_delays_s[idx]
        return ArrayGeometry(self.positions_m[idx], tuple(self.channels[k] for k in idx), self.name,
                             self.rigid_sphere_radius_m, self.sphere_centre_m, offsets, ph, pd,
                             self.phase_cal_center_hz)

    def to_dict(self) -> dict:
        """JSON-ready description: ``{"positions_m": [...], "channels": [...]}``.

        A rigid-sphere array adds ``"rigid_sphere_radius_m"``, and
        ``"rigid_sphere_centre_m"`` when the centre is not the positions' centroid;
        an array with channel delay offsets adds ``"delay_offsets_s"``; a phase calibration
        adds ``"phase_offsets_deg"`` (degrees, as every angle in JSON), ``"phase_cal_delays_s"``
        and ``"phase_cal_center_hz"`` (those it has).
        """
        d: dict = {"positions_m": self.positions_m.tolist(), "channels": list(self.channels)}
        if self.name:
            d["name"] = self.name
        if self.rigid_sphere_radius_m is not None:
            d["rigid_sphere_radius_m"] = self.rigid_sphere_radius_m
            assert self.sphere_centre_m is not None
            off = float(np.linalg.norm(self.sphere_centre_m - self.centroid_m))
            if off > 1e-12 * max(self.rigid_sphere_radius_m, 1e-300):
                d["rigid_sphere_centre_m"] = self.sphere_centre_m.tolist()
        if self.delay_offsets_s is not None:
            d["delay_offsets_s"] = self.delay_offsets_s.tolist()
        if self.phase_offsets_rad is not None:
            d["phase_offsets_deg"] = np.degrees(self.phase_offsets_rad).tolist()
            if self.phase_cal_delays_s is not None:
                d["phase_cal_delays_s"] = self.phase_cal_delays_s.tolist()
            if self.phase_cal_center_hz is not None:
                d["phase_cal_center_hz"] = self.phase_cal_center_hz
        return d

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "array description") -> ArrayGeometry:
        """Build from a mapping with ``positions_m`` and optional ``channels``, ``name``,
        ``rigid_sphere_radius_m`` (metres; null or absent: free field),
        ``rigid_sphere_centre_m`` (metres; default the positions' centroid) and
        ``delay_offsets_s`` (seconds, one per sensor; null or absent: none), and a phase
        calibration: ``phase_offsets_deg`` (degrees, one per sensor), ``phase_cal_delays_s``
        (seconds) and ``phase_cal_center_hz`` (Hz)."""
        if not isinstance(d, dict) or "positions_m" not in d:
            keys = sorted(d) if isinstance(d, dict) else type(d).__name__
            raise GeometryError(
                f'{source}: expected an object with "positions_m": [[x, y, z], ...] in metres '
                f"(and optionally \"channels\"); found {keys}"
            )
        unknown = set(d) - {"positions_m", "channels", "name", "rigid_sphere_radius_m", "rigid_sphere_centre_m",
                            "delay_offsets_s", "phase_offsets_deg", "phase_cal_delays_s", "phase_cal_center_hz"}
        if unknown:
            raise GeometryError(
                f"{source}: unknown key(s) {sorted(unknown)}; allowed: positions_m, channels, name, "
                "rigid_sphere_radius_m, rigid_sphere_centre_m, delay_offsets_s, phase_offsets_deg, "
                "phase_cal_delays_s, phase_cal_center_hz"
            )
        radius = d.get("rigid_sphere_radius_m")
        centre = d.get("rigid_sphere_centre_m")
        phase_deg = d.get("phase_offsets_deg")
        try:
            if radius is not None:
                radius = _check_radius(radius)
            phase = None
            if phase_deg is not None:  # checked in the degrees the file gives, so the message quotes them
                m = len(d["positions_m"]) if isinstance(d["positions_m"], (list, tuple)) else -1
                phase = np.radians(_check_per_sensor(phase_deg, m, "phase_offsets_deg", "each channel's phase "
                                                     "relative to sensor a, degrees"))
            return cls(d["positions_m"], tuple(d.get("channels") or ()), str(d.get("name", "")), radius,
                       None if centre is None else np.asarray(centre, dtype=np.float64),
                       d.get("delay_offsets_s"), phase, d.get("phase_cal_delays_s"), d.get("phase_cal_center_hz"))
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


def sphere_tetrahedron(radius_m: float, *, name: str = "") -> ArrayGeometry:
    """The paper's Table 1 tetrahedron with its vertices on a rigid sphere of ``radius_m``.

    Parameters
    ----------
    radius_m : float > 0
        Sphere radius = the tetrahedron's circumradius, metres (edge ``4 / sqrt(6)`` times it).
    name : str, optional
        Label for reports (default ``"sphere-tetra:<radius_m>"``).

    Returns
    -------
    ArrayGeometry
        Sensors a, b, c, d of :func:`regular_tetrahedron`'s orientation on channels
        0..3, sphere centred on their centroid (the origin).

    Examples
    --------
    >>> g = sphere_tetrahedron(0.042)
    >>> g.rigid_sphere_radius_m, round(g.circumradius_m, 6)
    (0.042, 0.042)
    """
    a = _check_radius(radius_m, "the sphere-tetra radius")
    return ArrayGeometry(_unit_tetrahedron(a), (), name or f"sphere-tetra:{a:g}", a)


#: The bundled capsule table of the MIC format (Eigenmike em32 capsules 6, 10, 26, 22).
EM32_MIC_FILE = "em32_mic.json"


def em32_mic_array() -> ArrayGeometry:
    """The "MIC" format of the DCASE / TAU spatial sound event data sets: four em32 capsules on a 4.2 cm sphere.

    Capsules 6, 10, 26 and 22 of an mh acoustics Eigenmike em32 on channels 0..3, at
    (azimuth, elevation) (45, 35), (-45, -35), (135, -35), (-135, 35) degrees on a rigid
    sphere of radius 0.042 m, in the frame of docs/conventions.md section 3 (x front, y
    left, z up). The table, with its sources, is ``data/arrays/em32_mic.json``.
    """
    try:
        text = (files("tetraloc.data.arrays") / EM32_MIC_FILE).read_text(encoding="utf-8")
    except (OSError, ModuleNotFoundError) as exc:  # an incomplete installation
        raise GeometryError(f"the em32 capsule table {EM32_MIC_FILE} could not be read: {exc}") from None
    table = json.loads(text)
    r = float(table["rigid_sphere_radius_m"])
    az = np.radians([c["azimuth_deg"] for c in table["capsules"]])
    el = np.radians([c["elevation_deg"] for c in table["capsules"]])
    pos = r * np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return ArrayGeometry(pos, (), "mic:em32", r)


def load_array(spec: str | os.PathLike | ArrayGeometry) -> ArrayGeometry:
    """An array from a preset or a JSON file.

    Presets: ``"tetra:EDGE_M"`` (the paper's regular tetrahedron, edge in metres, free
    field), ``"mic:em32"`` (the DCASE/TAU-SELD MIC format: four em32 capsules on a rigid
    sphere of 4.2 cm, :func:`em32_mic_array`) and ``"sphere-tetra:RADIUS_M"`` (the paper's
    tetrahedron with its vertices on a rigid sphere of that radius, :func:`sphere_tetrahedron`).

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
    if s.startswith("mic:") or s == "mic":
        if s.partition(":")[2].strip().lower() != "em32":
            raise GeometryError(
                f"array preset {s!r}: the MIC-format preset known is 'mic:em32' (capsules 6, 10, 26, 22 of an "
                "Eigenmike em32, the DCASE/TAU-SELD MIC format)"
            )
        return em32_mic_array()
    if s.startswith("sphere-tetra:") or s == "sphere-tetra":
        radius = s.partition(":")[2]
        try:
            r = float(radius)
        except ValueError:
            raise GeometryError(
                f"array preset {s!r} needs the sphere's radius in metres after 'sphere-tetra:', "
                "e.g. 'sphere-tetra:0.042'"
            ) from None
        return sphere_tetrahedron(r)
    if not os.path.exists(s) and not s.lower().endswith(".json"):
        raise GeometryError(
            f"array {s!r} is neither a preset ('tetra:EDGE_M', e.g. 'tetra:0.5'; 'mic:em32'; "
            "'sphere-tetra:RADIUS_M') nor an existing JSON file"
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
