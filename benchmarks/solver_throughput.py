"""Solver throughput: solutions per second for each method, with baselines measured in the same run.

Baselines:
- a vectorised numpy far-field least-squares solve producing the same outputs
  (direction, azimuth, elevation, consistency ratio);
- a plain memory copy of the same input bytes (the limit: no solver can read its
  input faster);
- a per-row ``numpy.linalg.lstsq`` solve of the far-field equations with an
  unknown offset (the "solve the equations" approach the paper compares with).

Each method's rate is also given as a fraction of the memory copy's, and with the
bytes a solve reads and writes per row (the input, and the output arrays the public
call allocates and fills; outputs a method does not compute are constant views that
take no memory per row): the copy reads and writes the input's 32 bytes. ``farfield`` and
``simplex`` are also timed writing into an earlier solution's arrays (``solve(..., out=)``),
the like of the copy into an existing array: a new array's pages are zeroed by the system on
first touch, which is most of these two solvers' time on millions of rows.

Run:  python benchmarks/solver_throughput.py [--rows 4000000] [--repeat 3]
(part 4 of ``python -m benchmarks``). Prints a table and the ratios. Not a test:
nothing here asserts. On a shared machine pin it (``taskset``) and compare
versions in one run: the absolute figures move with the load.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from tetraloc import solver  # noqa: E402
from tetraloc.solver._solve import _prepared  # noqa: E402


def _best_time(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _best_times_in_turn(fns, repeat: int) -> list[float]:
    """Best time of each of ``fns``, run in turn ``repeat`` times (A, B, A, B, ...)."""
    best = [np.inf] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def numpy_farfield(r: np.ndarray, pinv: np.ndarray, gram: np.ndarray):
    """Vectorised numpy version of the far-field LS solve, same outputs as the kernel (no flags).

    What a user would write: whole-array operations, one pass each (about 13 of them,
    each reading and writing N-row temporaries)."""
    rc = r - r.mean(axis=1, keepdims=True)
    u = -(rc @ pinv.T)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    az = np.mod(np.arctan2(u[:, 1], u[:, 0]), 2 * np.pi)
    el = np.arctan2(u[:, 2], np.hypot(u[:, 0], u[:, 1]))
    q = np.einsum("nk,nk->n", rc, rc) / np.einsum("ni,ij,nj->n", u, gram, u)
    return u, az, el, q


def lstsq_rows(r: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Per-row least squares of r_k = -u . s_k + c0 for (u, c0)."""
    a = np.hstack([-positions, np.ones((positions.shape[0], 1))])
    out = np.empty((r.shape[0], 3))
    for n in range(r.shape[0]):
        x = np.linalg.lstsq(a, r[n], rcond=None)[0]
        out[n] = x[:3] / np.linalg.norm(x[:3])
    return out


def bytes_per_row(sol) -> tuple[int, int]:
    """(read, written) bytes per row of a public solve: the float64 input, and the output
    arrays that own memory (a broadcast constant, strides 0, takes none)."""
    n = len(sol)
    written = 0
    for name in ("direction", "azimuth", "elevation", "range_m", "consistency", "flags", "up_vertex",
                 "face_elevation", "azimuth_std", "elevation_std", "range_std_m", "alt_direction",
                 "alt_range_m"):
        a = getattr(sol, name)
        if 0 not in a.strides:
            written += a.nbytes
    return 4 * 8, written // n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=4_000_000, help="rows per batch (default 4e6)")
    ap.add_argument("--repeat", type=int, default=3, help="timings per case; the best is kept")
    ap.add_argument("--lstsq-rows", type=int, default=20_000,
                    help="rows for the per-row lstsq baseline (its rate is per row)")
    args = ap.parse_args(argv)
    import numba

    n = args.rows
    rng = np.random.default_rng(1)
    g = solver.regular_tetrahedron(0.5)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = np.ascontiguousarray(solver.far_field_range_differences(u, g) + rng.normal(0, 1e-4, (n, 4)))
    prep = _prepared(g)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, numba {numba.__version__} "
          f"({numba.get_num_threads()} threads), numpy {np.__version__}, python "
          f"{platform.python_version()}")
    print(f"batch: {n:,} rows x 4 range differences (float64, {r.nbytes / 1e6:.0f} MB)\n")
    solver.warmup()

    rates = {}
    dst = np.empty_like(r)
    t = _best_time(lambda: np.copyto(dst, r), args.repeat)
    rates["memory copy"] = n / t
    # the same into a new array, as a solve must return new arrays: their pages are zeroed by
    # the system on first touch
    t = _best_time(lambda: r.copy(), args.repeat)
    rates["memory copy to a new array"] = n / t
    t = _best_time(lambda: numpy_farfield(r, prep.pinv, prep.gram), args.repeat)
    rates["numpy vectorised LS"] = n / t
    m = args.lstsq_rows
    t = _best_time(lambda: lstsq_rows(r[:m], g.centred_m), 1)
    rates["numpy lstsq per row"] = m / t
    into = {}
    for method in solver.METHODS:
        for par, label in ((False, "1 thread"), (True, f"{numba.get_num_threads()} threads")):
            fns = [lambda method=method, par=par: solver.solve(r, g, method, parallel=par)]
            if method != "exact":
                # the same into the arrays of an earlier solution (solve(..., out=)): no new pages to
                # zero, as the copy above writes into an existing array; timed in turn with the public
                # call, so that both see the same phases of a shared host
                prev = solver.solve(r, g, method, parallel=par)
                fns.append(lambda method=method, par=par, prev=prev: solver.solve(r, g, method, parallel=par,
                                                                                   out=prev))
            # every method repeated, exact too: one timing of it moved by 30 % between runs
            times = _best_times_in_turn(fns, args.repeat)
            rates[f"{method} ({label})"] = n / times[0]
            if len(times) > 1:
                into[f"{method} ({label}, out=)"] = n / times[1]
    rates.update(into)

    # check the baseline agrees with the solver, so the comparison is like for like
    ref = numpy_farfield(r[:1000], prep.pinv, prep.gram)[0]
    got = solver.solve(r[:1000], g, "farfield").direction
    assert np.allclose(ref, got, atol=1e-12), "numpy baseline and solver disagree"

    moved = {}
    for method in solver.METHODS:
        moved[method] = bytes_per_row(solver.solve(r[:1000], g, method))

    base = rates["numpy vectorised LS"]
    copy = rates["memory copy"]
    print(f"{'case':34} {'solutions/s':>14} {'x numpy LS':>11} {'x copy':>8}")
    for k, v in rates.items():
        print(f"{k:34} {v:14,.0f} {v / base:11.2f} {v / copy:8.3f}")
    lst = rates["numpy lstsq per row"]
    print()
    print("bytes per row (public call): memory copy reads 32, writes 32; x copy above is against the "
          "copy into an existing array")
    for method, (rd, wr) in moved.items():
        best = max(v for k, v in rates.items() if k.startswith(method + " "))
        print(f"{method:8} reads {rd} B, writes {wr} B per row; at its best rate "
              f"{best * (rd + wr) / 1e9:.2f} GB/s moved (the copy {copy * 64 / 1e9:.2f} GB/s)")
    print()
    for method in solver.METHODS:
        best = max(v for k, v in rates.items() if k.startswith(method + " ") and "out=" not in k)
        print(f"{method:8} best {best / base:6.2f}x numpy vectorised LS, {best / lst:9,.0f}x per-row "
              f"lstsq, {best / copy:5.3f} of a memory copy")
    new_copy = rates["memory copy to a new array"]
    for method in ("simplex", "farfield"):
        best = max(v for k, v in rates.items() if k.startswith(method + " ") and "out=" not in k)
        into = max(v for k, v in rates.items() if k.startswith(method + " ") and "out=" in k)
        print(f"{method:8} into new arrays {best / new_copy:5.3f} of a copy into a new array; with out= "
              f"{into / copy:5.3f} of a copy into an existing array")
    return 0


if __name__ == "__main__":
    sys.exit(main())
