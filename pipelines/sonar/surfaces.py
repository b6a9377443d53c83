"""Surfaces in a sonar map: which echoes are higher-order (multipath), and planes fitted to the map.

Multipath (:func:`classify_echoes`)
-----------------------------------
A flat surface returns the pulse as from the transmitter's mirror image
I = 2 f - q (f the reflection point, q the transmitter). An echo that went
over surface A and then surface B comes from the mirror of A's image through
B; over three surfaces, from the mirror of that, and so on. Echoes are taken
in order of range: one whose image is, within ``max(abs_tol_m, rel_tol *
|I - q|)``, the mirror of an earlier echo's image through a found surface
(not the last one that image went over) is ``multipath`` and records the
surfaces; otherwise an echo that fits the flat-surface model is a new
``surface`` (its plane: through f, normal along f - q) and one that fits the
point model better a ``point`` (whose plane serves as a mirror all the same:
far away the two models fit alike). This finds the paths between opposite walls
(the mirror of a wall's image through the opposite wall) as well as the
corner paths of two adjacent walls (the sum of their two image vectors).

Planes (:func:`fit_planes`)
---------------------------
A specular echo's direction is its surface's normal, and its point lies on
the surface: every surface point carries a plane hypothesis (n, n . x).
Hypotheses are grouped strongest first (normals within ``angle_tol_deg``,
offsets within ``offset_tol_m``), and each group is fitted: the normal is the
smallest principal axis of the points when they span the plane in two
directions (a moving array), else the mean echo direction; the offset is the
mean of n . x. The RMS is that of the points' distances to the plane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .points import PointMap

__all__ = ["Plane", "classify_echoes", "fit_planes", "write_planes"]


def _mirror(x: NDArray[np.float64], n: NDArray[np.float64], d: float) -> NDArray[np.float64]:
    return x - 2.0 * (float(n @ x) - d) * n


def classify_echoes(
    points_m: ArrayLike,
    mirror: ArrayLike,
    transmitter_m: ArrayLike = (0.0, 0.0, 0.0),
    *,
    abs_tol_m: float = 0.1,
    rel_tol: float = 0.03,
) -> tuple[NDArray[np.str_], NDArray[np.int64]]:
    """Kind of each echo (``surface``, ``point``, ``multipath``) and, for multipath, its surfaces.

    Parameters
    ----------
    points_m : (N, 3) reflection points of one ping, array frame, metres.
    mirror : (N,) bool, True where the flat-surface (mirror) model fitted better.
    transmitter_m : the transmitter q, array frame.
    abs_tol_m, rel_tol : how close (metres, and relative to the image's
        distance from q) an image must be to a predicted mirror image.

    Returns
    -------
    kind : (N,) str
    surfaces : (N, 2) int, indices (rows of ``points_m``) of the first two
        surfaces a multipath echo went over, -1 where none.
    """
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    mir = np.asarray(mirror, dtype=bool).reshape(-1)
    q = np.asarray(transmitter_m, dtype=np.float64)
    n = p.shape[0]
    kind = np.full(n, "point", dtype="<U9")
    sur = np.full((n, 2), -1, dtype=np.int64)
    img = 2.0 * p - q
    planes: list[tuple[int, NDArray[np.float64], float]] = []  # (row, normal, offset)
    known: list[tuple[NDArray[np.float64], tuple[int, ...]]] = []  # image, surfaces it went over
    for i in np.argsort(np.linalg.norm(p - q, axis=1), kind="stable"):
        tol = max(abs_tol_m, rel_tol * float(np.linalg.norm(img[i] - q)))
        hit: tuple[int, ...] | None = None
        best = tol
        for im, path in known:
            for row, nrm, off in planes:
                if row == path[-1]:
                    continue
                e = float(np.linalg.norm(_mirror(im, nrm, off) - img[i]))
                if e <= best:
                    best, hit = e, (*path, row)
        if hit is not None:
            kind[i] = "multipath"
            sur[i, : min(2, len(hit))] = hit[:2]
            known.append((img[i], hit))
        else:
            # far away the two echo models fit alike: an echo the point model fitted a little better may
            # still be a surface's, and serves as a mirror for the echoes after it
            kind[i] = "surface" if mir[i] else "point"
            v = p[i] - q
            nrm = v / max(float(np.linalg.norm(v)), 1e-300)
            planes.append((int(i), nrm, float(nrm @ p[i])))
            known.append((img[i], (int(i),)))
    return kind, sur


@dataclass(frozen=True)
class Plane:
    """A plane ``normal . x = offset_m`` (unit normal pointing away from where it was seen), its fit and support."""

    normal: tuple[float, float, float]
    offset_m: float
    rms_m: float
    n_points: int
    point_ids: tuple[int, ...]
    pings: int

    def to_dict(self) -> dict:
        return {"normal": list(self.normal), "offset_m": self.offset_m, "rms_m": self.rms_m,
                "n_points": self.n_points, "pings": self.pings, "point_ids": list(self.point_ids)}


def fit_planes(
    points: PointMap,
    *,
    angle_tol_deg: float = 10.0,
    offset_tol_m: float = 0.1,
    min_points: int = 1,
) -> list[Plane]:
    """Planes of a (merged) map from its surface points and their echo directions; see the module docstring.

    Returned best supported (most points) first.
    """
    sel = np.flatnonzero(np.asarray(points.kind) == "surface")
    if sel.size == 0:
        return []
    X = points.xyz_m[sel]
    N = points.directions[sel]
    N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    D = np.einsum("ij,ij->i", N, X)
    order = np.argsort(-np.asarray(points.strength_db)[sel], kind="stable")
    cos_tol = math.cos(math.radians(angle_tol_deg))
    free = np.ones(sel.size, dtype=bool)
    out: list[Plane] = []
    for i in order:
        if not free[i]:
            continue
        n0, d0 = N[i], D[i]
        for _ in range(3):  # gather, refit, gather again
            member = free & (N @ n0 >= cos_tol) & (np.abs(X @ n0 - d0) <= offset_tol_m)
            member[i] = free[i]
            n0, d0 = _fit(X[member], N[member])
        member = free & (N @ n0 >= cos_tol) & (np.abs(X @ n0 - d0) <= offset_tol_m)
        if member.sum() < min_points:
            free[i] = False
            continue
        free &= ~member
        n0, d0 = _fit(X[member], N[member])
        dist = X[member] @ n0 - d0
        ids = tuple(int(v) for v in np.asarray(points.id)[sel][member])
        out.append(Plane((float(n0[0]), float(n0[1]), float(n0[2])), float(d0), float(np.sqrt(np.mean(dist * dist))),
                         int(member.sum()), ids, int(np.unique(np.asarray(points.ping)[sel][member]).size)))
    out.sort(key=lambda pl: -pl.n_points)  # best supported first (stable: strongest first among equals)
    return out


def _fit(X: NDArray[np.float64], N: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Normal and offset of points X with echo directions N (see :func:`fit_planes`)."""
    nm = N.mean(axis=0)
    nm /= max(float(np.linalg.norm(nm)), 1e-300)
    if X.shape[0] >= 3:
        c = X.mean(axis=0)
        _, sv, vt = np.linalg.svd(X - c, full_matrices=False)
        # the points span the plane when its two in-plane axes are both well populated
        if sv.size >= 2 and sv[1] > 5.0 * max(sv[-1], 1e-12) and sv[1] > 0.05 * math.sqrt(X.shape[0]):
            n = vt[-1]
            n = n if n @ nm >= 0 else -n
            return n, float(np.mean(X @ n))
    return nm, float(np.mean(X @ nm))


def write_planes(path: str, planes: list[Plane]) -> None:
    """Planes as CSV: nx, ny, nz, offset_m, rms_m, n_points, pings."""
    with open(path, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("nx,ny,nz,offset_m,rms_m,n_points,pings\n")
        for pl in planes:
            fh.write(f"{pl.normal[0]:.6f},{pl.normal[1]:.6f},{pl.normal[2]:.6f},{pl.offset_m:.6f},"
                     f"{pl.rms_m:.6f},{pl.n_points},{pl.pings}\n")
