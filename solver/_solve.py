"""Checked public solvers in front of the numba kernels of :mod:`solver._kernels`."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from . import _kernels as K
from ._flags import AMBIGUOUS, DEGENERATE, DEGRADED, INVALID, NO_DIRECTION
from .geometry import ArrayGeometry, GeometryError, check_speed

__all__ = [
    "Method",
    "METHODS",
    "Solution",
    "DegradedSolution",
    "solve",
    "solve_delays",
    "solve_degraded",
    "range_from_height",
    "angular_rms_bound",
    "warmup",
    "fixed_range_fits",
]

Method = Literal["simplex", "farfield", "exact"]
METHODS: tuple[Method, ...] = get_args(Method)

#: Rows from which the parallel build of a kernel is used.
PARALLEL_MIN_ROWS = 20_000
#: Rows from which ``farfield`` and ``simplex`` on four sensors run the kernels written for
#: SIMD code (solver._kernels._farfield4_rows, _simplex4_rows; about 4x the rows per second).
#: Smaller batches -- a pipeline's blocks -- keep the row-by-row kernels, to the bit as before.
#: Both compute the same formulas, but the compiler orders the sums of the unrolled
#: four-sensor form differently, so the two agree to round-off (a few ulps of a direction),
#: not to the bit (the old serial and parallel builds already differed so in the consistency
#: ratio); tests/test_solver_simd.py holds them together.
SIMD_MIN_ROWS = PARALLEL_MIN_ROWS
#: Default tolerance on the far-field consistency ratio before a row is flagged.
CONSISTENCY_TOL = 0.25


@dataclass(frozen=True)
class Solution:
    """Directions solved from a batch of range differences.

    Arrays have one entry per input row (shape (N,), ``direction`` (N, 3)); a
    single row in gives 0-d arrays and ``direction`` of shape (3,).

    Attributes
    ----------
    method : str
        ``"simplex"``, ``"farfield"`` or ``"exact"``.
    direction : ndarray
        Unit vector from the array centroid towards the source, array frame.
    azimuth : ndarray
        Bearing in radians, in [0, 2 pi), from +x towards +y.
    elevation : ndarray
        Radians above the xy-plane, in [-pi/2, pi/2].
    range_m : ndarray
        Distance from the centroid in metres where observable (``exact`` only),
        else NaN.
    consistency : ndarray
        Far-field consistency ratio (docs/method.md section 7.1): 1 for a clean far source.
    flags : ndarray of uint16
        Bits of :mod:`solver.flags`; 0 is a clean solve. Rows with NaN or inf
        input have the ``INVALID`` bit and NaN outputs.
    up_vertex : ndarray of int8
        ``simplex``: the vertex read as "up" (0..3 = a..d); -1 otherwise.
    face_elevation : ndarray
        ``simplex``: magnitude of the angle to the face plane from Eq. 14
        (corrected), radians, a check on the vertex elevation; NaN otherwise.
    azimuth_std, elevation_std : ndarray
        Standard deviations in radians for the given delay noise, NaN when
        none was given.
    range_std_m : ndarray
        Standard deviation of ``range_m`` in metres (``exact`` with noise), else NaN.
    alt_direction, alt_range_m : ndarray
        ``exact``: where two sources explain the delays equally well (flag
        ``AMBIGUOUS``; with four sensors this happens, mostly for sources within
        a few array sizes), the solution not chosen; NaN elsewhere.
    """

    method: str
    direction: NDArray[np.float64]
    azimuth: NDArray[np.float64]
    elevation: NDArray[np.float64]
    range_m: NDArray[np.float64]
    consistency: NDArray[np.float64]
    flags: NDArray[np.uint16]
    up_vertex: NDArray[np.int8]
    face_elevation: NDArray[np.float64]
    azimuth_std: NDArray[np.float64]
    elevation_std: NDArray[np.float64]
    range_std_m: NDArray[np.float64]
    alt_direction: NDArray[np.float64]
    alt_range_m: NDArray[np.float64]

    @property
    def ok(self) -> NDArray[np.bool_]:
        """True where a direction was found (no ``INVALID`` or ``DEGENERATE`` bit)."""
        return (self.flags & NO_DIRECTION) == 0

    def __len__(self) -> int:
        return 1 if self.flags.ndim == 0 else int(self.flags.shape[0])


@dataclass(frozen=True)
class DegradedSolution:
    """Three-sensor solve (docs/method.md section 5): a direction and its mirror in the face plane.

    Attributes
    ----------
    direction : ndarray, shape (N, 3)
        The chosen unit vector: the one the hint picks, else the one on the side
        the face normal points to (flagged ``AMBIGUOUS``).
    mirror : ndarray, shape (N, 3)
        The other solution, reflected in the face plane.
    azimuth, elevation : ndarray, shape (N,)
        Angles of ``direction`` in radians.
    face_angle : ndarray, shape (N,)
        Magnitude of the angle between the source direction and the face plane.
    normal : ndarray, shape (3,)
        Unit normal of the face; ``direction`` is on its side when unresolved.
    flags : ndarray of uint16
        ``DEGRADED`` always; ``AMBIGUOUS`` where no hint resolved the mirror.
    """

    direction: NDArray[np.float64]
    mirror: NDArray[np.float64]
    azimuth: NDArray[np.float64]
    elevation: NDArray[np.float64]
    face_angle: NDArray[np.float64]
    normal: NDArray[np.float64]
    flags: NDArray[np.uint16]

    @property
    def resolved(self) -> NDArray[np.bool_]:
        """True where the up/down ambiguity was resolved by a hint."""
        return (self.flags & (AMBIGUOUS | NO_DIRECTION)) == 0


# -- prepared geometry --------------------------------------------------------------
@dataclass(frozen=True)
class _Prepared:
    centred: NDArray[np.float64]
    pinv: NDArray[np.float64]
    gram: NDArray[np.float64]
    scale_m: float


@functools.lru_cache(maxsize=64)
def _prepared(geometry: ArrayGeometry) -> _Prepared:
    s = np.ascontiguousarray(geometry.centred_m)
    return _Prepared(s, np.ascontiguousarray(np.linalg.pinv(s)), s.T @ s, geometry.aperture_m)


@functools.lru_cache(maxsize=64)
def _prepared_simplex(geometry: ArrayGeometry):
    geometry.require_tetrahedron()
    s = geometry.centred_m
    radii = np.linalg.norm(s, axis=1)
    axes = s / radii[:, None]
    face_pinv = np.zeros((4, 3, 4))
    for k in range(4):
        others = [j for j in range(4) if j != k]
        w = s[others] - s[others].mean(axis=0)
        face_pinv[k][:, others] = np.linalg.pinv(w)
    return np.ascontiguousarray(axes), radii, face_pinv


@functools.lru_cache(maxsize=64)
def _prepared_exact(geometry: ArrayGeometry):
    s = geometry.centred_m
    a = 2.0 * (s[1:] - s[0])
    return np.ascontiguousarray(np.linalg.pinv(a)), np.sum(s * s, axis=1)


def _check_rows(x: ArrayLike, m: int, what: str, unit: str) -> tuple[NDArray[np.float64], bool]:
    try:
        arr = np.asarray(x)
    except Exception as exc:  # pragma: no cover - numpy's own message is clear
        raise InputError(f"{what} must be an array of numbers in {unit}: {exc}") from None
    if arr.dtype.kind == "c":
        raise InputError(f"{what} must be real numbers in {unit}; got complex values")
    if arr.dtype.kind not in "fiub":
        try:
            arr = arr.astype(np.float64)
        except (TypeError, ValueError):
            raise InputError(
                f"{what} must be an array of numbers in {unit}; got dtype {arr.dtype}"
            ) from None
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != m:
        raise InputError(
            f"{what} must have shape (N, {m}) or ({m},): one {unit} value per sensor of the "
            f"{m}-sensor array; got shape {np.shape(x)}"
        )
    return np.ascontiguousarray(arr, dtype=np.float64), single


def _pick(kernels, nrows: int, parallel: bool | None):
    use = nrows >= PARALLEL_MIN_ROWS if parallel is None else bool(parallel)
    return kernels[1] if use else kernels[0]


#: The outputs each method's kernel writes, every one for every row (so new ones need no initial
#: values, and ``solve(..., out=)`` may pass used ones): name -> (trailing shape, dtype).
_WRITTEN: dict[str, dict[str, tuple[tuple[int, ...], type]]] = {
    "farfield": {"direction": ((3,), np.float64), "azimuth": ((), np.float64), "elevation": ((), np.float64),
                 "consistency": ((), np.float64), "flags": ((), np.uint16)},
}
_WRITTEN["simplex"] = {**_WRITTEN["farfield"], "up_vertex": ((), np.int8), "face_elevation": ((), np.float64)}
_WRITTEN["exact"] = {**_WRITTEN["farfield"], "range_m": ((), np.float64), "alt_direction": ((3,), np.float64),
                     "alt_range_m": ((), np.float64)}


def _run(
    r: NDArray[np.float64],
    geometry: ArrayGeometry,
    method: str,
    up: int,
    tol: float,
    parallel: bool | None,
    sigma: NDArray[np.float64] | None = None,
    min_range_m: float = 0.0,
    max_range_m: float = math.inf,
    into: dict[str, NDArray] | None = None,
) -> dict[str, NDArray]:
    """The kernel's outputs for the rows ``r``: new arrays, or those of ``into`` (checked by
    :func:`_out_arrays`), which every kernel writes in full for every row."""
    n, m = r.shape
    prep = _prepared(geometry)
    # outputs a method does not compute: read-only views, no memory per row
    up_none, nan_rows, nan_dirs = _absent(n)
    out: dict[str, NDArray] = dict(up_vertex=up_none, face_elevation=nan_rows, range_m=nan_rows,
                                   alt_direction=nan_dirs, alt_range_m=nan_rows)
    out.update(into if into is not None else
               {name: np.empty((n, *tail), dtype=dtype) for name, (tail, dtype) in _WRITTEN[method].items()})
    if n == 0:
        return out
    simd = m == 4 and n >= SIMD_MIN_ROWS
    if method == "farfield":
        _pick(K.farfield4 if simd else K.farfield, n, parallel)(
            r, prep.pinv, prep.gram, tol, out["direction"], out["azimuth"], out["elevation"], out["consistency"],
            out["flags"],
        )
    elif method == "simplex":
        axes, radii, face_pinv = _prepared_simplex(geometry)
        _pick(K.simplex4 if simd else K.simplex, n, parallel)(
            r, axes, radii, face_pinv, prep.gram, up, tol, out["direction"], out["azimuth"],
            out["elevation"], out["consistency"], out["flags"], out["up_vertex"],
            out["face_elevation"],
        )
    else:
        ainv, sq = _prepared_exact(geometry)
        sig = np.zeros(n) if sigma is None else np.ascontiguousarray(sigma, dtype=np.float64)
        _pick(K.exact4 if m == 4 else K.exact, n, parallel)(
            r, prep.centred, ainv, sq, prep.pinv, prep.gram, sig,
            1.0 / min_range_m if min_range_m > 0 else np.inf, 1.0 / max_range_m, tol, out["direction"],
            out["azimuth"], out["elevation"], out["consistency"], out["flags"], out["range_m"],
            out["alt_direction"], out["alt_range_m"],
        )
    return out


def _out_arrays(out: object, method: str, r: NDArray[np.float64], single: bool) -> dict[str, NDArray]:
    """The arrays of ``out`` that ``method``'s kernel will overwrite, after checking that it can."""
    if not isinstance(out, Solution):
        raise InputError(f"out must be a Solution returned by an earlier solve(); got {type(out).__name__}")
    if single or out.flags.ndim != 1:
        raise InputError("out= works with batches: give range_diffs_m of shape (N, M) and an out solved from "
                         "(N, M) rows, not a single row")
    if out.method != method:
        raise InputError(f"out holds a {out.method!r} solution and cannot take the outputs of method {method!r}: "
                         f"pass an out solved with method={method!r}")
    n = r.shape[0]
    arrays: dict[str, NDArray] = {}
    for name, (tail, dtype) in _WRITTEN[method].items():
        a = getattr(out, name)
        if not (isinstance(a, np.ndarray) and a.shape == (n, *tail) and a.dtype == dtype
                and a.flags.c_contiguous and a.flags.writeable):
            raise InputError(
                f"out.{name} cannot take {n} rows: it must be a writeable C-contiguous {np.dtype(dtype).name} "
                f"array of shape {(n, *tail)}; got {getattr(a, 'shape', None)} "
                f"(pass an out solved from {n} rows by the same method, or no out)"
            )
        if np.may_share_memory(a, r):
            raise InputError(f"out.{name} overlaps range_diffs_m: the solve would overwrite its own input; "
                             "pass input and out in separate arrays")
        for other, b in arrays.items():
            if np.may_share_memory(a, b):
                raise InputError(f"out.{name} and out.{other} share memory: each output needs its own array "
                                 "(pass an out returned by solve())")
        arrays[name] = a
    return arrays


@functools.lru_cache(maxsize=64)
def _absent(n: int) -> tuple[NDArray, NDArray, NDArray]:
    """The constants of outputs not computed, for n rows: up vertex -1 (n,), NaN (n,) and NaN (n, 3)
    (one cached look-up for the five outputs of a call)."""
    return _constant(-1, (n,), np.int8), _constant(np.nan, (n,)), _constant(np.nan, (n, 3))


def _constant(value, shape, dtype=np.float64) -> NDArray:
    """A read-only array of one value that takes no memory per element (cached: a pipeline asks for
    the same few, one or ten rows at a time, and ``np.broadcast_to`` costs microseconds a call)."""
    return _constant_cached(value, tuple(shape), np.dtype(dtype).str)


@functools.lru_cache(maxsize=256)
def _constant_cached(value, shape: tuple[int, ...], dtype: str) -> NDArray:
    # a NaN key matches by identity (the callers pass np.nan); another NaN object is a new entry
    return np.broadcast_to(np.asarray(value, dtype=dtype), shape)


def _check_method(method: str, geometry: ArrayGeometry) -> None:
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    if geometry.n_sensors < 4 or geometry.is_coplanar:
        raise GeometryError(
            f"method {method!r} needs a 3-D array of at least 4 sensors not all in one plane; "
            f"this one has {geometry.n_sensors}"
            + (" in one plane" if geometry.n_sensors >= 4 else "")
            + ". Use solve_degraded() for three sensors"
        )
    if method == "simplex":
        geometry.require_tetrahedron()


def solve(
    range_diffs_m: ArrayLike,
    geometry: ArrayGeometry,
    method: Method = "farfield",
    *,
    up_vertex: int | Literal["best"] = "best",
    sigma_m: ArrayLike | None = None,
    min_range_m: float = 0.0,
    max_range_m: float = math.inf,
    consistency_tol: float = CONSISTENCY_TOL,
    parallel: bool | None = None,
    stds: bool = True,
    out: Solution | None = None,
) -> Solution:
    """Direction (and, with ``method="exact"``, range) of a source from range differences.

    Parameters
    ----------
    range_diffs_m : array_like, shape (N, M) or (M,)
        r_k = c * tau_k in metres: how much farther the source is from sensor k
        than from a common reference. Any common offset per row is allowed.
        Rows with NaN or inf come back flagged ``INVALID``, with NaN outputs.
    geometry : ArrayGeometry
        The array; M sensors, not all in one plane.
    method : {"farfield", "simplex", "exact"}
        ``"farfield"``: least squares for any geometry (docs/method.md section 3), the efficient
        estimator for a far source. ``"simplex"``: the paper's direct method
        (docs/method.md section 2), regular tetrahedron only. ``"exact"``: closed-form near-field
        solve with range, far-field fallback (docs/method.md section 4).
    up_vertex : "best" or int in 0..3
        ``simplex``: which vertex to read as "up"; ``"best"`` picks, per row, the
        vertex whose reading is nearest its equator (the paper's Section 6;
        docs/method.md section 2.5).
    sigma_m : float or array_like of shape (N,), optional
        Standard deviation of the independent range-difference noise in metres
        (c times the delay noise). When given, ``azimuth_std``,
        ``elevation_std`` (and ``range_std_m`` for ``exact``) are propagated
        through the solver to first order. For ``exact`` give it with measured
        data: the near-field direction is kept only where the near solution fits
        better than the far field by more than a far source would plausibly
        produce, weighed by how far apart the two directions are, and the range is
        reported only where the inverse range also exceeds 5 of its standard
        deviations (docs/method.md section 4.3). Without ``sigma_m`` only
        round-off is assumed, so near solutions made by the noise are kept and
        far sources lose much of their accuracy (``python -m benchmarks``,
        part 1, compares the solvers with the bound).
    min_range_m : float >= 0
        ``exact``: sources nearer than this to the centroid are not considered.
        With four sensors, a second source position often fits the same delays
        (mostly within a few array sizes of the centroid; flag ``AMBIGUOUS``);
        a known minimum range removes it.
    max_range_m : float > min_range_m, or inf
        ``exact``: the source is known to be within this distance of the
        centroid (a room, a test tank). The far field is then ruled out: the best
        near solution within the range limits is taken even where a plane wave
        fits almost as well -- the directions where, without this, the solver
        keeps the far-field fit and its curvature bias (``python -m
        benchmarks``, part 1). ``FARFIELD_FALLBACK`` only when no near solution
        lies within the limits.
    consistency_tol : float >= 0
        Rows whose far-field consistency ratio differs from 1 by more get the
        ``INCONSISTENT`` flag (for ``exact``, only when it fell back to far field).
    parallel : bool, optional
        Use the multi-threaded kernel (default: for batches of 20,000 rows or more).
    stds : bool
        Propagate ``sigma_m`` to ``azimuth_std``, ``elevation_std`` and ``range_std_m``
        (default). ``False`` leaves them NaN and skips the work (for ``exact`` 2 M more
        kernel runs); ``sigma_m`` still drives the ``exact`` method's choice between the
        near and the far solution.
    out : Solution, optional
        A solution returned by an earlier call with the same method and number of rows:
        its arrays are overwritten with this call's results instead of allocating new
        ones (numpy's ``out=``). Worth it for large batches solved again and again: for
        ``farfield`` and ``simplex`` on millions of rows, most of a call's time is the
        system zeroing the new arrays' pages (docs/speed.md section 11). The standard
        deviations are new arrays when computed. The earlier solution's values are lost.

    Returns
    -------
    Solution
        With ``out``: a Solution holding ``out``'s arrays.

    Examples
    --------
    >>> import numpy as np
    >>> from tetraloc.solver import regular_tetrahedron, far_field_range_differences, direction_vector
    >>> g = regular_tetrahedron(0.5)
    >>> r = far_field_range_differences(direction_vector(np.radians(30), np.radians(10)), g)
    >>> s = solve(r, g, "simplex")
    >>> round(float(np.degrees(s.azimuth)), 9), round(float(np.degrees(s.elevation)), 9)
    (30.0, 10.0)
    """
    if not isinstance(geometry, ArrayGeometry):
        raise InputError(
            f"geometry must be an ArrayGeometry (e.g. regular_tetrahedron(0.5)); got {geometry!r}"
        )
    _check_method(method, geometry)
    up = _check_up(up_vertex)
    tol = float(consistency_tol)
    if not tol >= 0:
        raise InputError(f"consistency_tol must be >= 0; got {consistency_tol!r}")
    mr = float(min_range_m)
    if not (math.isfinite(mr) and mr >= 0):
        raise InputError(f"min_range_m must be a finite distance >= 0 in metres; got {min_range_m!r}")
    xr = float(max_range_m)
    if not (xr > mr):
        raise InputError(
            f"max_range_m must be a distance in metres above min_range_m ({mr:g}), or inf; got {max_range_m!r}"
        )
    r, single = _check_rows(range_diffs_m, geometry.n_sensors, "range_diffs_m", "metres")
    n = r.shape[0]
    sig = None
    if isinstance(sigma_m, (float, int, np.floating, np.integer)) and not isinstance(sigma_m, bool):
        # one noise for every row (a pipeline's call): the same array, without the broadcast's cost
        if not (math.isfinite(sigma_m) and sigma_m >= 0):
            raise InputError(f"sigma_m must be finite and >= 0 metres; got {sigma_m!r}")
        sig = np.full(n, float(sigma_m))
    elif sigma_m is not None:
        sig = np.ascontiguousarray(
            np.broadcast_to(np.asarray(sigma_m, dtype=np.float64), (n,))
        )
        if np.any(~(np.isfinite(sig) & (sig >= 0))):
            raise InputError(f"sigma_m must be finite and >= 0 metres; got {sigma_m!r}")
    into = None if out is None else _out_arrays(out, method, r, single)
    res = _run(r, geometry, method, up, tol, parallel, sig, mr, xr, into)
    az_std = el_std = rng_std = _absent(n)[1]
    if sig is not None and n and stds:
        az_std, el_std, rng_std = _propagate(r, geometry, method, up, res, sig, parallel, mr, xr)
    res.update(azimuth_std=az_std, elevation_std=el_std, range_std_m=rng_std)
    if single:  # the one row's values (numpy scalars, and (3,) directions)
        res = {k: v[0] for k, v in res.items()}
    return Solution(method=method, **res)


def _check_up(up_vertex) -> int:
    if isinstance(up_vertex, str):
        if up_vertex != "best":
            raise InputError(f"up_vertex must be 'best' or a vertex 0..3; got {up_vertex!r}")
        return -1
    if up_vertex not in (0, 1, 2, 3):
        raise InputError(f"up_vertex must be 'best' or a vertex 0..3 (a..d); got {up_vertex!r}")
    return int(up_vertex)


def _propagate(r, geometry, method, up, out, sig, parallel, min_range_m, max_range_m=math.inf):
    """First-order covariance of the direction: analytic for ``farfield``, else by central
    differences of the kernel (2 M + 1 kernel calls).

    ``farfield``: u = v / |v| with v = -pinv(S_c) r (pinv(S_c) annihilates a common
    offset), so du/dr = -(I - u u^T) pinv(S_c) / |v|, and the covariance
    ``sigma^2 J J^T`` projected onto the azimuth and elevation unit vectors (which
    are orthogonal to u) needs no further kernel call.
    """
    n, m = r.shape
    if method == "farfield":
        # rows flagged INVALID (NaN/inf input) give NaN here, quietly, as everywhere else; each row's
        # sums run in a fixed order in the kernel, so a row's std does not depend on its batch's size
        az_std, el_std = np.empty(n), np.empty(n)
        _pick(K.farfield_std, n, parallel)(r, _prepared(geometry).pinv, out["azimuth"], out["elevation"], sig,
                                           az_std, el_std)
        return az_std, el_std, _absent(n)[1]
    h = 1e-6 * _prepared(geometry).scale_m
    jac = np.empty((n, 3, m))
    jr = np.empty((n, m))
    # the 2 M displaced copies of the rows in one kernel call (rows are solved independently);
    # the build (serial or parallel) chosen for the N rows, as one call per copy chose it
    rr = np.empty((2 * m, n, m))
    rr[:] = r
    for k in range(m):
        rr[2 * k, :, k] += h
        rr[2 * k + 1, :, k] -= h
    par = n >= PARALLEL_MIN_ROWS if parallel is None else bool(parallel)
    sig2 = None if sig is None else np.tile(sig, 2 * m)
    o = _run(rr.reshape(2 * m * n, m), geometry, method, up, math.inf, par, sig2, min_range_m, max_range_m)
    d = o["direction"].reshape(2 * m, n, 3)
    rg = np.asarray(o["range_m"]).reshape(2 * m, n)
    for k in range(m):
        jac[:, :, k] = (d[2 * k] - d[2 * k + 1]) / (2 * h)
        jr[:, k] = (rg[2 * k] - rg[2 * k + 1]) / (2 * h)
    az, el = out["azimuth"], out["elevation"]
    e_az = np.stack([-np.sin(az), np.cos(az), np.zeros_like(az)], axis=1)
    e_el = np.stack([-np.sin(el) * np.cos(az), -np.sin(el) * np.sin(az), np.cos(el)], axis=1)
    g_az = np.einsum("ni,nik->nk", e_az, jac)
    g_el = np.einsum("ni,nik->nk", e_el, jac)
    with np.errstate(divide="ignore", invalid="ignore"):
        az_std = sig * np.linalg.norm(g_az, axis=1) / np.cos(el)
    el_std = sig * np.linalg.norm(g_el, axis=1)
    rng_std = sig * np.linalg.norm(jr, axis=1)
    return az_std, el_std, rng_std


def angular_rms_bound(
    geometry: ArrayGeometry, sigma_m: float, direction: ArrayLike | None = None
) -> float | NDArray[np.float64]:
    """Cramer-Rao bound on the far-field angular RMS error, radians (docs/method.md section 3).

    For independent Gaussian range-difference noise of standard deviation
    ``sigma_m`` (metres), the covariance of the efficient (least-squares)
    direction estimate is ``C = sigma^2 pinv(S_c) pinv(S_c)^T``; its angular RMS
    error towards ``u`` is ``sqrt(trace((I - u u^T) C))``. Without a direction,
    the mean over all directions, ``sqrt(2/3 trace(C))``: for the regular
    tetrahedron ``sqrt(3/2) * sigma_m / R`` whatever the direction.

    Parameters
    ----------
    geometry : ArrayGeometry
    sigma_m : float >= 0
        Range-difference noise in metres (speed times delay noise).
    direction : array_like of shape (..., 3), optional
        Unit vectors towards the source.
    """
    p = _prepared(geometry).pinv
    c = p @ p.T
    if direction is None:
        return float(sigma_m * math.sqrt(2.0 / 3.0 * np.trace(c)))
    u = np.asarray(direction, dtype=np.float64)
    t = np.trace(c) - np.einsum("...i,ij,...j->...", u, c, u)
    return sigma_m * np.sqrt(t)


def solve_delays(
    delays_s: ArrayLike,
    geometry: ArrayGeometry,
    speed_m_s: float,
    method: Method = "farfield",
    *,
    sigma_s: ArrayLike | None = None,
    **kwargs,
) -> Solution:
    """:func:`solve` for delays in seconds: r_k = ``speed_m_s`` * tau_k.

    Parameters
    ----------
    delays_s : array_like, shape (N, M) or (M,)
        Arrival time at each sensor minus that at a common reference, seconds.
    speed_m_s : float > 0
        Speed of propagation, m/s (343 in air at 20 C, about 1482 in water).
    sigma_s : float or array_like, optional
        Delay noise standard deviation in seconds, for the uncertainty outputs.
    **kwargs
        Passed to :func:`solve` (``up_vertex``, ``consistency_tol``, ``parallel``, ``stds``, ``out``).
    """
    c = check_speed(speed_m_s)
    r, single = _check_rows(delays_s, geometry.n_sensors, "delays_s", "seconds")
    sig = None if sigma_s is None else c * np.asarray(sigma_s, dtype=np.float64)
    return solve(r[0] * c if single else r * c, geometry, method, sigma_m=sig, **kwargs)


def fixed_range_fits(
    range_diffs_m: ArrayLike,
    geometry: ArrayGeometry,
    ranges_m: ArrayLike,
    start_directions: ArrayLike,
    *,
    iterations: int = 8,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The exact model (docs/method.md section 4.2) fitted with the source's range held fixed.

    For each row and each range, the direction alone is fitted (damped Gauss-Newton from the
    row's start direction): the curvature profile of section 4.5 -- which directions the
    delays allow for a source at that range.

    Parameters
    ----------
    range_diffs_m : array_like, shape (N, M) or (M,)
        Range differences (delay times speed), metres; any common offset.
    geometry : ArrayGeometry
    ranges_m : array_like, shape (K,)
        Source ranges from the centroid, metres, each > 0 (inf: the far field).
    start_directions : array_like, shape (N, 3) or (3,)
        Unit vectors to start from (e.g. the far-field answer), array frame.
    iterations : int >= 1
        Gauss-Newton iterations.

    Returns
    -------
    directions : ndarray, shape (N, K, 3) (or (K, 3) for one row)
        Unit vectors; NaN where the fit failed.
    rss_m2 : ndarray, shape (N, K) (or (K,))
        Residual sum of squares with the common offset removed, m^2 (divide by the range
        differences' noise variance for chi-squared).
    """
    if not isinstance(geometry, ArrayGeometry):
        raise InputError(f"geometry must be an ArrayGeometry (e.g. regular_tetrahedron(0.5)); got {geometry!r}")
    r, single = _check_rows(range_diffs_m, geometry.n_sensors, "range_diffs_m", "metres")
    rng = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    if rng.size == 0 or not np.all(rng > 0) or np.any(np.isnan(rng)):
        raise InputError(f"ranges_m must be one or more ranges > 0 in metres (inf for the far field); got {ranges_m!r}")
    u0 = np.asarray(start_directions, dtype=np.float64)
    u0 = np.ascontiguousarray(u0.reshape(1, 3) if single else u0)
    if u0.shape != (r.shape[0], 3):
        raise InputError(f"start_directions must be one unit vector per row, shape ({r.shape[0]}, 3); "
                         f"got shape {np.shape(start_directions)}")
    if int(iterations) != iterations or iterations < 1:
        raise InputError(f"iterations must be an integer >= 1; got {iterations!r}")
    s = np.ascontiguousarray(geometry.centred_m)
    out_dir = np.empty((r.shape[0], rng.size, 3))
    out_rss = np.empty((r.shape[0], rng.size))
    _pick(K.profile, r.shape[0] * rng.size, None)(
        np.ascontiguousarray(r), s, np.sum(s * s, axis=1), 1.0 / rng, u0, int(iterations), out_dir, out_rss)
    return (out_dir[0], out_rss[0]) if single else (out_dir, out_rss)


def _face_normal(geometry: ArrayGeometry, sensors: list[int]) -> NDArray[np.float64]:
    s = geometry.centred_m
    p = s[sensors]
    nrm = np.cross(p[1] - p[0], p[2] - p[0])
    nrm /= np.linalg.norm(nrm)
    rest = [k for k in range(geometry.n_sensors) if k not in sensors]
    if rest:
        # towards the sensors left out (for a tetrahedron face: towards the opposite vertex)
        if np.dot(s[rest].mean(axis=0) - p.mean(axis=0), nrm) < 0:
            nrm = -nrm
    elif nrm[2] < 0 or (nrm[2] == 0 and (nrm[1] < 0 or (nrm[1] == 0 and nrm[0] < 0))):
        nrm = -nrm
    return nrm


def solve_degraded(
    range_diffs_m: ArrayLike,
    geometry: ArrayGeometry,
    sensors: tuple[int, int, int] | None = None,
    *,
    height_sign: ArrayLike | None = None,
    previous: ArrayLike | None = None,
    parallel: bool | None = None,
) -> DegradedSolution:
    """Direction from three sensors (one face), with its mirror in the face plane (docs/method.md section 5).

    Parameters
    ----------
    range_diffs_m : array_like, shape (N, 3) or (3,), or (N, M) with ``sensors``
        Range differences of the three working sensors, metres.
    geometry : ArrayGeometry
        The array. With more than three sensors, ``sensors`` names the face.
    sensors : three ints, optional
        Which sensors work (e.g. ``(0, 1, 2)``: d is shielded). Required when the
        array has more than three sensors.
    height_sign : float or array_like of shape (N,), optional
        Sign of the source's height over the array (z in the array frame), e.g.
        from exchanged altimeter readings (paper Section 3.4-3.5): picks the
        mirror whose z has that sign where the two differ.
    previous : array_like, shape (3,) or (N, 3), optional
        A previous direction estimate: picks the mirror nearer to it.

    Returns
    -------
    DegradedSolution
    """
    m = geometry.n_sensors
    if sensors is None:
        if m != 3:
            raise InputError(
                f"the array has {m} sensors; name the three working ones with sensors=(i, j, k)"
            )
        sensors = (0, 1, 2)
    idx = [int(k) for k in sensors]
    if len(idx) != 3 or len(set(idx)) != 3 or not all(0 <= k < m for k in idx):
        raise InputError(f"sensors must be three distinct indices below {m}; got {sensors!r}")
    arr = np.asarray(range_diffs_m)
    if arr.shape[-1:] == (m,) and m != 3:
        arr = arr[..., idx]
    r, single = _check_rows(arr, 3, "range_diffs_m", "metres")
    face = geometry.subset(idx)
    w = face.centred_m
    normal = _face_normal(geometry, idx)
    fp = np.ascontiguousarray(np.linalg.pinv(w))
    n = r.shape[0]
    up = np.empty((n, 3))
    down = np.empty((n, 3))
    flags = np.zeros(n, dtype=np.uint16)
    if n:
        _pick(K.face, n, parallel)(r, fp, normal, up, down, flags)
    flags |= DEGRADED
    choose_down = np.zeros(n, dtype=bool)
    resolved = np.zeros(n, dtype=bool)
    if previous is not None:
        prev = np.broadcast_to(np.asarray(previous, dtype=np.float64), (n, 3))
        du = np.einsum("ni,ni->n", up, prev)
        dd = np.einsum("ni,ni->n", down, prev)
        ok = np.isfinite(du) & np.isfinite(dd) & (du != dd)
        choose_down |= ok & (dd > du)
        resolved |= ok
    if height_sign is not None:
        hs = np.broadcast_to(np.asarray(height_sign, dtype=np.float64), (n,))
        zu, zd = up[:, 2], down[:, 2]
        ok = ~resolved & (np.sign(zu) != np.sign(zd)) & (hs != 0) & np.isfinite(hs)
        choose_down |= ok & (np.sign(zd) == np.sign(hs))
        resolved |= ok
    flags[resolved] &= np.uint16(~AMBIGUOUS & 0xFFFF)
    # a perfectly in-plane source has no mirror: not ambiguous
    same = np.all(up == down, axis=1) & ((flags & (INVALID | DEGENERATE)) == 0)
    flags[same] &= np.uint16(~AMBIGUOUS & 0xFFFF)
    direction = np.where(choose_down[:, None], down, up)
    mirror = np.where(choose_down[:, None], up, down)
    az = np.mod(np.arctan2(direction[:, 1], direction[:, 0]), 2 * np.pi)
    el = np.arctan2(direction[:, 2], np.hypot(direction[:, 0], direction[:, 1]))
    face_angle = np.abs(np.arcsin(np.clip(np.einsum("ni,i->n", direction, normal), -1, 1)))
    sol = DegradedSolution(direction, mirror, az, el, face_angle, normal, flags)
    if single:
        return DegradedSolution(
            direction[0], mirror[0], az[0], el[0], face_angle[0], normal, flags[0]
        )
    return sol


def range_from_height(
    height_m: ArrayLike,
    elevation: ArrayLike,
    *,
    min_elevation: float = math.radians(1.0),
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Range from a height difference and an elevation: R = h / sin(theta) (docs/method.md section 6).

    Parameters
    ----------
    height_m : array_like
        Height of the source over the array, metres (e.g. from altimeters).
    elevation : array_like
        Elevation of the source in radians.
    min_elevation : float
        Below this magnitude of elevation (radians, default 1 degree) the range
        is reported as not observable instead of dividing by nearly zero.

    Returns
    -------
    range_m : ndarray
        Range in metres; NaN where not observable.
    observable : ndarray of bool
        False where the elevation is too small, or height and elevation disagree
        in sign (the source cannot be above the array and seen below it).
    """
    h = np.asarray(height_m, dtype=np.float64)
    el = np.asarray(elevation, dtype=np.float64)
    with np.errstate(invalid="ignore"):  # sin(inf) is NaN: reported as not observable
        s = np.sin(el)
    obs = np.isfinite(h) & np.isfinite(s) & (np.abs(el) >= min_elevation)
    obs &= (np.sign(h) == np.sign(s)) | (h == 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rng = np.where(obs, h / np.where(obs, s, 1.0), np.nan)
    return rng, obs


def warmup() -> None:
    """Compile every kernel a four-sensor array uses (serial and parallel builds) now, so no later call
    waits for it. The exact solver's build for other sensor counts compiles on its first use (18 s
    serial, about a minute parallel, here): twice that in every first run was too much for the few
    arrays that need it."""
    from .geometry import regular_tetrahedron

    g = regular_tetrahedron(0.5)
    r = np.zeros((2, 4))
    r[:, 0] = 0.1
    for method in METHODS:
        for par in (False, True):
            solve(r, g, method, parallel=par)
    for par in (False, True):
        solve_degraded(r[:, :3], g, (0, 1, 2), parallel=par)
