"""The paper's simulation protocol (its Section 8; docs/method.md section 10).

A regular tetrahedron (edge 0.5 m, face abc flat, d up) and point sources at
distances 1 m to 1,000,000 m, bearings 0-355 degrees and elevations -35..+35
degrees in 5 degree steps. Exact (noise-free, near-field-true) range differences
go into a solver; each point's bearing and elevation errors become positional
errors CD = 2 x sin(|err| / 2) (Eq. 15), combined as sqrt(CD_b^2 + CD_e^2)
(Eq. 16).
"""

from __future__ import annotations

from typing import Any

import os
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from tetraloc import solver
from tetraloc.solver import flags as F

__all__ = ["SweepResult", "SweepRow", "run_sweep", "plot_sweep", "PAPER_DISTANCES_M"]

#: Source distances of the protocol, metres.
PAPER_DISTANCES_M = (1.0, 10.0, 100.0, 1_000.0, 10_000.0, 100_000.0, 1_000_000.0)


@dataclass
class SweepRow:
    """Errors at one distance; positional errors in centimetres."""

    distance_m: float
    min_cm: float
    avg_cm: float
    max_cm: float
    n_points: int
    n_ambiguous: int
    max_cm_unambiguous: float
    max_cm_resolved: float
    bearing_error_deg: NDArray[np.float64] = field(repr=False)
    elevation_error_deg: NDArray[np.float64] = field(repr=False)

    def to_dict(self) -> dict:
        return {
            "distance_m": self.distance_m,
            "min_cm": self.min_cm,
            "avg_cm": self.avg_cm,
            "max_cm": self.max_cm,
            "n_points": self.n_points,
            "n_ambiguous": self.n_ambiguous,
            "max_cm_unambiguous": self.max_cm_unambiguous,
            "max_cm_resolved": self.max_cm_resolved,
        }


@dataclass
class SweepResult:
    method: str
    edge_m: float
    up_vertex: str  # the simplex method's up vertex by name ("d"), or "best"
    bearings_deg: NDArray[np.float64]
    elevations_deg: NDArray[np.float64]
    rows: list[SweepRow]

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "edge_m": self.edge_m,
            "up_vertex": self.up_vertex,
            "rows": [r.to_dict() for r in self.rows],
        }


def _wrap(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _positional_cm(
    az: NDArray, el: NDArray, az0: NDArray, el0: NDArray, x: float
) -> tuple[NDArray, NDArray, NDArray]:
    eb = _wrap(az - az0)
    ee = el - el0
    cd_b = 2.0 * x * np.sin(np.abs(eb) / 2.0)
    cd_e = 2.0 * x * np.sin(np.abs(ee) / 2.0)
    return 100.0 * np.hypot(cd_b, cd_e), eb, ee


def run_sweep(
    method: solver.Method = "simplex",
    edge_m: float = 0.5,
    distances_m: tuple[float, ...] = PAPER_DISTANCES_M,
    *,
    up_vertex: int | str = 3,
    step_deg: float = 5.0,
) -> SweepResult:
    """Run the protocol for one solver.

    Parameters
    ----------
    method : {"simplex", "farfield", "exact"}
    edge_m : float > 0
        Edge of the regular tetrahedron, metres.
    distances_m : tuple of float
        Source distances from the centroid, metres.
    up_vertex : 3 (d, the paper's choice) or "best"
        ``simplex`` only: which vertex is read as up (d by default, as the paper
        does; the best-range choice of docs/method.md section 2.5 as an option).
    step_deg : float
        Grid step of bearing and elevation, degrees.

    Returns
    -------
    SweepResult
        Per distance: minimum, average and maximum positional error in cm, the
        count of points the solver flagged ``AMBIGUOUS`` (two sources fit the
        delays; ``exact`` only), the maximum over the other points, and the
        maximum when each ambiguity is resolved towards the truth (as a hint
        such as a previous fix or a known range would).
    """
    g = solver.regular_tetrahedron(edge_m)
    bearings = np.arange(0.0, 360.0, step_deg)
    elevations = np.arange(-35.0, 35.0 + 1e-9, step_deg)
    az0, el0 = np.meshgrid(np.radians(bearings), np.radians(elevations), indexing="ij")
    u = solver.direction_vector(az0.ravel(), el0.ravel())
    rows = []
    for x in distances_m:
        r = solver.range_differences(float(x) * u, g)
        kw: dict[str, Any] = {"up_vertex": up_vertex} if method == "simplex" else {}
        s = solver.solve(r, g, method, **kw)
        tot, eb, ee = _positional_cm(s.azimuth, s.elevation, az0.ravel(), el0.ravel(), float(x))
        amb = (s.flags & F.AMBIGUOUS) != 0
        resolved = tot.copy()
        if np.any(amb):
            alt = s.alt_direction[amb]
            a_az = np.mod(np.arctan2(alt[:, 1], alt[:, 0]), 2 * np.pi)
            a_el = np.arctan2(alt[:, 2], np.hypot(alt[:, 0], alt[:, 1]))
            t_alt, _, _ = _positional_cm(a_az, a_el, az0.ravel()[amb], el0.ravel()[amb], float(x))
            resolved[amb] = np.minimum(tot[amb], t_alt)
        rows.append(
            SweepRow(
                distance_m=float(x),
                min_cm=float(tot.min()),
                avg_cm=float(tot.mean()),
                max_cm=float(tot.max()),
                n_points=int(tot.size),
                n_ambiguous=int(amb.sum()),
                max_cm_unambiguous=float(tot[~amb].max()) if np.any(~amb) else float("nan"),
                max_cm_resolved=float(resolved.max()),
                bearing_error_deg=np.degrees(eb).reshape(az0.shape),
                elevation_error_deg=np.degrees(ee).reshape(az0.shape),
            )
        )
    up_name = "best" if up_vertex == "best" else solver.VERTEX_NAMES[int(up_vertex)]  # "d", as the docs name it
    return SweepResult(method, float(edge_m), up_name, bearings, elevations, rows)


def format_table(res: SweepResult) -> str:
    """The sweep as a fixed-width text table (cm)."""
    lines = [
        f"method {res.method}, regular tetrahedron edge {res.edge_m:g} m"
        + (f", up vertex {res.up_vertex}" if res.method == "simplex" else "")
        + f"; {res.rows[0].n_points} directions per distance",
        f"{'distance_m':>12} {'min_cm':>11} {'avg_cm':>11} {'max_cm':>11}"
        + (f" {'ambiguous':>9} {'max_unamb_cm':>12} {'max_resolved_cm':>15}"
           if any(r.n_ambiguous for r in res.rows) else ""),
    ]
    for r in res.rows:
        line = f"{r.distance_m:>12,.0f} {r.min_cm:>11.3e} {r.avg_cm:>11.3e} {r.max_cm:>11.3e}"
        if any(q.n_ambiguous for q in res.rows):
            line += f" {r.n_ambiguous:>9d} {r.max_cm_unambiguous:>12.3e} {r.max_cm_resolved:>15.3e}"
        lines.append(line)
    return "\n".join(lines)


def plot_sweep(res: SweepResult, out_dir: str | os.PathLike) -> list[str]:
    """Bearing- and elevation-error grids against bearing and elevation, one PNG per distance,
    and a summary of the positional error against distance. Returns the paths written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - depends on the install
        raise RuntimeError(
            "plots need matplotlib: pip install 'tetraloc[plot]' (or pip install matplotlib)"
        ) from None
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    extent = [res.bearings_deg[0], res.bearings_deg[-1], res.elevations_deg[0],
              res.elevations_deg[-1]]
    for row in res.rows:
        fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True, constrained_layout=True)
        for ax, grid, what in (
            (axes[0], row.bearing_error_deg, "bearing error"),
            (axes[1], row.elevation_error_deg, "elevation error"),
        ):
            lim = float(np.max(np.abs(grid))) or 1e-300
            im = ax.imshow(grid.T, origin="lower", aspect="auto", extent=extent, cmap="RdBu_r",
                           vmin=-lim, vmax=lim, interpolation="nearest")
            ax.set_ylabel("elevation (deg)")
            ax.set_title(f"{what} (deg), max |error| {lim:.3g} deg")
            fig.colorbar(im, ax=ax, label="deg")
        axes[1].set_xlabel("bearing (deg)")
        fig.suptitle(f"{res.method}: source at {row.distance_m:,.0f} m, tetrahedron edge "
                     f"{res.edge_m:g} m")
        p = os.path.join(out_dir, f"sweep_{res.method}_{row.distance_m:.0f}m.png")
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    fig, ax = plt.subplots(figsize=(7, 4.5), constrained_layout=True)
    d = [r.distance_m for r in res.rows]
    ax.loglog(d, [max(r.max_cm, 1e-12) for r in res.rows], "o-", label="max")
    ax.loglog(d, [max(r.avg_cm, 1e-12) for r in res.rows], "s-", label="average")
    ax.loglog(d, [max(r.min_cm, 1e-12) for r in res.rows], "^-", label="min")
    if any(r.n_ambiguous for r in res.rows):
        ax.loglog(d, [max(r.max_cm_unambiguous, 1e-12) for r in res.rows], "x--",
                  label="max, unambiguous points")
    ax.set_xlabel("source distance (m)")
    ax.set_ylabel("positional error (cm)")
    ax.set_title(f"{res.method}: positional error (Eq. 16), edge {res.edge_m:g} m")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    p = os.path.join(out_dir, f"sweep_{res.method}_summary.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths
