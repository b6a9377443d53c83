"""Plots of a sonar point map (matplotlib, imported only when a plot is made)."""

from __future__ import annotations

from typing import Any

import numpy as np

from tetraloc.solver import ArrayGeometry

from .errors import SonarError
from .points import PointMap

__all__ = ["plot_points"]


def plot_points(points: PointMap, path: str, geometry: ArrayGeometry | None = None, title: str = "") -> None:
    """The points in 3D and as a top view (x-y), coloured by strength; the receivers as black triangles."""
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
