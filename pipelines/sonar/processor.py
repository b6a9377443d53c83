"""The sonar processor: one ping's receiver samples -> echo points, and whole captures -> point maps.

See :mod:`pipelines.sonar` for the steps (matched filter, blanking, CFAR
detection, association, round-trip solve). :class:`SonarProcessor` is made
once per (pulse, rate, options, window length) and processes one listening
window; :func:`sonar_capture` (samples in memory) and :func:`sonar_file`
(read one window at a time) cut a capture into pings and collect the maps.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.fft as sfft
from numpy.typing import ArrayLike, NDArray
from scipy.signal import find_peaks

from tetraloc import dsp, solver
from tetraloc._validate import check_positive
from tetraloc.errors import InputError
from tetraloc.solver import ArrayGeometry, solve_round_trip

from .errors import SonarError
from .points import PointMap
from .poses import Poses
from .surfaces import Plane, classify_echoes, fit_planes
from .pulses import PulseCheck, check_pulse, load_pulse

__all__ = [
    "CFAR_CHOICES",
    "SonarCfar",
    "SonarOptions",
    "PingMap",
    "SonarResult",
    "SonarProcessor",
    "sonar_capture",
    "sonar_file",
]


#: Detection thresholds: the noise floor alone (``off``), or a CFAR estimator of :func:`dsp.cfar_threshold` on top.
CFAR_CHOICES: tuple[str, ...] = ("off", *dsp.CFAR_MODES)
SonarCfar = Literal["off", "ca", "go", "so"]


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
        False-alarm probability per independent cell of the per-receiver
        detection (noise floor and, if on, CFAR). The detections are only
        candidates: an echo must be found on every receiver with arrivals that
        fit the round-trip geometry, which is what keeps noise out of the map.
    cfar : {"off", "ca", "go", "so"}
        ``off`` (default): the threshold is ``-ln(pfa)`` times the channel's
        noise power (from its median). A CFAR estimator
        (:func:`dsp.cfar_threshold`) on top adapts to clutter, but in a room
        or tank its training cells hold the other walls' echoes, which then
        mask each other.
    train_widths, guard_widths : float
        CFAR training and guard cells on each side, in compressed widths.
    dynamic_range_db : float
        Detections no weaker than this below the strongest echo of the channel.
    censor_passes : int
        Excision passes of the CFAR (:func:`dsp.cfar_threshold`): detected
        echoes leave the training cells, so walls and close targets do not
        mask each other.
    sidelobe_margin_db : float
        With ``resolve=False``: a peak is kept only if it exceeds the range
        sidelobe of every stronger peak at its lag by more than this.
    method : {"farfield", "exact", "simplex"}
        Solver for the starting direction (the final point is the exact
        round-trip solve in every case).
    transmitter_m : 3 floats, optional
        Transmitter position in the array frame (default: the array centroid).
    residual_tol_m : float, optional
        Largest RMS round-trip residual of an accepted echo, metres (default:
        a quarter of the compressed pulse in space, ``c * width / 4``).
    poses : Poses, optional
        The array's pose at each ping (:func:`load_poses`): points and
        directions are then in the world frame, all pings in one map.
    resolve : bool
        True (default): echoes on each receiver by successive subtraction of
        the compressed pulse (:meth:`SonarProcessor.detect`); False: local
        maxima of the envelope, less those that a stronger peak's range
        sidelobes explain (faster; echoes closer than about a pulse length
        mask each other).
    """

    geometry: ArrayGeometry
    speed_m_s: float
    blank_s: float | None = None
    max_range_m: float | None = None
    t0_s: float = 0.0
    period_s: float | None = None
    pfa: float = 1e-6
    cfar: SonarCfar = "off"
    train_widths: float = 16.0
    guard_widths: float = 2.0
    dynamic_range_db: float = 60.0
    sidelobe_margin_db: float = 6.0
    censor_passes: int = 1
    method: str = "farfield"
    transmitter_m: tuple[float, float, float] | None = None
    residual_tol_m: float | None = None
    poses: Poses | None = None
    resolve: bool = True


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
    _frame: str = "array"

    @property
    def frame(self) -> str:
        """``world`` when poses placed the pings, else ``array``."""
        return self._frame

    def planes(self, *, include_multipath: bool = False, **kwargs) -> list[Plane]:
        """Planes fitted to the combined map (:func:`fit_planes`); multipath echoes never make a plane."""
        return fit_planes(self.points if include_multipath else self.points.surface_map(), **kwargs)

    def to_dict(self) -> dict:
        return {
            "frame": self.frame,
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


def _shifted_acf(pulse: NDArray[np.float64], steps: int) -> tuple[int, NDArray[np.complex128]]:
    """Analytic autocorrelation of the pulse (peak 1) at lags -L..L shifted by 0, 1/steps, .., 1 sample."""
    L = pulse.size
    nf = int(sfft.next_fast_len(4 * L + 4))
    P = sfft.fft(pulse, nf)
    H = (P * np.conj(P)).real / float(np.dot(pulse, pulse))
    H[1:(nf + 1) // 2] *= 2.0
    H[(nf + 1) // 2:] = 0.0
    if nf % 2 == 0:
        H[nf // 2] = (P[nf // 2] * np.conj(P[nf // 2])).real / float(np.dot(pulse, pulse))
    f = sfft.fftfreq(nf)
    tab = np.empty((steps + 1, 2 * L + 1), dtype=np.complex128)
    for s in range(steps + 1):
        a = sfft.ifft(H * np.exp(-2j * np.pi * f * (s / steps)))
        tab[s] = np.concatenate([a[nf - L:], a[:L + 1]])
    return L, tab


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
        if o.cfar not in CFAR_CHOICES:
            raise SonarError(f"unknown CFAR mode {o.cfar!r}; choose one of {', '.join(CFAR_CHOICES)}")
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
                               else 0.25 * c * self.width_s)
        self.max_candidates = 50_000
        self.max_pack = 3_000
        self.share_cost = 0.3
        self.point_factor = 4.0
        self.max_share = 1
        self.max_echoes = 400
        self.clean_sweeps = 2
        # what a subtraction leaves of an echo (the pulse as received is never exactly the template):
        # nothing weaker than this beside a subtracted echo is taken for an echo
        self.clean_floor = 10.0 ** (-14.0 / 20.0)
        self._tab_steps = 32
        self._tab_half, self._tab = _shifted_acf(p, self._tab_steps)
        self._fit_half = max(1, int(math.ceil(0.5 * self.width_n)))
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
        if self.options.cfar == "off":
            thr = np.broadcast_to(floor[None, :], pw.shape)
        else:
            thr = dsp.cfar_threshold(pw, self.n_train, self.n_guard, pfa=self.options.pfa, mode=self.options.cfar,
                                     valid=np.broadcast_to(valid[:, None], pw.shape),
                                     cells_per_independent=self.width_n, censor_passes=self.options.censor_passes)
            thr = np.maximum(thr, floor[None, :])
        times, amps = [], []
        if self.options.resolve:
            for k in range(m):
                t_k, a_k = self._clean(z[:, k], valid, np.sqrt(thr[:, k]), nd - self.pulse.size)
                order = np.argsort(t_k)
                times.append((t_k[order] - frac) / self.fs)
                amps.append(a_k[order])
            return times, amps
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
        for k in range(m):
            sel = ch == k
            t_k, a_k = self._drop_sidelobes(pos[sel], height[sel])
            order = np.argsort(t_k)
            times.append((t_k[order] - frac) / self.fs)
            amps.append(a_k[order])
        return times, amps

    def _template(self, tau: float) -> tuple[int, NDArray[np.complex128]]:
        """First lag and values of a unit echo's analytic correlation arriving at fractional sample ``tau``."""
        n0 = int(math.floor(tau))
        u = (tau - n0) * self._tab_steps
        s0 = min(int(u), self._tab_steps - 1)
        a = u - s0
        return n0 - self._tab_half, (1.0 - a) * self._tab[s0] + a * self._tab[s0 + 1]

    def _subtract(self, r: NDArray[np.complex128], tau: float, h: complex, sign: float = -1.0) -> None:
        lo, tpl = self._template(tau)
        a, b = max(lo, 0), min(lo + tpl.size, r.size)
        if b > a:
            r[a:b] += sign * h * tpl[a - lo:b - lo]

    def _fit_one(self, r: NDArray[np.complex128], n0: int) -> tuple[float, complex]:
        """Sub-sample time and complex amplitude of the echo whose envelope peaks near sample ``n0`` of ``r``."""
        pos, _ = dsp.refine_peaks(r[:, None], [n0], [0], center_cycles_per_sample=self.fc_norm)
        tau = float(pos[0])
        lo, tpl = self._template(tau)
        w = self._fit_half
        c = int(round(tau)) - lo
        seg_lo, seg_hi = max(c - w, 0, -lo), min(c + w + 1, tpl.size, r.size - lo)
        t = tpl[seg_lo:seg_hi]
        h = complex(np.vdot(t, r[lo + seg_lo:lo + seg_hi]) / max(float(np.vdot(t, t).real), 1e-300))
        return tau, h

    def _clean(self, z: NDArray[np.complex128], valid: NDArray[np.bool_], thr: NDArray[np.float64], n_full: int):
        """Echoes of one receiver by successive subtraction (CLEAN) of the compressed pulse.

        The strongest envelope peak above ``thr`` (and above ``clean_floor`` times any echo already
        subtracted within the pulse length of it) is timed (:func:`dsp.refine_peaks`), its complex
        amplitude fitted on the main lobe, and the whole compressed pulse (main lobe and range
        sidelobes, at that fractional delay) subtracted; repeated until no peak is left. Then every
        echo is timed again with all the others subtracted, so that two echoes closer than the
        pulse's resolution do not pull each other's peaks. Sidelobes never become detections, and
        an echo hidden beside a stronger one is found once that one is removed. Echoes that the
        end of the data cuts (after lag ``n_full``) do not match the template: there, what is left
        gives at most one echo per pulse length, at its envelope peak.
        """
        r = z.copy()
        e_valid = valid.copy()
        tail = valid.copy()
        e_valid[max(n_full, 0):] = False
        tail[:max(n_full, 0)] = False
        lim = np.array(thr, dtype=np.float64)
        L = self._tab_half
        taus: list[float] = []
        hs: list[complex] = []
        for _ in range(self.max_echoes):
            e = np.where(e_valid, np.abs(r), 0.0)
            n0 = int(np.argmax(e))
            if e[n0] <= lim[n0]:
                break
            tau, h = self._fit_one(r, n0)
            if not math.isfinite(tau) or abs(h) == 0:
                e_valid[n0] = False
                continue
            self._subtract(r, tau, h)
            c = int(round(tau))
            seg = lim[max(0, c - L):c + L + 1]
            np.maximum(seg, self.clean_floor * abs(h), out=seg)
            j = next((i for i, t in enumerate(taus) if abs(t - tau) < 0.5), None)
            if j is not None:  # the remainder of an echo already taken: one echo
                self._subtract(r, taus[j], hs[j], +1.0)
                self._subtract(r, tau, h, +1.0)
                tau2, h2 = self._fit_one(r, int(round(taus[j])))
                self._subtract(r, tau2, h2)
                taus[j], hs[j] = tau2, h2
                e_valid[max(0, int(round(tau2)) - 1):int(round(tau2)) + 2] = False
                continue
            taus.append(tau)
            hs.append(h)
        for _ in range(self.clean_sweeps):
            for i in np.argsort(-np.abs(np.array(hs))):
                self._subtract(r, taus[i], hs[i], +1.0)
                n0 = int(np.clip(round(taus[i]), 0, r.size - 1))
                tau, h = self._fit_one(r, n0)
                if math.isfinite(tau) and abs(tau - taus[i]) < 0.5 * self.width_n + 1.0:
                    taus[i], hs[i] = tau, h
                self._subtract(r, taus[i], hs[i])
        amps = [abs(h) for h in hs]
        if np.any(tail):
            e = np.where(tail, np.abs(r), 0.0)
            pk, _ = find_peaks(e, height=lim, distance=max(1, self.pulse.size))
            if pk.size:
                pos, hgt = dsp.refine_peaks(r[:, None], pk, np.zeros(pk.size, dtype=np.int64),
                                            center_cycles_per_sample=self.fc_norm)
                taus += [float(v) for v in pos]
                amps += [float(v) for v in hgt]
        if not taus:
            return np.zeros(0), np.zeros(0)
        return np.array(taus), np.array(amps)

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

    def candidates(self, times) -> NDArray[np.int64] | None:
        """Every combination of one detection per receiver that obeys the pairwise transit bounds: (N, M) indices.

        None when there would be more than ``max_candidates`` of them.

        Built receiver by receiver: a partial combination admits on receiver k
        only the detections inside the intersection of its members' windows
        ``t_i +- bound[i, k]``, so the result is exactly the set of admissible
        combinations, however the echoes of different reflectors interleave.
        """
        m = len(times)
        B = self.bound_s
        cur = np.arange(times[0].size, dtype=np.int64)[:, None]
        for k in range(1, m):
            tk = times[k]
            if cur.shape[0] == 0 or tk.size == 0:
                return np.zeros((0, m), dtype=np.int64)
            tt = np.stack([times[i][cur[:, i]] for i in range(k)], axis=1)  # (P, k)
            lo = np.max(tt - B[:k, k][None, :], axis=1)
            hi = np.min(tt + B[:k, k][None, :], axis=1)
            a = np.searchsorted(tk, lo, "left")
            b = np.searchsorted(tk, hi, "right")
            cnt = np.maximum(b - a, 0)
            if cnt.sum() > self.max_candidates:
                return None
            rep = np.repeat(np.arange(cur.shape[0]), cnt)
            off = np.arange(rep.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
            cur = np.hstack([cur[rep], (a[rep] + off)[:, None]])
        return cur

    def associate(self, times, amps):
        """Echoes of one ping from the per-receiver detections.

        Every admissible combination (:meth:`candidates`) is solved on both
        echo models (a flat surface's mirror image, a point reflector;
        :func:`solver.solve_round_trip`) and kept while the mirror model's RMS
        residual, or four times the point model's, is within
        ``residual_tol_m``. The kept combinations compete in a weighted set
        packing (:meth:`_select`): an echo is the one explanation of its four
        arrivals, and a combination that mixes the arrivals of two reflectors
        (a point that is neither) must fit the round-trip geometry to the
        timing noise to compete at all, and loses to the two true echoes whose
        detections it would take. A detection serves a second echo only where
        the two echoes coincide on that receiver.

        Returns
        -------
        T, A : (G, M) arrival times (s) and amplitudes
        points : (G, 3) reflection points (array frame, m)
        residual : (G,) RMS residual of the chosen model, m
        mirror : (G,) bool, True where the flat-surface (mirror) model fits better
        """
        m = len(times)
        empty = (np.zeros((0, m)), np.zeros((0, m)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=bool))
        idx = self.candidates(times)
        while idx is None:  # too dense (a wrong pulse, clutter): keep the stronger detections
            keep = [np.sort(np.argsort(-a, kind="stable")[: max(1, int(0.8 * a.size))]) for a in amps]
            times = [t[k] for t, k in zip(times, keep, strict=True)]
            amps = [a[k] for a, k in zip(amps, keep, strict=True)]
            idx = self.candidates(times)
        if idx.shape[0] == 0:
            return empty
        T = np.stack([times[k][idx[:, k]] for k in range(m)], axis=1)
        A = np.stack([amps[k][idx[:, k]] for k in range(m)], axis=1)
        kw = dict(transmitter_m=self.q, method=self.options.method)
        p_m, r_m = solve_round_trip(T, self.geometry, self.c, model="mirror", **kw)  # type: ignore[arg-type]
        p_p, r_p = solve_round_trip(T, self.geometry, self.c, model="point", **kw)  # type: ignore[arg-type]
        r_m = np.where(np.isfinite(r_m), r_m, np.inf)
        r_p = np.where(np.isfinite(r_p), r_p, np.inf)
        # the point model must fit four times closer: with two models a combination that mixes two
        # echoes would pass twice as often, and walls (the mirror model) are what rooms and tanks hold
        mirror = r_m <= self.point_factor * r_p
        res = np.where(mirror, r_m, self.point_factor * r_p)
        pts = np.where(mirror[:, None], p_m, p_p)
        ok = np.flatnonzero(res <= self.residual_tol_m)
        if ok.size == 0:
            return empty
        pick = self._select(idx[ok], res[ok], [t.size for t in times])
        pick_a = ok[pick]
        return T[pick_a], A[pick_a], pts[pick_a], res[pick_a], mirror[pick_a]

    def _select(self, idx: NDArray[np.int64], res: NDArray[np.float64], sizes: list[int]) -> NDArray[np.int64]:
        """The set of combinations that explains the detections best: a weighted set packing.

        Each combination is worth ``1 - residual / tol``; a detection
        serves at most one combination, or two at a cost of ``share_cost``
        (two echoes that coincide on one receiver leave one peak there). Each
        group of combinations linked by shared detections is packed exactly as
        a small integer programme (:meth:`_pack`).
        """
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        g, m = idx.shape
        w = 1.0 - res / self.residual_tol_m
        base = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        det = (idx + base[None, :]).ravel()  # global detection ids, row-major (g, m)
        uniq, col = np.unique(det, return_inverse=True)
        d = uniq.size
        inc = coo_matrix((np.ones(g * m), (np.repeat(np.arange(g), m), col)), shape=(g, d)).tocsr()
        # combinations that share no detection with another are taken as they are; each group of
        # combinations linked through shared detections is one small packing problem
        graph = coo_matrix((np.ones(g * m), (np.repeat(np.arange(g), m), g + col)), shape=(g + d, g + d))
        _, lab_all = connected_components(graph, directed=False)
        lab = lab_all[:g]
        picks = []
        for mem in np.split(np.argsort(lab, kind="stable"), np.flatnonzero(np.diff(np.sort(lab))) + 1):
            if mem.size == 0:
                continue
            if mem.size == 1:
                picks.append(mem)
                continue
            picks.append(mem[self._pack(inc[mem], w[mem], res[mem])])
        return np.sort(np.concatenate(picks)) if picks else np.zeros(0, dtype=np.int64)

    def _pack(self, inc, w, res) -> NDArray[np.int64]:
        """Exact weighted packing of one group: every subset of a small group at once, else an integer
        programme (HiGHS through :func:`scipy.optimize.milp`, a quarter second at most); greedy if that fails."""
        from scipy.optimize import Bounds, LinearConstraint, milp
        from scipy.sparse import coo_matrix, hstack, identity, vstack

        keep = np.asarray(inc.sum(axis=0)).ravel() > 0
        inc = inc[:, keep]
        g, d = inc.shape
        if g > self.max_pack:
            return self._greedy(inc, res)
        # two echoes may coincide on one receiver, never on two: combinations sharing two or more
        # detections exclude each other
        ov = (inc @ inc.T).tocoo()
        two = (ov.data >= 2) & (ov.row < ov.col)
        if g <= 12:  # small: every subset, at once
            sub = ((np.arange(1 << g)[:, None] >> np.arange(g)[None, :]) & 1).astype(np.float64)
            use = np.asarray(inc.T @ sub.T).T  # (S, d) how many chosen combinations use each detection
            ok = np.all(use <= 2.0, axis=1)
            for a, b in zip(ov.row[two], ov.col[two], strict=True):
                ok &= ~((sub[:, a] > 0) & (sub[:, b] > 0))
            val = sub @ w - self.share_cost * np.maximum(use - 1.0, 0.0).sum(axis=1)
            val[~ok] = -np.inf
            return np.flatnonzero(sub[int(np.argmax(val))] > 0)
        A = hstack([inc.T, -identity(d)]).tocsr()
        if np.any(two):
            k = int(two.sum())
            pr = coo_matrix((np.ones(2 * k), (np.repeat(np.arange(k), 2),
                                               np.column_stack([ov.row[two], ov.col[two]]).ravel())),
                            shape=(k, g + d))
            A = vstack([A, pr]).tocsr()
        cost = np.concatenate([-w, np.full(d, self.share_cost)])
        try:
            r = milp(cost, constraints=LinearConstraint(A, -np.inf, 1.0), integrality=np.ones(g + d),
                     bounds=Bounds(0.0, np.concatenate([np.ones(g), np.full(d, float(self.max_share))])),
                     options={"time_limit": 0.25})
            if r.x is not None:
                return np.flatnonzero(r.x[:g] > 0.5)
        except (ValueError, RuntimeError):  # pragma: no cover - a solver failure
            pass
        return self._greedy(inc, res)

    @staticmethod
    def _greedy(inc, res) -> NDArray[np.int64]:
        """Smallest residual first, each combination only if its detections are still free."""
        det = inc.tocsr()
        order = np.argsort(res, kind="stable")
        used: set[int] = set()
        pick = []
        for j in order:
            ids = set(det[j].indices.tolist())
            if not ids & used:
                pick.append(j)
                used |= ids
        return np.array(pick, dtype=np.int64)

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
        T, A, pts, res, mirror = self.associate(times, amps)
        m = self.geometry.n_sensors
        if T.shape[0] == 0:
            return PointMap.empty(m), det
        v = pts - self.q
        rng = np.linalg.norm(v, axis=1)
        az = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360.0
        el = np.degrees(np.arcsin(np.clip(v[:, 2] / np.maximum(rng, 1e-300), -1.0, 1.0)))
        strength = 20.0 * np.log10(np.maximum(A.mean(axis=1), 1e-300))
        u = v / np.maximum(rng, 1e-300)[:, None]
        kind, sur = classify_echoes(pts, mirror, self.q)
        pm = PointMap(pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy(), rng, az, el, strength,
                      transmit_s + T.mean(axis=1), np.full(rng.size, int(ping), dtype=np.int64), T, res,
                      dir_x=u[:, 0], dir_y=u[:, 1], dir_z=u[:, 2], kind=kind, surfaces=sur)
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
        _frame="world" if proc.options.poses is not None else "array",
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
    if proc.options.poses is not None:
        R, pos = proc.options.poses.at(t_tx)
        pts = pts.transformed(R, pos)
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
