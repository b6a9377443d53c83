"""Six pairwise delays -> four per-channel delays, with quality figures.

With ``tau_ij = tau_i - tau_j`` for pairs (i, j) in :func:`dsp.channel_pairs`
order, the per-channel delays minimise ``sum_p w_p (d_p - (tau_i - tau_j))^2``
subject to ``sum_k tau_k = 0`` (the common offset is not observable; docs/conventions.md section 4.1
lets the solvers take any offset). For four channels there are 3 unknowns and
6 measurements, so the residual has 3 degrees of freedom: it and the loop
closures ``d_ij + d_jk - d_ik`` of the four triangles are zero for consistent
delays and flag multipath, a wrong peak or a wrong channel order.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from .._validate import check_positions, check_speed
from .crosscorr import channel_pairs

__all__ = ["FusedDelays", "fuse_pair_delays", "fuse_complete_pairs", "loop_closures", "far_field_consistency"]


@dataclass(frozen=True)
class FusedDelays:
    """Per-channel delays fused from pair delays.

    For a batch of N rows of pair delays in, arrays gain a leading axis N.

    Attributes
    ----------
    delays_s : ndarray, shape (M,)
        Per-channel delays in seconds, sum zero over the channels that are
        connected; NaN for a channel that no finite pair reaches.
    residual_rms_s : float or ndarray
        RMS over the used pairs of ``d_p - (tau_i - tau_j)``, seconds.
    loop_closure_s : ndarray, shape (T,)
        ``d_ij + d_jk - d_ik`` for each triangle i < j < k (``triangles``),
        seconds; NaN where a pair is missing.
    max_loop_closure_s : float or ndarray
        Largest ``|loop_closure_s|`` (NaN when no triangle is complete).
    n_pairs_used : int or ndarray
        Finite pairs that went into the fit.
    triangles : ndarray of int, shape (T, 3)
    """

    delays_s: NDArray[np.float64]
    residual_rms_s: NDArray[np.float64]
    loop_closure_s: NDArray[np.float64]
    max_loop_closure_s: NDArray[np.float64]
    n_pairs_used: NDArray[np.int64]
    triangles: NDArray[np.intp]


@functools.lru_cache(maxsize=16)
def _n_channels_for(n_pairs: int) -> int:
    m = int(round((1 + np.sqrt(1 + 8 * n_pairs)) / 2))
    if m * (m - 1) // 2 != n_pairs or m < 2:
        raise InputError(
            f"got {n_pairs} pair delays; expected M (M - 1) / 2 of them for M channels "
            "(6 for a tetrahedron), in channel_pairs() order"
        )
    return m


def _triangles(m: int) -> NDArray[np.intp]:
    return np.array(list(itertools.combinations(range(m), 3)), dtype=np.intp).reshape(-1, 3)


def loop_closures(pair_delays_s: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Loop closures ``d_ij + d_jk - d_ik`` of every triangle i < j < k, seconds.

    Parameters
    ----------
    pair_delays_s : array_like, shape (..., P)
        Pair delays in :func:`dsp.channel_pairs` order.

    Returns
    -------
    closures : ndarray, shape (..., T)
    triangles : ndarray of int, shape (T, 3)
    """
    d = np.asarray(pair_delays_s, dtype=np.float64)
    m = _n_channels_for(d.shape[-1])
    tri = _triangles(m)
    idx = {tuple(p): n for n, p in enumerate(channel_pairs(m).tolist())}
    ij = [idx[(i, j)] for i, j, _ in tri]
    jk = [idx[(j, k)] for _, j, k in tri]
    ik = [idx[(i, k)] for i, _, k in tri]
    return d[..., ij] + d[..., jk] - d[..., ik], tri


def _fuse_row(d, w, pairs, m):
    use = np.isfinite(d) & (w > 0)
    tau = np.full(m, np.nan)
    if not np.any(use):
        return tau, np.nan, 0
    p = pairs[use]
    A = np.zeros((p.shape[0], m))
    A[np.arange(p.shape[0]), p[:, 0]] = 1.0
    A[np.arange(p.shape[0]), p[:, 1]] = -1.0
    # channels reached by a used pair, and the connected component of the largest degree
    conn = np.zeros(m, dtype=bool)
    conn[p.ravel()] = True
    sw = np.sqrt(w[use])
    sol = np.linalg.lstsq(A[:, conn] * sw[:, None], d[use] * sw, rcond=None)[0]
    sol -= sol.mean()  # minimum-norm already; remove round-off for disconnected parts
    tau[conn] = sol
    res = d[use] - A[:, conn] @ sol
    return tau, float(np.sqrt(np.mean(res**2))), int(use.sum())


@functools.lru_cache(maxsize=8)
def _complete_design(m: int):
    """Incidence matrix A (P, M) of all pairs, its pseudo-inverse (M, P), and the loop-closure
    indices (ij, jk, ik) of every triangle, for the complete, equally weighted case."""
    pairs = channel_pairs(m)
    a = np.zeros((pairs.shape[0], m))
    a[np.arange(pairs.shape[0]), pairs[:, 0]] = 1.0
    a[np.arange(pairs.shape[0]), pairs[:, 1]] = -1.0
    pinv = np.linalg.pinv(a)
    tri = _triangles(m)
    idx = {tuple(p): n for n, p in enumerate(pairs.tolist())}
    ij = np.array([idx[(i, j)] for i, j, _ in tri], dtype=np.intp)
    jk = np.array([idx[(j, k)] for _, j, k in tri], dtype=np.intp)
    ik = np.array([idx[(i, k)] for i, _, k in tri], dtype=np.intp)
    for v in (a, pinv, tri, ij, jk, ik):
        v.flags.writeable = False
    return a, pinv, tri, ij, jk, ik


def _fuse_complete(d: NDArray, m: int) -> FusedDelays:
    """Every pair finite, equal weights: the least-squares fit is the pseudo-inverse of the
    incidence matrix (minimum norm: sum zero), precomputed; row by row, so that a row's
    result does not depend on the batch it is in."""
    a, pinv, tri, ij, jk, ik = _complete_design(m)
    rows = np.atleast_2d(d)
    n = rows.shape[0]
    tau = np.empty((n, m))
    rms = np.empty(n)
    for r in range(n):
        sol = pinv @ rows[r]
        sol -= sol.mean()
        tau[r] = sol
        res = rows[r] - a @ sol
        rms[r] = np.sqrt(np.mean(res**2))
    used = np.full(n, a.shape[0], dtype=np.int64)
    clos = rows[:, ij] + rows[:, jk] - rows[:, ik]
    mx = np.max(np.abs(clos), axis=1) if clos.shape[1] else np.full(n, np.nan)
    if d.ndim == 1:
        return FusedDelays(tau[0], rms[0], clos[0], mx[0], used[0], tri)
    return FusedDelays(tau, rms, clos, mx, used, tri)


def fuse_pair_delays(
    pair_delays_s: ArrayLike,
    *,
    weights: ArrayLike | None = None,
) -> FusedDelays:
    """Least-squares per-channel delays from pair delays, with residual and loop closures.

    Parameters
    ----------
    pair_delays_s : array_like, shape (P,) or (N, P)
        ``tau_i - tau_j`` in seconds for the pairs of :func:`dsp.channel_pairs`
        (P = 6 for four channels). NaN marks a missing pair (e.g. a dead
        channel): it is left out of the fit.
    weights : array_like, shape (P,) or (N, P), optional
        Non-negative weights per pair (inverse variances); default equal.

    Returns
    -------
    FusedDelays
        Per-channel delays with ``sum_k tau_k = 0``, and the quality figures.

    Examples
    --------
    >>> f = fuse_pair_delays([-1.0, -2.0, -3.0, -1.0, -2.0, -1.0])  # tau = 0, 1, 2, 3 + c
    >>> np.round(f.delays_s, 12).tolist(), bool(f.residual_rms_s < 1e-12)
    ([-1.5, -0.5, 0.5, 1.5], True)
    """
    d = np.asarray(pair_delays_s, dtype=np.float64)
    if d.ndim not in (1, 2):
        raise InputError(f"pair_delays_s has shape {d.shape}; expected (P,) or (N, P)")
    m = _n_channels_for(d.shape[-1])
    if np.any(np.isinf(d)):
        raise InputError("pair_delays_s has inf values; use NaN to mark a missing pair")
    if weights is None:
        w = np.ones_like(d)
    else:
        w = np.broadcast_to(np.asarray(weights, dtype=np.float64), d.shape)
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InputError(f"weights must be finite and >= 0; got {np.asarray(weights).tolist()}")
    if weights is None and np.all(np.isfinite(d)):
        return _fuse_complete(d, m)
    pairs = channel_pairs(m)
    rows = np.atleast_2d(d)
    wr = np.atleast_2d(w)
    tau = np.empty((rows.shape[0], m))
    rms = np.empty(rows.shape[0])
    used = np.empty(rows.shape[0], dtype=np.int64)
    for n in range(rows.shape[0]):
        tau[n], rms[n], used[n] = _fuse_row(rows[n], wr[n], pairs, m)
    clos, tri = loop_closures(rows)
    with np.errstate(invalid="ignore"):
        mx = np.array([np.nanmax(np.abs(c)) if np.any(np.isfinite(c)) else np.nan for c in clos])
    if d.ndim == 1:
        return FusedDelays(tau[0], rms[0], clos[0], mx[0], used[0], tri)
    return FusedDelays(tau, rms, clos, mx, used, tri)


def fuse_complete_pairs(pair_delays_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """Per-channel delays and residual RMS of one complete, equally weighted set of pair delays.

    The least-squares fit of :func:`fuse_pair_delays` when every pair is
    finite and no weights are given (the same arithmetic), without the loop
    closures: for a caller that fuses block after block.

    Parameters
    ----------
    pair_delays_s : ndarray, shape (P,)
        ``tau_i - tau_j`` in seconds for the pairs of :func:`dsp.channel_pairs`,
        every one finite.

    Returns
    -------
    delays_s : ndarray, shape (M,)
        Per-channel delays, seconds, sum zero.
    residual_rms_s : float
        RMS over the pairs of ``d_p - (tau_i - tau_j)``, seconds.
    """
    d = pair_delays_s
    if not isinstance(d, np.ndarray) or d.ndim != 1 or d.dtype != np.float64:
        d = np.asarray(d, dtype=np.float64)
        if d.ndim != 1:
            raise InputError(f"pair_delays_s has shape {d.shape}; expected (P,) (fuse_pair_delays() takes batches)")
    if not np.isfinite(d).all():
        raise InputError(f"pair_delays_s must all be finite seconds; got {d.tolist()} (fuse_pair_delays() "
                         "leaves NaN pairs out)")
    a, pinv = _complete_design(_n_channels_for(d.shape[0]))[:2]
    delays = pinv @ d
    delays -= np.add.reduce(delays) / delays.shape[0]  # the mean, without np.mean's per-call overhead
    res = d - a @ delays
    return delays, math.sqrt(np.add.reduce(res * res) / res.shape[0])


def far_field_consistency(
    delays_s: ArrayLike, positions_m: ArrayLike, speed_m_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Far-field consistency (docs/method.md section 7.1) of per-channel delays.

    For a plane wave, ``tau_k = (g . s_k) + const`` with slowness ``g = -u / c``,
    ``|g| = 1 / c``. The least-squares slowness of the (mean-removed) delays is
    ``g = pinv(S_c) tau'``; ``q = c |g|`` is 1 for a far source and departs from
    1 with a wrong whole cycle, multipath, near field, a wrong speed or a wrong
    channel order.

    Parameters
    ----------
    delays_s : array_like, shape (M,) or (N, M)
        Per-channel delays in seconds (any common offset).
    positions_m : array_like, shape (M, 3)
        Sensor positions in metres.
    speed_m_s : float > 0
        Propagation speed in m/s.

    Returns
    -------
    q : ndarray, shape () or (N,)
        ``c |g|``, dimensionless.
    slowness_s_m : ndarray, shape (3,) or (N, 3)
        ``g`` in s/m; ``-g / |g|`` is the far-field direction towards the source.
    """
    tau = np.asarray(delays_s, dtype=np.float64)
    p = check_positions(positions_m)
    c = check_speed(speed_m_s)
    if tau.shape[-1] != p.shape[0]:
        raise InputError(
            f"delays_s has {tau.shape[-1]} channels but positions_m has {p.shape[0]} sensors"
        )
    pinv = np.linalg.pinv(p - p.mean(axis=0))
    tc = tau - tau.mean(axis=-1, keepdims=True)
    g = tc @ pinv.T
    return c * np.linalg.norm(g, axis=-1), g
