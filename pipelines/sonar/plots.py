"""Plots of a sonar point map (matplotlib, imported only when a plot is made)."""

from __future__ import annotations

from typing import Any

import numpy as np

from tetraloc.solver import ArrayGeometry

from .errors import SonarError
from .points import PointMap
from .surfaces import Plane

__all__ = ["plot_points"]


def _plane_patch(pl: Plane, xyz: np.ndarray) -> np.ndarray:
    """Corners (5, 3; closed) of a rectangle of the plane around its points (at least 0.5 m a side)."""
    n = np.asarray(pl.normal, dtype=np.float64)
    a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    pts = xyz if xyz.shape[0] else np.zeros((1, 3))
    c = pts.mean(axis=0)
    c = c - (float(n @ c) - pl.offset_m) * n
    ua, ub = (pts - c) @ a, (pts - c) @ b
    ha = max(0.25, 0.5 * float(np.ptp(ua)) + 0.15)
    hb = max(0.25, 0.5 * float(np.ptp(ub)) + 0.15)
    ca, cb = 0.5 * (ua.max() + ua.min()), 0.5 * (ub.max() + ub.min())
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1)]
    return np.array([c + (ca + sa * ha) * a + (cb + sb * hb) * b for sa, sb in corners])


def plot_points(points: PointMap, path: str, geometry: ArrayGeometry | None = None, title: str = "",
                planes: list[Plane] | None = None, poses: np.ndarray | None = None) -> None:
    """The points in 3D and as a top view (x-y), coloured by strength; the receivers as black triangles.

    ``planes`` (:func:`fit_planes`) are drawn as rectangles around their points (in a merged map
    those that more than one echo supports, at most ten); ``poses`` (P, 3) array positions (a moving
    array) as a black path.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        raise SonarError("plots need matplotlib: pip install 'tetraloc[plot]'") from None
    xyz = points.xyz_m
    s = points.strength_db
    fig = plt.figure(figsize=(12, 5.5), constrained_layout=True)
    a3 = fig.add_subplot(1, 2, 1, projection="3d")
    a2 = fig.add_subplot(1, 2, 2)
    kw: dict[str, Any] = dict(c=s, cmap="viridis", s=14)
    if len(points):
        sc = a3.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], **kw)
        a2.scatter(xyz[:, 0], xyz[:, 1], **kw)
        fig.colorbar(sc, ax=[a3, a2], label="strength (dB re pulse)", shrink=0.8)
    ids = {int(v): i for i, v in enumerate(np.asarray(points.id))}
    shown = list(planes or [])
    if any(pl.n_points > 1 for pl in shown):  # a merged map: the planes that several echoes support
        shown = [pl for pl in shown if pl.n_points > 1]
    shown = sorted(shown, key=lambda pl: -pl.n_points)[:10]
    for j, pl in enumerate(shown):
        rows = [ids[i] for i in pl.point_ids if i in ids]
        corners = _plane_patch(pl, xyz[rows] if rows else np.zeros((0, 3)))
        col = f"C{j % 10}"
        a3.plot(corners[:, 0], corners[:, 1], corners[:, 2], color=col, lw=1.2)
        a2.plot(corners[:, 0], corners[:, 1], color=col, lw=1.0, alpha=0.7,
                label=f"plane {j}: {pl.n_points} pts, RMS {pl.rms_m * 100:.1f} cm")
    if poses is not None and len(poses):
        pp = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        a3.plot(pp[:, 0], pp[:, 1], pp[:, 2], "k.-", ms=3, lw=0.8)
        a2.plot(pp[:, 0], pp[:, 1], "k.-", ms=3, lw=0.8, label="array path")
        xyz = np.vstack([xyz, pp])
    if shown or poses is not None:
        a2.legend(loc="upper right", fontsize=7)
    if geometry is not None:
        g = geometry.positions_m
        a3.scatter(g[:, 0], g[:, 1], g[:, 2], c="k", marker="^", s=20)
        a2.scatter(g[:, 0], g[:, 1], c="k", marker="^", s=20, label="receivers")
        a2.legend(loc="upper right")
    allp = np.vstack([xyz, geometry.positions_m]) if geometry is not None else xyz
    if allp.shape[0]:
        a3.set_box_aspect(tuple(np.maximum(np.ptp(allp, axis=0), 0.05 * max(float(np.ptp(allp)), 1e-3))))
    a3.set_xlabel("x (m)")
    a3.set_ylabel("y (m)")
    a3.set_zlabel("z (m)")
    a3.set_title("3D")
    a2.set_xlabel("x (m)")
    a2.set_ylabel("y (m)")
    a2.set_aspect("equal", adjustable="datalim")
    a2.grid(alpha=0.3)
    a2.set_title("top view")
    fig.suptitle(f"{title}: {len(points)} points" if title else f"{len(points)} points")
    fig.savefig(path, dpi=110)
    plt.close(fig)
