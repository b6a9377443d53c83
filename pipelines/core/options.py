"""What the block core takes and gives: the options, one estimate, the error."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

from tetraloc import dsp, solver
from tetraloc.errors import InputError

#: How a capture is cut into estimates (``auto`` decides from its first seconds).
Mode = Literal["auto", "ping", "continuous"]

__all__ = ["LocateOptions", "Estimate", "LocateError", "Mode", "num"]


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
        Analysis band in Hz; default: found from the signal's spectrum. Complex baseband
        (radio captures) may reach below 0 Hz (an interval about the centre frequency);
        real samples need ``0 <= low_hz``.
    method : {"farfield", "simplex", "exact"}
        Solver (``exact`` also gives range where observable).
    block_s : float > 0
        Continuous mode: analysis block length, seconds; one estimate per block.
    integrate_s : float >= block_s, optional
        Continuous mode: each block's estimate uses the last ``integrate_s``
        seconds up to the block's end (one longer analysis window, hopped by
        ``block_s``), for a stationary source: more samples lower the delay noise
        and the detection threshold, at the cost of time resolution and of
        ``integrate_s / block_s`` times the work. An estimate's ``time_s`` is its
        window's centre. Default: the block alone.
    fallback_s : float >= block_s, or None
        Continuous mode: a block in which the detection test finds no source is
        tried once more on the last ``fallback_s`` seconds up to its end (as
        ``integrate_s`` does for every block), and answers from there if that
        passes: a weak or reverberant source then still gives an estimate every
        block, a moving one a slightly late one (the estimate is flagged
        ``integrated``, its ``time_s`` the window's centre). The second test runs at
        a tenth of ``pfa``. A block that finds no source there either, and whose
        energy stands at least 6 dB above the quietest block of the last
        ``2 fallback_s`` (a sound started within it), is tried on that window too,
        at a tenth of ``pfa``: noise alone passes in at most ``1.2 pfa`` of blocks.
        A block whose own delays fit no single direction is tried on the same
        windows (docs/method.md section 8.10).
        ``None`` turns it off; ignored where ``integrate_s`` is as long or longer.
    fuse_s : float >= block_s, or None
        Continuous mode, sound captures on a free-field array: a block's channel
        delays are averaged (inverse-variance weights) with those of the earlier
        blocks of the last ``fuse_s`` seconds that agree with them, each earlier
        block within the 99 % chi-square gate of the two blocks' delay noise. The
        std carries the fused blocks' scatter where it exceeds their noise (a
        source that moves), and keeps the part of their errors they share where
        they scatter less (a steady source's reverberation errs alike in every
        block). In free field a still source's scatter falls about as the square
        root of the number fused; in a room a talker's blocks err differently and
        average out (docs/method.md section 8.13). A moving source leaves the gate
        within a few blocks. Flag ``fused`` (and ``Estimate.blocks_fused``);
        ``time_s`` and ``samples`` stay the block's.
        Blocks answered from a fallback or onset window are neither fused nor
        fused with. ``None`` turns it off, and so does ``integrate_s`` (its windows
        overlap).
    tail_s : float > 0, or None
        Continuous mode, real samples: a located block whose energy is at least
        5 dB below that of a block located within the last ``tail_s`` seconds,
        and whose direction differs from that block's by more than five times
        their combined std (and 3 degrees), holds the louder sound's reflections
        (a clap's, a word's reverberant tail) rather than a source of its own: it
        is "no source" (docs/method.md section 8.14). ``None`` turns it off (a
        quieter second source right after a louder one is then located within
        the louder one's reverberation too).
    weighting : str
        GCC weighting ("scot", default; "phat", "roth", "ht", "none"). SCOT
        whitens by the smoothed auto-spectra, so the bins where this block's
        signal is strong count more: near the delay bound for a broadband
        source in white noise, where PHAT (every bin alike) loses efficiency
        (``python -m benchmarks`` measures both against the bound).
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
    pfa : float in (0, 0.5)
        Continuous mode: the probability that a block of independent noise passes
        the detection test (:func:`tetraloc.dsp.peak_threshold`), per block.
    center_hz : float > 0, optional
        Radio captures (complex baseband): the centre (tuning) frequency, Hz, from the
        capture's metadata or ``--center-hz``. With it, a narrowband emitter's carrier
        phase differences give the delays where the array spans less than half a
        wavelength (docs/method.md section 14); without it only the envelope (GCC)
        delays are measured.
    signal_hz : float, optional
        Radio captures: the emitter's offset from ``center_hz``, Hz (baseband, may be
        negative); default: the strongest emitter, found from each block's spectrum.
    squelch_db : float > 0, optional
        Continuous mode: a squelch for a keyed (push-to-talk) channel that is mostly
        silence. A block whose envelope power is less than ``squelch_db`` over the noise
        floor (the least block power of the last 30 s; docs/method.md section 14.9) is
        "no source" before any delay is estimated, its reason giving the levels; open, it
        closes 3 dB lower (or at half of ``squelch_db``). Off by default: the floor is
        learnt from silent blocks, so an emitter on from the first block would be
        squelched until its first pause, and the detection test already rejects noise
        alone at ``pfa``.
    gate_s : float > 0, optional
        Radio captures with ``squelch_db``: on the block where the squelch opens (a
        transmitter's key-up), the delays come from the ``gate_s`` seconds after the
        first arrival on the complex envelope (plus the array's transit), not the whole
        block, so that multipath arriving later than ``gate_s`` is outside the gate
        (docs/method.md section 14.9); flag ``gated``.
    height_m : float, optional
        The source's height above the array, metres (altimeter, a known flight level;
        negative below): fills ``range_m`` from the elevation, ``height / sin(el)``
        (:func:`tetraloc.solver.range_from_height`, docs/method.md section 6) where the
        method gives no range; left empty where the elevation is within 1 degree of the
        horizon or of the other sign than the height.
    """

    geometry: solver.ArrayGeometry
    speed_m_s: float
    mode: Mode = "auto"
    band_hz: tuple[float, float] | None = None
    method: solver.Method = "farfield"
    block_s: float = 0.1
    integrate_s: float | None = None
    fallback_s: float | None = 0.4
    fuse_s: float | None = 0.5
    tail_s: float | None = 0.3
    weighting: dsp.Weighting = "scot"
    limiter: dsp.LimiterMode | None = None
    period_s: float | None = None
    carrier_hz: float | None = None
    edge_window_s: float = 3e-4
    edge_adaptive: bool = True
    broadband_window_s: float | None = None
    min_range_m: float = 0.0
    max_range_m: float = math.inf
    height_sign: int | None = None
    pfa: float = 1e-3
    center_hz: float | None = None
    signal_hz: float | None = None
    height_m: float | None = None
    squelch_db: float | None = None
    gate_s: float | None = None

    def __post_init__(self):
        solver.check_speed(self.speed_m_s)
        if self.mode not in get_args(Mode):
            raise LocateError(f"mode must be auto, ping or continuous; got {self.mode!r}")
        if self.method not in solver.METHODS:
            raise LocateError(f"method must be one of {', '.join(solver.METHODS)}; got {self.method!r}")
        if self.band_hz is not None:
            lo, hi = self.band_hz
            # a complex-baseband interval may reach below 0 Hz; real samples are refused one at the core's start
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise LocateError(f"band must be LO:HI in Hz with LO < HI (and 0 <= LO for real samples); got "
                                  f"{lo:g}:{hi:g}")
        if not self.block_s > 0:
            raise LocateError(f"block length must be > 0 s; got {self.block_s}")
        if self.integrate_s is not None and not (self.integrate_s >= self.block_s
                                                 and math.isfinite(self.integrate_s)):
            raise LocateError(f"integration time must be at least the block length ({self.block_s:g} s) "
                              f"and finite; got {self.integrate_s!r} s")
        if self.fallback_s is not None and not (self.fallback_s >= self.block_s and math.isfinite(self.fallback_s)):
            raise LocateError(f"fallback integration time must be at least the block length ({self.block_s:g} s) "
                              f"and finite, or None; got {self.fallback_s!r} s")
        if self.fuse_s is not None and not (self.fuse_s >= self.block_s and math.isfinite(self.fuse_s)):
            raise LocateError(f"fusion time must be at least the block length ({self.block_s:g} s) and finite, "
                              f"or None; got {self.fuse_s!r} s")
        if self.tail_s is not None and not (self.tail_s > 0 and math.isfinite(self.tail_s)):
            raise LocateError(f"reverberant-tail time must be > 0 s and finite, or None; got {self.tail_s!r} s")
        if self.limiter not in (None, "hard", "soft"):
            raise LocateError(f"limiter must be hard or soft; got {self.limiter!r}")
        if self.weighting not in dsp.WEIGHTINGS:
            raise LocateError(f"weighting must be one of {', '.join(dsp.WEIGHTINGS)}; got {self.weighting!r}")
        if not (self.min_range_m >= 0 and self.max_range_m > self.min_range_m):
            raise LocateError(f"ranges must be 0 <= --min-range-m < --max-range-m (metres); got "
                              f"{self.min_range_m:g} and {self.max_range_m:g}")
        if self.center_hz is not None and not (isinstance(self.center_hz, (int, float))
                                               and math.isfinite(self.center_hz) and self.center_hz > 0):
            raise LocateError(f"centre frequency must be a positive frequency in Hz; got {self.center_hz!r}")
        for name, v in (("signal offset (--signal-hz)", self.signal_hz), ("height (--height-m)", self.height_m)):
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise LocateError(f"{name} must be a finite number; got {v!r}")
        if self.signal_hz is not None and self.center_hz is None:
            raise LocateError(f"--signal-hz {self.signal_hz:g} is an offset from the centre frequency of a radio "
                              "capture: give --center-hz too (a SigMF capture has it in its metadata)")
        if self.gate_s is not None:
            if not (isinstance(self.gate_s, (int, float)) and math.isfinite(self.gate_s) and self.gate_s > 0):
                raise LocateError(f"gate_s must be a duration in seconds > 0 (the gate after a key-up's first "
                                  f"arrival), or None; got {self.gate_s!r}")
            if self.squelch_db is None:
                raise LocateError("gate_s gates the block where the squelch opens: give squelch_db too "
                                  "(--squelch-db DB --gate-s S)")
        if self.squelch_db is not None and not (isinstance(self.squelch_db, (int, float))
                                                and math.isfinite(self.squelch_db) and self.squelch_db > 0):
            raise LocateError(f"squelch level (--squelch-db) must be a positive number of dB over the noise floor; "
                              f"got {self.squelch_db!r}")
        if not (isinstance(self.pfa, (int, float)) and 0 < self.pfa < 0.5):
            raise LocateError(f"pfa must be a false-alarm probability per block in (0, 0.5); got {self.pfa!r}")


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
    #: Blocks whose delays an estimate flagged ``fused`` averaged (``LocateOptions.fuse_s``; 1
    #: otherwise). Successive fused estimates share blocks, so their errors are correlated: a
    #: statistic over a run's estimates counts ``n / blocks_fused`` independent ones. Not in
    #: :meth:`to_dict`.
    blocks_fused: int = field(default=1, compare=False)
    #: For a far-field row flagged ``near_field``: the exact check's range (m) and how far its
    #: direction lies from the row's (degrees), which the row's std includes; None otherwise.
    #: What a run's warning about a near source reports. Not in :meth:`to_dict`.
    near_check_range_m: float | None = field(default=None, compare=False)
    near_check_shift_deg: float | None = field(default=None, compare=False)

    def to_dict(self) -> dict:
        d = {
            "time_s": num(self.time_s),
            "azimuth_deg": num(self.azimuth_deg),
            "elevation_deg": num(self.elevation_deg),
            "range_m": num(self.range_m),
            "azimuth_std_deg": num(self.azimuth_std_deg),
            "elevation_std_deg": num(self.elevation_std_deg),
            "quality": num(self.quality),
            "method": self.method,
            "mode": self.mode,
            "status": self.status,
            "kind": self.kind,
            "consistency": num(self.consistency),
            "flags": list(self.flags),
            "channels": self.channels,
        }
        if self.reason:
            d["reason"] = self.reason
        if self.mode == "degraded":
            d["mirror_azimuth_deg"] = num(self.mirror_azimuth_deg)
            d["mirror_elevation_deg"] = num(self.mirror_elevation_deg)
        return d


def num(x) -> float | None:
    """``x`` as a float; None for None or a non-finite value (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None

