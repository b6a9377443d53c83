"""Echo simulator: receiver samples of point reflectors insonified by a transmitter (spherical sonar).

The round-trip counterpart of :mod:`pipelines.simulate.capture`: a transmitter
at q (default: the array centroid) sends a pulse, and every point reflector p
returns it to receiver k along ``|p - q| + |p - s_k|``
(:func:`solver.round_trip_times`). Delays are exact: applied as phase factors
on an odd-length FFT grid of the pulse's band-limited interpolant, as
:func:`pipelines.simulate.fractional_delay` does, never rounded to samples.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tetraloc import solver
from tetraloc._validate import check_positive
from tetraloc.solver import ArrayGeometry

from .capture import odd_fast_length

__all__ = ["simulate_echoes"]


def simulate_echoes(
    geometry: ArrayGeometry,
    speed_m_s: float,
    pulse: ArrayLike,
    fs_hz: float,
    reflectors_m: ArrayLike,
    strengths: ArrayLike = 1.0,
    *,
    duration_s: float,
    t0_s: float = 0.0,
    period_s: float | None = None,
    direct_blast: float = 1.0,
    noise_rms: float = 0.0,
    seed: int = 0,
    transmitter_m: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Receiver samples of point reflectors insonified by a transmitter (exact fractional delays).

    Receiver k hears, for every ping at ``t0_s + m * period_s`` and every
    reflector p of strength rho, the pulse delayed by
    ``(|p - q| + |p - s_k|) / c`` with amplitude ``rho / (|p - q| |p - s_k|)``
    (spherical spreading out and back), and the direct blast
    ``direct_blast / |s_k - q|`` delayed by ``|s_k - q| / c``. Delays are
    applied as phase factors on an odd-length FFT grid, as
    :func:`pipelines.simulate.fractional_delay` does: exact for the pulse's
    band-limited interpolant, no rounding to samples. White Gaussian noise of
    ``noise_rms`` (seeded) is added.

    Parameters
    ----------
    geometry : ArrayGeometry
        Receiver positions and the capture channel of each.
    speed_m_s : float
        Speed of sound, m/s.
    pulse : array_like (L,)
        The transmitted pulse, sampled at ``fs_hz``; its sample 0 leaves at each transmit instant.
    fs_hz : float
        Sampling rate, Hz.
    reflectors_m : array_like (N, 3)
        Reflector positions in the array frame, metres.
    strengths : float or array_like (N,)
        Reflection amplitude rho of each reflector (at 1 m out and 1 m back).
    duration_s : float
        Length of the capture, seconds.
    t0_s : float
        Capture time of the first transmit instant, seconds.
    period_s : float, optional
        Ping repetition period, seconds: pings while ``t0_s + m * period_s`` is inside the capture.
    direct_blast : float
        Amplitude of the direct path from the transmitter at 1 m (0: none).
    noise_rms : float
        Standard deviation of the white Gaussian noise added to every channel.
    seed : int
        Seed of the noise.
    transmitter_m : 3 floats, optional
        Transmitter position in the array frame, metres (default: the array centroid).

    Returns
    -------
    ndarray (n, C): column ``geometry.channels[k]`` holds receiver k, n = round(duration_s * fs_hz).
    """
    c = solver.check_speed(speed_m_s)
    fs = check_positive(fs_hz, "fs_hz", "Hz")
    p = np.asarray(pulse, dtype=np.float64)
    P = np.atleast_2d(np.asarray(reflectors_m, dtype=np.float64)).reshape(-1, 3)
    rho = np.broadcast_to(np.asarray(strengths, dtype=np.float64), (P.shape[0],))
    q = solver.transmitter_position(geometry, transmitter_m)
    s = geometry.positions_m
    m_s = s.shape[0]
    n = int(round(check_positive(duration_s, "duration_s", "s") * fs))
    delays, gains = [], []  # per path: (M,) seconds and amplitudes, for one ping starting at 0
    if P.shape[0]:
        d_out = np.linalg.norm(P - q, axis=1)
        d_back = np.linalg.norm(P[:, None, :] - s[None], axis=-1)
        delays.append((d_out[:, None] + d_back) / c)
        gains.append(rho[:, None] / (d_out[:, None] * d_back))
    if direct_blast:
        d = np.linalg.norm(s - q, axis=1)
        delays.append((d / c)[None])
        gains.append((direct_blast / d)[None])
    if not delays:
        D = np.zeros((0, m_s))
        G = np.zeros((0, m_s))
    else:
        D, G = np.vstack(delays), np.vstack(gains)
    starts = [float(t0_s)]
    if period_s is not None:
        T = check_positive(period_s, "period_s", "s")
        k = 1
        while t0_s + k * T < n / fs:
            starts.append(t0_s + k * T)
            k += 1
    span = (float(D.max()) if D.size else 0.0) * fs + p.size + 64
    N = odd_fast_length(int(math.ceil(n + span)))
    spec = np.fft.rfft(p, N)
    kk = np.arange(spec.size, dtype=np.float64)
    ch = list(geometry.channels)
    out = np.zeros((n, max(ch) + 1))
    for k in range(m_s):
        acc = np.zeros(spec.size, dtype=np.complex128)
        for t_start in starts:
            for dly, gain in zip(D[:, k], G[:, k], strict=True):
                ds = (t_start + dly) * fs
                di = math.floor(ds)
                cycles = ((np.arange(spec.size, dtype=np.int64) * (di % N)) % N) + kk * (ds - di)
                acc += gain * np.exp(-2j * np.pi * cycles / N)
        out[:, ch[k]] = np.fft.irfft(spec * acc, N)[:n]
    if noise_rms:
        out += float(noise_rms) * np.random.default_rng(seed).standard_normal(out.shape)
    return out
