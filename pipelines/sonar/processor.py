"""The sonar processor: one ping's receiver samples -> echo points, and whole captures -> point maps.

See :mod:`pipelines.sonar` for the steps (matched filter, blanking, CFAR
detection, association, round-trip solve). :class:`SonarProcessor` is made
once per (pulse, rate, options, window length) and processes one listening
window; :func:`sonar_capture` (samples in memory) and :func:`sonar_file`
(read one window at a time) cut a capture into pings and collect the maps.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import find_peaks

from tetraloc import dsp, solver
from tetraloc._validate import check_positive
from tetraloc.errors import InputError
from tetraloc.solver import ArrayGeometry, solve_round_trip

from .errors import SonarError
from .points import PointMap
from .pulses import PulseCheck, check_pulse, load_pulse

__all__ = [
    "SonarOptions",
    "PingMap",
    "SonarResult",
    "SonarProcessor",
    "sonar_capture",
    "sonar_file",
]


# -- options and results ----------------------------------------------------------------------
@dataclass(frozen=True)
class SonarOptions:
    """What the sonar needs besides the capture and the pulse.

    Parameters
    ----------
    geometry : ArrayGeometry
        Receiver positions (four, not in one plane) and their capture channels.
    speed_m_s : float
        Speed of sound, m/s.
    blank_s : float, optional
        Round-trip times shorter than this are not searched (the direct blast).
        Default: pulse length + transit from the transmitter to the farthest
        receiver + two compressed widths.
    max_range_m : float, optional
        Largest range searched; sets the listening window (default: up to the
        next ping or the end of the capture).
    t0_s : float
        Capture time of the (first) transmit instant, seconds (default 0).
    period_s : float, optional
        Ping repetition period: pings at ``t0_s + m * period_s`` while they fit.
    pfa : float
        CFAR false-alarm probability per independent cell.
    cfar : {"ca", "go", "so"}
        CFAR noise estimator (:func:`dsp.cfar_threshold`).
    train_widths, guard_widths : float
        CFAR training and guard cells on each side, in compressed widths.
    dynamic_range_db : float
        Detections no weaker than this below the strongest echo of the channel.
    censor_passes : int
        Excision passes of the CFAR (:func:`dsp.cfar_threshold`): detected
        echoes leave the training cells, so walls and close targets do not
        mask each other.
    sidelobe_margin_db : float
        A peak is kept only if it exceeds the range sidelobe of every stronger
        peak at its lag by more than this.
    method : {"farfield", "exact", "simplex"}
        Solver for the starting direction (the final point is the exact
        round-trip solve in every case).
    transmitter_m : 3 floats, optional
        Transmitter position in the array frame (default: the array centroid).
    residual_tol_m : float, optional
        Largest RMS round-trip residual of an accepted point, metres (default:
        ``max(4 c / fs, c * compressed width / 2)``).
    """

    geometry: ArrayGeometry
    speed_m_s: float
    blank_s: float | None = None
    max_range_m: float | None = None
    t0_s: float = 0.0
    period_s: float | None = None
    pfa: float = 1e-6
    cfar: dsp.CfarMode = "ca"
    train_widths: float = 16.0
    guard_widths: float = 2.0
    dynamic_range_db: float = 60.0
    sidelobe_margin_db: float = 6.0
    censor_passes: int = 1
    method: str = "farfield"
    transmitter_m: tuple[float, float, float] | None = None
    residual_tol_m: float | None = None


@dataclass(frozen=True, eq=False)
class PingMap:
    """One ping: its index, transmit instant (capture seconds), detections per receiver, and its points."""

    index: int
    transmit_s: float
    detections: tuple[int, ...]
    points: PointMap
    note: str = ""


@dataclass(frozen=True, eq=False)
class SonarResult:
    """Per-ping maps, the combined map (all pings' points), the pulse check and warnings."""

    pings: list[PingMap]
    points: PointMap
    check: PulseCheck
    warnings: list[str]
    fs_hz: float
    blank_s: float
    listen_s: float
    min_range_m: float
    max_range_m: float

    def to_dict(self) -> dict:
        return {
            "fs_hz": self.fs_hz,
            "blank_s": self.blank_s,
            "listen_s": self.listen_s,
            "min_range_m": self.min_range_m,
            "max_range_m": self.max_range_m,
            "pulse_check": self.check.to_dict(),
            "warnings": list(self.warnings),
            "pings": [
                {"index": p.index, "transmit_s": p.transmit_s, "detections": list(p.detections),
                 "n_points": len(p.points), "note": p.note}
                for p in self.pings
            ],
            "points": self.points.records(),
        }


# -- the transmitter ------------------------------------------------------------------------
def _tx(geometry: ArrayGeometry, transmitter_m) -> NDArray[np.float64]:
    """The transmitter position (:func:`solver.transmitter_position`), a bad one as a :class:`SonarError`."""
    try:
        return solver.transmitter_position(geometry, transmitter_m)
    except InputError as exc:
        raise SonarError(str(exc)) from None


# -- the processor ------------------------------------------------------------------------------
class SonarProcessor:
    """Pulse echoes of one ping -> points. Made once per (pulse, rate, options, window length).

    Parameters
    ----------
    pulse : array_like (L,)
        The transmitted pulse, sampled at ``fs_hz``.
    fs_hz : float
    options : SonarOptions
    listen_s : float
        Length of the listening window after each transmit instant, seconds.

    :meth:`process` takes one window of receiver samples, sensor order
    (column k feeds sensor k), starting at the sample at or just before the
    transmit instant.
    """

    def __init__(self, pulse: ArrayLike, fs_hz: float, options: SonarOptions, listen_s: float) -> None:
        o = options
        g = o.geometry
        if not isinstance(g, ArrayGeometry):
            raise SonarError(f"geometry must be an ArrayGeometry (solver.load_array('tetra:0.5')); got {g!r}")
        if g.n_sensors < 4:
            raise SonarError(f"the sonar needs four receivers (a 3-D array); this array has {g.n_sensors}")
        g.require_3d()
        self.c = c = solver.check_speed(o.speed_m_s)
        self.fs = fs = check_positive(fs_hz, "fs_hz", "Hz")
        self.pulse = p = np.ascontiguousarray(pulse, dtype=np.float64)
        if p.ndim != 1 or p.size < 2 or not np.all(np.isfinite(p)) or not np.any(p):
            raise SonarError("the pulse must be one channel of at least 2 finite, not all zero, samples")
        if o.cfar not in dsp.CFAR_MODES:
            raise SonarError(f"unknown CFAR mode {o.cfar!r}; choose one of {', '.join(dsp.CFAR_MODES)}")
        if not (0.0 < float(o.pfa) < 1.0):
            raise SonarError(f"pfa must be a probability in (0, 1); got {o.pfa!r}")
        self.options = o
        self.geometry = g
        self.check = check_pulse(p, fs, g, c)
        self.q = _tx(g, o.transmitter_m)
        self.width_s = self.check.compressed_s
        self.width_n = max(1.0, self.width_s * fs)
        reach = float(np.max(np.linalg.norm(g.positions_m - self.q, axis=1)))
        self.reach_m = reach
        if o.blank_s is None:
            self.blank_s = p.size / fs + reach / c + 2.0 * self.width_s
        else:
            b = float(o.blank_s)
            if not (math.isfinite(b) and b >= 0):
                raise SonarError(f"--blank-s must be a finite non-negative number of seconds; got {o.blank_s!r}")
            self.blank_s = b
        if o.max_range_m is not None:
            self.max_delay_s = (2.0 * check_positive(o.max_range_m, "--max-range-m", "metres") + reach) / c
        else:
            self.max_delay_s = math.inf
        self.listen_s = check_positive(listen_s, "listening window", "s")
        self.n = int(math.ceil(self.listen_s * fs)) + 1
        if p.size > self.n:
            raise SonarError(
                f"the pulse ({p.size} samples, {p.size / fs:g} s) is longer than the listening window "
                f"({self.n} samples, {self.listen_s:g} s); shorten the pulse or listen longer"
            )
        self.mf = dsp.MatchedFilter(p, self.n)
        self.acf = dsp.autocorrelation_envelope(p)
        self.fc_norm = dsp.center_frequency_hz(p, fs) / fs
        self.n_train = max(4, int(math.ceil(o.train_widths * self.width_n)))
        self.n_guard = max(1, int(math.ceil(o.guard_widths * self.width_n)))
        self.margin_s = 2.0 / fs + 0.25 * self.width_s
        pos = g.positions_m
        self.bound_s = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1) / c + self.margin_s
        self.pinv = np.linalg.pinv(g.centred_m)  # (3, M)
        self.residual_tol_m = (float(o.residual_tol_m) if o.residual_tol_m is not None
                               else max(4.0 * c / fs, 0.5 * c * self.width_s))
        self.sidelobe_factor = 10.0 ** (float(o.sidelobe_margin_db) / 20.0)
        self.floor_factor = 10.0 ** (-float(o.dynamic_range_db) / 10.0)
        self._lags = np.arange(self.n)

    # -- steps ----------------------------------------------------------------------------------
    def _valid(self, frac: float, n_data: int) -> NDArray[np.bool_]:
        tau = (self._lags - frac) / self.fs
        return (tau >= self.blank_s) & (tau <= self.max_delay_s) & (self._lags < n_data)

    def detect(self, window: ArrayLike, frac: float = 0.0, n_data: int | None = None):
        """Per receiver: sorted arrival times (s after the transmit instant) and amplitudes of the echoes."""
        x = np.asarray(window, dtype=np.float64)
        m = self.geometry.n_sensors
        if x.ndim != 2 or x.shape[1] != m:
            raise SonarError(f"a ping window must have shape (n, {m}); got {x.shape}")
        nd = x.shape[0] if n_data is None else int(n_data)
        if x.shape[0] < self.n:
            x = np.vstack([x, np.zeros((self.n - x.shape[0], m))])
        elif x.shape[0] > self.n:
            x = x[: self.n]
        z = self.mf(dsp.remove_dc(x))
        env = np.abs(z)
        pw = env * env
        valid = self._valid(frac, nd)
        if not np.any(valid):
            return [np.zeros(0)] * m, [np.zeros(0)] * m
        pv = pw[valid]
        noise = np.median(pv, axis=0) / math.log(2.0)  # mean of exponential noise from its median
        floor = np.maximum(-math.log(self.options.pfa) * noise, self.floor_factor * pv.max(axis=0))
        thr = dsp.cfar_threshold(pw, self.n_train, self.n_guard, pfa=self.options.pfa, mode=self.options.cfar,
                                 valid=np.broadcast_to(valid[:, None], pw.shape),
                                 cells_per_independent=self.width_n, censor_passes=self.options.censor_passes)
        thr = np.maximum(thr, floor[None, :])
        dist = max(1, int(round(self.width_n)))
        idx_all, ch_all = [], []
        for k in range(m):
            e = np.where(valid, env[:, k], 0.0)
            pk, _ = find_peaks(e, height=np.sqrt(thr[:, k]), distance=dist)
            idx_all.append(pk)
            ch_all.append(np.full(pk.size, k))
        idx = np.concatenate(idx_all)
        ch = np.concatenate(ch_all)
        pos, height = dsp.refine_peaks(z, idx, ch, center_cycles_per_sample=self.fc_norm)
        times, amps = [], []
        for k in range(m):
            sel = ch == k
            t_k, a_k = self._drop_sidelobes(pos[sel], height[sel])
            order = np.argsort(t_k)
            times.append((t_k[order] - frac) / self.fs)
            amps.append(a_k[order])
        return times, amps

    def _drop_sidelobes(self, pos, h):
        """Drop peaks that a stronger kept peak's range sidelobes explain (greedy, strongest first)."""
        if pos.size < 2:
            return pos, h
        order = np.argsort(-h)
        pos, h = pos[order], h[order]
        L = self.acf.size
        dl = np.abs(pos[:, None] - pos[None, :])
        level = h[None, :] * np.interp(np.minimum(dl, L - 1), np.arange(L), self.acf)
        # explained[j, i]: peak j is within the sidelobes of the stronger peak i
        explained = (h[:, None] <= self.sidelobe_factor * level) & (dl < L - 1)
        explained &= np.tri(pos.size, k=-1, dtype=bool)
        if not explained.any():
            return pos, h
        keep = np.ones(pos.size, dtype=bool)
        for j in np.flatnonzero(explained.any(axis=1)):
            if explained[j, :j][keep[:j]].any():
                keep[j] = False
        return pos[keep], h[keep]

    def associate(self, times, amps) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """One arrival per receiver for each echo: (G, M) times and amplitudes."""
        m = len(times)
        used = [np.zeros(t.size, dtype=bool) for t in times]
        seeds = sorted(((float(a), k, i) for k in range(m) for i, a in enumerate(amps[k])), reverse=True)
        groups_t, groups_a = [], []
        B = self.bound_s
        for _, k0, i0 in seeds:
            if used[k0][i0]:
                continue
            t0 = times[k0][i0]
            cands = []
            for k in range(m):
                if k == k0:
                    cands.append([i0])
                    continue
                lo = int(np.searchsorted(times[k], t0 - B[k0, k], "left"))
                hi = int(np.searchsorted(times[k], t0 + B[k0, k], "right"))
                idx = [j for j in range(lo, hi) if not used[k][j]]
                if not idx:
                    break
                if len(idx) > 4:  # keep the strongest few; the product stays small
                    idx = sorted(idx, key=amps[k].__getitem__, reverse=True)[:4]  # stable: ties keep their order
                cands.append(idx)
            else:
                best, best_score = None, math.inf
                for combo in itertools.product(*cands):
                    t = np.array([times[k][j] for k, j in enumerate(combo)])
                    if np.any(np.abs(t[:, None] - t[None, :]) > B):
                        continue
                    r = self.c * (t - t.mean())
                    score = abs(float(np.linalg.norm(self.pinv @ r)) - 1.0)
                    if score < best_score:
                        best, best_score = combo, score
                if best is None:
                    continue
                for k, j in enumerate(best):
                    used[k][j] = True
                groups_t.append([times[k][j] for k, j in enumerate(best)])
                groups_a.append([amps[k][j] for k, j in enumerate(best)])
        if not groups_t:
            return np.zeros((0, m)), np.zeros((0, m))
        return np.array(groups_t), np.array(groups_a)

    def process(self, window: ArrayLike, transmit_s: float = 0.0, *, frac: float = 0.0,
                n_data: int | None = None, ping: int = 0) -> tuple[PointMap, tuple[int, ...]]:
        """Points of one ping, and the number of detections per receiver.

        Parameters
        ----------
        window : array_like (n, M)
            Receiver samples in sensor order; sample 0 is ``frac`` samples
            before the transmit instant (0 <= frac < 1).
        transmit_s : float
            Capture time of the transmit instant (for ``time_s``).
        n_data : int, optional
            How many rows of ``window`` are real samples (the rest padding).
        """
        times, amps = self.detect(window, frac, n_data)
        det = tuple(int(t.size) for t in times)
        T, A = self.associate(times, amps)
        m = self.geometry.n_sensors
        if T.shape[0] == 0:
            return PointMap.empty(m), det
        pts, res = solve_round_trip(T, self.geometry, self.c, transmitter_m=self.q,
                                    method=self.options.method)  # type: ignore[arg-type]
        ok = np.all(np.isfinite(pts), axis=1) & (res <= self.residual_tol_m)
        pts, res, T, A = pts[ok], res[ok], T[ok], A[ok]
        v = pts - self.q
        rng = np.linalg.norm(v, axis=1)
        az = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360.0
        el = np.degrees(np.arcsin(np.clip(v[:, 2] / np.maximum(rng, 1e-300), -1.0, 1.0)))
        strength = 20.0 * np.log10(np.maximum(A.mean(axis=1), 1e-300))
        pm = PointMap(pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy(), rng, az, el, strength,
                      transmit_s + T.mean(axis=1), np.full(rng.size, int(ping), dtype=np.int64), T, res)
        return pm, det


# -- captures ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Plan:
    listen_s: float
    pings: list[tuple[int, float, int, float]] = field(default_factory=list)  # index, t_tx, start, frac
    warnings: list[str] = field(default_factory=list)


def _plan(n_frames: int, fs: float, pulse: NDArray, options: SonarOptions) -> _Plan:
    o = options
    c = solver.check_speed(o.speed_m_s)
    if n_frames <= 0:
        raise SonarError("the capture holds no samples")
    dur = n_frames / fs
    t0 = float(o.t0_s)
    if not (math.isfinite(t0) and 0 <= t0 < dur):
        raise SonarError(f"--t0-s {o.t0_s!r} is outside the capture (0 .. {dur:g} s)")
    L = pulse.size / fs
    if pulse.size > n_frames - int(math.floor(t0 * fs)):
        raise SonarError(
            f"the pulse ({pulse.size} samples, {L:g} s) is longer than the capture after the transmit instant "
            f"({n_frames - int(math.floor(t0 * fs))} samples, {dur - t0:g} s); give the right pulse or a longer "
            "capture"
        )
    warnings: list[str] = []
    g = o.geometry
    q = _tx(g, o.transmitter_m)
    reach = float(np.max(np.linalg.norm(g.positions_m - q, axis=1)))
    width = dsp.compressed_width_s(pulse, fs)
    if o.max_range_m is not None:
        need = (2.0 * check_positive(o.max_range_m, "--max-range-m", "metres") + reach) / c + L + 4.0 * width
    else:
        need = math.inf
    if o.period_s is not None:
        T = check_positive(o.period_s, "--period-s", "s")
        if T <= L:
            raise SonarError(f"--period-s {T:g} s is not longer than the pulse ({L:g} s)")
        if need > T:
            if o.max_range_m is not None:
                warnings.append(
                    f"--max-range-m {o.max_range_m:g} needs {need:g} s of listening but pings come every {T:g} s; "
                    f"echoes beyond about {c * (T - L) / 2:g} m are lost (range ambiguity)")
        listen = min(need, T)
        pings = []
        m = 0
        while True:
            t_tx = t0 + m * T
            start = int(math.floor(t_tx * fs))
            if start + pulse.size > n_frames:
                break
            pings.append((m, t_tx, start, t_tx * fs - start))
            m += 1
    else:
        listen = min(need, dur - t0)
        start = int(math.floor(t0 * fs))
        pings = [(0, t0, start, t0 * fs - start)]
    return _Plan(listen, pings, warnings)


def _select(block: NDArray, geometry: ArrayGeometry, n_channels: int) -> NDArray:
    ch = list(geometry.channels)
    if max(ch) >= n_channels:
        raise SonarError(
            f"capture has {n_channels} channel(s); the array's receivers are on channels {ch} "
            "(a sonar map needs all four receivers)"
        )
    return block[:, ch]


def _result(proc: SonarProcessor, pings: list[PingMap], warnings: list[str], max_range: float) -> SonarResult:
    w = list(warnings)
    if not proc.check.ok:
        w.insert(0, "pulse check: " + proc.check.message)
    min_pulse_blank = proc.pulse.size / proc.fs + proc.reach_m / proc.c
    if proc.blank_s < min_pulse_blank:
        w.append(f"--blank-s {proc.blank_s:g} s is shorter than the direct blast ({min_pulse_blank:g} s: pulse "
                 "plus transit to the receivers); its correlation may show up as echoes")
    pts = PointMap.concatenate([p.points for p in pings], proc.geometry.n_sensors)
    return SonarResult(
        pings=pings, points=pts, check=proc.check, warnings=w, fs_hz=proc.fs, blank_s=proc.blank_s,
        listen_s=proc.listen_s, min_range_m=0.5 * proc.c * proc.blank_s, max_range_m=max_range,
    )


def _check_rate(pulse_fs: float | None, fs: float, label: str) -> None:
    if pulse_fs is not None and abs(float(pulse_fs) - fs) > 1e-9 * fs:
        raise SonarError(
            f"the pulse{label} is sampled at {float(pulse_fs):g} Hz but the capture at {fs:g} Hz; make the pulse "
            f"at the capture's rate (tetraloc pulse ... --fs {fs:g})"
        )


def _max_range(proc: SonarProcessor, listen_s: float) -> float:
    reach_time = min(proc.max_delay_s, listen_s - proc.pulse.size / proc.fs)
    return max(0.0, 0.5 * (proc.c * reach_time - proc.reach_m))


def sonar_capture(
    samples: ArrayLike,
    fs_hz: float,
    pulse: ArrayLike,
    options: SonarOptions,
    *,
    pulse_fs_hz: float | None = None,
) -> SonarResult:
    """Point maps from a capture held in memory (shape (n, C), C >= the array's channels).

    ``pulse_fs_hz``, when given, must equal ``fs_hz`` (the pulse is not resampled).
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 2:
        raise SonarError(f"samples must have shape (n_samples, n_channels); got {x.shape}")
    fs = check_positive(fs_hz, "fs_hz", "Hz")
    _check_rate(pulse_fs_hz, fs, "")
    p = np.ascontiguousarray(pulse, dtype=np.float64)
    plan = _plan(x.shape[0], fs, p, options)
    x = _select(x, options.geometry, x.shape[1])
    proc = SonarProcessor(p, fs, options, plan.listen_s)
    pings = []
    for m, t_tx, start, frac in plan.pings:
        win = x[start:start + proc.n]
        pings.append(_one_ping(proc, win, m, t_tx, frac))
    return _result(proc, pings, plan.warnings, _max_range(proc, plan.listen_s))


def _one_ping(proc: SonarProcessor, win: NDArray, m: int, t_tx: float, frac: float) -> PingMap:
    if not np.all(np.isfinite(win)):
        return PingMap(m, t_tx, (0,) * proc.geometry.n_sensors, PointMap.empty(proc.geometry.n_sensors),
                       "skipped: NaN or infinite samples in the listening window")
    pts, det = proc.process(win, t_tx, frac=frac, n_data=win.shape[0], ping=m)
    return PingMap(m, t_tx, det, pts)


def sonar_file(
    path: str | os.PathLike,
    pulse: ArrayLike | str | os.PathLike,
    options: SonarOptions,
    *,
    pulse_fs_hz: float | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SonarResult:
    """Point maps from a capture file, read one listening window at a time (bounded memory).

    Parameters
    ----------
    path : capture (WAV, FLAC, anything soundfile reads); sample 0 is the transmit instant unless ``t0_s``.
    pulse : array (sampled at the capture's rate; say so with ``pulse_fs_hz``) or a mono sound file.
    options : SonarOptions
    progress : callable(pings_done, pings_total), optional
    """
    from ..files import open_capture

    label = ""
    if isinstance(pulse, (str, os.PathLike)):
        label = f" {os.fspath(pulse)!r}"
        p, pulse_fs_hz = load_pulse(pulse)
    else:
        p = np.ascontiguousarray(pulse, dtype=np.float64)
    f = open_capture(path)
    with f:
        fs = float(f.samplerate)
        _check_rate(pulse_fs_hz, fs, label)
        plan = _plan(f.frames, fs, p, options)
        ch = list(options.geometry.channels)
        if max(ch) >= f.channels:
            raise SonarError(
                f"capture has {f.channels} channel(s); the array's receivers are on channels {ch} "
                "(a sonar map needs all four receivers)"
            )
        proc = SonarProcessor(p, fs, options, plan.listen_s)
        pings = []
        for done, (m, t_tx, start, frac) in enumerate(plan.pings):
            try:
                f.seek(start)
                blk = f.read(min(proc.n, f.frames - start), dtype="float64", always_2d=True)
            except RuntimeError as exc:
                raise SonarError(f"capture {f.name!r}: reading stopped at frame {start}: {exc}") from None
            if blk.shape[0] == 0:
                break
            pings.append(_one_ping(proc, blk[:, ch], m, t_tx, frac))
            if progress:
                progress(done + 1, len(plan.pings))
    return _result(proc, pings, plan.warnings, _max_range(proc, plan.listen_s))
