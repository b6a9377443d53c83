"""Carrier-phase delays of narrowband pingers, with whole-cycle resolution.

A pinger at carrier f gives on channel k, after mixing to complex baseband,
``b_k(t) = a(t - tau_k) exp(-j 2 pi f tau_k)`` (times a common factor), so the
pair product ``b_i conj(b_j)`` has phase ``-2 pi f tau_ij``: the carrier phase
difference measures ``tau_ij`` modulo one period ``T = 1 / f``, far more
finely than the envelope does. When the sensor spacing exceeds half a
wavelength, ``|tau_ij|`` can exceed ``T / 2`` and the whole number of cycles
must be chosen:

1. the per-channel phase delays are made mutually consistent (one reference
   channel, pair residuals wrapped and fused by least squares);
2. the envelope's leading edge on each channel gives a coarse (group) delay;
3. every vector of whole cycles whose pair delays respect the geometry
   (``|tau_ij| <= |s_i - s_j| / c + margin``) is scored by its distance to the
   coarse delays and by the far-field consistency (docs/method.md section 7.1) (a plane wave
   across the given sensor positions has slowness ``1 / c``); the best wins,
   and the runner-up's score is reported as the ambiguity margin.

Delays follow the package convention: ``tau_ij = tau_i - tau_j``, positive
when channel i receives later. A carrier that is off its nominal value scales
all delays by the same factor, which leaves the direction unchanged (only the
consistency moves); ``refine_carrier`` estimates it from the data.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InputError
from . import _kernels as K
from .._validate import (
    check_block,
    check_fs,
    check_positions,
    check_positive,
    check_speed,
    check_window,
)
from .filters import _design
from .fusion import FusedDelays, _complete_design, fuse_pair_delays
from .gating import gate_window
from .crosscorr import channel_pairs

__all__ = [
    "baseband",
    "estimate_carrier_hz",
    "phase_pair_delays",
    "channel_phase_delays",
    "leading_edge_times",
    "CycleResolution",
    "resolve_cycles",
    "PingerDelays",
    "pinger_delays",
    "pinger_gate",
    "echo_free_stop",
]

#: Percentile of |b|^2 taken as each channel's noise floor in the gate search.
_NOISE_PERCENTILE = 25.0


def _wrap(x, period):
    """Wrap into [-period / 2, period / 2)."""
    return (x + 0.5 * period) % period - 0.5 * period


def baseband(
    block: ArrayLike,
    fs_hz: float,
    carrier_hz: float,
    bandwidth_hz: float,
    *,
    order: int = 4,
) -> NDArray[np.complex128]:
    """Complex baseband of each channel around ``carrier_hz`` (zero-phase low-pass).

    ``b_k[n] = LP{2 x_k[n] exp(-j 2 pi carrier_hz n / fs_hz)}``, so a tone of
    amplitude A at the carrier gives ``|b_k| = A``.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples.
    fs_hz : float > 0
        Sampling rate in Hz.
    carrier_hz : float, 0 < carrier_hz < fs_hz / 2
        Mixing frequency in Hz.
    bandwidth_hz : float > 0
        Two-sided bandwidth kept, Hz (low-pass cut-off ``bandwidth_hz / 2``).
    order : int
        Butterworth order of the low-pass (applied forward and backward).

    Returns
    -------
    ndarray of complex128, shape (n_samples, n_channels)
    """
    x = check_block(block, min_samples=2)
    fs, f0, bw = _check_mixing(fs_hz, carrier_hz, bandwidth_hz)
    return _baseband(x, fs, f0, bw, int(order))


def _check_mixing(fs_hz, carrier_hz, bandwidth_hz) -> tuple[float, float, float]:
    """:func:`baseband`'s checks of the rate, the carrier and the bandwidth."""
    fs = check_fs(fs_hz)
    f0 = check_positive(carrier_hz, "carrier_hz", "Hz")
    bw = check_positive(bandwidth_hz, "bandwidth_hz", "Hz")
    if f0 >= fs / 2:
        raise InputError(f"carrier_hz = {f0:g} Hz must be below fs_hz / 2 = {fs / 2:g} Hz")
    if bw / 2 >= min(f0, fs / 2 - f0):
        raise InputError(
            f"bandwidth_hz = {bw:g} Hz is too wide for a carrier at {f0:g} Hz sampled at {fs:g} Hz; "
            f"keep it below {2 * min(f0, fs / 2 - f0):g} Hz"
        )
    return fs, f0, bw


@functools.lru_cache(maxsize=8)
def _mixer(n: int, f0: float, fs: float) -> tuple[NDArray, NDArray]:
    """Real and imaginary parts of ``2 exp(-j 2 pi f0 / fs n)``, n = 0..n-1 (read-only; a pipeline
    mixes every ping of a capture with the same carrier and length)."""
    mix = 2.0 * np.exp(-2j * np.pi * (f0 / fs) * np.arange(n))
    re, im = np.ascontiguousarray(mix.real)[:, None], np.ascontiguousarray(mix.imag)[:, None]
    re.flags.writeable = False
    im.flags.writeable = False
    return re, im


def _baseband(x: NDArray, fs: float, f0: float, bw: float, order: int = 4) -> NDArray[np.complex128]:
    """:func:`baseband` of a checked block (C-contiguous float64) and checked parameters."""
    re, im = _mixer(x.shape[0], f0, fs)
    m = x.shape[1]
    # real and imaginary parts side by side: one pass of the numba forward-backward filter
    # (scipy.signal.sosfiltfilt's arithmetic) with the design cached per (fs, cut-off, order)
    y = np.empty((x.shape[0], 2 * m))
    K.mix(x, re, im, y)
    sos, zi, _ = _design(fs, None, bw / 2, order)
    padlen = min(3 * (2 * len(sos) + 1), x.shape[0] - 1)
    ext = np.empty((x.shape[0] + 2 * padlen, 2 * m))
    out = np.empty_like(y)
    K.sosfiltfilt(sos, zi, y, padlen, ext, out)
    b = np.empty((x.shape[0], m), dtype=np.complex128)
    K.to_complex(out, b)
    return b


def _check_bb(bb) -> NDArray[np.complex128]:
    b = check_block(bb, name="baseband", allow_complex=True, min_channels=2)
    if not np.iscomplexobj(b):
        raise InputError("baseband must be complex (the output of dsp.baseband)")
    return b


def estimate_carrier_hz(
    bb: ArrayLike,
    fs_hz: float,
    carrier_hz: float,
    *,
    start: int | None = None,
    stop: int | None = None,
) -> float:
    """Actual carrier frequency from the phase advance of the baseband, in Hz.

    ``carrier_hz + fs_hz / (2 pi) * angle(sum_n,k b[n+1, k] conj(b[n, k]))``
    over samples [start, stop): the mixing frequency plus the mean rotation.
    """
    b = _check_bb(bb)
    fs = check_fs(fs_hz)
    f0 = check_positive(carrier_hz, "carrier_hz", "Hz")
    s, e = check_window(start, stop, b.shape[0])
    return _carrier(b, fs, f0, s, e)


def _carrier(b: NDArray, fs: float, f0: float, s: int, e: int) -> float:
    """:func:`estimate_carrier_hz` of checked arguments."""
    seg = b[s:e]
    z = np.sum(seg[1:] * np.conj(seg[:-1]))
    return f0 + fs * float(np.angle(z)) / (2.0 * np.pi)


def phase_pair_delays(
    bb: ArrayLike,
    carrier_hz: float,
    *,
    start: int | None = None,
    stop: int | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Wrapped carrier-phase delays of every pair over samples [start, stop).

    Parameters
    ----------
    bb : array_like of complex, shape (n_samples, n_channels)
        Complex baseband (:func:`baseband`).
    carrier_hz : float > 0
        The carrier frequency, Hz (converts phase to time).
    start, stop : int, optional
        The gate (leading edge, before any echo).

    Returns
    -------
    delays_s : ndarray, shape (P,)
        ``tau_i - tau_j`` modulo the period, wrapped into [-T/2, T/2), seconds.
    coherence : ndarray, shape (P,)
        ``|sum b_i conj b_j| / sqrt(sum |b_i|^2 sum |b_j|^2)``, 0..1 (1: one
        clean tone; an echo inside the gate or noise lowers it).
    """
    b = _check_bb(bb)
    f = check_positive(carrier_hz, "carrier_hz", "Hz")
    s, e = check_window(start, stop, b.shape[0])
    return _phase_pairs(b, f, s, e)


@functools.lru_cache(maxsize=16)
def _pair_columns(m: int) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """``channel_pairs(m)`` and its first and second columns (read-only, computed once per m)."""
    pr = channel_pairs(m)
    i, j = np.ascontiguousarray(pr[:, 0]), np.ascontiguousarray(pr[:, 1])
    for v in (pr, i, j):
        v.flags.writeable = False
    return pr, i, j


def _phase_pairs(b: NDArray, f: float, s: int, e: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`phase_pair_delays` of checked arguments."""
    d, coh, _ = _phase_pairs_power(b, f, s, e)
    return d, coh


def _phase_pairs_power(b: NDArray, f: float, s: int, e: int) -> tuple[NDArray, NDArray, NDArray]:
    """:func:`_phase_pairs` and each channel's energy ``sum |b_k|^2`` over the gate."""
    _, pi, pj = _pair_columns(b.shape[1])
    z = np.empty(pi.shape[0], dtype=np.complex128)
    pw = np.empty(b.shape[1])
    coh = np.empty(pi.shape[0])
    K.gate_sums(b, s, e, pi, pj, z, pw, coh)
    period = 1.0 / f
    return _wrap(-np.angle(z) / (2.0 * np.pi * f), period), coh, pw


def channel_phase_delays(wrapped_pair_s: ArrayLike, n_channels: int, period_s: float) -> FusedDelays:
    """Per-channel delays modulo one period from wrapped pair phase delays.

    Parameters
    ----------
    wrapped_pair_s : array_like, shape (P,)
        Pair delays ``tau_i - tau_j`` known modulo ``period_s`` (pairs in
        ``channel_pairs`` order), seconds.
    n_channels : int >= 2
    period_s : float > 0
        The carrier period, seconds.

    Returns
    -------
    FusedDelays
        Per-channel delays (channel 0 the reference of the cycles, then fused by least
        squares: sum zero), each known modulo ``period_s``; the residual is the RMS
        misfit of the wrapped pairs (seconds).
    """
    m = int(n_channels)
    d = np.asarray(wrapped_pair_s, dtype=np.float64)
    if m < 2 or d.shape != (m * (m - 1) // 2,) or not np.all(np.isfinite(d)):
        raise InputError(f"wrapped_pair_s must be {m * (m - 1) // 2} finite pair delays for {m} channels; "
                         f"got shape {d.shape}")
    return _consistent_channel_phases(d, m, check_positive(period_s, "period_s", "s"))


def _consistent_channel_phases(wrapped_pair_s, m, period):
    """Per-channel delays modulo the period from wrapped pair delays (channel 0 reference)."""
    _, pi, pj = _pair_columns(m)
    # every pair finite (the usual case): one kernel, the complete equally weighted least squares
    # of fuse_pair_delays to round-off (numpy's calls on six values took ~40 us a ping)
    _, pinv, tri, ij, jk, ik = _complete_design(m)
    tau = np.empty(m)
    clos = np.empty(tri.shape[0])
    fig = np.empty(2)
    if K.phase_fuse(np.ascontiguousarray(wrapped_pair_s, dtype=np.float64), float(period), pinv, pi, pj,
                    ij, jk, ik, tau, clos, fig):
        used = np.full(1, pi.shape[0], dtype=np.int64)
        return FusedDelays(tau, fig[0], clos, fig[1], used[0], tri)  # one row's scalars, as fuse_pair_delays'
    # a pair is not finite: its unwrapped delay is NaN too, and fuse_pair_delays leaves it out
    f = np.zeros(m)
    f[1:] = -wrapped_pair_s[: m - 1]  # pairs (0, k) come first, in k order
    fd = f[pi] - f[pj]
    return fuse_pair_delays(fd + _wrap(wrapped_pair_s - fd, period))


def leading_edge_times(
    bb: ArrayLike,
    *,
    start: int | None = None,
    stop: int | None = None,
    fraction: float = 0.5,
    plateau_from: int | None = None,
) -> NDArray[np.float64]:
    """Where each channel's envelope ``|b_k|`` first reaches ``fraction`` of its plateau.

    Parameters
    ----------
    bb : array_like of complex, shape (n_samples, n_channels)
        Complex baseband.
    start, stop : int, optional
        The gate [start, stop).
    fraction : float in (0, 1)
        Level of the crossing relative to the plateau (0.5: half amplitude).
    plateau_from : int, optional
        The plateau level is the 90th percentile of ``|b_k|`` over
        [plateau_from, stop) (default: over the whole gate).

    Returns
    -------
    ndarray, shape (n_channels,)
        Fractional sample indices into ``bb``; NaN where there is no crossing.
    """
    b = _check_bb(bb)
    s, e = check_window(start, stop, b.shape[0])
    if not 0.0 < float(fraction) < 1.0:
        raise InputError(f"fraction must be in (0, 1); got {fraction!r}")
    return _edges(b, s, e, float(fraction), plateau_from)


def _edges(b: NDArray, s: int, e: int, fraction: float, plateau_from: int | None) -> NDArray[np.float64]:
    """:func:`leading_edge_times` of checked arguments."""
    mag = np.empty(b.shape)  # |b| of the gate only: the crossings and the plateau read no other row
    np.abs(b[s:e], out=mag[s:e])
    p0 = s if plateau_from is None else min(max(int(plateau_from), s), e - 1)
    plateau = _percentile0(mag[p0:e], 90.0)
    out = np.empty(b.shape[1])
    K.first_crossings(mag, fraction * plateau, s, e, out)
    return out


def _percentile0(a: NDArray[np.float64], q: float) -> NDArray[np.float64]:
    """``numpy.percentile(a, q, axis=0)`` (method "linear") of a 2-D float array, the same
    values with fewer calls: the two order statistics either side of ``(n - 1) q / 100`` from
    one partition, combined by numpy's own interpolation rule. NaN: numpy's."""
    n = a.shape[0]
    qq = q / 100.0
    vi = (n - 1) * qq
    lo = int(np.floor(vi))
    if n < 2 or lo >= n - 1 or lo < 0:
        return np.percentile(a, q, axis=0)
    part = np.partition(a, (lo, lo + 1), axis=0)
    if np.isnan(part[lo + 1:]).any():  # NaN sorts last: numpy gives NaN there
        return np.percentile(a, q, axis=0)
    lower, upper = part[lo], part[lo + 1]
    t = vi - lo
    d = upper - lower
    return upper - d * (1 - t) if t >= 0.5 else lower + d * t


@dataclass(frozen=True)
class CycleResolution:
    """Whole-cycle choice for carrier-phase delays.

    Attributes
    ----------
    delays_s : ndarray, shape (M,)
        Per-channel delays with the chosen cycles, sum zero, seconds.
    cycles : ndarray of int, shape (M,)
        Whole periods added to each channel's phase delay (channel 0: 0).
    cost : float
        Score of the choice (chi-square-like: coarse misfit over
        ``coarse_sigma_s`` squared plus consistency misfit over
        ``consistency_sigma`` squared); ``inf`` when no vector fits the geometry.
    runner_up_cost : float
        Score of the next best vector (``inf`` when there is none); a margin
        ``runner_up_cost - cost`` of a few units or less means ambiguous.
    consistency : float
        Far-field consistency ``c |g|`` of the chosen delays (1 for a plane wave).
    n_candidates : int
        Cycle vectors that respect the geometric bounds.
    runner_up_delays_s : ndarray, shape (M,), or None
        Per-channel delays of the runner-up vector, sum zero, seconds (None when
        there is none).
    runner_up_cycles : ndarray of int, shape (M,), or None
        Its whole cycles.
    """

    delays_s: NDArray[np.float64]
    cycles: NDArray[np.int64]
    cost: float
    runner_up_cost: float
    consistency: float
    n_candidates: int
    runner_up_delays_s: NDArray[np.float64] | None = None
    runner_up_cycles: NDArray[np.int64] | None = None

    @property
    def margin(self) -> float:
        """``runner_up_cost - cost``: how clearly the choice won."""
        return self.runner_up_cost - self.cost


def resolve_cycles(
    phase_delays_s: ArrayLike,
    coarse_delays_s: ArrayLike,
    carrier_hz: float,
    positions_m: ArrayLike,
    speed_m_s: float,
    *,
    coarse_sigma_s: float | None = None,
    consistency_sigma: float = 0.05,
    margin_s: float | None = None,
    consistency_ref: float = 1.0,
    prior_direction: ArrayLike | None = None,
    prior_sigma_rad: float | None = None,
    max_vectors: int = 4_000_000,
) -> CycleResolution:
    """Choose the whole cycles of per-channel carrier-phase delays.

    Parameters
    ----------
    phase_delays_s : array_like, shape (M,)
        Per-channel delays known modulo the period ``1 / carrier_hz``, seconds.
    coarse_delays_s : array_like, shape (M,)
        Unambiguous but coarse delays (envelope leading edges), seconds; any
        common offset.
    carrier_hz : float > 0
        Carrier frequency in Hz.
    positions_m : array_like, shape (M, 3)
        Sensor positions in metres, channel order.
    speed_m_s : float > 0
        Propagation speed in m/s.
    coarse_sigma_s : float > 0, optional
        Standard deviation of the coarse delays, seconds (default a quarter period).
    consistency_sigma : float > 0
        Tolerance on the far-field consistency ``c |g|`` (speed and position
        errors, near field).
    margin_s : float >= 0, optional
        Slack on the geometric pair bounds, seconds (default a tenth of a period).
    consistency_ref : float > 0
        The consistency expected of the right cycles (1 for a plane wave at
        ``speed_m_s``). A speed or array-scale error moves every ping's
        consistency alike: a caller that has learnt it from earlier,
        unambiguous pings (as ``tetraloc locate`` does) can pass it with a
        tighter ``consistency_sigma``.
    prior_direction : array_like, shape (3,), optional
        A direction expected (unit vector towards the source, array frame), e.g. the
        previous block's: each vector's cost then adds ``|u - prior|^2 /
        prior_sigma_rad^2``, u the far-field direction of its delays (whole-cycle
        tracking, docs/method.md section 14.5). Default none.
    prior_sigma_rad : float > 0, optional
        How far the direction may be from ``prior_direction``, radians (required with it).
    max_vectors : int > 0
        Most cycle vectors searched. A search wider than this (an array of many
        wavelengths) is centred on the coarse delays and narrowed to +-6
        ``coarse_sigma_s`` about them; still wider is refused.

    Returns
    -------
    CycleResolution
    """
    f = check_positive(carrier_hz, "carrier_hz", "Hz")
    period = 1.0 / f
    fine = np.asarray(phase_delays_s, dtype=np.float64)
    coarse = np.asarray(coarse_delays_s, dtype=np.float64)
    if fine.ndim != 1 or coarse.shape != fine.shape:
        raise InputError(
            f"phase_delays_s and coarse_delays_s must both have shape (M,); got {fine.shape} "
            f"and {coarse.shape}"
        )
    if not (np.all(np.isfinite(fine)) and np.all(np.isfinite(coarse))):
        raise InputError(
            f"delays must be finite; got phase {fine.tolist()} and coarse {coarse.tolist()} "
            "(NaN coarse delays mean no leading edge was found in the gate)"
        )
    p = check_positions(positions_m, fine.shape[0])
    c = check_speed(speed_m_s)
    sig_c = period / 4.0 if coarse_sigma_s is None else check_positive(
        coarse_sigma_s, "coarse_sigma_s", "s"
    )
    sig_q = check_positive(consistency_sigma, "consistency_sigma", "(dimensionless)")
    q_ref = check_positive(consistency_ref, "consistency_ref", "(dimensionless)")
    mg = period / 10.0 if margin_s is None else check_positive(margin_s, "margin_s", "s", allow_zero=True)
    m = fine.shape[0]
    if m > 8:
        raise InputError(f"resolve_cycles searches all cycle vectors; {m} channels is too many (<= 8)")
    if prior_direction is None:
        prior_u = np.zeros(3)
        w_prior = 0.0
    else:
        prior_u = np.asarray(prior_direction, dtype=np.float64)
        nu = float(np.linalg.norm(prior_u)) if prior_u.shape == (3,) else float("nan")
        if not (np.isfinite(nu) and nu > 0):
            raise InputError(f"prior_direction must be a finite non-zero 3-vector; got {prior_direction!r}")
        if prior_sigma_rad is None:
            raise InputError("prior_direction needs prior_sigma_rad (radians), how far the direction may be from it")
        prior_u = prior_u / nu
        w_prior = 1.0 / check_positive(prior_sigma_rad, "prior_sigma_rad", "rad") ** 2
    return _resolve(fine, coarse, f, p, c, sig_c, sig_q, q_ref, mg, prior_u, w_prior, max_vectors)


@functools.lru_cache(maxsize=16)
def _array_terms(key: bytes, m: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(distances (M, M), pinv of the centred positions (3, M)) of positions given as bytes
    (read-only; a pipeline resolves every ping on the same array)."""
    p = np.frombuffer(key, dtype=np.float64).reshape(m, 3)
    dist = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    pinv = np.ascontiguousarray(np.linalg.pinv(p - p.mean(axis=0)))
    dist.flags.writeable = False
    pinv.flags.writeable = False
    return dist, pinv


def _resolve(fine, coarse, f, p, c, sig_c, sig_q, q_ref, mg, prior_u, w_prior, max_vectors) -> CycleResolution:
    """:func:`resolve_cycles` of checked arguments (p C-contiguous float64 (M, 3))."""
    period = 1.0 / f
    m = fine.shape[0]
    dist, pinv = _array_terms(p.tobytes(), m)
    bound = dist / c + mg
    kmax = np.ceil(bound[0] / period).astype(np.int64) + 1
    ncen = np.zeros(m, dtype=np.int64)
    if float(np.prod(2.0 * kmax[1:] + 1.0)) > max_vectors:
        # an array of many wavelengths: search about the coarse delays only
        ncen[1:] = np.round(((coarse[1:] - coarse[0]) - (fine[1:] - fine[0])) / period).astype(np.int64)
        kmax = np.minimum(kmax, np.int64(np.ceil(6.0 * sig_c / period)) + 1)
        if float(np.prod(2.0 * kmax[1:] + 1.0)) > max_vectors:
            raise InputError(
                f"the whole-cycle search needs {float(np.prod(2.0 * kmax[1:] + 1.0)):.3g} cycle vectors, more than "
                f"max_vectors = {max_vectors}: the array spans {float(dist.max()) * f / c:.0f} periods and the "
                f"coarse delays (sigma {sig_c:.3g} s) do not narrow it; give finer coarse delays")
    n_out = np.zeros(m, dtype=np.int64)
    n_two = np.zeros(m, dtype=np.int64)
    stats = np.empty(4)
    K.cycle_search(fine, coarse, period, pinv, bound, c, 1.0 / sig_c**2, 1.0 / sig_q**2, kmax,
                   n_out, stats, q_ref, ncen, prior_u, w_prior, n_two)
    tau = fine - fine[0] + n_out * period
    tau -= tau.mean()
    two = None
    if np.isfinite(stats[1]):
        two = fine - fine[0] + n_two * period
        two -= two.mean()
    return CycleResolution(tau, n_out, float(stats[0]), float(stats[1]), float(stats[2]),
                           int(stats[3]), two, n_two if two is not None else None)


@dataclass(frozen=True)
class PingerDelays:
    """Delays of one ping from its carrier phase.

    Attributes
    ----------
    delays_s : ndarray, shape (M,)
        Per-channel delays, sum zero, seconds (feed to ``solver.solve_delays``).
    pair_delays_s : ndarray, shape (P,)
        ``tau_i - tau_j`` from ``delays_s``.
    coarse_delays_s : ndarray, shape (M,)
        Envelope leading-edge delays, sum zero, seconds.
    resolution : CycleResolution
        The whole-cycle choice and its scores.
    coherence : ndarray, shape (P,)
        Pair phase coherence in the gate (see :func:`phase_pair_delays`).
    residual_rms_s : float
        RMS misfit of the wrapped pair phases to the per-channel phases, seconds.
    max_loop_closure_s : float
        Largest loop closure of the (consistently unwrapped) pair phase delays, seconds.
    carrier_hz : float
        Carrier used to turn phase into time (estimated if asked).
    start, stop : int
        The gate used, sample indices into the block.
    gate_energy : ndarray, shape (M,)
        Each channel's baseband energy over the gate, ``sum |b_k|^2`` (squared sample units;
        noise included).
    """

    delays_s: NDArray[np.float64]
    pair_delays_s: NDArray[np.float64]
    coarse_delays_s: NDArray[np.float64]
    resolution: CycleResolution
    coherence: NDArray[np.float64]
    residual_rms_s: float
    max_loop_closure_s: float
    carrier_hz: float
    start: int
    stop: int
    gate_energy: NDArray[np.float64]


def pinger_delays(
    block: ArrayLike,
    fs_hz: float,
    carrier_hz: float,
    positions_m: ArrayLike,
    speed_m_s: float,
    *,
    bandwidth_hz: float | None = None,
    window: tuple[int, int] | None = None,
    window_s: float = 3e-4,
    margin_s: float = 5e-5,
    pre_s: float = 1e-4,
    threshold_db: float = 12.0,
    peak_db: float = 20.0,
    start: int | None = None,
    stop: int | None = None,
    refine_carrier: bool = True,
    coarse_sigma_s: float | None = None,
    consistency_sigma: float = 0.05,
    consistency_ref: float = 1.0,
    baseband: ArrayLike | None = None,
) -> PingerDelays:
    """Per-channel delays of a narrowband ping from carrier phase on its leading edge.

    Mixes to baseband, gates on the first arrival on any channel (Section 7.1:
    open for the array's longest transit time plus ``margin_s`` and the
    leading-edge window ``window_s``; echoes that arrive later are left out),
    measures the pair carrier phases in the gate, and resolves the whole
    cycles with the envelope edges and the far-field consistency.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples holding one ping (or search it within [start, stop)).
    fs_hz : float > 0
        Sampling rate in Hz.
    carrier_hz : float > 0
        Nominal pinger frequency in Hz.
    positions_m : array_like, shape (M, 3)
        Sensor positions in metres, channel order.
    speed_m_s : float > 0
        Propagation speed in m/s.
    bandwidth_hz : float, optional
        Baseband bandwidth in Hz (default 40 % of the carrier: short filter
        responses keep an echo from leaking back into the gate).
    window : (start, stop), optional
        Use exactly these samples as the gate instead of finding it.
    window_s : float >= 0
        Leading-edge integration time after the transit, seconds; keep it
        shorter than the earliest echo's excess delay.
    margin_s : float >= 0
        Extra gate time after the transit, seconds.
    pre_s : float >= 0
        Gate time before the first arrival, seconds.
    threshold_db : float > 0
        First-arrival level above each channel's noise floor, dB.
    peak_db : float > 0
        ... and at most this far below the strongest ping power in the search
        range, dB (the gate opens on the ping's leading edge, not on the
        low-pass filter's pre-response at high SNR).
    start, stop : int, optional
        Where to look for the first arrival.
    refine_carrier : bool
        Estimate the actual carrier from the phase advance in the gate.
    coarse_sigma_s, consistency_sigma, consistency_ref
        As for :func:`resolve_cycles`.
    baseband : array_like of complex, shape (n_samples, n_channels), optional
        The block's :func:`baseband` at ``carrier_hz`` and ``bandwidth_hz`` when the
        caller has it already (:func:`pinger_gate` returns it), instead of mixing
        the block again.

    Returns
    -------
    PingerDelays
    """
    x, fs, f0, p, c, bw = _check_pinger(block, fs_hz, carrier_hz, positions_m, speed_m_s, bandwidth_hz)
    if baseband is None:
        bb = _baseband(x, fs, f0, bw)
    else:
        bb = _check_bb(baseband)
        if bb.shape != x.shape:
            raise InputError(f"baseband has shape {bb.shape} but the block has shape {x.shape}; give the "
                             "block's own baseband (dsp.baseband or dsp.pinger_gate)")
    if window is None:
        gs, ge, plateau_from = _pinger_gate(bb, fs, p, c, margin_s, window_s, pre_s, threshold_db, peak_db,
                                            start, stop)
    else:
        gs, ge = check_window(window[0], window[1], x.shape[0], "window")
        plateau_from = None
    f = _carrier(bb, fs, f0, gs, ge) if refine_carrier else f0
    period = 1.0 / f
    wrapped, coh, energy = _phase_pairs_power(bb, f, gs, ge)
    fused = _consistent_channel_phases(wrapped, x.shape[1], period)
    edges = _edges(bb, gs, ge, 0.5, plateau_from) / fs
    res = _resolve_checked(fused.delays_s, edges, f, p, c, coarse_sigma_s, consistency_sigma, consistency_ref)
    pr, _, _ = _pair_columns(x.shape[1])
    coarse = edges - edges.mean()  # every edge is finite here (_resolve_checked refuses NaN): nanmean's value
    return PingerDelays(
        res.delays_s,
        res.delays_s[pr[:, 0]] - res.delays_s[pr[:, 1]],
        coarse,
        res,
        coh,
        float(fused.residual_rms_s),
        float(fused.max_loop_closure_s),
        float(f),
        int(gs),
        int(ge),
        energy,
    )



def _resolve_checked(fine, coarse, f, p, c, coarse_sigma_s, consistency_sigma, consistency_ref) -> CycleResolution:
    """:func:`resolve_cycles` with its defaults, for delays (M,) and checked positions (M, 3) and speed:
    its remaining checks in its order (the same errors), then :func:`_resolve`."""
    f = check_positive(f, "carrier_hz", "Hz")
    if not (np.all(np.isfinite(fine)) and np.all(np.isfinite(coarse))):
        raise InputError(
            f"delays must be finite; got phase {fine.tolist()} and coarse {coarse.tolist()} "
            "(NaN coarse delays mean no leading edge was found in the gate)"
        )
    period = 1.0 / f
    sig_c = period / 4.0 if coarse_sigma_s is None else check_positive(
        coarse_sigma_s, "coarse_sigma_s", "s"
    )
    sig_q = check_positive(consistency_sigma, "consistency_sigma", "(dimensionless)")
    q_ref = check_positive(consistency_ref, "consistency_ref", "(dimensionless)")
    if fine.shape[0] > 8:
        raise InputError(f"resolve_cycles searches all cycle vectors; {fine.shape[0]} channels is too many (<= 8)")
    return _resolve(fine, coarse, f, p, c, sig_c, sig_q, q_ref, period / 10.0, np.zeros(3), 0.0, 4_000_000)


@functools.lru_cache(maxsize=16)
def _positions_ok(key: bytes, m: int) -> bool:
    """:func:`check_positions` of positions given as bytes passed (it raises otherwise); cached."""
    check_positions(np.frombuffer(key, dtype=np.float64).reshape(m, 3), m)
    return True


def _positions(positions_m, n_channels: int) -> NDArray[np.float64]:
    """:func:`check_positions` (the same errors), its verdict on a float64 (M, 3) array cached by value:
    a pipeline passes the same array positions with every ping."""
    if (isinstance(positions_m, np.ndarray) and positions_m.dtype == np.float64
            and positions_m.shape == (n_channels, 3)):
        p = np.ascontiguousarray(positions_m)
        if _positions_ok(p.tobytes(), n_channels):
            return p
    return check_positions(positions_m, n_channels)


def _check_pinger(block, fs_hz, carrier_hz, positions_m, speed_m_s, bandwidth_hz):
    """:func:`pinger_delays`'s checks, in its order: (block, fs, carrier, positions, speed, bandwidth),
    the block C-contiguous float64; the rate, carrier and bandwidth also as :func:`baseband` checks them."""
    x = check_block(block, min_channels=2, min_samples=8)
    fs = check_fs(fs_hz)
    f0 = check_positive(carrier_hz, "carrier_hz", "Hz")
    p = _positions(positions_m, x.shape[1])
    c = check_speed(speed_m_s)
    bw = 0.4 * f0 if bandwidth_hz is None else check_positive(bandwidth_hz, "bandwidth_hz", "Hz")
    _check_mixing(fs, f0, bw)
    return x, fs, f0, p, c, bw


def _pinger_gate(bb, fs, p, c, margin_s, window_s, pre_s, threshold_db, peak_db, start, stop):
    """The gate of :func:`pinger_delays` on the baseband ``bb``: (start, stop, plateau_from)."""
    n, m = bb.shape
    dist, _ = _array_terms(p.tobytes(), m)
    transit = float(dist.max()) / c
    s0, e0 = check_window(start, stop, n, "search range")
    pw = np.abs(bb) ** 2
    thr = check_positive(threshold_db, "threshold_db", "dB")
    # |b|^2 of complex Gaussian noise is exponential: mean = p25 / ln(4/3)
    noise = _percentile0(pw, _NOISE_PERCENTILE) / np.log(4.0 / 3.0)
    rel = check_positive(peak_db, "peak_db", "dB")
    # above the noise, and not so far below the ping that a filter's
    # pre-response (zero-phase low-pass) opens the gate early at high SNR
    peak = pw[s0:e0].max()  # one pass over the rows (max(axis=0) first: 50 us a ping, the same value)
    level = np.maximum(noise * 10.0 ** (thr / 10.0), peak * 10.0 ** (-rel / 10.0))
    t = np.empty(m)
    K.first_crossings(pw, level, s0, e0, t)
    if not np.any(np.isfinite(t)):
        raise InputError(
            f"no channel rose {thr:g} dB above its noise floor in samples [{s0}, {e0}); "
            "lower threshold_db or check the carrier frequency and the gain"
        )
    first = float(np.nanmin(t))
    gs, ge = gate_window(first, fs, transit, margin_s=margin_s, window_s=window_s, pre_s=pre_s, n_samples=n)
    return gs, ge, int(first + (transit + margin_s) * fs)


def pinger_gate(
    block: ArrayLike,
    fs_hz: float,
    carrier_hz: float,
    positions_m: ArrayLike,
    speed_m_s: float,
    *,
    bandwidth_hz: float | None = None,
    window_s: float = 3e-4,
    margin_s: float = 5e-5,
    pre_s: float = 1e-4,
    threshold_db: float = 12.0,
    peak_db: float = 20.0,
    start: int | None = None,
    stop: int | None = None,
    coarse_sigma_s: float | None = None,
    consistency_sigma: float = 0.05,
    consistency_ref: float = 1.0,
) -> tuple[int, int, NDArray[np.complex128]]:
    """The gate that :func:`pinger_delays` opens on a ping's first arrival, and the baseband.

    The first step of :func:`pinger_delays` alone, for a caller that chooses its
    own window from there (e.g. up to the first echo) and then calls
    :func:`pinger_delays` with ``window=`` and ``baseband=``: the same checks and
    the same gate, and it raises whatever :func:`pinger_delays` with the same
    arguments would raise (a gate whose leading edges or carrier cannot be
    measured, or whose whole-cycle search is too wide, is refused here too).

    Parameters
    ----------
    block, fs_hz, carrier_hz, positions_m, speed_m_s, bandwidth_hz, window_s, margin_s, pre_s,
    threshold_db, peak_db, start, stop, coarse_sigma_s, consistency_sigma, consistency_ref
        As for :func:`pinger_delays`.

    Returns
    -------
    start, stop : int
        The gate, sample indices into the block (``PingerDelays.start``, ``.stop``).
    baseband : ndarray of complex128, shape (n_samples, n_channels)
        The block's :func:`baseband` at ``carrier_hz`` and the bandwidth.
    """
    x, fs, f0, p, c, bw = _check_pinger(block, fs_hz, carrier_hz, positions_m, speed_m_s, bandwidth_hz)
    bb = _baseband(x, fs, f0, bw)
    gs, ge, plateau_from = _pinger_gate(bb, fs, p, c, margin_s, window_s, pre_s, threshold_db, peak_db,
                                        start, stop)
    if _may_refuse(bb, fs, f0, p, c, gs, ge, plateau_from):
        # rare: let the rest of pinger_delays raise what it raises on this gate
        pinger_delays(x, fs, f0, p, c, bandwidth_hz=bw, window_s=window_s, margin_s=margin_s, pre_s=pre_s,
                      threshold_db=threshold_db, peak_db=peak_db, start=start, stop=stop,
                      coarse_sigma_s=coarse_sigma_s, consistency_sigma=consistency_sigma,
                      consistency_ref=consistency_ref, baseband=bb)
    return gs, ge, bb


def _may_refuse(bb, fs, f0, p, c, gs, ge, plateau_from) -> bool:
    """Whether :func:`pinger_delays` might raise after finding the gate [gs, ge): a refined carrier
    that is not positive, a leading edge not found, or a whole-cycle search that may be too wide
    (a bound of ``resolve_cycles``'s count of cycle vectors, never below it, against its default
    ``max_vectors``); False means it cannot (its other checks are of the arguments, which the
    caller's later call checks again)."""
    f = _carrier(bb, fs, f0, gs, ge)
    if not (math.isfinite(f) and f > 0):
        return True
    if not np.isfinite(_edges(bb, gs, ge, 0.5, plateau_from)).all():
        return True
    m = bb.shape[1]
    dist, _ = _array_terms(p.tobytes(), m)
    k = math.ceil(float(dist.max()) / c * f + 0.1) + 2
    return m > 8 or (2.0 * k + 1.0) ** (m - 1) > 4_000_000


def echo_free_stop(
    bb: ArrayLike,
    start: int,
    open_end: int,
    noise_level: ArrayLike,
    chunk: int,
    *,
    chi2: float = 30.0,
    backoff_chunks: int = 2,
) -> int:
    """End of the part of a ping where every channel's carrier phase stays constant.

    The gate [start, open_end) holds the direct arrival on every channel. After
    it, the baseband is cut into chunks of ``chunk`` samples; the window is
    extended over every chunk before the first change of the channels' relative
    phases (an echo, or the end of the direct pulse with an echo still on).
    Changes are found by binary segmentation: for each split of the chunks, the
    phase of the sum after it against the sum before it, each channel weighted
    by the inverse variance of that difference, common phase removed, gives a
    chi-square statistic (M - 1 degrees of freedom); the best split above
    ``chi2`` cuts the window ``backoff_chunks`` chunks before it, and the part
    before is searched again.

    Parameters
    ----------
    bb : array_like of complex, shape (n_samples, n_channels)
        Complex baseband of the ping (:func:`baseband`).
    start, open_end : int
        The gate on the first arrival, sample indices, ``0 <= start <= open_end <= n_samples``.
    noise_level : array_like, shape (n_channels,)
        Each channel's noise level ``S0`` near the carrier (power per sample of
        the sum over many samples), squared sample units.
    chunk : int >= 1
        Samples per chunk (about the low-pass's response time).
    chi2 : float > 0
        Threshold on the statistic.
    backoff_chunks : int >= 0
        Chunks dropped before a change found (its leading edge rises gradually).

    Returns
    -------
    int
        The window's end, a sample index in [open_end, n_samples].
    """
    b = _check_bb(bb)
    n, m = b.shape
    s, e = int(start), int(open_end)
    if not 0 <= s <= e <= n:
        raise InputError(f"start = {start!r} and open_end = {open_end!r} must satisfy 0 <= start <= open_end "
                         f"<= {n} (the baseband's samples)")
    s0 = np.ascontiguousarray(noise_level, dtype=np.float64)
    if s0.shape != (m,) or not np.all(np.isfinite(s0) & (s0 >= 0)):
        raise InputError(f"noise_level must be {m} finite levels >= 0, one per channel; got {noise_level!r}")
    if int(chunk) != chunk or chunk < 1 or int(backoff_chunks) != backoff_chunks or backoff_chunks < 0:
        raise InputError(f"chunk must be an integer >= 1 and backoff_chunks one >= 0; got {chunk!r} and "
                         f"{backoff_chunks!r}")
    thr = check_positive(chi2, "chi2", "(dimensionless)")
    return _echo_free_stop(b, s, e, s0, int(chunk), thr, int(backoff_chunks))


def _echo_free_stop(b, start, open_end, s0, chunk, chi2, backoff) -> int:
    """:func:`echo_free_stop` of checked arguments."""
    n_chunks = (b.shape[0] - open_end) // chunk
    if n_chunks <= 0:
        return open_end
    u0 = np.empty(b.shape[1], dtype=np.complex128)
    m = np.empty((n_chunks, b.shape[1]), dtype=np.complex128)
    K.chunk_sums(b, start, open_end, chunk, u0, m)
    end = K.echo_split(u0, m, open_end - start, chunk, s0, chi2, backoff)
    return open_end + end * chunk
