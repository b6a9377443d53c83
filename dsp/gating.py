"""Ping detection and first-arrival gating (paper Section 7.1).

The gate waits for the first event on any channel (a pulse's leading edge, or
the first zero crossing after an onset), opens every channel for the longest
transit time across the array plus a margin (and, for phase estimation, a
short leading-edge window), and ignores what comes later: reflections
(multipath) arrive after the direct path and fall outside it. For a pulsed
source with a repetition period the detector stays closed until just before
the next expected pulse.

All times returned are sample indices into the block given (int for onsets,
fractional float for arrival times); divide by ``fs_hz`` for seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import median_filter, uniform_filter1d

from ..errors import InputError
from . import _kernels as K
from .._validate import check_block, check_fs, check_positive, check_window

__all__ = [
    "energy_envelope",
    "block_energy",
    "detect_pings",
    "BlockOnsets",
    "detect_block_onsets",
    "first_arrivals",
    "Gate",
    "gate_window",
    "gate",
]

#: Percentile of the envelope taken as the initial noise floor (pulses are
#: expected to fill less than this fraction of a block).
_NOISE_PERCENTILE = 25.0


def _samples(t_s: float, fs: float) -> int:
    return int(round(t_s * fs))


def energy_envelope(
    block: ArrayLike,
    fs_hz: float,
    *,
    smooth_s: float = 2e-4,
    combine: bool = True,
    method: Literal["mean", "median"] = "mean",
) -> NDArray[np.float64]:
    """Smoothed power envelope: moving average (or median) of ``x^2`` over ``smooth_s``, centred.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples, band-passed around the signal.
    fs_hz : float > 0
        Sampling rate in Hz.
    smooth_s : float > 0
        Averaging length in seconds (about the pulse's rise time).
    combine : bool
        ``True``: sum over channels, shape (n_samples,) (best detection SNR);
        ``False``: per channel, shape (n_samples, n_channels).
    method : {"mean", "median"}
        ``"median"``: a moving median, which ignores bursts (impulses and their
        filter ringing) shorter than half of ``smooth_s`` and keeps a pulse's
        edge sharp.

    Returns
    -------
    ndarray
        Power in squared sample units.
    """
    x = check_block(block)
    fs = check_fs(fs_hz)
    L = max(1, _samples(check_positive(smooth_s, "smooth_s", "s"), fs))
    p = x * x
    if combine:
        p = p.sum(axis=1)
    if method == "mean":
        return uniform_filter1d(p, L, axis=0, mode="nearest")
    if method == "median":
        size = (L,) if p.ndim == 1 else (L, 1)
        return median_filter(p, size=size, mode="nearest")
    raise InputError(f"method must be 'mean' or 'median'; got {method!r}")


def block_energy(block: ArrayLike, block_len: int) -> NDArray[np.float64]:
    """Decimated energy envelope: each block's energy about its mean, summed over channels.

    One number per ``block_len`` samples, cheap enough to run over every sample of
    a high-rate capture; a detector on it needs full-rate processing only around
    the pulses it finds. Non-finite samples are left out.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples (NaN and inf allowed).
    block_len : int >= 1
        Samples per envelope value; a trailing partial block is dropped.

    Returns
    -------
    ndarray, shape (n_samples // block_len,)
        Energy in squared sample units (per-block DC removed).
    """
    x = check_block(block, require_finite=False)
    if int(block_len) != block_len or block_len < 1:
        raise InputError(f"block_len must be a positive integer number of samples; got {block_len!r}")
    L = int(block_len)
    out = np.empty(x.shape[0] // L)
    K.block_energy(x, L, out)
    return out


def detect_pings(
    block: ArrayLike,
    fs_hz: float,
    *,
    period_s: float | None = None,
    holdoff_s: float | None = None,
    threshold_db: float = 10.0,
    smooth_s: float = 5e-4,
    noise_tau_s: float = 0.05,
    rearm_guard_s: float | None = None,
    noise_power: float | None = None,
) -> NDArray[np.int64]:
    """Onsets of pulses (pings) by an energy detector with an adaptive threshold.

    The channel-summed power envelope (:func:`energy_envelope`, moving
    median, so impulses and clicks shorter than half of ``smooth_s`` do not
    fire it) is compared
    with ``threshold_db`` above a running noise floor, which follows the
    envelope (time constant ``noise_tau_s``) while no pulse is present. A
    detection is traced back to where the envelope left the noise (3 dB above
    the floor). The detector then stays closed: until just before the next
    expected pulse (``period_s - rearm_guard_s``) when the repetition period is
    given, else for ``holdoff_s`` -- so echoes of a ping are not new pings.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples, band-passed around the pinger frequency.
    fs_hz : float > 0
        Sampling rate in Hz.
    period_s : float > 0, optional
        Pulse repetition period in seconds.
    holdoff_s : float > 0, optional
        Closed time after an onset when ``period_s`` is not given (default
        50 ms); also the shortest time between onsets.
    threshold_db : float > 0
        Detection threshold in dB (power) above the noise floor.
    smooth_s : float > 0
        Envelope median length in seconds: longer than twice the longest
        impulse to reject, shorter than the pulse.
    noise_tau_s : float > 0
        Time constant of the noise-floor tracker in seconds.
    rearm_guard_s : float >= 0, optional
        How long before the next expected pulse to re-arm (default 10 % of
        ``period_s``).
    noise_power : float > 0, optional
        Starting noise floor (power, squared sample units, summed over
        channels), e.g. carried over from the previous block. Default: the
        25th percentile of the block's envelope.

    Returns
    -------
    ndarray of int64
        Onset sample indices, increasing.
    """
    fs = check_fs(fs_hz)
    env = energy_envelope(block, fs, smooth_s=smooth_s, method="median")
    thr = check_positive(threshold_db, "threshold_db", "dB")
    tau = check_positive(noise_tau_s, "noise_tau_s", "s")
    if period_s is not None:
        per = check_positive(period_s, "period_s", "s")
        guard = 0.1 * per if rearm_guard_s is None else check_positive(
            rearm_guard_s, "rearm_guard_s", "s", allow_zero=True
        )
        if guard >= per:
            raise InputError(
                f"rearm_guard_s = {guard:g} s must be shorter than period_s = {per:g} s"
            )
        period_n = max(1, _samples(per, fs))
        guard_n = _samples(guard, fs)
        hold_n = period_n - guard_n
    else:
        hold = 0.05 if holdoff_s is None else check_positive(holdoff_s, "holdoff_s", "s")
        period_n, guard_n = 0, 0
        hold_n = max(1, _samples(hold, fs))
    if noise_power is None:
        noise0 = float(np.percentile(env, _NOISE_PERCENTILE))
    else:
        noise0 = check_positive(noise_power, "noise_power", "squared sample units")
    noise0 = max(noise0, np.finfo(np.float64).tiny)
    alpha = 1.0 - np.exp(-1.0 / (tau * fs))
    max_back = 4 * max(1, _samples(smooth_s, fs))
    out = np.empty(env.shape[0] // max(1, hold_n) + 2, dtype=np.int64)
    count = K.detect_onsets(
        env, 10.0 ** (thr / 10.0), 10.0 ** 0.3, noise0, alpha, hold_n, period_n, guard_n,
        max_back, out,
    )
    return out[:count].copy()


@dataclass(frozen=True)
class BlockOnsets:
    """Onsets found by :func:`detect_block_onsets`, and the detector state to carry on.

    Attributes
    ----------
    onsets : ndarray of int64
        Envelope block indices (into the ``energy`` given) of the onsets, increasing.
    noise_power : float
        The noise floor at the end of the scan (block energy, squared sample units).
    rearm_block : int
        Envelope block index (into ``energy``) from which the detector is armed again.
    """

    onsets: NDArray[np.int64]
    noise_power: float
    rearm_block: int


def detect_block_onsets(
    energy: ArrayLike,
    fs_hz: float,
    block_len: int,
    *,
    start: int = 0,
    stop: int | None = None,
    threshold_db: float = 10.0,
    noise_tau_s: float = 0.05,
    hold_blocks: int = 1,
    period_blocks: int = 0,
    guard_blocks: int = 0,
    max_back_blocks: int = 8,
    noise_power: float | None = None,
    rearm_block: int = 0,
    noise_percentile: float = _NOISE_PERCENTILE,
) -> BlockOnsets:
    """Pulse onsets on a decimated energy envelope, the detector's state carried between calls.

    The detector of :func:`detect_pings` on :func:`block_energy`'s envelope, for
    a caller that feeds a long input piece by piece: its noise floor and re-arm
    time are returned and given back with the next piece, so a piece's start is
    not a new start. A block fires it when the three-block running median of
    the energy (an impulse shorter than a block cannot) exceeds
    ``threshold_db`` over the noise floor while armed; the onset is traced back
    over the blocks 3 dB above the floor (at most ``max_back_blocks``); it then
    stays closed for ``period_blocks - guard_blocks`` blocks when the period is
    known, else ``hold_blocks``.

    Parameters
    ----------
    energy : array_like, shape (B,)
        Block energies (:func:`block_energy`), squared sample units; one block of
        look-ahead after ``stop`` gives the last block its running median.
    fs_hz : float > 0
        Sampling rate of the samples, Hz.
    block_len : int >= 1
        Samples per envelope block.
    start, stop : int
        Blocks ``start <= i < stop`` are scanned (default: all).
    threshold_db : float > 0
        Detection threshold, dB (power) over the noise floor.
    noise_tau_s : float > 0
        Time constant of the noise-floor tracker, seconds.
    hold_blocks : int >= 1
        Closed time after an onset when ``period_blocks`` is 0, blocks.
    period_blocks, guard_blocks : int >= 0
        Pulse repetition period and how long before the next pulse to re-arm,
        blocks (0: period unknown).
    max_back_blocks : int >= 0
        Longest trace-back from a detection to its onset, blocks.
    noise_power : float > 0, optional
        Noise floor carried over; default the ``noise_percentile`` percentile of
        the running median from ``start`` on.
    rearm_block : int
        Block index from which the detector is armed (carried over).
    noise_percentile : float in [0, 100]
        See ``noise_power``.

    Returns
    -------
    BlockOnsets
    """
    env = np.ascontiguousarray(energy, dtype=np.float64)
    if env.ndim != 1:
        raise InputError(f"energy has shape {env.shape}; expected (n_blocks,) from block_energy()")
    fs = check_fs(fs_hz)
    ints = {"block_len": block_len, "start": start, "hold_blocks": hold_blocks, "period_blocks": period_blocks,
            "guard_blocks": guard_blocks, "max_back_blocks": max_back_blocks}
    for name, v in ints.items():
        if int(v) != v or v < (1 if name in ("block_len", "hold_blocks") else 0):
            raise InputError(f"{name} must be an integer >= {1 if name in ('block_len', 'hold_blocks') else 0} "
                             f"(blocks); got {v!r}")
    b = env.shape[0]
    stop_i = b if stop is None else int(stop)
    if not int(start) <= stop_i <= b:
        raise InputError(f"start = {start!r} and stop = {stop!r} must satisfy 0 <= start <= stop <= "
                         f"{b} (the envelope's blocks)")
    thr = check_positive(threshold_db, "threshold_db", "dB")
    tau = check_positive(noise_tau_s, "noise_tau_s", "s")
    if not 0.0 <= float(noise_percentile) <= 100.0:
        raise InputError(f"noise_percentile must be in [0, 100]; got {noise_percentile!r}")
    if period_blocks and guard_blocks >= period_blocks:
        raise InputError(f"guard_blocks = {guard_blocks} must be shorter than period_blocks = {period_blocks}")
    start_i = int(start)
    med = env.copy()
    if b >= 3:
        med[1:-1] = np.median(np.stack([env[:-2], env[1:-1], env[2:]]), axis=0)
    if noise_power is None:
        noise0 = max(float(np.percentile(med[start_i:], float(noise_percentile))), 1e-300) if b > start_i else 1e-300
    else:
        noise0 = check_positive(noise_power, "noise_power", "squared sample units")
    state = np.array([noise0, float(rearm_block)])
    found = np.empty(stop_i - start_i + 1, dtype=np.int64)
    L = int(block_len)
    count = K.detect_blocks(
        env, med[:stop_i], start_i, 10.0 ** (thr / 10.0), 10.0 ** 0.3, 1.0 - math.exp(-L / (tau * fs)),
        int(hold_blocks), int(period_blocks), int(guard_blocks), int(max_back_blocks), state, found)
    return BlockOnsets(found[:count].copy(), float(state[0]), int(state[1]))


def first_arrivals(
    block: ArrayLike,
    fs_hz: float,
    *,
    mode: Literal["edge", "zero_crossing"] = "edge",
    threshold_db: float = 10.0,
    level: float | ArrayLike | None = None,
    peak_db: float | None = None,
    smooth_s: float = 2e-4,
    start: int | None = None,
    stop: int | None = None,
) -> NDArray[np.float64]:
    """Arrival time of the first event on each channel, fractional sample index.

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples, band-passed around the signal.
    fs_hz : float > 0
        Sampling rate in Hz.
    mode : {"edge", "zero_crossing"}
        ``"edge"``: where the channel's smoothed power envelope first crosses
        the level (a pulse's leading edge). ``"zero_crossing"``: the first zero
        crossing of the samples after that edge (the paper's event).
    threshold_db : float > 0
        Level above the channel's noise floor (25th-percentile power) in dB,
        when ``level`` is not given.
    level : float or array_like (n_channels,), optional
        Absolute power level(s) in squared sample units.
    peak_db : float > 0, optional
        Raise the level to at least the strongest envelope power in
        [start, stop) minus ``peak_db`` dB (on a strong pulse the edge is then
        found on the pulse itself, not on a filter's pre-response).
    smooth_s : float > 0
        Envelope smoothing in seconds.
    start, stop : int, optional
        Search only samples [start, stop) (e.g. after a detected onset).

    Returns
    -------
    ndarray, shape (n_channels,)
        Fractional sample indices into ``block``; NaN where nothing crossed.
    """
    x = check_block(block)
    fs = check_fs(fs_hz)
    s, e = check_window(start, stop, x.shape[0])
    env = energy_envelope(x, fs, smooth_s=smooth_s, combine=False)
    if level is None:
        thr = check_positive(threshold_db, "threshold_db", "dB")
        lv = np.percentile(env, _NOISE_PERCENTILE, axis=0) * 10.0 ** (thr / 10.0)
    else:
        lv = np.broadcast_to(np.asarray(level, dtype=np.float64), (x.shape[1],)).copy()
        if not np.all(np.isfinite(lv)) or np.any(lv <= 0):
            raise InputError(f"level must be positive powers per channel; got {lv.tolist()}")
    if peak_db is not None:
        rel = check_positive(peak_db, "peak_db", "dB")
        lv = np.maximum(lv, env[s:e].max() * 10.0 ** (-rel / 10.0))
    t = np.empty(x.shape[1])
    K.first_crossings(np.ascontiguousarray(env), lv, s, e, t)
    if mode == "edge":
        return t
    if mode != "zero_crossing":
        raise InputError(f"mode must be 'edge' or 'zero_crossing'; got {mode!r}")
    z = np.empty(x.shape[1])
    K.zero_crossings_after(x, t, e, z)
    return z


@dataclass(frozen=True)
class Gate:
    """A gate: the samples [start, stop) of the block that hold the direct arrival.

    Attributes
    ----------
    start, stop : int
        Sample indices into the block (stop exclusive).
    first_sample : float
        Fractional sample index of the first event on any channel.
    first_channel : int
        The channel on which it occurred.
    arrivals : ndarray, shape (n_channels,)
        Each channel's first event (fractional samples, NaN if none).
    """

    start: int
    stop: int
    first_sample: float
    first_channel: int
    arrivals: NDArray[np.float64]

    def apply(self, block: ArrayLike) -> NDArray:
        """The gated samples ``block[start:stop]``."""
        return np.asarray(block)[self.start : self.stop]


def gate_window(
    first_sample: float,
    fs_hz: float,
    max_transit_s: float,
    *,
    margin_s: float = 0.0,
    window_s: float = 0.0,
    pre_s: float = 0.0,
    n_samples: int | None = None,
) -> tuple[int, int]:
    """Sample window of the Section 7.1 gate opened by an event at ``first_sample``.

    The gate runs from ``first_sample - pre_s`` to ``first_sample +
    max_transit_s + margin_s + window_s``: every channel has received the
    direct arrival by then, and later arrivals (multipath) are left out.

    Parameters
    ----------
    first_sample : float
        Sample index of the first event on any channel.
    fs_hz : float > 0
        Sampling rate in Hz.
    max_transit_s : float >= 0
        Longest transit time across the array, ``max |s_i - s_j| / c`` in s.
    margin_s : float >= 0
        Extra open time in seconds (filter rise time, position errors).
    window_s : float >= 0
        Leading-edge integration time after the transit, seconds (phase and
        correlation estimates need some cycles; keep it shorter than the
        earliest echo's excess delay).
    pre_s : float >= 0
        Time before the event to include, seconds (the onset's rise).
    n_samples : int, optional
        Block length to clip the window to.

    Returns
    -------
    (start, stop) : tuple of int
    """
    fs = check_fs(fs_hz)
    f = float(first_sample)
    if not np.isfinite(f):
        raise InputError(f"first_sample must be a finite sample index; got {first_sample!r}")
    tr = check_positive(max_transit_s, "max_transit_s", "s", allow_zero=True)
    mg = check_positive(margin_s, "margin_s", "s", allow_zero=True)
    wn = check_positive(window_s, "window_s", "s", allow_zero=True)
    pre = check_positive(pre_s, "pre_s", "s", allow_zero=True)
    start = int(np.floor(f - pre * fs))
    stop = int(np.ceil(f + (tr + mg + wn) * fs)) + 1
    if n_samples is not None:
        start = max(start, 0)
        stop = min(stop, int(n_samples))
    return start, stop


def gate(
    block: ArrayLike,
    fs_hz: float,
    max_transit_s: float,
    *,
    margin_s: float = 0.0,
    window_s: float = 0.0,
    pre_s: float = 0.0,
    mode: Literal["edge", "zero_crossing"] = "edge",
    threshold_db: float = 10.0,
    peak_db: float | None = 20.0,
    smooth_s: float = 2e-4,
    start: int | None = None,
    stop: int | None = None,
    level: float | ArrayLike | None = None,
) -> Gate | None:
    """Find the first event on any channel and the gate it opens (Section 7.1).

    Parameters
    ----------
    block, fs_hz, mode, threshold_db, level, peak_db, smooth_s, start, stop
        As for :func:`first_arrivals` (``start`` is typically an onset from
        :func:`detect_pings` minus a little).
    max_transit_s, margin_s, window_s, pre_s
        As for :func:`gate_window`.

    Returns
    -------
    Gate or None
        None when no channel has an event in [start, stop).
    """
    x = check_block(block)
    t = first_arrivals(
        x, fs_hz, mode=mode, threshold_db=threshold_db, level=level, peak_db=peak_db,
        smooth_s=smooth_s, start=start, stop=stop,
    )
    if not np.any(np.isfinite(t)):
        return None
    k = int(np.nanargmin(t))
    s, e = gate_window(
        t[k], fs_hz, max_transit_s, margin_s=margin_s, window_s=window_s, pre_s=pre_s,
        n_samples=x.shape[0],
    )
    return Gate(s, e, float(t[k]), k, t)
