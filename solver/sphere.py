"""Rigid-sphere arrays: the pressure on the surface of a rigid sphere, for a plane wave or a point source.

Capsules mounted in a rigid sphere do not hear the free field: the sphere scatters the
wave, and the delays between capsules are longer than the free-field ones and depend on
frequency (docs/method.md section 12). This module gives the exact transfer of a rigid
sphere to points on its surface, as the spherical-harmonic series (Morse & Ingard,
*Theoretical Acoustics*, 1968, section 8.2; Duda & Martens, "Range dependence of the
response of a spherical head model", J. Acoust. Soc. Am. 104(5), 1998):

plane wave from direction u, capsule at angle theta from u (cos theta = u . v),

    H(theta, k) = sum_n (2n+1) i^n [j_n(ka) - j_n'(ka) h_n(ka) / h_n'(ka)] P_n(cos theta)
                = -i / (ka)^2  sum_n (2n+1) i^n P_n(cos theta) / h_n'(ka)

(the second form by the Wronskian j_n h_n' - j_n' h_n = -i / x^2), and a point source at
distance r from the centre,

    H(theta, k) = -(r / (k a^2)) e^{ikr}  sum_n (2n+1) P_n(cos theta) h_n(kr) / h_n'(ka),

both normalised to the free-field pressure the same source makes at the sphere's centre
(so H -> 1 as ka -> 0, and the point-source series tends to the plane-wave one as r grows).

Time convention: e^{+i omega t}, the one of numpy's FFT and of the simulator (a delay tau
multiplies a spectrum by e^{-i omega tau}); the outgoing spherical Hankel function is then
h_n = h_n^(2) = j_n - i y_n. A capsule facing the source leads (its phase is ahead), and
at ka << 1 the transfer is e^{i 1.5 ka cos theta}: 1.5 times the free-field lead
a cos theta / c (docs/conventions.md section 4.3 for the delay sign).

Evaluation: h_0 and h_1 from ``scipy.special.spherical_jn`` / ``spherical_yn``, then the
ratios h_n / h_{n-1} by the upward recurrence (stable for h_n, the dominant solution),
so that no term overflows however small ka and however many terms. Truncation: per
frequency, the series stops at the first order n > ka + 2 whose term bound
(2n+1) |coefficient| (|P_n| <= 1), extrapolated geometrically over the rest of the
series, is below ``rtol`` (default 1e-10) times the smallest capsule magnitude; at most
``max_terms`` terms, else :class:`SeriesError` (a point source very close to the sphere).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import spherical_jn, spherical_yn

from .._validate import check_speed
from ..errors import InputError
from .geometry import ArrayGeometry, GeometryError, check_on_sphere

__all__ = [
    "rigid_sphere_response",
    "rigid_sphere_delays",
    "free_field_response",
    "SeriesError",
    "DelayKind",
    "DELAY_KINDS",
    "SERIES_RTOL",
    "MAX_TERMS",
]

#: Relative tolerance of the series' truncation (of the smallest capsule magnitude).
SERIES_RTOL = 1e-10
#: Most terms the series may take before it counts as not converged.
MAX_TERMS = 4000
#: The orders summed past ka before the truncation test may stop the series.
_PAST_KA = 2

DelayKind = Literal["phase", "group"]
DELAY_KINDS: tuple[DelayKind, ...] = ("phase", "group")

# Phase-delay unwrapping: a grid of this step in ka from ka -> 0 up to the highest frequency.
_UNWRAP_DKA = 0.05
# Group delay: central difference over +-this fraction of the frequency.
_GROUP_REL_STEP = 1e-5


class SeriesError(InputError):
    """The scattering series did not converge within the allowed number of terms."""


def _hankel01(x: NDArray[np.float64]) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
    """h_0^(2)(x), h_1^(2)(x) = j_n(x) - i y_n(x) for x > 0."""
    h0 = spherical_jn(0, x) - 1j * spherical_yn(0, x)
    h1 = spherical_jn(1, x) - 1j * spherical_yn(1, x)
    return h0, h1


def _series(
    ka: NDArray[np.float64],
    cos_t: NDArray[np.float64],
    kr: NDArray[np.float64] | None,
    rtol: float,
    max_terms: int,
    terms: NDArray[np.int64] | None,
) -> tuple[NDArray[np.complex128], NDArray[np.int64]]:
    """The rigid-sphere transfer (F, M) for ka (F,) > 0, cos theta (M,), and kr (F,) or None (plane wave).

    H = -(e^{i ka} / ka) sum_n (2n+1) P_n(cos theta) G_n / D_n, where D_n = h_n'(ka) / h_n(ka)
    and G_n = prod_{m=1..n} s_m / rho_m(ka), rho_m = h_m / h_{m-1}, s_m = rho_m(kr) for a
    point source and i for a plane wave (the large-argument limit of rho_m). This is the
    formula of the module docstring with h_n(ka) = h_0(ka) prod rho_m(ka) and
    e^{ikr} h_0(kr) = i / (kr). Returns the transfer and the number of terms per frequency.
    """
    f_n, m_n = ka.shape[0], cos_t.shape[0]
    x = ka
    h0x, h1x = _hankel01(x)
    rho_x = h1x / h0x  # rho_1(ka)
    if kr is not None:
        h0y, h1y = _hankel01(kr)
        rho_y = h1y / h0y
    total = np.zeros((f_n, m_n), dtype=np.complex128)
    g = np.ones(f_n, dtype=np.complex128)  # G_n
    p_prev = np.ones(m_n)  # P_{n-1}, starts as P_0
    p_cur = cos_t.copy()  # P_n for n = 1
    active = np.ones(f_n, dtype=bool)
    used = np.zeros(f_n, dtype=np.int64)
    prev_bound = np.full(f_n, np.inf)
    limit = max_terms if terms is None else int(terms.max())
    rho_x_n, rho_y_n = rho_x, (rho_y if kr is not None else None)
    n = 0
    while n < limit and np.any(active):
        if n == 0:
            d = -rho_x  # h_0' = -h_1
            p_n = np.ones(m_n)
        else:
            if n > 1:  # rho_n = (2n - 1)/x - 1/rho_{n-1}
                rho_x_n = (2 * n - 1) / x - 1.0 / rho_x_n
                if rho_y_n is not None:
                    assert kr is not None
                    rho_y_n = (2 * n - 1) / kr - 1.0 / rho_y_n
            s = 1j if rho_y_n is None else rho_y_n
            g = g * (s / rho_x_n)
            d = 1.0 / rho_x_n - (n + 1) / x
            if n == 1:
                p_n = p_cur
            else:
                p_next = ((2 * n - 1) * cos_t * p_cur - (n - 1) * p_prev) / n
                p_prev, p_cur = p_cur, p_next
                p_n = p_cur
        if terms is not None:
            active = n < terms
        coef = np.where(active, (2 * n + 1) * g / d, 0.0)
        total += coef[:, None] * p_n[None, :]
        used += active
        if terms is None:
            bound = np.abs(coef)
            q = np.where(prev_bound > 0, bound / np.where(prev_bound > 0, prev_bound, 1.0), 0.0)
            tail = np.where(q < 1.0, bound * np.maximum(1.0, q / np.maximum(1.0 - q, 1e-300)), np.inf)
            scale = np.maximum(np.min(np.abs(total), axis=1) * x, 1e-6 * x)  # |H| = |total| / x
            done = (n > x + _PAST_KA) & (tail < rtol * scale)
            prev_bound = bound
            active = active & ~done
        n += 1
    if terms is None and np.any(active):
        worst = int(np.argmax(np.where(active, x, -np.inf)))
        extra = "" if kr is None else f", source at {kr[worst] / x[worst]:.6g} sphere radii from the centre"
        raise SeriesError(
            f"the rigid-sphere series did not converge to rtol {rtol:g} within {max_terms} terms at ka = "
            f"{x[worst]:.6g}{extra}; move the source farther from the sphere, or raise max_terms"
        )
    return -(np.exp(1j * x) / x)[:, None] * total, used


def _capsules(
    array: ArrayGeometry | ArrayLike, radius_m: float | None, centre_m: ArrayLike | None
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """(radius, centre (3,), unit capsule directions (M, 3)) of a rigid-sphere array."""
    if isinstance(array, ArrayGeometry):
        pos = array.positions_m
        if radius_m is None:
            radius_m = array.rigid_sphere_radius_m
        if centre_m is None and array.sphere_centre_m is not None:
            centre_m = array.sphere_centre_m
    else:
        pos = np.asarray(array, dtype=np.float64)
        if pos.ndim == 1 and pos.shape == (3,):
            pos = pos[None, :]
    if radius_m is None:
        raise GeometryError(
            "the array has no rigid-sphere radius: give radius_m, or an ArrayGeometry with rigid_sphere_radius_m "
            "(e.g. load_array('mic:em32'))"
        )
    centre, dirs = check_on_sphere(pos, radius_m, centre_m)
    return float(radius_m), centre, dirs


def _freqs(freqs_hz: ArrayLike, *, positive: bool) -> NDArray[np.float64]:
    f = np.atleast_1d(np.asarray(freqs_hz, dtype=np.float64))
    if f.ndim != 1 or not np.all(np.isfinite(f)) or np.any(f < 0) or (positive and np.any(f == 0)):
        need = "positive" if positive else "non-negative"
        raise InputError(f"freqs_hz must be a 1-D array of finite {need} frequencies in Hz; got {freqs_hz!r}")
    return f


def _source(
    direction: ArrayLike | None, source_m: ArrayLike | None, centre: NDArray[np.float64], radius: float
) -> tuple[NDArray[np.float64], float | None]:
    """(unit vector from the centre to the source, source distance from the centre or None for a plane wave)."""
    if (direction is None) == (source_m is None):
        raise InputError(
            "give exactly one of direction=(ux, uy, uz) (a plane wave from that direction) or "
            "source_m=(x, y, z) (a point source, metres)"
        )
    if direction is not None:
        u = np.asarray(direction, dtype=np.float64).reshape(-1)
        nu = float(np.linalg.norm(u)) if u.shape == (3,) and np.all(np.isfinite(u)) else 0.0
        if nu == 0.0:
            raise InputError(f"direction must be a finite non-zero (ux, uy, uz) towards the source; got {direction!r}")
        return u / nu, None
    p = np.asarray(source_m, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InputError(f"source_m must be a finite (x, y, z) position in metres; got {source_m!r}")
    rel = p - centre
    r = float(np.linalg.norm(rel))
    if r <= radius:
        raise InputError(
            f"the source is {r:g} m from the sphere's centre, inside or on the rigid sphere of radius {radius:g} m; "
            "a point source must be outside the sphere"
        )
    return rel / r, r


def rigid_sphere_response(
    array: ArrayGeometry | ArrayLike,
    radius_m: float | None,
    freqs_hz: ArrayLike,
    speed_m_s: float,
    *,
    direction: ArrayLike | None = None,
    source_m: ArrayLike | None = None,
    centre_m: ArrayLike | None = None,
    rtol: float = SERIES_RTOL,
    max_terms: int = MAX_TERMS,
    terms: int | None = None,
) -> NDArray[np.complex128]:
    """Complex pressure transfer from a source to capsules on a rigid sphere, normalised to the free-field centre.

    The exact series of the module docstring (Morse & Ingard, *Theoretical Acoustics*,
    section 8.2; Duda & Martens 1998, JASA 104(5)), with time convention e^{+i omega t}:
    a capsule that hears the wave later by tau has transfer ``|H| exp(-2 pi i f tau)``.

    Parameters
    ----------
    array : ArrayGeometry or array_like (M, 3)
        The capsules, metres. An ArrayGeometry with ``rigid_sphere_radius_m`` gives
        the radius and centre; bare positions need ``radius_m`` and are centred on
        their centroid unless ``centre_m`` is given. Every capsule must lie on the
        sphere within :func:`~tetraloc.solver.geometry.sphere_tolerance_m`; it is
        taken at its direction from the centre, on the surface.
    radius_m : float or None
        Sphere radius, metres; None takes the geometry's.
    freqs_hz : array_like (F,)
        Frequencies >= 0, Hz (at 0 Hz the transfer is 1).
    speed_m_s : float > 0
        Speed of sound, m/s.
    direction : 3 floats, optional
        A plane wave arriving from this direction (unit vector from the centre towards the
        source, docs/conventions.md section 3; normalised here). Or:
    source_m : 3 floats, optional
        A point source at this position, metres, array frame, outside the sphere.
    centre_m : 3 floats, optional
        Sphere centre, metres (default: the geometry's, or the positions' centroid).
    rtol : float
        Truncation tolerance, relative to the smallest capsule magnitude.
    max_terms : int
        Most terms before :class:`SeriesError`.
    terms : int, optional
        Sum exactly this many terms (n = 0 .. terms-1) at every frequency instead of the
        adaptive truncation (to check the convergence).

    Returns
    -------
    ndarray, complex, shape (F, M)
        Pressure at each capsule over the free-field pressure the same source gives at
        the sphere's centre (plane wave: the incident wave at the centre; point source:
        ``exp(-i k r) / r``, r its distance from the centre).

    Raises
    ------
    InputError
        Bad frequencies, speed, direction or source (inside the sphere).
    GeometryError
        No radius, or a capsule off the sphere.
    SeriesError
        Not converged within ``max_terms`` (a point source very close to the sphere).
    """
    speed = check_speed(speed_m_s)
    radius, centre, dirs = _capsules(array, radius_m, centre_m)
    f = _freqs(freqs_hz, positive=False)
    u, r_src = _source(direction, source_m, centre, radius)
    rtol_v = float(rtol)
    if not (math.isfinite(rtol_v) and 0.0 < rtol_v < 1.0):
        raise InputError(f"rtol must be a number between 0 and 1 (e.g. 1e-10); got {rtol!r}")
    if int(max_terms) < 1:
        raise InputError(f"max_terms must be a positive whole number; got {max_terms!r}")
    if terms is not None and int(terms) < 1:
        raise InputError(f"terms must be a positive whole number (or None for the adaptive truncation); got {terms!r}")
    return _response(f, speed, radius, dirs @ u, r_src, rtol_v, int(max_terms),
                     None if terms is None else int(terms))[0]


def _response(
    f: NDArray[np.float64],
    speed: float,
    radius: float,
    cos_t: NDArray[np.float64],
    r_src: float | None,
    rtol: float,
    max_terms: int,
    terms: int | NDArray[np.int64] | None,
) -> tuple[NDArray[np.complex128], NDArray[np.int64]]:
    """Checked-input core of :func:`rigid_sphere_response`: (transfer (F, M), terms used (F,))."""
    cos_t = np.clip(cos_t, -1.0, 1.0)
    out = np.ones((f.shape[0], cos_t.shape[0]), dtype=np.complex128)
    used = np.zeros(f.shape[0], dtype=np.int64)
    nz = f > 0
    if np.any(nz):
        k = 2.0 * np.pi * f[nz] / speed
        t = None if terms is None else np.broadcast_to(np.asarray(terms, dtype=np.int64), f.shape)[nz]
        h, n_used = _series(k * radius, cos_t, None if r_src is None else k * r_src, rtol, max_terms, t)
        out[nz], used[nz] = h, n_used
    return out, used


def free_field_response(
    array: ArrayGeometry | ArrayLike,
    freqs_hz: ArrayLike,
    speed_m_s: float,
    *,
    direction: ArrayLike | None = None,
    source_m: ArrayLike | None = None,
    centre_m: ArrayLike | None = None,
) -> NDArray[np.complex128]:
    """The free-field transfer (F, M) to the same points, with the normalisation of :func:`rigid_sphere_response`.

    Plane wave: ``exp(2 pi i f (u . x_k) / c)``; point source:
    ``(r / R_k) exp(-2 pi i f (R_k - r) / c)``, x_k the capsule position about the centre
    (default the positions' centroid), r and R_k the source's distance from the centre and
    from capsule k. What the delays are without the sphere.
    """
    speed = check_speed(speed_m_s)
    if isinstance(array, ArrayGeometry):
        pos = array.positions_m
        if centre_m is None:
            centre_m = array.sphere_centre_m if array.sphere_centre_m is not None else array.centroid_m
    else:
        pos = np.atleast_2d(np.asarray(array, dtype=np.float64))
    if pos.ndim != 2 or pos.shape[1] != 3 or not np.all(np.isfinite(pos)):
        raise InputError(f"capsule positions must be finite (x, y, z) rows in metres; got shape {pos.shape}")
    centre = pos.mean(axis=0) if centre_m is None else np.asarray(centre_m, dtype=np.float64).reshape(3)
    f = _freqs(freqs_hz, positive=False)
    x = pos - centre
    u, r_src = _source(direction, source_m, centre, 0.0)
    w = 2.0 * np.pi * f[:, None] / speed
    if r_src is None:
        return np.exp(1j * w * (x @ u)[None, :])
    p = r_src * u
    dist = np.linalg.norm(p - x, axis=1)
    lag = (np.sum(x * x, axis=1) - 2.0 * (x @ p)) / (dist + r_src)  # R_k - r without cancellation
    return (r_src / dist)[None, :] * np.exp(-1j * w * lag[None, :])


def rigid_sphere_delays(
    array: ArrayGeometry | ArrayLike,
    radius_m: float | None,
    freqs_hz: ArrayLike,
    speed_m_s: float,
    *,
    direction: ArrayLike | None = None,
    source_m: ArrayLike | None = None,
    centre_m: ArrayLike | None = None,
    kind: DelayKind = "phase",
    rtol: float = SERIES_RTOL,
    max_terms: int = MAX_TERMS,
) -> NDArray[np.float64]:
    """Per-capsule delay (F, M), seconds, of a rigid-sphere array relative to the free-field arrival at its centre.

    Parameters
    ----------
    array, radius_m, freqs_hz, speed_m_s, direction, source_m, centre_m, rtol, max_terms
        As in :func:`rigid_sphere_response`; the frequencies must be > 0.
    kind : {"phase", "group"}
        ``"phase"``: tau = -arg H / (2 pi f), the phase taken continuous in frequency from
        0 Hz (where it is 0), so the delay has no whole-cycle ambiguity; ``"group"``:
        tau = -d arg H / d(2 pi f), by a central difference of the exact series.

    Returns
    -------
    ndarray, shape (F, M)
        Delays, seconds: the capsule hears the source tau later than a free-field
        receiver at the sphere's centre would (negative: earlier). At ka << 1 both tend
        to -1.5 a cos(theta) / c, 1.5 times the free-field delay.
    """
    if kind not in DELAY_KINDS:
        raise InputError(f"kind must be one of {', '.join(DELAY_KINDS)}; got {kind!r}")
    speed = check_speed(speed_m_s)
    radius, centre, dirs = _capsules(array, radius_m, centre_m)
    f = _freqs(freqs_hz, positive=True)
    u, r_src = _source(direction, source_m, centre, radius)
    cos_t = dirs @ u
    rtol_v, max_t = float(rtol), int(max_terms)
    if kind == "group":
        df = _GROUP_REL_STEP * f
        hi, used = _response(f + df, speed, radius, cos_t, r_src, rtol_v, max_t, None)
        lo, _ = _response(f - df, speed, radius, cos_t, r_src, rtol_v, max_t, used)
        return -np.angle(hi * np.conj(lo)) / (2.0 * np.pi * (2.0 * df))[:, None]
    # phase: the sphere's excess phase over free field is small where ka is small; follow it
    # continuously from ka -> 0 on a fine grid merged with the requested frequencies
    x_cap = radius * dirs
    f_max = float(f.max())
    step = _UNWRAP_DKA * speed / (2.0 * np.pi * radius)
    grid = np.union1d(np.arange(1, int(math.ceil(f_max / step)) + 1) * step, f).astype(np.float64)
    grid = grid[grid <= f_max]
    h, _ = _response(grid, speed, radius, cos_t, r_src, rtol_v, max_t, None)
    ff = free_field_response(x_cap, grid, speed, direction=u if r_src is None else None,
                             source_m=None if r_src is None else r_src * u, centre_m=np.zeros(3))
    excess = np.unwrap(np.angle(h * np.conj(ff)), axis=0)
    w = 2.0 * np.pi * grid[:, None]
    # the free-field delay itself, exactly (no phase wrapping): -(u . x)/c, or (R_k - r)/c
    ff_lag = (-(x_cap @ u) if r_src is None else
              (np.sum(x_cap**2, axis=1) - 2.0 * r_src * (x_cap @ u))
              / (np.linalg.norm(r_src * u - x_cap, axis=1) + r_src)) / speed
    tau = ff_lag[None, :] - excess / w
    idx = np.searchsorted(grid, f)
    return tau[idx]
