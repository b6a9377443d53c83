"""Part 1: the solvers against the far-field Cramer-Rao bound (docs/method.md section 3).

Exact range differences of a source seen by the 0.5 m regular tetrahedron plus
independent Gaussian noise of known standard deviation ``sigma_r`` per sensor;
each method's RMS angular error (Monte Carlo) divided by
``solver.angular_rms_bound`` (sqrt(3/2) sigma_r / R for this array, whatever the
direction). Two sweeps: elevation -90..90 deg at bearing 30 deg, and bearing
0..360 deg at elevation 20 deg; each at a far source (plane wave) and near
sources (range 5 m and 1.5 m from the centroid).

Besides the RMS ratio, each point records a robust ratio (median error over the
median the bound implies, bound * sqrt(ln 2)), which separates a few gross
outliers from a wide core, and, at finite range, the near-field CRLB (azimuth,
elevation, range and the common offset unknown; :func:`near_field_bound`) over
the far-field one.

The near-field rows keep the far-field bound as the yardstick (the bound of
docs/method.md section 3): a far-field method there carries the curvature bias
of a plane-wave model, which the ratio shows; ``exact`` models the curvature.
"""

from __future__ import annotations

import math

import numpy as np

from tetraloc import solver

EDGE_M = 0.5
#: Range-difference noise, metres (about 1 us of delay in air).
SIGMA_R_M = 3.0e-4
RANGES_M = (math.inf, 5.0, 1.5)
METHODS = ("farfield", "simplex", "exact")


def _angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle between unit vectors (rows), radians, accurate for small angles."""
    return 2.0 * np.arcsin(np.clip(0.5 * np.linalg.norm(u - v, axis=-1), 0.0, 1.0))


def near_field_bound(g, az, el, range_m, sigma=SIGMA_R_M):
    """CRLB on the angular RMS error of a source at finite range, radians.

    Unknowns: the direction (two angles in the tangent plane at the true
    direction, so the bound also holds at the poles, where azimuth is undefined),
    the range and a common offset of the range differences; Fisher matrix
    H^T H / sigma^2 from the numerical Jacobian H of the exact range differences.
    Angular RMS = sqrt of the trace of the tangent-angle covariance.
    """
    u = solver.direction_vector(az, el)
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(u, a)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(u, t1)

    def model(x):
        v = u + x[0] * t1 + x[1] * t2
        return solver.range_differences(g.centroid_m + (range_m + x[2]) * v / np.linalg.norm(v), g)

    h = np.array([1e-6, 1e-6, 1e-6 * range_m])
    cols = [(model(np.eye(3)[i] * h[i]) - model(-np.eye(3)[i] * h[i])) / (2 * h[i]) for i in range(3)]
    H = np.column_stack(cols + [np.ones(g.n_sensors)])
    C = sigma**2 * np.linalg.inv(H.T @ H)
    return float(math.sqrt(C[0, 0] + C[1, 1]))


def ratio_point(g, az, el, range_m, n, rng, sigma=SIGMA_R_M):
    u = solver.direction_vector(az, el)
    if math.isinf(range_m):
        r0 = solver.far_field_range_differences(u, g)
    else:
        r0 = solver.range_differences(g.centroid_m + range_m * u, g)
    r = r0[None, :] + rng.normal(0.0, sigma, (n, 4))
    bound = float(solver.angular_rms_bound(g, sigma, u))
    out = {}
    for m in METHODS:
        # the exact solver decides whether the range is observable against the noise it is
        # told; without sigma_m it assumes round-off only and keeps noise-made near solutions
        kw = {"min_range_m": 0.5, "sigma_m": sigma} if m == "exact" else {}
        d = solver.solve(r, g, m, **kw).direction
        e = _angle(d, u[None, :])
        e = e[np.isfinite(e)]
        out[m] = float(np.sqrt(np.mean(e**2)) / bound) if e.size else float("nan")
        # robust view: the median error over the median of a Rayleigh-like error of the same RMS
        out[m + "_median"] = float(np.median(e) / (bound * math.sqrt(math.log(2.0)))) if e.size else float("nan")
    if not math.isinf(range_m):
        nb = near_field_bound(g, az, el, range_m, sigma)
        out["nf_bound_over_ff"] = nb / bound
    return out, bound


def run(quick: bool = False, seed: int = 0) -> dict:
    g = solver.regular_tetrahedron(EDGE_M)
    rng = np.random.default_rng(seed)
    n = 4000 if quick else 20000
    step = 10.0 if quick else 5.0
    els = np.arange(-90.0, 90.0 + 1e-9, step)
    azs = np.arange(0.0, 360.0 + 1e-9, 2 * step)
    res = {"sigma_r_m": SIGMA_R_M, "edge_m": EDGE_M, "circumradius_m": g.circumradius_m, "trials": n,
           "bound_deg": math.degrees(float(solver.angular_rms_bound(g, SIGMA_R_M))),
           "bound_formula": "sqrt(3/2) sigma_r / R (docs/method.md section 3)", "sweeps": {}}
    for rng_m in RANGES_M:
        key = "far" if math.isinf(rng_m) else f"{rng_m:g}m"
        ev = {m: [] for m in METHODS}
        ev.update({m + "_median": [] for m in METHODS})
        ev["nf_bound_over_ff"] = []
        for el in els:
            r, _ = ratio_point(g, math.radians(30.0), math.radians(el), rng_m, n, rng)
            for k in ev:
                ev[k].append(r.get(k, 1.0))
        bv = {k: [] for k in ev}
        for az in azs:
            r, _ = ratio_point(g, math.radians(az), math.radians(20.0), rng_m, n, rng)
            for k in bv:
                bv[k].append(r.get(k, 1.0))
        res["sweeps"][key] = {"range_m": None if math.isinf(rng_m) else rng_m,
                              "elevation_deg": els.tolist(), "vs_elevation": ev,
                              "azimuth_deg": azs.tolist(), "vs_bearing": bv}
    for m in METHODS:
        s = {}
        for key, sw in res["sweeps"].items():
            v = np.array(sw["vs_elevation"][m] + sw["vs_bearing"][m])
            med = np.array(sw["vs_elevation"][m + "_median"] + sw["vs_bearing"][m + "_median"])
            nf = np.array(sw["vs_elevation"]["nf_bound_over_ff"] + sw["vs_bearing"]["nf_bound_over_ff"])
            s[key] = {"max_ratio": float(np.nanmax(v)), "mean_ratio": float(np.nanmean(v)),
                      "min_ratio": float(np.nanmin(v)), "max_median_ratio": float(np.nanmax(med)),
                      "max_ratio_to_near_field_bound": float(np.nanmax(v / nf))}
        res[m] = {"max_ratio": s["far"]["max_ratio"], "mean_ratio": s["far"]["mean_ratio"],
                  "min_ratio": s["far"]["min_ratio"], "by_range": s}
    return res


def plot(res: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(res["sweeps"])
    fig, ax = plt.subplots(2, len(keys), figsize=(4.2 * len(keys), 6.5), squeeze=False)
    for j, key in enumerate(keys):
        sw = res["sweeps"][key]
        for m in METHODS:
            ax[0, j].plot(sw["elevation_deg"], sw["vs_elevation"][m], marker=".", label=m)
            ax[1, j].plot(sw["azimuth_deg"], sw["vs_bearing"][m], marker=".", label=m)
        if key != "far":
            ax[0, j].plot(sw["elevation_deg"], sw["vs_elevation"]["nf_bound_over_ff"], "k--", lw=1,
                          label="near-field CRLB")
            ax[1, j].plot(sw["azimuth_deg"], sw["vs_bearing"]["nf_bound_over_ff"], "k--", lw=1,
                          label="near-field CRLB")
        title = "far field" if key == "far" else f"range {key}"
        ax[0, j].set_title(f"{title}: bearing 30 deg")
        ax[1, j].set_title(f"{title}: elevation 20 deg")
        ax[0, j].set_xlabel("elevation, deg")
        ax[1, j].set_xlabel("bearing, deg")
        for a in ax[:, j]:
            a.axhline(1.0, color="k", lw=0.8)
            a.set_yscale("log")
            a.grid(True, which="both", alpha=0.3)
        ax[0, j].set_ylabel("RMS error / CRLB")
        ax[1, j].set_ylabel("RMS error / CRLB")
    ax[0, 0].legend()
    ax[0, -1].legend()
    fig.suptitle(f"Solvers vs the far-field CRLB (tetra 0.5 m, sigma_r = {res['sigma_r_m'] * 1e3:g} mm, "
                 f"bound {res['bound_deg']:.3f} deg)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    import json
    import time
    t = time.perf_counter()
    r = run(quick=True)
    print(json.dumps({m: r[m] for m in METHODS}, indent=1), time.perf_counter() - t)
