"""Ping detection, first-arrival gating (paper Section 7.1) and the squelch of a keyed channel.

The gate waits for the first event on any channel (a pulse's leading edge, or
the first zero crossing after an onset), opens every channel for the longest
transit time across the array plus a margin (and, for phase estimation, a
short leading-edge window), and ignores what comes later: reflections
(multipath) arrive after the direct path and fall outside it. For a pulsed
source with a repetition period the detector stays closed until just before
the next expected pulse.

A squelch (:class:`Squelch`, :func:`squelch_blocks`) says block by block whether a
channel that is mostly silence (a push-to-talk voice channel) carries a signal: the
block's envelope power against a noise floor tracked by minimum statistics over the
recent blocks, with hysteresis (docs/method.md section 14.9). Real and complex
(baseband) samples alike; the envelope functions and the edge gate take complex
baseband too, whose power is ``|x|^2``.

All times returned are sample indices into the block given (int for onsets,
fractional float for arrival times); divide by ``fs_hz`` for seconds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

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
    "block_power",
    "SquelchDecision",
    "Squelch",
    "squelch_blocks",
]

#: Percentile of the envelope taken as the initial noise floor (pulses are
#: expected to fill less than this fraction of a block).
_NOISE_PERCENTILE = 25.0


def _samples(t_s: float, fs: float) -> int:
    return int(round(t_s * fs))


def _power(x: NDArray) -> NDArray[np.float64]:
    """Instantaneous power: ``x^2`` for real samples, ``|x|^2`` for complex baseband."""
    if np.iscomplexobj(x):
        return x.real * x.real + x.imag * x.imag
    return x * x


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
        Real samples, band-passed around the signal, or complex baseband (power
        ``|x|^2``: the complex envelope's).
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
    x = check_block(block, allow_complex=True)
    fs = check_fs(fs_hz)
    L = max(1, _samples(check_positive(smooth_s, "smooth_s", "s"), fs))
    p = _power(x)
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
        # the median of three, np.median's value (NaN where one is NaN) without its sort
        lo3, hi3 = np.minimum(env[:-2], env[1:-1]), np.maximum(env[:-2], env[1:-1])
        np.maximum(lo3, np.minimum(hi3, env[2:]), out=med[1:-1])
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
        Real samples, band-passed around the signal; or complex baseband for
        ``mode="edge"`` (the leading edge of the complex envelope, ``|x|^2``:
        a transmitter's key-up).
    fs_hz : float > 0
        Sampling rate in Hz.
    mode : {"edge", "zero_crossing"}
        ``"edge"``: where the channel's smoothed power envelope first crosses
        the level (a pulse's leading edge). ``"zero_crossing"``: the first zero
        crossing of the samples after that edge (the paper's event; real
        samples only).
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
    x = check_block(block, allow_complex=True)
    if mode == "zero_crossing" and np.iscomplexobj(x):
        raise InputError("mode 'zero_crossing' takes real samples; complex baseband has no zero crossings to "
                         "gate on: use mode='edge' (the complex envelope's leading edge)")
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

    Complex baseband is gated on the leading edge of its envelope (``mode="edge"``):
    a transmitter's key-up, docs/method.md section 14.9.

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
    x = check_block(block, allow_complex=True)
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


def block_power(block: ArrayLike) -> float:
    """A block's envelope power: the mean over samples and channels of ``x^2`` (real) or ``|x|^2`` (complex).

    Parameters
    ----------
    block : array_like, shape (n_samples, n_channels)
        Real samples or complex baseband, finite.

    Returns
    -------
    float
        Power in squared sample units (full scale 1 gives 1 for a full-scale complex
        carrier, 1/2 for a full-scale real sine).
    """
    x = check_block(block, allow_complex=True)
    v = x.reshape(-1).view(np.float64) if np.iscomplexobj(x) else x.reshape(-1)
    return float(np.dot(v, v)) / (x.shape[0] * x.shape[1])


@dataclass(frozen=True)
class SquelchDecision:
    """What :meth:`Squelch.update` decided for one block.

    Attributes
    ----------
    open : bool
        The squelch is open: the block carries a signal.
    power : float
        The block's envelope power (:func:`block_power`), squared sample units.
    noise_power : float
        The noise floor it was compared with, squared sample units.
    level_db : float
        ``10 log10(power / noise_power)``, dB (inf over a zero floor).
    """

    open: bool
    power: float
    noise_power: float
    level_db: float


class Squelch:
    """A squelch for a keyed channel: block power against a tracked noise floor, with hysteresis.

    A closed squelch opens on a block whose envelope power is ``open_db`` or more over
    the noise floor; an open one closes when a block's falls below ``open_db -
    hysteresis_db``. The floor is the given ``noise_power``, or else the least block
    power of the last ``history`` blocks, the current one included (minimum
    statistics: a channel that is silent for one block in ``history`` shows its
    noise there, and a transmission shorter than ``history`` blocks cannot lift it).

    The tracked floor needs silence to learn from: until a quiet block has been seen
    it is the least power so far, so an emitter keyed from the first block keeps the
    squelch closed until its first pause (give ``noise_power`` when the floor is known).
    The least of ``history`` noise-only powers is below their mean by about
    ``sqrt(2 ln history / N)`` of it, N the samples times channels of a block (complex
    samples; twice that for real ones): below 0.1 dB for blocks of 10^4 samples or more,
    so the squelch opens that much early.

    Parameters
    ----------
    open_db : float > 0
        Opening level over the noise floor, dB (power).
    hysteresis_db : float >= 0
        How far below ``open_db`` an open squelch closes, dB; less than ``open_db``.
    history : int >= 1
        Blocks over which the floor is the minimum.
    noise_power : float > 0, optional
        A known noise floor (squared sample units, per sample and channel), used
        instead of the tracked one.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> noise = lambda: (rng.standard_normal((1000, 4)) + 1j * rng.standard_normal((1000, 4))) / np.sqrt(2)
    >>> sq = Squelch(6.0)
    >>> [sq.update(noise()).open for _ in range(3)]
    [False, False, False]
    >>> d = sq.update(noise() + 3.0)  # a carrier 9.5 dB over the noise
    >>> d.open, round(d.level_db)
    (True, 10)
    """

    def __init__(self, open_db: float, *, hysteresis_db: float = 3.0, history: int = 100,
                 noise_power: float | None = None):
        self.open_db = check_positive(open_db, "open_db", "dB")
        self.hysteresis_db = check_positive(hysteresis_db, "hysteresis_db", "dB", allow_zero=True)
        if not self.hysteresis_db < self.open_db:
            raise InputError(f"hysteresis_db = {hysteresis_db!r} must be below open_db = {open_db!r}: an open "
                             "squelch would never close")
        if int(history) != history or history < 1:
            raise InputError(f"history must be a whole number of blocks >= 1; got {history!r}")
        self.history = int(history)
        self.given_noise_power = None if noise_power is None else check_positive(
            noise_power, "noise_power", "squared sample units")
        self._powers: deque[float] = deque(maxlen=self.history)
        self.is_open = False

    @property
    def noise_power(self) -> float | None:
        """The floor the next block is compared with before its own power joins it (None before any block)."""
        if self.given_noise_power is not None:
            return self.given_noise_power
        return min(self._powers) if self._powers else None

    def update(self, block: ArrayLike) -> SquelchDecision:
        """Decide for the next block (real or complex samples, (n_samples, n_channels)); see the class."""
        return self.update_power(block_power(block))

    def update_power(self, power: float) -> SquelchDecision:
        """:meth:`update` from the block's envelope power (:func:`block_power`) given."""
        p = float(power)
        if not (math.isfinite(p) and p >= 0):
            raise InputError(f"block power must be a finite power >= 0; got {power!r}")
        self._powers.append(p)
        floor = self.given_noise_power if self.given_noise_power is not None else min(self._powers)
        level = 10.0 * math.log10(p / floor) if floor > 0 and p > 0 else (math.inf if p > 0 else -math.inf)
        self.is_open = level >= (self.open_db - self.hysteresis_db if self.is_open else self.open_db)
        return SquelchDecision(self.is_open, p, floor, level)


def squelch_blocks(
    powers: ArrayLike,
    open_db: float,
    *,
    hysteresis_db: float = 3.0,
    history: int = 100,
    noise_power: float | None = None,
) -> NDArray[np.bool_]:
    """:class:`Squelch` over a sequence of block powers: whether each block is open.

    Parameters
    ----------
    powers : array_like, shape (n_blocks,)
        Envelope powers of consecutive blocks (:func:`block_power`), squared sample units.
    open_db, hysteresis_db, history, noise_power
        As for :class:`Squelch`.

    Returns
    -------
    ndarray of bool, shape (n_blocks,)
    """
    p = np.asarray(powers, dtype=np.float64)
    if p.ndim != 1:
        raise InputError(f"powers has shape {p.shape}; expected (n_blocks,), one power per block")
    sq = Squelch(open_db, hysteresis_db=hysteresis_db, history=history, noise_power=noise_power)
    return np.array([sq.update_power(v).open for v in p], dtype=bool)
