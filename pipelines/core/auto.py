"""``auto`` mode, decided in one place: from the first seconds of the input.

:class:`CoreStarter` is what the file pipeline and the live stream feed: it
holds the input until :data:`AUTO_DECIDE_S` seconds have arrived (or the input
ends), lets :func:`decide_mode` choose from exactly those first seconds, builds
the :class:`~.block.BlockCore` and feeds it everything held; with the mode
given it builds the core at once.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from tetraloc import dsp

from .block import BlockCore
from .options import Estimate, LocateError, LocateOptions
from .ping import PING_THRESHOLD_DB, narrowband_carrier

__all__ = ["AUTO_DECIDE_S", "REPEAT_MIN_ONSETS", "REPEAT_TOLERANCE", "REPEAT_WAVEFORM_MIN", "decide_mode",
           "CoreStarter"]

#: ``auto`` mode: seconds of input looked at before the mode is chosen.
AUTO_DECIDE_S = 2.0


#: ``auto`` mode: pulses repeat when at least this many onsets come at intervals that
#: agree within :data:`REPEAT_TOLERANCE` of their median.
REPEAT_MIN_ONSETS = 3
REPEAT_TOLERANCE = 0.1
#: ... and where the pulses repeat as waveforms too: the median over consecutive pulses of the
#: normalised correlation of their starts (the pulses' loud length, within :data:`REPEAT_WINDOW_S`;
#: the best lag within :data:`REPEAT_LAG_S`, all channels) is at least this. Pulses of one emitter
#: arrive by the same paths each time; claps or coughs that happen to come at steady intervals are
#: new noise each time (docs/method.md section 9).
REPEAT_WAVEFORM_MIN = 0.8
REPEAT_WINDOW_S = (0.01, 0.05)
REPEAT_LAG_S = 0.002


def decide_mode(x: NDArray, fs_hz: float) -> str:
    """``ping`` for pulses -- short loud events over a quiet floor that repeat at a steady
    period or are tone bursts -- else ``continuous``.

    Coughs, claps, door slams and speech are short loud events too, but they neither
    repeat at a period nor share a carrier; they go the continuous way, whose blocks
    hold them whole. A pinger's tone burst is recognised from a single pulse (a beacon
    may ping less often than once in the seconds looked at).
    """
    y = dsp.remove_dc(np.where(np.isfinite(x), x, 0.0))
    env = dsp.energy_envelope(y, fs_hz, smooth_s=1e-3)
    if not np.any(env > 0):
        return "continuous"
    floor = np.percentile(env, 20)
    loud = env > max(floor, 1e-30) * 10 ** (PING_THRESHOLD_DB / 10)
    duty = float(np.mean(loud))
    if not 0 < duty < 0.3:
        return "continuous"
    onsets, lengths = _events(loud, fs_hz)
    if onsets.size >= REPEAT_MIN_ONSETS:
        gaps = np.diff(onsets.astype(np.float64))
        if np.ptp(gaps) <= REPEAT_TOLERANCE * np.median(gaps) and \
                not pulse_similarity(y, onsets, fs_hz, float(np.median(lengths)) / fs_hz) < REPEAT_WAVEFORM_MIN:
            return "ping"
    for o in onsets[:4]:  # a tone burst: most of the pulse's energy near one frequency
        if narrowband_carrier(y[int(o):], fs_hz) > 0:
            return "ping"
    return "continuous"


def pulse_similarity(y: NDArray, onsets: NDArray, fs_hz: float, length_s: float = 0.0) -> float:
    """The median over consecutive pulses of the normalised correlation of their starts, all
    channels together, at the best lag within :data:`REPEAT_LAG_S` of the onsets' difference: about
    1 for pulses that repeat (one emitter's, by the same paths) and well below for new noise each
    time (claps, coughs). NaN when no two pulses have their windows inside ``y``.

    Parameters
    ----------
    y : ndarray, shape (n_samples, n_channels)
        Real samples without their mean.
    onsets : ndarray of int
        Sample indices where the pulses start, ascending.
    fs_hz : float
        Sampling rate, Hz.
    length_s : float
        The pulses' length, s: the window compared is this long, within :data:`REPEAT_WINDOW_S`
        and at most half the pulses' least interval (a long low thump compared over a few of its
        cycles alone would look alike every time).

    Returns
    -------
    float
        The median correlation, at most 1.
    """
    if len(onsets) < 2:
        return float("nan")
    gaps = np.diff(np.asarray(onsets, dtype=np.int64))
    lo, hi = REPEAT_WINDOW_S
    w = max(8, min(int(round(min(max(length_s, lo), hi) * fs_hz)), int(gaps.min()) // 2))
    lag = max(1, int(round(REPEAT_LAG_S * fs_hz)))
    pre = lag // 4  # a pulse's energy starts a little before its envelope crosses the threshold
    y2 = y.reshape(y.shape[0], -1)
    scores = []
    for o0, o1 in zip(onsets[:-1], onsets[1:], strict=True):
        a0, a1 = int(o0) - pre, int(o1) - pre - lag
        if a0 < 0 or a1 < 0 or a1 + w + 2 * lag > y2.shape[0]:
            continue
        ref = y2[a0:a0 + w]
        seg = y2[a1:a1 + w + 2 * lag]
        num = sum(np.correlate(seg[:, c], ref[:, c], mode="valid") for c in range(y2.shape[1]))
        e = np.concatenate([[0.0], np.cumsum(np.sum(seg * seg, axis=1))])
        den = np.sqrt(float(np.sum(ref * ref)) * np.maximum(e[w:] - e[:-w], 1e-300))
        scores.append(float(np.max(num / den)))
    return float(np.median(scores)) if scores else float("nan")


#: Loud stretches closer than this (s) are one event (a decaying sound dips and rises).
_EVENT_GAP_S = 0.02


def _event_starts(loud: NDArray, fs_hz: float) -> NDArray:
    """Sample indices where loud events start: one per event, however long it rings."""
    return _events(loud, fs_hz)[0]


def _events(loud: NDArray, fs_hz: float) -> tuple[NDArray, NDArray]:
    """(starts, lengths) of the loud events, in samples: one per event, however long it rings."""
    rises = np.flatnonzero(np.diff(loud.astype(np.int8), prepend=np.int8(0)) == 1)
    falls = np.flatnonzero(np.diff(loud.astype(np.int8), append=np.int8(0)) == -1)
    if rises.size == 0:
        return rises, rises
    gap = int(round(_EVENT_GAP_S * fs_hz))
    keep = np.ones(rises.size, dtype=bool)
    keep[1:] = rises[1:] - falls[:-1] > gap
    ends = falls[np.flatnonzero(np.append(keep[1:], True))]  # each event's last fall
    return rises[keep], ends - rises[keep] + 1


class CoreStarter:
    """The block core behind a mode that may still have to be decided.

    Parameters
    ----------
    options : LocateOptions
        ``options.mode`` ``auto``: the mode is decided from the first
        :data:`AUTO_DECIDE_S` seconds of input; else the core is built now.
    fs_hz : float
        Sampling rate of the input, Hz.
    n_channels : int
        Channels of the input blocks.

    Attributes
    ----------
    mode : str or None
        The mode (None until decided).
    core : BlockCore or None
        The core (None until the mode is decided).
    """

    def __init__(self, options: LocateOptions, fs_hz: float, n_channels: int):
        self.options = options
        self.fs = float(fs_hz)
        self.n_channels = n_channels
        self.decide_n = int(round(AUTO_DECIDE_S * self.fs))
        self._pending: list[NDArray] = []
        self._pending_n = 0
        self.mode: str | None = None
        self.core: BlockCore | None = None
        if options.mode != "auto":
            self._build(options.mode)

    @property
    def skipped_nonfinite(self) -> int:
        """The core's count of skipped blocks or pings (0 before it exists)."""
        return 0 if self.core is None else self.core.skipped_nonfinite

    def reserve(self, n: int) -> NDArray | None:
        """:meth:`BlockCore.reserve` once the core exists, else None (use :meth:`feed`)."""
        return None if self.core is None else self.core.reserve(n)

    def feed_reserved(self, n: int) -> list[Estimate]:
        """:meth:`BlockCore.feed_reserved` (only after :meth:`reserve` gave room)."""
        if self.core is None:
            raise RuntimeError("feed_reserved() before the core exists: reserve() gave no room")
        return self.core.feed_reserved(n)

    def feed(self, block: NDArray) -> list[Estimate]:
        """Add samples (n, n_channels); the estimates now complete (none before the mode is decided)."""
        if self.core is not None:
            return self.core.feed(block)
        self._pending.append(np.asarray(block))
        self._pending_n += self._pending[-1].shape[0]
        if self._pending_n < self.decide_n:
            return []
        return self._start()

    def flush(self) -> list[Estimate]:
        """The end of the input: decide on what there is if still undecided, then flush the core."""
        out = self._start() if self.core is None and self._pending else []
        if self.core is None:  # no input at all
            return out
        return out + self.core.flush()

    def _start(self) -> list[Estimate]:
        held = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
        self._pending.clear()
        self._pending_n = 0
        band = self.options.band_hz
        if band is not None and band[0] < 0 and not np.iscomplexobj(held):
            raise LocateError(f"band {band[0]:g}:{band[1]:g} Hz reaches below 0 Hz, but the samples are real "
                              "(only complex baseband has negative frequencies); give 0 <= LO < HI")
        # complex baseband (a radio capture) is located block by block: no pulse detector for it yet
        mode = "continuous" if np.iscomplexobj(held) else decide_mode(held[: self.decide_n].astype(np.float64),
                                                                      self.fs)
        return self._build(mode).feed(held)

    def _build(self, mode: str) -> BlockCore:
        core = self.core = BlockCore(self.options, self.fs, self.n_channels, mode)
        self.mode = mode
        return core
