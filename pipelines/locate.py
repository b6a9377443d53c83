"""The file pipeline: from a multichannel capture to directions.

One block-processing core, :class:`BlockCore`, turns samples into estimates.
It is fed by :func:`locate_file` (soundfile blocks, bounded memory) and by the
live stream, and it cuts its analysis frames by absolute sample index, so the
same samples give the same estimates however they arrive.

Two modes:

- ``continuous``: one estimate per analysis block (``block_s`` long) of a
  continuous source: GCC on all pairs, least-squares fusion, solver.
- ``ping``: pulses are detected (energy detector with hold-off), each is
  gated on its first arrival (paper Section 7.1: later multipath falls
  outside the gate) and gives one estimate. Narrowband pulses (a pinger's
  tone burst) use the carrier phase on the leading edge with the whole-cycle
  ambiguity resolved; broadband pulses use GCC on the gate.

``auto`` decides from the first seconds of the capture.
"""

from __future__ import annotations

import functools
import importlib
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sfft

from tetraloc.errors import InputError
from tetraloc import dsp
from tetraloc import solver
from tetraloc.dsp import _kernels as _K

_gcc = importlib.import_module("tetraloc.dsp.gcc")  # the module (dsp.gcc is also the function's name)
_fusion = importlib.import_module("tetraloc.dsp.fusion")

__all__ = [
    "LocateOptions",
    "Estimate",
    "BlockCore",
    "decide_mode",
    "LocateError",
    "PEAK_OVER_NOISE",
    "PING_THRESHOLD_DB",
    "ECHO_CHI2",
]


class LocateError(InputError):
    """A capture or an option that cannot be used; the message says why and how to fix it."""


@dataclass(frozen=True)
class LocateOptions:
    """How to turn a capture into directions.

    Parameters
    ----------
    geometry : ArrayGeometry
        The array; ``geometry.channels[k]`` is the capture channel of sensor k.
    speed_m_s : float > 0
        Speed of propagation, m/s.
    mode : {"auto", "ping", "continuous"}
    band_hz : (low_hz, high_hz), optional
        Analysis band in Hz; default: found from the signal's spectrum.
    method : {"farfield", "simplex", "exact"}
        Solver (``exact`` also gives range where observable).
    block_s : float > 0
        Continuous mode: analysis block length, seconds.
    weighting : str
        GCC weighting ("scot", default; "phat", "roth", "ht", "none"). SCOT
        whitens by the smoothed auto-spectra, so the bins where this block's
        signal is strong count more: within 2 % of the delay CRLB for a
        broadband source in white noise, where PHAT (every bin alike) is
        1.5-1.6x the bound, and as good or better in the reverberant-room
        benchmarks (``python -m benchmarks``).
    limiter : {None, "hard", "soft"}
        Limit each channel before the delay estimation (impulsive noise,
        strong amplitude-modulated interference: FM capture).
    period_s : float, optional
        Ping mode: pulse repetition period (re-arms the detector just before
        the next pulse); default found from the first pulses.
    carrier_hz : float, optional
        Ping mode: pinger frequency; default found per pulse. ``0`` forces
        broadband processing of pulses.
    edge_window_s : float > 0
        Ping mode: how much of the leading edge after the transit across the
        array is used, seconds; keep it shorter than the earliest echo's
        extra delay. Pingers use it only with ``edge_adaptive=False``.
    edge_adaptive : bool
        Pingers: use the whole echo-free part of each pulse -- from the first
        arrival until the channels' carrier phases change (an echo arrives,
        or the pulse ends) -- instead of ``edge_window_s``; the change is
        found by a chi-square test (:data:`ECHO_CHI2`).
    broadband_window_s : float > 0, optional
        Broadband pulses: GCC window after the transit, seconds (default
        ``edge_window_s``); end it before the first reflection.
    min_range_m : float >= 0
        ``exact``: sources nearer than this are not considered.
    max_range_m : float > min_range_m, or inf
        ``exact``: the source is known to be within this distance (a room, a
        tank): the far field is ruled out (``solver.solve``'s ``max_range_m``).
    height_sign : {None, +1, -1}
        Degraded (three-sensor) mode: the source is above (+1) or below (-1)
        the array; picks one of the two mirror solutions.
    """

    geometry: solver.ArrayGeometry
    speed_m_s: float
    mode: str = "auto"
    band_hz: tuple[float, float] | None = None
    method: str = "farfield"
    block_s: float = 0.1
    weighting: str = "scot"
    limiter: str | None = None
    period_s: float | None = None
    carrier_hz: float | None = None
    edge_window_s: float = 3e-4
    edge_adaptive: bool = True
    broadband_window_s: float | None = None
    min_range_m: float = 0.0
    max_range_m: float = math.inf
    height_sign: int | None = None

    def __post_init__(self):
        solver.check_speed(self.speed_m_s)
        if self.mode not in ("auto", "ping", "continuous"):
            raise LocateError(f"mode must be auto, ping or continuous; got {self.mode!r}")
        if self.method not in solver.METHODS:
            raise LocateError(f"method must be one of {', '.join(solver.METHODS)}; got {self.method!r}")
        if self.band_hz is not None:
            lo, hi = self.band_hz
            if not (0 <= lo < hi):
                raise LocateError(f"band must be LO:HI in Hz with 0 <= LO < HI; got {lo:g}:{hi:g}")
        if not self.block_s > 0:
            raise LocateError(f"block length must be > 0 s; got {self.block_s}")
        if self.limiter not in (None, "hard", "soft"):
            raise LocateError(f"limiter must be hard or soft; got {self.limiter!r}")
        if self.weighting not in dsp.WEIGHTINGS:
            raise LocateError(f"weighting must be one of {', '.join(dsp.WEIGHTINGS)}; got {self.weighting!r}")
        if not (self.min_range_m >= 0 and self.max_range_m > self.min_range_m):
            raise LocateError(f"ranges must be 0 <= --min-range-m < --max-range-m (metres); got "
                              f"{self.min_range_m:g} and {self.max_range_m:g}")


@dataclass
class Estimate:
    """One direction estimate (or the reason there is none).

    Angles in degrees; ``None`` where not available (never NaN).
    """

    time_s: float
    status: str  # "ok", "no_source", "bad_block"
    mode: str | None = None  # "full" or "degraded"
    kind: str = "continuous"  # "continuous" or "ping"
    method: str = "farfield"
    azimuth_deg: float | None = None
    elevation_deg: float | None = None
    range_m: float | None = None
    azimuth_std_deg: float | None = None
    elevation_std_deg: float | None = None
    quality: float | None = None
    consistency: float | None = None
    flags: list[str] = field(default_factory=list)
    reason: str | None = None
    mirror_azimuth_deg: float | None = None
    mirror_elevation_deg: float | None = None
    channels: list[dict] = field(default_factory=list)
    samples: tuple[int, int] = (0, 0)

    def to_dict(self) -> dict:
        d = {
            "time_s": _num(self.time_s),
            "azimuth_deg": _num(self.azimuth_deg),
            "elevation_deg": _num(self.elevation_deg),
            "range_m": _num(self.range_m),
            "azimuth_std_deg": _num(self.azimuth_std_deg),
            "elevation_std_deg": _num(self.elevation_std_deg),
            "quality": _num(self.quality),
            "method": self.method,
            "mode": self.mode,
            "status": self.status,
            "kind": self.kind,
            "consistency": _num(self.consistency),
            "flags": list(self.flags),
            "channels": self.channels,
        }
        if self.reason:
            d["reason"] = self.reason
        if self.mode == "degraded":
            d["mirror_azimuth_deg"] = _num(self.mirror_azimuth_deg)
            d["mirror_elevation_deg"] = _num(self.mirror_elevation_deg)
        return d


def _num(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


# -- the block core ----------------------------------------------------------------------
#: Continuous mode: least mean GCC peak (about the channels' coherence) for a located
#: source, as a multiple of the peak that noise alone reaches over the band's bins
#: (:func:`_noise_peak_scale`).
PEAK_OVER_NOISE = 4.0


def _noise_peak_scale(weighting: str) -> float:
    """Noise-only GCC peak of a weighting relative to PHAT's.

    The normalised peak is a weighted mean of the bins' cosines. PHAT weights
    every bin alike; the others weight by |X_i| |X_j| over a smooth level, which
    for noise (|X|^2 exponential) has E[w^2] / E[w]^2 = 16 / pi^2: the mean's
    standard deviation is 4 / pi times PHAT's.
    """
    return 1.0 if weighting == "phat" else 4.0 / math.pi


#: Continuous mode's auto band: a window of bins is signal when the squared coherence
#: of neighbouring channels (mean over the pairs) is at least this fraction of the
#: block's largest -- for a strong source, a per-bin SNR of about 0 dB -- and at
#: least a multiple of the ~1 / window that noise alone reaches (its largest over a
#: block's windows stays below ~4.5 / window for the window sums used); the window
#: has at least _COH_MIN_BINS bins.
_COH_RELATIVE = 0.5
_COH_NOISE_MULTIPLE = 4.5
_COH_MIN_BINS = 8
#: Ping mode: detection threshold of the energy detector, dB over the noise floor.
PING_THRESHOLD_DB = 12.0
#: Ping detector: envelope block length (s), longest trace-back from the detection to
#: the onset (blocks of the envelope), noise-floor time constant (s), and the percentile
#: of the first frame's envelope taken as the starting noise floor.
_ENV_BLOCK_S = 2.5e-4
_MAX_BACK_BLOCKS = 8
_DET_NOISE_TAU_S = 0.05
_DET_NOISE_PERCENTILE = 25.0


class BlockCore:
    """Samples in, estimates out: the one core behind files and live input.

    Parameters
    ----------
    options : LocateOptions
    fs_hz : float
        Sampling rate of the samples fed in.
    n_channels : int
        Channels of the capture (the geometry's channel map selects sensors).
    mode : {"ping", "continuous"}
        The resolved mode (see :func:`decide_mode` for ``auto``).
    """

    def __init__(self, options: LocateOptions, fs_hz: float, n_channels: int, mode: str):
        self.o = options
        self.fs = float(fs_hz)
        self.mode = mode
        g = options.geometry
        self.sensor_channel = [c if c < n_channels else -1 for c in g.channels]
        self.available = np.array([c >= 0 for c in self.sensor_channel])
        n_avail = int(self.available.sum())
        if n_avail < 3:
            raise LocateError(
                f"capture has {n_channels} channel(s) but the array needs its sensors on channels "
                f"{list(g.channels)}; a tetrahedral array needs 4 channels (or 3 for the degraded "
                "mode)"
            )
        nyq = self.fs / 2
        if options.band_hz is not None and options.band_hz[1] > nyq:
            raise LocateError(
                f"band {options.band_hz[0]:g}:{options.band_hz[1]:g} Hz reaches above the Nyquist "
                f"frequency {nyq:g} Hz of this {self.fs:g} Hz capture; choose HI below {nyq:g}"
            )
        self.pos = g.centred_m
        self.transit_s = g.max_transit_s(options.speed_m_s)
        m = len(self.sensor_channel)
        self._store = np.zeros((0, m))  # buf is a view of it: appending rarely reallocates
        self._used = 0  # rows of _store in use
        self.buf = self._store[:0]
        self.buf_start = 0  # absolute sample index of buf[0]
        self._identity = self.sensor_channel == list(range(n_channels))
        self.n_fed = 0
        self.skipped_nonfinite = 0
        # continuous
        self.block_n = max(16, int(round(options.block_s * self.fs)))
        self.next_block = 0
        # ping: a decimated energy envelope (blocks of env_n samples, cut at absolute multiples
        # of env_n) feeds a detector whose state carries over from frame to frame
        self.env_n = max(1, int(round(_ENV_BLOCK_S * self.fs)))
        frame_n = max(int(round(0.5 * self.fs)), 8 * int(math.ceil(self.transit_s * self.fs)))
        self.frame_n = self.env_n * int(math.ceil(frame_n / self.env_n))
        self.head_n = int(round(0.06 * self.fs))  # detector warm-up before each frame
        self.tail_n = int(round(0.03 * self.fs)) + int(math.ceil(self.transit_s * self.fs))
        self.next_frame = 0
        self.last_onset = -(10**18)
        self.period_s = options.period_s
        self.onsets: list[int] = []
        self.noise_power: float | None = None  # detector's noise floor (block energy)
        self._rearm_block = 0  # absolute envelope block from which the detector is armed
        self._det_band: tuple[float, float] | None = options.band_hz
        # continuous mode's per-block scratch and caches
        self._stats_out = np.empty((m, 5))
        self._band_out = np.empty(3)
        self._coh_out = np.empty(3)
        # pinger: the far-field consistency of unambiguous pings, per sensor set (_cycle_prior)
        self._q_hist: dict[bytes, list[float]] = {}
        self._avail_list = [bool(v) for v in self.available]
        self._gcc_cache: dict = {}

    # feeding ---------------------------------------------------------------------------
    def reserve(self, n: int) -> NDArray | None:
        """Room for ``n`` samples at the end of the input buffer, to be filled in place.

        For a reader that can decode straight into memory (``soundfile.read(out=...)``)
        and saves the copy that :meth:`feed` makes: fill the first rows of the array
        returned, shape (n, n_channels), then call :meth:`feed_reserved` with how many.
        None when the capture's channels are not the sensors in order (use :meth:`feed`).
        """
        if not self._identity:
            return None
        self._make_room(int(n))
        return self._store[self._used:self._used + int(n)]

    def feed_reserved(self, n: int) -> list[Estimate]:
        """:meth:`feed` for ``n`` samples written into the array from :meth:`reserve`."""
        n = int(n)
        start = self._used - self.buf.shape[0]
        if not 0 <= n <= self._store.shape[0] - self._used:
            raise InputError(f"feed_reserved({n}): more samples than reserved")
        self._used += n
        self.buf = self._store[start:self._used]
        self.n_fed += n
        return self._drain(final=False)

    def _make_room(self, n: int) -> None:
        m = self._store.shape[1]
        live = self.buf.shape[0]
        start = self._used - live
        if self._used + n > self._store.shape[0]:
            cap = max(2 * (live + n), 1024)
            new = np.zeros((cap, m)) if cap > self._store.shape[0] else self._store
            new[:live] = self._store[start:self._used]  # overlapping move is safe (copy first)
            self._store = new
            self._used = live
            self.buf = self._store[:live]

    def _append(self, block: NDArray) -> None:
        """Copy a capture block's sensor channels to the end of the buffer (one copy)."""
        n = block.shape[0]
        self._make_room(n)
        start = self._used - self.buf.shape[0]
        dst = self._store[self._used:self._used + n]
        if self._identity:
            dst[...] = block
        else:
            for k, c in enumerate(self.sensor_channel):
                if c >= 0:
                    dst[:, k] = block[:, c]
                else:
                    dst[:, k] = 0.0
        self._used += n
        self.buf = self._store[start:self._used]

    def feed(self, block: NDArray) -> list[Estimate]:
        """Add samples (shape (n, n_channels), capture order); return the estimates now complete."""
        b = np.asarray(block)
        self._append(b.reshape(b.shape[0], -1))
        self.n_fed += b.shape[0]
        return self._drain(final=False)

    def flush(self) -> list[Estimate]:
        """Process what is left at the end of the input."""
        return self._drain(final=True)

    def _take(self, start: int, stop: int) -> NDArray:
        a = max(start, self.buf_start) - self.buf_start
        b = min(stop, self.n_fed) - self.buf_start
        return self.buf[a:b]

    def _trim(self, keep_from: int) -> None:
        cut = min(keep_from - self.buf_start, self.buf.shape[0])
        if cut > 0:
            self.buf = self.buf[cut:]
            self.buf_start += cut

    def _drain(self, final: bool) -> list[Estimate]:
        out: list[Estimate] = []
        if self.mode == "continuous":
            blocks = []  # every block complete now: processed as one batch
            while self.next_block + self.block_n <= self.n_fed or (
                final and self.next_block < self.n_fed
            ):
                a = self.next_block
                b = min(a + self.block_n, self.n_fed)
                if b - a >= max(16, self.block_n // 4):
                    blocks.append((self._take(a, b), a))
                self.next_block = a + self.block_n
            if blocks:
                out.extend(self._continuous_batch(blocks))
            self._trim(self.next_block)
        else:
            while self.next_frame + self.frame_n + self.tail_n <= self.n_fed or (
                final and self.next_frame < self.n_fed
            ):
                out.extend(self._ping_frame(self.next_frame))
                self.next_frame += self.frame_n
            self._trim(max(0, self.next_frame - self.head_n))
        return out

    # shared pieces ---------------------------------------------------------------------
    def _health(self, x: NDArray):
        h = dsp.channel_health(x)
        chans = []
        # Python scalars once (numpy scalar indexing per field costs more than the figures)
        rms, clip, bad = h.rms.tolist(), h.clip_fraction.tolist(), h.n_nonfinite.tolist()
        ok, dead, clipped = h.ok.tolist(), h.dead.tolist(), h.clipped.tolist()
        four = self.o.geometry.n_sensors == 4
        for k, c in enumerate(self.sensor_channel):
            chans.append(
                {
                    "sensor": solver.VERTEX_NAMES[k] if k < 4 and four else k,
                    "channel": c if c >= 0 else None,
                    "rms_dbfs": _num(20 * np.log10(h.rms[k])) if c >= 0 and rms[k] > 0 else None,
                    "clip_fraction": _num(clip[k]) if c >= 0 else None,
                    "nonfinite": int(bad[k]) if c >= 0 else 0,
                    "ok": bool(ok[k] and c >= 0),
                    "state": "missing" if c < 0 else (
                        "nonfinite" if bad[k] else "dead" if dead[k] else
                        "clipped" if clipped[k] else "ok"),
                }
            )
        return h, chans

    def _auto_band(self, x: NDArray) -> tuple[float, float]:
        """The band of a segment x (n, M) (ping mode): :meth:`_auto_band_spectrum` of its
        Hann-windowed spectrum, the 30 dB rule only (the segment's reverberation is
        coherent mostly at low frequencies: measured in the room tests, the coherence rule
        narrowed the band to them and cost degrees)."""
        if self.o.band_hz is not None:
            return self.o.band_hz
        n = x.shape[0]
        nfft = sfft.next_fast_len(n, real=True)  # the raw length may have a large prime factor
        return self._auto_band_spectrum(sfft.rfft(x * _hann(n)[:, None], nfft, axis=0), nfft, coherent=False)

    def _auto_band_spectrum(self, X: NDArray, nfft: int, coherent: bool = True) -> tuple[float, float]:
        """Auto band from a block's spectrum X (K, M) (continuous mode: the GCC's, the rfft
        of the mean-free, Tukey-tapered block zero-padded to ``nfft``).

        The bins where the channels' summed power, smoothed over nfft / 256 bins, is
        within 30 dB of its peak (above 20 Hz); within those, from the first to the last
        bin where neighbouring channels are coherent (:data:`_COH_RELATIVE`), so that
        noise-only bins within 30 dB of the peak do not get a whitening weighting's full
        weight. The coherence window keeps a pair delay's phase turn across it below
        ~1 rad; when that leaves fewer than :data:`_COH_MIN_BINS` bins, or no bin is
        coherent, or ``coherent`` is False, the 30 dB rule alone decides."""
        if self.o.band_hz is not None:
            return self.o.band_hz
        df = self.fs / nfft
        out = self._band_out
        cut = int(math.ceil(20.0 / df))
        _K.band_edges(X, max(1, nfft // 256), cut, out)
        if out[1] < 0:
            return (0.0, self.fs / 2)
        k_lo, k_hi = out[1], out[2]
        wc = min(nfft // 256, int(nfft / (2.0 * math.pi * max(1.0, self.transit_s * self.fs))))
        if coherent and wc >= _COH_MIN_BINS and X.shape[1] >= 2:
            coh = self._coh_out
            _K.coherent_band(X, wc, cut, _COH_RELATIVE, _COH_NOISE_MULTIPLE / wc, coh)
            if coh[0] >= 0 and coh[1] > coh[0]:
                k_lo, k_hi = max(k_lo, coh[0]), min(k_hi, coh[1])
        lo = float(k_lo * df)
        hi = float(min(k_hi * df, 0.98 * self.fs / 2))
        return (lo, hi) if hi > lo else (0.0, self.fs / 2)

    def _pair_delays_spectrum(self, X: NDArray, nfft: int, n: int, use: NDArray, band) -> dsp.PairDelays:
        """``dsp.pair_delays(y, fs, max_lag_s=self._max_lags_s(use), weighting=..., band_hz=band)``
        from y's spectrum :func:`dsp.gcc._block_spectrum` (the same arithmetic, but the
        integer peak searched on half the inverse transform: ``half_search``)."""
        _, pairs, bounds, _, w, _ = self._gcc_args(n, use)
        return _gcc._pair_delays_spectrum(X, nfft, n, self.fs, pairs, bounds, w, band, half_search=True)

    def _gcc_args(self, n: int, use: NDArray):
        """(n, pairs, lag bounds in samples, transform length, weighting, sensor columns)
        of the GCC of an n-sample block on the sensors ``use`` (cached)."""
        key = (n, use.tobytes())
        args = self._gcc_cache.get(key)
        if args is None:
            w = _gcc._check_weighting(self.o.weighting)
            pairs = _gcc._pairs(int(use.sum()))
            bounds = _gcc._lag_bounds(self._max_lags_s(use), len(pairs), self.fs, n)
            bounds.flags.writeable = False
            # the default 2n - 1 points: a transform only as long as the bounded lags need
            # (n + L + 2, wrap-free there) halves the work but its coarser PHAT grid costs
            # ~7 % in direction error (measured), so it is not used
            nfft = _gcc._gcc_nfft(n)
            cols = np.flatnonzero(use)
            args = self._gcc_cache[key] = (n, pairs, bounds, nfft, w, cols)
        return args

    def _health_continuous(self, x: NDArray):
        """``dsp.channel_health(x)`` (default thresholds) as Python scalars, for continuous
        mode: (channel dicts, non-finite block, silence, sensors to use, why none)."""
        m = x.shape[1]
        n = x.shape[0]
        stats = self._stats_out
        _K.health_stats(x, 1.0 - 1e-3, stats)  # dsp.channel_health: full scale 1, clip_tol 1e-3
        st = stats.tolist()
        rms = [math.sqrt(r[0] / r[1]) if r[1] > 0 else math.nan for r in st]
        fin = [v for v in rms if math.isfinite(v)]
        if fin:
            fin.sort()
            h = len(fin) // 2
            med = fin[h] if len(fin) % 2 else (fin[h - 1] + fin[h]) / 2.0
        else:
            med = math.nan
        rel = med * 10.0 ** (-30.0 / 20.0)
        avail = self._avail_list
        four = self.o.geometry.n_sensors == 4
        chans = []
        ok = []
        usable = []
        any_bad = False
        all_dead = True
        for k, c in enumerate(self.sensor_channel):
            r = rms[k]
            clip = st[k][2] / n
            nbad = int(st[k][3])
            dead = not (r > 1e-6) or r < rel
            clipped = clip > 1e-3
            good = not dead and not clipped and nbad == 0
            a = avail[k]
            ok.append(good and a)
            usable.append(not dead and nbad == 0 and a)
            if a and nbad > 0:
                any_bad = True
            if a and not dead:
                all_dead = False
            chans.append(
                {
                    "sensor": solver.VERTEX_NAMES[k] if k < 4 and four else k,
                    "channel": c if c >= 0 else None,
                    "rms_dbfs": _num(20 * math.log10(r)) if c >= 0 and r > 0 else None,
                    "clip_fraction": _num(clip) if c >= 0 else None,
                    "nonfinite": nbad if c >= 0 else 0,
                    "ok": bool(good and c >= 0),
                    "state": "missing" if c < 0 else (
                        "nonfinite" if nbad else "dead" if dead else
                        "clipped" if clipped else "ok"),
                }
            )
        if m != len(ok):
            raise AssertionError("health: channel count")
        # _choose_sensors
        if sum(ok) >= 3:
            use, why = np.array(ok), None
        elif sum(usable) >= 3:
            use, why = np.array(usable), None
        else:
            use, why = np.array(ok), f"only {sum(usable)} working channel(s); at least 3 are needed"
        return chans, any_bad, all_dead, use, why

    def _condition(self, x: NDArray, band: tuple[float, float], *, dc: bool = True) -> NDArray:
        y = dsp.remove_dc(x) if dc else x
        lo, hi = band
        if lo > 0 or hi < 0.98 * self.fs / 2:
            y = dsp.bandpass(y, self.fs, lo if lo > 0 else None, hi if hi < 0.98 * self.fs / 2 else None)
        if self.o.limiter:
            y = dsp.limit(y, self.o.limiter)
        return y

    def _solve(self, delays_s: NDArray, use: NDArray, sigma_s: float, est: Estimate) -> Estimate:
        """Per-channel delays of the sensors ``use`` -> a direction, filled into ``est``."""
        o = self.o
        c = o.speed_m_s
        idx = np.nonzero(use)[0]
        if len(idx) >= 4:
            method, s = self._solve_full(delays_s, use, sigma_s)
            return self._fill_full(est, method, s, None)
        else:
            d = solver.solve_degraded(delays_s * c, o.geometry, tuple(int(i) for i in idx),
                                      height_sign=o.height_sign)
            est.mode = "degraded"
            est.method = "face"
            names = [solver.VERTEX_NAMES[int(i)] if o.geometry.n_sensors == 4 else str(int(i)) for i in idx]
            est.reason = (f"degraded 3-sensor mode on sensors {', '.join(names)} (the others are dead, "
                          "clipped or missing): the source is this direction or its mirror in their face "
                          "plane (mirror_*); height_sign picks one")
            est.azimuth_deg = math.degrees(float(d.azimuth))
            est.elevation_deg = math.degrees(float(d.elevation))
            m = d.mirror
            est.mirror_azimuth_deg = math.degrees(float(np.mod(np.arctan2(m[1], m[0]), 2 * np.pi)))
            est.mirror_elevation_deg = math.degrees(float(np.arctan2(m[2], np.hypot(m[0], m[1]))))
            est.flags = solver.flag_names(d.flags)
            if not np.all(np.isfinite(d.direction)):
                est.status = "no_source"
                est.reason = "the three working channels give no direction"
        return est

    def _solve_full(self, delays_s: NDArray, use: NDArray, sigma_s):
        """The solver on four or more sensors ``use``: (method, Solution); delays (M,) or (N, M)."""
        o = self.o
        idx = np.nonzero(use)[0]
        g = o.geometry if len(idx) == o.geometry.n_sensors else o.geometry.subset(idx)
        method = o.method if (o.method != "simplex" or g.is_regular_tetrahedron) else "farfield"
        s = solver.solve_delays(delays_s, g, o.speed_m_s, method, sigma_s=sigma_s, min_range_m=o.min_range_m,
                                max_range_m=o.max_range_m)
        return method, s

    @staticmethod
    def _fill_full(est: Estimate, method: str, s, i: int | None) -> Estimate:
        """Fill ``est`` from a solution (row ``i`` of a batch, or the single one for None)."""
        def at(v):
            return v if i is None else v[i]

        est.mode = "full"
        est.method = method
        flags = solver.flag_names(at(s.flags))
        if not bool(at(s.ok)):
            est.status = "no_source"
            est.reason = "the delays give no direction (" + ", ".join(flags) + ")"
            est.flags = flags
            return est
        est.azimuth_deg = math.degrees(float(at(s.azimuth)))
        est.elevation_deg = math.degrees(float(at(s.elevation)))
        est.range_m = float(at(s.range_m))
        est.azimuth_std_deg = math.degrees(float(at(s.azimuth_std)))
        est.elevation_std_deg = math.degrees(float(at(s.elevation_std)))
        est.consistency = float(at(s.consistency))
        est.flags = flags
        return est

    def _choose_sensors(self, h) -> tuple[NDArray, str | None]:
        ok = h.ok & self.available
        if ok.sum() >= 3:
            return ok, None
        # clipping alone does not stop delay estimation: use clipped channels if needed
        usable = ~h.dead & (h.n_nonfinite == 0) & self.available
        if usable.sum() >= 3:
            return usable, None
        return ok, f"only {int(usable.sum())} working channel(s); at least 3 are needed"

    # continuous mode -------------------------------------------------------------------
    def _continuous(self, x: NDArray, start: int) -> Estimate:
        """One analysis block (a batch of one: :meth:`_continuous_batch`)."""
        return self._continuous_batch([(x, start)])[0]

    def _max_lags_s(self, use: NDArray) -> NDArray:
        """Geometric GCC lag bounds of the sensors ``use`` (cached per sensor set)."""
        key = use.tobytes()
        b = self._lag_cache.get(key) if hasattr(self, "_lag_cache") else None
        if b is None:
            if not hasattr(self, "_lag_cache"):
                self._lag_cache = {}
            b = dsp.pair_max_lags_s(self.pos[use], self.o.speed_m_s, margin_s=2.0 / self.fs)
            b.flags.writeable = False
            self._lag_cache[key] = b
        return b

    def _continuous_batch(self, blocks: list[tuple[NDArray, int]]) -> list[Estimate]:
        """Estimates of analysis blocks ``(samples, start)``, each on its own.

        Every block goes through the same arithmetic as alone (health, band, GCC,
        fusion); only the solver runs once on the stacked delays of the blocks that
        reach it with the same sensors (its rows are independent), which saves the
        per-call overhead when a reader delivers many blocks at once.
        """
        out: list[Estimate] = []
        pending: dict[bytes, list] = {}
        for x, start in blocks:
            r = self._continuous_delays(x, start)
            out.append(r[0])
            if r[1] is not None:
                est, use, delays, sigma, peak, at_bound = r
                if int(use.sum()) >= 4:
                    pending.setdefault(use.tobytes(), []).append(r)
                else:
                    self._finish_continuous(self._solve(delays, use, sigma, est), peak, at_bound)
        for group in pending.values():
            use = group[0][1]
            d = np.stack([g[2] for g in group])
            sig = np.array([g[3] for g in group])
            method, sol = self._solve_full(d, use, sig)
            for i, (est, _, _, _, peak, at_bound) in enumerate(group):
                self._finish_continuous(self._fill_full(est, method, sol, i), peak, at_bound)
        return out

    def _finish_continuous(self, est: Estimate, peak: float, at_bound: NDArray) -> None:
        if est.status == "ok":
            est.quality = min(1.0, peak) * _consistency_factor(est)
            if np.any(at_bound):
                est.flags = [*est.flags, "delay_at_bound"]

    def _continuous_delays(self, x: NDArray, start: int):
        """A block's estimate shell and, when it has a source, what the solver needs:
        ``(est, use, delays_s, sigma_s, mean peak, at_bound)`` (``use`` None: est is final)."""
        n = x.shape[0]
        est = Estimate(time_s=(start + n / 2) / self.fs, status="ok", kind="continuous",
                       method=self.o.method, samples=(start, start + n))
        none = (est, None, None, None, None, None)
        est.channels, bad, silent, use, why = self._health_continuous(x)
        if bad:
            self.skipped_nonfinite += 1
            est.status, est.reason = "bad_block", "non-finite samples (NaN or inf): block skipped"
            return none
        if silent:
            est.status, est.reason = "no_source", "silence: no signal on any channel"
            return none
        if why:
            est.status, est.reason = "no_source", why
            return none
        # the sensors' samples without their means (dsp.remove_dc without its input
        # checks) and times the GCC's Tukey taper, in one pass
        _, _, _, nfft, _, cols = self._gcc_args(n, use)
        y = np.empty((n, cols.shape[0]))
        yt = np.empty((n, cols.shape[0]))
        _K.demean_taper(x, cols, _gcc._taper_cached(0.1, n), y, yt)
        # one transform: the GCC's spectrum (Tukey taper, zero-padded) also gives the band
        X = sfft.rfft(yt, nfft, axis=0)
        band = self._auto_band_spectrum(X, nfft)
        if self.o.limiter:
            y = self._condition(y, band, dc=False)
            nfft, X = _gcc._block_spectrum(y, 0.1, nfft)
        # else no time-domain band-pass: GCC uses only the band's bins, and a filter that is
        # the same on every channel cancels in the whitened cross-spectrum
        margin = 2.0 / self.fs
        pd = self._pair_delays_spectrum(X, nfft, n, use, band)
        bins = max(1.0, n * (band[1] - band[0]) / self.fs)
        lags = max(2.0, 2 * (self.transit_s + margin) * self.fs)
        noise_peak = math.sqrt(2.0 * math.log(lags) / bins) * _noise_peak_scale(self.o.weighting)
        peak = float(np.mean(pd.peak))
        if not peak > PEAK_OVER_NOISE * noise_peak:
            est.status = "no_source"
            est.reason = f"no coherent source (mean GCC peak {peak:.3f}, noise level {noise_peak:.3f})"
            return none
        d = pd.delays_s
        if np.isfinite(d).all():
            # dsp.fuse_pair_delays's complete-pairs fit (the same arithmetic) without its
            # input checks and the loop closures, which are not used here
            a, pinv = _fusion._complete_design(int(use.sum()))[:2]
            delays = pinv @ d
            delays -= delays.mean()
            res = d - a @ delays
            residual = float(np.sqrt(np.mean(res**2)))
        else:
            fused = dsp.fuse_pair_delays(d)
            delays, residual = fused.delays_s, float(fused.residual_rms_s)
        sigma = _gcc_channel_sigma_s(pd.peak, n, band, self.fs, residual, self.o.weighting)
        return est, use, delays, sigma, peak, pd.at_bound

    # ping mode -------------------------------------------------------------------------
    def _ping_frame(self, frame_start: int) -> list[Estimate]:
        """Scan the envelope blocks of one frame with the detector; locate the pulses found.

        The detector runs on a decimated energy envelope (:func:`dsp.block_energy`,
        blocks of ``env_n`` samples at absolute multiples of ``env_n``); its noise
        floor and re-arm time carry over from frame to frame, so a frame's start is
        not a new start (the reverberation of the previous pulse does not fire it,
        and its hold-off is not forgotten). Full-rate processing runs only around
        the onsets found.
        """
        L = self.env_n
        fb0 = frame_start // L  # first block of the frame (frame_start is a multiple of L)
        n_blocks = self.frame_n // L
        back = _MAX_BACK_BLOCKS + 1
        e0 = max(fb0 - back, self.buf_start // L + (1 if self.buf_start % L else 0))
        e1 = min(fb0 + n_blocks + 1, self.n_fed // L)  # one block of look-ahead for the median
        if e1 <= fb0:
            return []
        x = self._take(e0 * L, e1 * L)
        env = np.empty(e1 - e0)
        dsp._kernels.block_energy(x, L, env)
        med = env.copy()
        if env.shape[0] >= 3:
            med[1:-1] = np.median(np.stack([env[:-2], env[1:-1], env[2:]]), axis=0)
        if self.noise_power is None:
            self.noise_power = max(float(np.percentile(med[fb0 - e0:], _DET_NOISE_PERCENTILE)), 1e-300)
        period_b = int(round(self.period_s * self.fs / L)) if self.period_s else 0
        holdoff = 0.8 * self.period_s if self.period_s else 0.05
        state = np.array([self.noise_power, float(self._rearm_block - e0)])
        found = np.empty(n_blocks // 2 + 2, dtype=np.int64)
        stop = min(fb0 + n_blocks, e1) - e0
        count = dsp._kernels.detect_blocks(
            env, med[:stop], fb0 - e0, 10.0 ** (PING_THRESHOLD_DB / 10.0), 10.0 ** 0.3,
            1.0 - math.exp(-L / (_DET_NOISE_TAU_S * self.fs)), max(1, int(round(0.05 * self.fs / L))),
            period_b, int(round(0.1 * period_b)), _MAX_BACK_BLOCKS, state, found)
        self.noise_power = float(state[0])
        self._rearm_block = int(state[1]) + e0
        out = []
        for jb in found[:count]:
            o_abs = (int(jb) + e0) * L
            if o_abs - self.last_onset < holdoff * self.fs:
                continue
            self.last_onset = o_abs
            self.onsets.append(o_abs)
            if self.period_s is None and len(self.onsets) >= 3:
                d = np.diff(self.onsets[-5:]) / self.fs
                if np.ptp(d) < 0.1 * np.median(d):
                    self.period_s = float(np.median(d))
            if self._det_band is None:  # once per capture, from the first frame with a pulse
                self._det_band = self._frame_band(frame_start)
            out.append(self._ping(o_abs, self._det_band))
        return out

    def _frame_band(self, frame_start: int) -> tuple[float, float]:
        a = max(0, frame_start - self.head_n)
        x = self._take(a, min(frame_start + self.frame_n + self.tail_n, self.n_fed))[:, self.available]
        if not np.all(np.isfinite(x)):
            x = np.where(np.isfinite(x), x, 0.0)
        return self._auto_band(dsp.remove_dc(x)) if x.shape[0] > 64 else (0.0, self.fs / 2)

    def _ping(self, onset: int, band: tuple[float, float]) -> Estimate:
        fs = self.fs
        pre = int(round(2e-3 * fs))
        post = int(round(6e-3 * fs)) + int(math.ceil(self.transit_s * fs))
        a = max(self.buf_start, onset - pre)
        seg = self._take(a, onset + post)
        est = Estimate(time_s=onset / fs, status="ok", kind="ping", method=self.o.method,
                       samples=(a, a + seg.shape[0]))
        h, est.channels = self._health(seg)
        if np.any(h.n_nonfinite[self.available] > 0):
            self.skipped_nonfinite += 1
            est.status, est.reason = "bad_block", "non-finite samples (NaN or inf) in the ping: skipped"
            return est
        use, why = self._choose_sensors(h)
        if why:
            est.status, est.reason = "no_source", why
            return est
        # DC from the samples before the onset: the mean of the whole segment holds the
        # pulse's low-frequency content, and subtracting it would leave a step before the
        # onset that a short segment's high-pass cannot remove (it raises the noise level
        # the first-arrival gate is set from)
        n_pre = onset - a
        x = seg[:, use] - (seg[:n_pre, use].mean(axis=0) if n_pre >= 16 else seg[:, use].mean(axis=0))
        pos = self.pos[use]
        c = self.o.speed_m_s
        carrier = self.o.carrier_hz
        if carrier is None:
            carrier = _narrowband_carrier(x[pre:], fs)
        if carrier:
            return self._ping_carrier(x, a, carrier, use, est)
        # broadband pulse: GCC on the gate opened by the first arrival
        # a high-pass edge far below the segment's reciprocal length rings for longer than the
        # segment: the zero-phase filter would spread the pulse's edge back over the samples
        # before it, where the gate reads the noise level
        band = (max(band[0], _LOW_EDGE_CYCLES * fs / max(1, x.shape[0])), band[1])
        y = self._condition(x, band, dc=False)
        bb_window = self.o.edge_window_s if self.o.broadband_window_s is None else self.o.broadband_window_s
        # first-arrival level from the noise before the onset (the detector's pre-time), not
        # from a percentile of the whole segment: a long pulse (or its reverberation) fills
        # more than 75 % of the segment, and a percentile inside the pulse opens the gate late
        env = dsp.energy_envelope(y, fs, smooth_s=2e-4, combine=False)
        quiet = env[: max(8, onset - a - int(round(2e-4 * fs)))]
        level = np.maximum(np.median(quiet, axis=0), np.finfo(np.float64).tiny) * 10.0 ** (
            PING_THRESHOLD_DB / 10.0)
        gt = dsp.gate(y, fs, self.transit_s, margin_s=2.0 / fs, window_s=bb_window,
                      pre_s=5e-4, level=level)
        if gt is None:
            est.status, est.reason = "no_source", "no first arrival found in the ping"
            return est
        z = gt.apply(y)
        est.time_s = (a + gt.first_sample) / fs
        pd = dsp.pair_delays(z, fs, max_lag_s=dsp.pair_max_lags_s(pos, c, margin_s=2.0 / fs),
                             weighting=self.o.weighting, band_hz=band)
        fused = dsp.fuse_pair_delays(pd.delays_s)
        n_win = z.shape[0]
        if _ALIGN_BROADBAND:
            pd, fused, n_win = _aligned_pass(y, gt, fused.delays_s, fs, bb_window, pos, c,
                                             self.o.weighting, band)
        sigma = _gcc_channel_sigma_s(pd.peak, n_win, band, fs, float(fused.residual_rms_s), self.o.weighting)
        est = self._solve(fused.delays_s, use, sigma, est)
        if est.status == "ok":
            est.quality = min(1.0, float(np.mean(pd.peak))) * _consistency_factor(est)
        return est

    def _ping_carrier(self, x: NDArray, a: int, carrier: float, use: NDArray, est: Estimate) -> Estimate:
        """A tone burst: carrier phase on the echo-free part of the pulse, with whole cycles resolved."""
        fs = self.fs
        pos = self.pos[use]
        c = self.o.speed_m_s
        bw = _PINGER_BW_FRACTION * carrier
        q_ref, q_sigma = self._cycle_prior(use)
        try:
            pdl = dsp.pinger_delays(x, fs, carrier, pos, c, bandwidth_hz=bw, window_s=self.o.edge_window_s,
                                    margin_s=_PINGER_MARGIN_S, pre_s=_PINGER_PRE_S,
                                    threshold_db=PING_THRESHOLD_DB, consistency_ref=q_ref,
                                    consistency_sigma=q_sigma)
            bb = dsp.baseband(x, fs, carrier, bw)
            p_noise, s0 = _baseband_noise(bb, pdl.start, fs, bw)
            start, stop = pdl.start, pdl.stop
            if self.o.edge_adaptive:
                first = start + _PINGER_PRE_S * fs
                open_end = int(math.ceil(first + (self.transit_s + _PINGER_MARGIN_S) * fs)) + 1
                stop = _echo_free_stop(bb, start, min(open_end, bb.shape[0]), s0,
                                       max(4, int(round(fs / bw))))
                pdl = dsp.pinger_delays(x, fs, carrier, pos, c, bandwidth_hz=bw, window=(start, stop),
                                        consistency_ref=q_ref, consistency_sigma=q_sigma)
        except ValueError as exc:
            est.status, est.reason = "no_source", f"ping not usable: {exc}"
            return est
        # first-order carrier-phase noise of each channel over the window (module notes)
        seg = bb[start:stop]
        n_w = seg.shape[0]
        energy = np.maximum(np.sum(np.abs(seg) ** 2, axis=0) - n_w * p_noise, 1e-300)
        var_phase = s0 / (2.0 * energy) * (1.0 + n_w * p_noise / energy)
        sigma_model = math.sqrt(float(np.mean(var_phase))) / (2.0 * math.pi * pdl.carrier_hz)
        sigma = max(sigma_model, float(pdl.residual_rms_s), 1e-6 / fs)
        est.time_s = (a + pdl.start) / fs
        est = self._solve(pdl.delays_s, use, sigma, est)
        if est.status == "ok":
            r = pdl.resolution
            margin = r.runner_up_cost - r.cost
            q = float(np.mean(pdl.coherence))
            if math.isfinite(margin) and margin < 4.0:
                est.flags = [*est.flags, "cycle_ambiguous"]
                q *= max(0.0, margin / 4.0)
            elif math.isfinite(r.consistency):
                hist = self._q_hist.setdefault(use.tobytes(), [])
                hist.append(r.consistency)
                del hist[:-_CYCLE_PRIOR_PINGS]
            est.quality = max(0.0, min(1.0, q))
        return est

    def _cycle_prior(self, use: NDArray) -> tuple[float, float]:
        """(expected consistency, its tolerance) for the whole-cycle choice of the next ping.

        Until :data:`_CYCLE_PRIOR_MIN` unambiguous pings have been seen with these
        sensors: 1 and dsp's loose default (0.05: speed, array-scale and position
        errors unknown). Then the median consistency of the last
        :data:`_CYCLE_PRIOR_PINGS` of them -- a speed of sound 2 % off moves every
        ping's consistency by 2 % -- and 4 robust standard deviations of their spread,
        at least :data:`_CYCLE_PRIOR_SIGMA_MIN`: wrong cycles that the envelope timing
        favours at low SNR are then held to what this array and water really give.
        """
        hist = self._q_hist.get(use.tobytes())
        if hist is None or len(hist) < _CYCLE_PRIOR_MIN:
            return 1.0, _CYCLE_PRIOR_SIGMA_MAX
        q = np.asarray(hist)
        ref = float(np.median(q))
        spread = 1.4826 * float(np.median(np.abs(q - ref)))
        return ref, min(_CYCLE_PRIOR_SIGMA_MAX, max(_CYCLE_PRIOR_SIGMA_MIN, 4.0 * spread))


_ALIGN_BROADBAND = True
#: Broadband pulses: the high-pass edge is raised to this many cycles per segment (see _ping).
_LOW_EDGE_CYCLES = 2.0


def _aligned_pass(y, gt, coarse_s, fs, window_s, pos, c, weighting, band):
    """Second GCC pass on per-channel windows that start at each channel's own arrival.

    The gate's common window holds a different part of the pulse on each channel
    (they receive it up to the transit time apart): the parts that are not shared
    act as noise on the correlation, and the earliest channel's window stays open
    for the whole transit after its arrival, letting in reflections that the
    others exclude. Shifting each channel's window by its (whole-sample) coarse
    delay makes the windows hold the same part of the pulse, each from just before
    its own direct arrival to ``window_s`` after it; GCC of the aligned windows
    gives the remaining sub-sample delays.
    """
    d = np.round((coarse_s - np.min(coarse_s)) * fs).astype(np.int64)
    pre = gt.first_sample - gt.start
    n_win = int(math.ceil(pre + window_s * fs + 2.0)) + 1
    s0 = gt.start
    m = y.shape[1]
    stop = min(y.shape[0], s0 + int(d.max()) + n_win)
    n_win = stop - s0 - int(d.max())
    if n_win < 16:
        pd = dsp.pair_delays(gt.apply(y), fs, max_lag_s=dsp.pair_max_lags_s(pos, c, margin_s=2.0 / fs),
                             weighting=weighting, band_hz=band)
        return pd, dsp.fuse_pair_delays(pd.delays_s), gt.stop - gt.start
    w = np.empty((n_win, m))
    for k in range(m):
        w[:, k] = y[s0 + d[k]: s0 + d[k] + n_win, k]
    pd = dsp.pair_delays(w, fs, max_lag_s=3.0 / fs, weighting=weighting, band_hz=band)
    pr = dsp.channel_pairs(m)
    total = pd.delays_s + (d[pr[:, 0]] - d[pr[:, 1]]) / fs
    pd = dsp.PairDelays(total, pd.peak, pd.at_bound, pd.pairs, pd.weighting)
    return pd, dsp.fuse_pair_delays(total), n_win


#: Scale of the coherence-based GCC delay noise of PHAT, measured: over 120 blocks each of
#: broadband captures (tetra:0.1, 48 kHz, -4 to 30 dB) PHAT's errors over the unscaled
#: figure had an RMS of 0.56-0.69. SCOT (and the other weightings, which also weight a bin
#: by its power) need no scale: 0.81-1.01 in azimuth, 0.69-0.85 in elevation.
_GCC_SIGMA_CAL_PHAT = 0.65


def _gcc_channel_sigma_s(peak: NDArray, n: int, band: tuple[float, float], fs: float,
                         residual_s: float, weighting: str) -> float:
    """Per-channel delay noise of GCC delays, seconds, from the pairs' peaks (coherence).

    The normalised peak ``rho`` estimates the coherence of the pair's channels
    over the band (PHAT: the mean over the band of ``cos(theta_k)``, theta_k
    the residual cross-spectral phase of bin k at the delay found; SCOT: the
    same mean weighted by the bins' power). Carter's bound for a pair's delay,
    ``1 / (2 T int w^2 g^2 / (1 - g^2))`` with coherence ``g`` flat over the
    band, is ``var = (1 - rho^2) / (rho^2 sum w_k^2)`` over the block's
    independent frequencies (``n * B / fs`` of them, ``w_k`` in rad/sample);
    at high SNR it is the linearised refinement's ``var(theta) / sum w_k^2``
    with ``1 - rho = var(theta) / 2``. Each pair's error is the difference of
    two channels' errors: a channel has half the pair variance. The fusion
    residual is a floor (it sees what is not a per-channel error). PHAT's
    ``1 - rho`` is dominated by the weak bins, which it weights as much as
    the strong ones: :data:`_GCC_SIGMA_CAL_PHAT` scales its figure to the
    errors measured over simulated captures.
    """
    rho = float(np.clip(np.mean(peak), 1e-3, 1.0 - 1e-6))
    lo, hi = band[0] / fs, band[1] / fs
    sum_w2 = max(n * (2.0 * math.pi) ** 2 * (hi**3 - lo**3) / 3.0, 1e-12)
    var_pair = (1.0 - rho * rho) / (rho * rho * sum_w2)  # samples^2
    cal = _GCC_SIGMA_CAL_PHAT if weighting == "phat" else 1.0
    return max(cal * math.sqrt(var_pair / 2.0) / fs, residual_s, 1e-6 / fs)


#: Pinger whole-cycle prior (BlockCore._cycle_prior): unambiguous pings needed, pings
#: kept, and the tolerance on the far-field consistency (loosest: dsp's default).
_CYCLE_PRIOR_MIN = 5
_CYCLE_PRIOR_PINGS = 32
_CYCLE_PRIOR_SIGMA_MIN = 0.01
_CYCLE_PRIOR_SIGMA_MAX = 0.05
#: Pinger baseband bandwidth (two-sided) as a fraction of the carrier.
_PINGER_BW_FRACTION = 0.4
#: Pinger gate: time before the first arrival and extra open time after the transit, seconds.
_PINGER_PRE_S = 1e-4
_PINGER_MARGIN_S = 5e-5
#: Echo test: a change of the channels' carrier phases is declared when the chi-square
#: statistic (M - 1 = 3 degrees of freedom) of the best split exceeds this. Under no
#: echo the statistic's maximum over the ~100 splits of a ping stays below it in about
#: 99 % of pulses; an echo that shifts the phases by a few noise standard deviations
#: (the size at which it starts to bias the direction) exceeds it.
ECHO_CHI2 = 30.0
#: Chunks dropped before a detected echo (its leading edge rises gradually).
_ECHO_BACKOFF_CHUNKS = 2


@functools.lru_cache(maxsize=16)
def _hann(n: int) -> NDArray:
    w = np.hanning(n)
    w.flags.writeable = False
    return w


@functools.lru_cache(maxsize=32)
def _lowpass_power_gain(fs: float, bw: float, order: int = 4) -> float:
    """Sum of the squared impulse response of ``dsp.baseband``'s zero-phase low-pass.

    The baseband noise power is ``S0`` times this, ``S0`` the noise level at the
    carrier (what a sum over many samples sees), for white noise near the carrier.
    """
    from scipy import signal as ss

    sos = ss.butter(order, bw / 2, btype="lowpass", fs=fs, output="sos")
    f, h = ss.sosfreqz(sos, worN=1 << 15, fs=fs)
    return float(2.0 / fs * np.trapezoid(np.abs(h) ** 4, f))


def _baseband_noise(bb: NDArray, start: int, fs: float, bw: float) -> tuple[NDArray, NDArray]:
    """Per-channel baseband noise power and its level ``S0`` near the carrier.

    From the samples before the gate (the detector gives 2 ms of them), else the
    quietest quarter of the segment. ``|b|^2`` of complex Gaussian noise is
    exponential: mean = median / ln 2.
    """
    guard = int(round(2.0 * fs / bw))  # the low-pass's response to the pulse's edge
    pre = bb[: max(0, start - guard)]
    pw = np.abs(pre if pre.shape[0] >= 32 else bb) ** 2
    if pre.shape[0] >= 32:
        p = np.median(pw, axis=0) / math.log(2.0)
    else:
        p = np.percentile(pw, 25.0, axis=0) / math.log(4.0 / 3.0)
    p = np.maximum(p, 1e-300)
    return p, p / _lowpass_power_gain(float(fs), float(bw))


def _echo_free_stop(bb: NDArray, start: int, open_end: int, s0: NDArray, chunk: int) -> int:
    """End of the part of a ping where every channel's carrier phase stays constant.

    The gate [start, open_end) holds the direct arrival on every channel. After
    it, the baseband is cut into chunks; the window is extended over every chunk
    before the first change of the channels' relative phases (an echo, or the
    end of the direct pulse with an echo still on). Changes are found by binary
    segmentation: for each split of the chunks, the phase of the sum after it
    against the sum before it, each channel weighted by the inverse variance of
    that difference, common phase removed, gives a chi-square statistic; the
    best split above :data:`ECHO_CHI2` cuts the window, and the part before it
    is searched again.
    """
    n = bb.shape[0]
    n_chunks = (n - open_end) // chunk
    if n_chunks <= 0:
        return open_end
    u0 = bb[start:open_end].sum(axis=0)
    m = bb[open_end:open_end + n_chunks * chunk].reshape(n_chunks, chunk, -1).sum(axis=1)
    n0 = open_end - start
    end = n_chunks
    while end > 0:
        cum = np.cumsum(m[:end], axis=0)
        u = u0 + np.vstack([np.zeros((1, m.shape[1])), cum[:-1]])  # before split t = 0..end-1
        v = cum[-1] - (u - u0)  # chunks t..end-1
        nu = (n0 + chunk * np.arange(end))[:, None]
        nv = (chunk * (end - np.arange(end)))[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            var = s0 * nv / (2.0 * np.abs(v) ** 2) + s0 * nu / (2.0 * np.abs(u) ** 2)
            w = np.where(np.isfinite(var) & (var > 0), 1.0 / var, 0.0)
        z = v * np.conj(u)
        d = np.angle(z)
        common = np.angle(np.sum(w * np.exp(1j * d), axis=1))
        r = np.angle(np.exp(1j * (d - common[:, None])))
        stat = np.sum(w * r * r, axis=1)
        t = int(np.argmax(stat))
        if not stat[t] > ECHO_CHI2:
            break
        end = max(0, t - _ECHO_BACKOFF_CHUNKS)
    return open_end + end * chunk


def _consistency_factor(est: Estimate) -> float:
    """Quality factor from the far-field consistency ratio (1 for a plane wave).

    A near source that the exact solver located with a range departs from far-field
    consistency by its curvature, not by an error: no penalty then.
    """
    if est.consistency is None or (est.range_m is not None and math.isfinite(est.range_m)):
        return 1.0
    return math.exp(-abs(est.consistency - 1.0) / 0.2)


def _narrowband_carrier(x: NDArray, fs: float) -> float:
    """The carrier of a tone burst, or 0.0 when the pulse is broadband.

    Narrowband: at least 80 % of the pulse's energy within +-10 % of the
    frequency of the spectral peak.
    """
    n = min(x.shape[0], int(round(5e-3 * fs)))
    if n < 32:
        return 0.0
    seg = x[:n] * _hann(n)[:, None]
    nf = 1 << int(math.ceil(math.log2(4 * n)))
    p = np.sum(np.abs(sfft.rfft(seg, nf, axis=0)) ** 2, axis=1)
    f = np.fft.rfftfreq(nf, 1 / fs)
    p[f < 20] = 0
    k = int(np.argmax(p))
    f0 = float(f[k])
    if f0 <= 0:
        return 0.0
    near = np.abs(f - f0) <= 0.1 * f0
    return f0 if p[near].sum() >= 0.8 * p.sum() else 0.0


def decide_mode(x: NDArray, fs_hz: float) -> str:
    """``ping`` when the capture is pulsed (short loud events over a quiet floor), else ``continuous``."""
    y = dsp.remove_dc(np.where(np.isfinite(x), x, 0.0))
    env = dsp.energy_envelope(y, fs_hz, smooth_s=1e-3)
    if not np.any(env > 0):
        return "continuous"
    floor = np.percentile(env, 20)
    loud = env > max(floor, 1e-30) * 10 ** (PING_THRESHOLD_DB / 10)
    duty = float(np.mean(loud))
    if 0 < duty < 0.3:
        onsets = dsp.detect_pings(y, fs_hz, threshold_db=PING_THRESHOLD_DB)
        if len(onsets) >= 1:
            return "ping"
    return "continuous"
