"""Deterministic test signals for the dsp tests (fixed seeds, exact delays).

Fractional delays are exact: broadband noise is delayed by an FFT phase
shift of a longer record (so the block seen is not a circular wrap), and
pulses are evaluated from their continuous-time formula at ``t - tau_k``.
Delays follow the dsp convention: channel k receives ``s(t - tau_k)``.
"""

from __future__ import annotations

import math

import numpy as np

#: Speed of sound in air at 20 C and in sea water, m/s.
C_AIR = 343.0
C_WATER = 1482.0


def tetra_positions(edge_m: float) -> np.ndarray:
    """Tetrahedron a, b, c, d of edge ``edge_m``, centroid at 0 (docs/conventions.md section 2.2), (4, 3) m."""
    R = math.sqrt(6.0) / 4.0 * edge_m
    return np.array(
        [
            [0.0, 2.0 * math.sqrt(2.0) * R / 3.0, -R / 3.0],
            [math.sqrt(6.0) * R / 3.0, -math.sqrt(2.0) * R / 3.0, -R / 3.0],
            [-math.sqrt(6.0) * R / 3.0, -math.sqrt(2.0) * R / 3.0, -R / 3.0],
            [0.0, 0.0, R],
        ]
    )


def unit_vector(az: float, el: float) -> np.ndarray:
    """Direction (docs/conventions.md section 3) from azimuth and elevation in radians."""
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def random_directions(n: int, seed: int) -> np.ndarray:
    """n unit vectors uniform on the sphere, (n, 3)."""
    v = np.random.default_rng(seed).standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def plane_wave_delays(positions_m: np.ndarray, u: np.ndarray, c: float) -> np.ndarray:
    """Far-field delays tau_k = -(u . s_k) / c, seconds, shape (M,)."""
    return -(positions_m @ u) / c


def bandlimited_noise(n: int, fs: float, low_hz: float, high_hz: float, seed: int) -> np.ndarray:
    """Unit-RMS Gaussian noise with a flat spectrum in [low_hz, high_hz], length n."""
    rng = np.random.default_rng(seed)
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1.0 / fs)
    spec[(f < low_hz) | (f > high_hz)] = 0.0
    x = np.fft.irfft(spec, n)
    return x / np.sqrt(np.mean(x**2))


def fractional_delay_copies(
    x: np.ndarray, delays_samples: np.ndarray, n_out: int, offset: int
) -> np.ndarray:
    """Exact band-limited delayed copies of a long record, cropped to (n_out, M).

    Column k is ``x(n - delays_samples[k])`` for n = offset .. offset + n_out - 1,
    by a phase shift ``exp(-j omega d)`` of x's spectrum. ``offset`` and the
    record's length must leave room for the largest delay on both sides, so
    the circular wrap of the FFT never reaches the output. The Nyquist bin is
    dropped (its half-sample shift is not real).
    """
    d = np.asarray(delays_samples, dtype=np.float64)
    n = x.shape[0]
    if offset - np.max(np.abs(d)) < 8 or offset + n_out + np.max(np.abs(d)) + 8 > n:
        raise ValueError("record too short for these delays and this crop")
    X = np.fft.rfft(x)
    if n % 2 == 0:
        X[-1] = 0.0
    w = 2.0 * np.pi * np.arange(X.shape[0]) / n
    Y = X[:, None] * np.exp(-1j * w[:, None] * d[None, :])
    y = np.fft.irfft(Y, n, axis=0)
    return np.ascontiguousarray(y[offset : offset + n_out])


def add_noise(block: np.ndarray, snr_db: float, seed: int, ref_rms: float | None = None) -> np.ndarray:
    """Add independent white Gaussian noise per channel at ``snr_db`` below ``ref_rms``.

    ``ref_rms`` defaults to the RMS of the whole block (for a pulse: pass the
    pulse's RMS so that SNR refers to the signal while it is on).
    """
    rng = np.random.default_rng(seed)
    r = float(np.sqrt(np.mean(block**2))) if ref_rms is None else ref_rms
    sigma = r * 10.0 ** (-snr_db / 20.0)
    return block + sigma * rng.standard_normal(block.shape)


def broadband_capture(
    positions_m, u, c, fs, n, *, low_hz=300.0, high_hz=12_000.0, snr_db=20.0, seed=0
):
    """Plane wave of band-limited noise across the array plus sensor noise.

    Returns (block (n, M), delays_s (M,)).
    """
    tau = plane_wave_delays(positions_m, u, c)
    pad = 256
    s = bandlimited_noise(n + 2 * pad, fs, low_hz, high_hz, seed)
    block = fractional_delay_copies(s, tau * fs, n, pad)
    return add_noise(block, snr_db, seed + 10_000, ref_rms=1.0), tau


def tone_burst(t, f_hz, duration_s, *, ramp_s=1e-4, phase=0.0):
    """A tone burst starting at t = 0: raised-cosine ramps of ``ramp_s`` at both ends.

    Evaluated at arbitrary times t (seconds), so a delay is exact: ``tone_burst(t - tau)``.
    Peak amplitude 1.
    """
    t = np.asarray(t, dtype=np.float64)
    env = np.zeros_like(t)
    on = (t >= 0.0) & (t <= duration_s)
    r = np.clip(np.minimum(t, duration_s - t) / ramp_s, 0.0, 1.0)
    env[on] = 0.5 - 0.5 * np.cos(np.pi * r[on])
    return env * np.cos(2.0 * np.pi * f_hz * t + phase)


def chirp_burst(t, f0_hz, f1_hz, duration_s, *, ramp_s=1e-4):
    """Linear chirp from f0 to f1 over ``duration_s`` with raised-cosine ramps; exact at any t."""
    t = np.asarray(t, dtype=np.float64)
    env = np.zeros_like(t)
    on = (t >= 0.0) & (t <= duration_s)
    r = np.clip(np.minimum(t, duration_s - t) / ramp_s, 0.0, 1.0)
    env[on] = 0.5 - 0.5 * np.cos(np.pi * r[on])
    k = (f1_hz - f0_hz) / duration_s
    return env * np.cos(2.0 * np.pi * (f0_hz * t + 0.5 * k * t * t))


def pinger_capture(
    positions_m,
    u,
    c,
    fs,
    *,
    f_hz=37_500.0,
    pulse_s=4e-3,
    ramp_s=1e-4,
    t0_s=2e-3,
    n=None,
    snr_db=20.0,
    echo=None,
    seed=0,
):
    """A pinger's tone burst across the array, optionally with a surface echo.

    echo : (excess_delay_s, amplitude, u_echo) or None -- a second plane wave
    from direction u_echo arriving ``excess_delay_s`` after the direct one (at
    the array centroid) with the given amplitude (negative for a pressure-release
    surface). SNR refers to the burst's RMS while on (1 / sqrt(2)).

    Returns (block (n, M), delays_s (M,)) -- the direct path's delays.
    """
    if n is None:
        n = int(round((t0_s + pulse_s + 2e-3) * fs))
    t = np.arange(n) / fs
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi)
    tau = plane_wave_delays(positions_m, u, c)
    block = np.stack(
        [tone_burst(t - t0_s - tk, f_hz, pulse_s, ramp_s=ramp_s, phase=phase) for tk in tau], axis=1
    )
    if echo is not None:
        ex, amp, ue = echo
        te = plane_wave_delays(positions_m, np.asarray(ue), c) + ex
        block += amp * np.stack(
            [tone_burst(t - t0_s - tk, f_hz, pulse_s, ramp_s=ramp_s, phase=phase) for tk in te],
            axis=1,
        )
    return add_noise(block, snr_db, seed + 20_000, ref_rms=1.0 / math.sqrt(2.0)), tau


def pulse_train(
    fs, n, onsets_s, *, f_hz=25_000.0, pulse_s=4e-3, amplitudes=None, snr_db=10.0, m=4,
    echo_delay_s=None, echo_amp=0.5, seed=0,
):
    """Tone bursts at the given onset times on m channels (same on each) plus noise.

    SNR refers to a unit-amplitude burst. Returns the block (n, m).
    """
    t = np.arange(n) / fs
    x = np.zeros(n)
    amps = np.ones(len(onsets_s)) if amplitudes is None else np.asarray(amplitudes)
    for a, t0 in zip(amps, onsets_s, strict=True):
        x += a * tone_burst(t - t0, f_hz, pulse_s)
        if echo_delay_s is not None:
            x += echo_amp * a * tone_burst(t - t0 - echo_delay_s, f_hz, pulse_s, phase=1.0)
    block = np.repeat(x[:, None], m, axis=1)
    return add_noise(block, snr_db, seed, ref_rms=1.0 / math.sqrt(2.0))


def impulsive_noise(shape, rate, amplitude, seed):
    """Bernoulli-Gaussian impulses: each sample is hit with probability ``rate``."""
    rng = np.random.default_rng(seed)
    hit = rng.random(shape) < rate
    return np.where(hit, amplitude * rng.standard_normal(shape), 0.0)
