"""Round-trip (echo) geometry: a transmitter, a reflector and the receivers of the array.

A transmitter at q sends a pulse; a point reflector at p returns it to
receiver k at s_k after the round-trip time

    c t_k = |p - q| + |p - s_k|

(one way out, one way back): the ``point`` model. A flat surface returns the
pulse as from the transmitter's mirror image 2f - q, f being the specular
reflection point (the foot of the perpendicular from q to the surface):

    c t_k = |2 f - q - s_k|

the ``mirror`` model, parametrised by that reflection point so that both
models give the point where the echo was reflected. The two differ only in
the wavefront's curvature across the array (about |s_perp|^2 / 4 r), which
at close range is well above the timing noise: the residual tells a point
reflector from a surface. :func:`round_trip_times` is the forward model;
:func:`solve_round_trip` inverts it for p from the M >= 4 times by damped
Gauss-Newton on the exact geometry (no far-field shortcut), started from the
direction :func:`solve_delays` gives for the arrival differences -- which are
exactly the one-way range differences of a source at p -- and the range
``c * mean(t) / 2``. :func:`transmitter_position` resolves the transmitter
(default: the array centroid) for both, and for callers that need q itself.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from ._solve import Method, _check_method, _check_rows, solve_delays
from .geometry import ArrayGeometry, GeometryError, check_speed

__all__ = [
    "EchoModel",
    "ECHO_MODELS",
    "transmitter_position",
    "round_trip_times",
    "solve_round_trip",
]


EchoModel = Literal["point", "mirror"]
#: Echo models: a point reflector (out and back), a flat surface (the transmitter's mirror image).
ECHO_MODELS: tuple[str, ...] = get_args(EchoModel)


def _check_model(model: str) -> EchoModel:
    if model not in ECHO_MODELS:
        raise InputError(f"model must be one of {', '.join(ECHO_MODELS)}; got {model!r}")
    return model  # type: ignore[return-value]


def _check_geometry(geometry: ArrayGeometry) -> ArrayGeometry:
    if not isinstance(geometry, ArrayGeometry):
        raise GeometryError(
            f"geometry must be an ArrayGeometry (solver.load_array('tetra:0.5') or "
            f"solver.regular_tetrahedron(0.5)); got {geometry!r}"
        )
    return geometry


def transmitter_position(
    geometry: ArrayGeometry, transmitter_m: ArrayLike | None = None
) -> NDArray[np.float64]:
    """The transmitter position q in the array frame, metres: ``transmitter_m`` checked, or the array centroid.

    Parameters
    ----------
    geometry : ArrayGeometry
        The receiving array; its centroid is the default transmitter.
    transmitter_m : 3 floats, optional
        Transmitter position in the array frame, metres.

    Returns
    -------
    ndarray of float64, shape (3,)

    Raises
    ------
    GeometryError
        ``geometry`` is not an :class:`ArrayGeometry`.
    InputError
        ``transmitter_m`` is not three finite numbers.
    """
    g = _check_geometry(geometry)
    if transmitter_m is None:
        return np.asarray(g.centroid_m, dtype=np.float64)
    try:
        q = np.asarray(transmitter_m, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        q = np.zeros(0)
    if q.shape != (3,) or not np.all(np.isfinite(q)):
        raise InputError(f"transmitter_m must be three finite coordinates in metres; got {transmitter_m!r}")
    return q


def round_trip_times(
    points_m: ArrayLike,
    geometry: ArrayGeometry,
    speed_m_s: float,
    *,
    transmitter_m: ArrayLike | None = None,
    model: EchoModel = "point",
) -> NDArray[np.float64]:
    """Round-trip times ``(|p - q| + |p - s_k|) / c`` of reflectors p via the receivers s_k of the array.

    With ``model="mirror"`` p is a specular reflection point on a flat
    surface and the times are ``|2 p - q - s_k| / c`` (the echo comes from the
    transmitter's mirror image).

    Parameters
    ----------
    points_m : array_like, shape (N, 3) or (3,)
        Reflector positions in the array frame, metres.
    geometry : ArrayGeometry
        Receiver positions s_k (M sensors).
    speed_m_s : float
        Speed of propagation, m/s.
    transmitter_m : 3 floats, optional
        Transmitter position q, metres (default: the array centroid).
    model : {"point", "mirror"}
        Point reflector, or reflection point of a flat surface.

    Returns
    -------
    ndarray of float64, shape (N, M)
        Seconds from the transmit instant to the echo's arrival at receiver k.

    Raises
    ------
    InputError
        A speed, point or transmitter that is not finite numbers of the right shape.
    """
    c = check_speed(speed_m_s)
    q = transmitter_position(geometry, transmitter_m)
    mdl = _check_model(model)
    p, _ = _check_rows(points_m, 3, "points_m", "metres")
    s = geometry.positions_m
    if mdl == "mirror":
        return np.linalg.norm((2.0 * p - q)[:, None, :] - s[None], axis=-1) / c
    return (np.linalg.norm(p - q, axis=1)[:, None] + np.linalg.norm(p[:, None, :] - s[None], axis=-1)) / c


def solve_round_trip(
    arrivals_s: ArrayLike,
    geometry: ArrayGeometry,
    speed_m_s: float,
    *,
    transmitter_m: ArrayLike | None = None,
    method: Method = "farfield",
    iterations: int = 12,
    model: EchoModel = "point",
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Reflector positions from per-receiver round-trip times, on the exact round-trip geometry.

    Solves ``c t_k = |p - q| + |p - s_k|`` for p in the least-squares sense
    (M >= 4 equations, 3 unknowns) by damped Gauss-Newton (Levenberg-Marquardt
    steps, accepted only where they lower the residual), started from the
    direction :func:`solve_delays` gives for the arrival differences and the
    range ``c * mean(t) / 2``. Iteration stops early once every step is below
    1e-9 of the range, far below what timing noise moves a point.

    Parameters
    ----------
    arrivals_s : array_like, shape (N, M) or (M,)
        Round-trip time to each receiver since the transmit instant, seconds.
        Rows with NaN or inf give NaN points.
    geometry : ArrayGeometry
        The receivers: M >= 4 sensors, not all in one plane.
    speed_m_s : float
        Speed of propagation, m/s.
    transmitter_m : 3 floats, optional
        Transmitter position q in the array frame, metres (default: the array centroid).
    method : {"farfield", "exact", "simplex"}
        Solver of the starting direction (:func:`solve_delays`); the final
        point is the exact round-trip solve whichever is chosen.
    iterations : int >= 1
        Most Gauss-Newton steps.
    model : {"point", "mirror"}
        ``point``: a point reflector, ``c t_k = |p - q| + |p - s_k|``;
        ``mirror``: p is the specular reflection point on a flat surface,
        ``c t_k = |2 p - q - s_k|`` (see the module docstring).

    Returns
    -------
    points_m : ndarray of float64, shape (N, 3)
        Reflector (or reflection) positions in the array frame, metres.
    residual_m : ndarray of float64, shape (N,)
        RMS of the model's path minus ``c t_k`` over the receivers at the solution, metres.

    Raises
    ------
    GeometryError
        The array is not an :class:`ArrayGeometry` of at least 4 sensors off one plane.
    InputError
        Times of the wrong shape, a bad speed, transmitter, method or iteration count.
    """
    c = check_speed(speed_m_s)
    q = transmitter_position(geometry, transmitter_m)
    _check_method(method, geometry)
    mirror = _check_model(model) == "mirror"
    try:
        n_iter = int(iterations)
    except (TypeError, ValueError):
        n_iter = 0
    if isinstance(iterations, bool) or n_iter != iterations or n_iter < 1:
        raise InputError(f"iterations must be a whole number >= 1 of Gauss-Newton steps; got {iterations!r}")
    m = geometry.n_sensors
    t, _ = _check_rows(arrivals_s, m, "arrivals_s", "seconds")
    s = geometry.positions_m - q  # receivers relative to the transmitter
    n = t.shape[0]
    if n == 0:
        return np.zeros((0, 3)), np.zeros(0)
    L = c * t
    sol = solve_delays(t - t.mean(axis=1, keepdims=True), geometry, c, method)
    u = np.asarray(sol.direction, dtype=np.float64).reshape(n, 3)
    bad = ~np.all(np.isfinite(u), axis=1)
    if np.any(bad):  # plain far-field least squares as a last resort
        sc = geometry.centred_m
        r = L[bad] - L[bad].mean(axis=1, keepdims=True)
        v = -(np.linalg.pinv(sc) @ r.T).T
        u[bad] = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
    p = u * (0.5 * L.mean(axis=1))[:, None]

    def cost(pp):
        d0 = np.linalg.norm(pp, axis=1)
        if mirror:
            dk = np.linalg.norm(2.0 * pp[:, None, :] - s[None], axis=-1)
            return dk - L, d0, dk
        dk = np.linalg.norm(pp[:, None, :] - s[None], axis=-1)
        f = d0[:, None] + dk - L
        return f, d0, dk

    f, d0, dk = cost(p)
    rss = np.sum(f * f, axis=1)
    lam = np.full(n, 1e-9)
    eye = np.eye(3)
    scale = max(float(np.max(np.linalg.norm(s, axis=1))), 1e-12)
    for _ in range(n_iter):
        if mirror:
            J = 2.0 * (2.0 * p[:, None, :] - s[None]) / np.maximum(dk, 1e-300)[..., None]
        else:
            J = (p / np.maximum(d0, 1e-300)[:, None])[:, None, :] + (p[:, None, :] - s[None]) / np.maximum(
                dk, 1e-300)[..., None]
        JtJ = np.einsum("nki,nkj->nij", J, J)
        Jtf = np.einsum("nki,nk->ni", J, f)
        diag = np.einsum("nii->ni", JtJ)
        A = JtJ + lam[:, None, None] * diag[:, None, :] * eye
        step = np.linalg.solve(A, Jtf[..., None])[..., 0]
        p_new = p - step
        f_new, d0_new, dk_new = cost(p_new)
        rss_new = np.sum(f_new * f_new, axis=1)
        better = rss_new <= rss
        p = np.where(better[:, None], p_new, p)
        f = np.where(better[:, None], f_new, f)
        d0 = np.where(better, d0_new, d0)
        dk = np.where(better[:, None], dk_new, dk)
        rss = np.where(better, rss_new, rss)
        lam = np.where(better, np.maximum(lam / 10.0, 1e-12), lam * 10.0)
        if np.all(np.linalg.norm(step, axis=1) < 1e-9 * (scale + d0)):
            break
    return p + q, np.sqrt(rss / m)

