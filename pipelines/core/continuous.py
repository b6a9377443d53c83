"""The continuous estimator: one estimate per analysis block of a continuous source.

Each block: the channels' health, the band where the signal is (from the GCC's
own spectrum), GCC on all pairs of the sensors used with the four channels' pair
peaks chosen jointly (docs/method.md section 8.9: in a reverberant room a pair's
largest peak is often a reflection's), a detection test (the mean
GCC peak against the level independent noise exceeds with probability ``pfa``,
:func:`tetraloc.dsp.peak_threshold`), least-squares fusion and the solver -- once
for every block that is complete, their rows stacked -- and a test that the delays
fit one direction (a diffuse field's do not).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sfft

from tetraloc import dsp

from .buffer import SampleBuffer
from .options import Estimate
from .squelch import BlockSquelch
from .shared import (
    CoreSetup,
    SphereRefiner,
    angle_between_deg,
    assess_channels,
    batch_rows,
    condition,
    consistency_factor,
    fill_full,
    gcc_channel_sigma_s,
    gcc_lag_speed,
    mean_of_few,
    near_field,
    offset_spread_s,
    solve,
    solve_full,
)

__all__ = ["ContinuousEstimator", "MIN_CONSISTENCY", "FALLBACK_PFA", "ONSET_DB", "CYCLE_AMBIGUOUS_MARGIN"]

#: Least far-field consistency (docs/method.md section 7.1) of a located block's delays.
#: A source gives about 1 (a near one within its curvature, ~R / r); a diffuse field,
#: coherent at low frequencies, peaks every pair near lag 0, which fits no direction
#: (consistency near 0), and so do several sources of similar strength.
MIN_CONSISTENCY = 0.5

#: How the reason of a block that failed the detection test begins (the blocks the fallback
#: window is tried on; the other "no source" reasons -- silence, dead channels -- are not retried).
NO_COHERENT_SOURCE = "no coherent source"
#: How the reason of a block whose delays fit no single direction begins (far-field consistency
#: below MIN_CONSISTENCY; such a block is tried on its fallback and onset windows too).
NO_SINGLE_DIRECTION = "the delays fit no single direction"
#: Blocks whose mean GCC peak is below this have their pair peaks checked against the plane-wave
#: steered response (dsp.steered_lobe_check); stronger blocks are left alone (their GCC lobe is clear).
LOBE_CHECK_PEAK = 0.5
#: Flag of an estimate whose pair peaks were chosen again at the steered response's maximum.
LOBE_RESOLVED = "lobe_resolved"

#: Radio whole cycles (docs/method.md section 14.5): a pick whose runner-up scores less than this
#: much worse (chi-square units: the runner-up's likelihood above about 0.12) is not unique.
CYCLE_AMBIGUOUS_MARGIN = 4.0
#: The least tolerance on the far-field consistency of the right cycles, beyond the phase noise's:
#: sensor positions known to about this fraction of the array's size.
CYCLE_CONSISTENCY_FLOOR = 3e-4
#: Whole-cycle tracking: the direction of the last unique pick is a prior of this width (degrees),
#: widened by this rate (degrees per second since that pick), for at most this long (seconds).
CYCLE_TRACK_SIGMA_DEG = 3.0
CYCLE_TRACK_RATE_DEG_S = 30.0
CYCLE_TRACK_MAX_S = 5.0

#: The fallback window's test (``fallback_s``) runs at this fraction of ``pfa``, so that a
#: block's chances together pass noise alone in at most 1.2 ``pfa`` of blocks (the block, and two
#: fallback windows at 0.1 ``pfa`` each).
FALLBACK_PFA = 0.1
#: A block whose fallback window finds no source either is tried on a window this many times as
#: long, if the block is active (:data:`ACTIVE_DB`).
FALLBACK_WIDEN = 2.0
#: A block is *active* when its energy is this far (dB) above the least of the whole blocks in its
#: widened fallback window: a sound started within the window. A stationary diffuse field's block
#: energies stay within 2.7 dB of each other over 0.8 s (48 captures of the room bench's diffuse
#: fields); a talker's voiced blocks in a reverberant room stand 6-19 dB above the window's
#: quietest. Only active blocks are tried on the widened window, where the detection test's
#: diffuse-field allowance is too small: diffuse fields passed it in 8 of 1440 blocks.
ACTIVE_DB = 6.0

#: Block fusion (``fuse_s``, docs/method.md section 8.13): an earlier block's channel delays join a
#: block's when their difference's chi-square (the two blocks' delay noise) has at most this upper
#: tail probability's quantile, for (channels - 1) degrees of freedom.
FUSE_GATE_P = 0.01
#: The fused blocks' scatter below this lower-tail quantile of its chi-square (for independent
#: errors) is read as errors correlated from block to block (docs/method.md section 8.13).
FUSE_SCATTER_P = 0.05
#: Flag of an estimate whose delays were averaged with earlier blocks'.
FUSED = "fused"

#: Reverberant tails (``tail_s``, docs/method.md section 8.14): a located block at least this many
#: dB below a block located within ``tail_s`` before it ...
TAIL_DB = 5.0
#: ... whose direction differs from that block's by more than this many times their combined std ...
TAIL_SIGMAS = 5.0
#: ... and by more than this (degrees) holds the louder sound's reflections: "no source".
TAIL_MIN_DEG = 3.0
#: How the reason of such a block begins.
REVERBERANT_TAIL = "reverberant tail"
#: Flag of a block from its own window that agrees with none of the earlier blocks of the last
#: ``fuse_s`` (or answered from a fallback window, which fusion never confirms) while the latest
#: fused (confirmed) estimate within it lies more than :data:`UNCONFIRMED_SIGMAS` combined stds
#: and :data:`TAIL_MIN_DEG` away: a wrong peak or a new source, which one block cannot tell; its
#: std is widened to cover the earlier direction (docs/method.md section 8.15).
UNCONFIRMED = "unconfirmed"
UNCONFIRMED_SIGMAS = 3.0


@functools.lru_cache(maxsize=64)
def _chi2_quantile(dof: int, upper_p: float) -> float:
    """The chi-square value with upper tail probability ``upper_p`` for ``dof`` degrees of freedom."""
    from scipy import special

    return float(special.chdtri(dof, upper_p))


#: Fewest samples of a key-up's gate (``gate_s``) that replace the block's.
GATE_MIN_SAMPLES = 8

#: Onset windows (docs/method.md section 8.11): a rise of the channels' energy this far (dB)
#: over its tracked floor starts a sound whose first milliseconds are direct sound.
ONSET_DB = 12.0
#: Energy envelope step, seconds.
ONSET_ENV_S = 0.002
#: The onset window starts this long before the onset, seconds.
ONSET_PRE_S = 0.002
#: Shortest onset window, seconds.
ONSET_MIN_S = 0.02
#: The detector's noise-floor time constant and its longest trace-back (envelope steps).
_ONSET_NOISE_TAU_S = 0.05
_ONSET_MAX_BACK = 8


class ContinuousEstimator:
    """Analysis blocks of ``block_s`` (absolute multiples of ``block_n`` samples) to estimates.

    Parameters
    ----------
    setup : CoreSetup
    """

    kind = "continuous"

    def __init__(self, setup: CoreSetup):
        self.setup = setup
        self.block_n = max(16, int(round(setup.o.block_s * setup.fs)))
        #: samples of the analysis window that ends each block (``integrate_s``)
        self.window_n = self.block_n if setup.o.integrate_s is None else max(
            self.block_n, int(round(setup.o.integrate_s * setup.fs)))
        #: samples of the longer windows a block without a detected source is tried on, shortest
        #: first (``fallback_s`` and :data:`FALLBACK_WIDEN` times it); the longest of them
        fb = setup.o.fallback_s
        n1 = 0 if fb is None else int(round(fb * setup.fs))
        # (both off where integrate_s is as long as fallback_s; the second is tried only on active
        # blocks, which batch() tells by its place in the list)
        self.fallback_ns = [n1, int(round(FALLBACK_WIDEN * n1))] if n1 > self.window_n else []
        self.fallback_n = max(self.fallback_ns, default=0)
        #: samples over which a block's delays are fused with earlier blocks' (``fuse_s``; 0: off)
        fu = setup.o.fuse_s
        self.fuse_n = 0 if (fu is None or setup.o.integrate_s is not None
                            or setup.o.geometry.is_rigid_sphere) else int(round(fu * setup.fs))
        if self.fuse_n <= self.block_n:
            self.fuse_n = 0
        #: earlier blocks' (end sample, sensors, channel delays, delay noise) for the fusion
        self._fuse_history: list[tuple[int, bytes, list[float], float]] = []
        #: reverberant tails: samples looked back (``tail_s``; 0: off), and the located blocks' (end
        #: sample, block power, unit direction, std in radians) within it
        ta = setup.o.tail_s
        self.tail_n = 0 if ta is None else int(round(ta * setup.fs))
        self._tail_history: list[tuple[int, float, tuple[float, float, float], float]] = []
        #: unconfirmed blocks: this batch's estimates whose delays agreed with none of the earlier
        #: blocks', and the latest fused estimate's (end sample, azimuth, elevation, std in degrees)
        self._lone: list[Estimate] = []
        self._last_fused: tuple[int, float, float, float] | None = None
        #: the power of each window that reached the solver in this batch, by (start, length): taken
        #: while its samples are in cache, for the tail test (the same value as taken there)
        self._window_power: dict[tuple[int, int], float] = {}
        self.next_block = 0
        self.skipped_nonfinite = 0
        self._plans: dict = {}
        self._lags: dict = {}
        self._thresholds: dict = {}
        #: radio whole cycles: per sensor set, (direction, time_s) of the last unique pick (tracking)
        self._cycle_track: dict[bytes, tuple[NDArray, float]] = {}
        #: rigid-sphere arrays: the model fit that replaces the free-field answer
        self.sphere = SphereRefiner(setup) if setup.o.geometry.is_rigid_sphere else None
        #: onset windows: envelope step (samples), next envelope step to scan, detector state, onsets
        self.env_n = max(1, int(round(ONSET_ENV_S * setup.fs)))
        self.onset_pre_n = int(round(ONSET_PRE_S * setup.fs))
        self.onset_min_n = max(16, int(round(ONSET_MIN_S * setup.fs)))
        self._env_next = 0
        self._env_noise: float | None = None
        self._env_rearm = 0
        self._onsets: list[int] = []
        #: ``squelch_db``: a closed block is "no source" before its GCC (docs/method.md section 14.9)
        self.squelch = None if setup.o.squelch_db is None else BlockSquelch(setup, self.block_n)

    def drain(self, buf: SampleBuffer, final: bool) -> list[Estimate]:
        """Estimates of every block complete in ``buf`` (and of the last partial one when ``final``)."""
        blocks = []  # every block complete now: processed as one batch
        n_fed = buf.n_fed
        bn = self.block_n
        extra = self.window_n - bn  # integration: the window reaches back before the block
        keep = max(extra, self.fallback_n - bn, bn + self.onset_pre_n + (_ONSET_MAX_BACK + 2) * self.env_n)
        self._scan_onsets(buf)
        while self.next_block + bn <= n_fed or (final and self.next_block < n_fed):
            a = self.next_block
            b = min(a + bn, n_fed)
            if b - a >= max(16, bn // 4):
                w = max(0, a - extra)
                longer, last = [], w
                for fn in self.fallback_ns:
                    fw = max(0, b - fn)
                    if fw < last:  # longer than the window before it (the capture's start may cut it)
                        longer.append((buf.take(fw, b), fw))
                        last = fw
                blocks.append((buf.take(w, b), w, longer, self._onset_window(buf, a, b)))
            self.next_block = a + bn
        out = self.batch(blocks) if blocks else []
        buf.trim(max(0, self.next_block - keep))
        self._onsets = [o for o in self._onsets if o >= self.next_block - bn]
        return out

    def _scan_onsets(self, buf: SampleBuffer) -> None:
        """Run the onset detector over the envelope steps that are complete in ``buf`` (one of
        look-ahead for its running median); its floor and re-arm time carry over."""
        L = self.env_n
        e1 = buf.n_fed // L  # envelope steps complete
        if e1 - 1 <= self._env_next:
            return
        if np.iscomplexobj(buf.data):  # radio captures: keyed emitters have their own squelch
            self._env_next = e1 - 1
            return
        if self._env_noise is None:  # the floor starts from the first block, however the samples arrive
            if buf.n_fed < self.block_n or buf.start > 0:
                return
            env0 = dsp.block_energy(buf.take(0, self.block_n), L)
            med = np.median(np.stack([env0[:-2], env0[1:-1], env0[2:]]), axis=0) if env0.size >= 3 else env0
            self._env_noise = max(float(np.percentile(med, 25.0)), 1e-300)
        e0 = max(self._env_next - _ONSET_MAX_BACK - 1, -(-buf.start // L))
        if e0 >= e1:
            return
        env = dsp.block_energy(buf.take(e0 * L, e1 * L), L)
        det = dsp.detect_block_onsets(
            env, self.setup.fs, L, start=max(0, self._env_next - e0), stop=e1 - 1 - e0, threshold_db=ONSET_DB,
            noise_tau_s=_ONSET_NOISE_TAU_S, hold_blocks=max(1, int(round(0.05 * self.setup.fs / L))),
            max_back_blocks=_ONSET_MAX_BACK, noise_power=self._env_noise,
            rearm_block=max(0, self._env_rearm - e0))
        self._env_noise = det.noise_power
        self._env_rearm = det.rearm_block + e0
        self._onsets += [(int(j) + e0) * L for j in det.onsets]
        self._env_next = e1 - 1

    def _onset_window(self, buf: SampleBuffer, a: int, b: int):
        """``(samples, start)`` of the onset window for the block ``[a, b)``, or None: from just
        before the latest onset that leaves a window of at least ``onset_min_n`` samples ending
        in the block, one block long at most."""
        best = None
        for o in self._onsets:
            ws = max(buf.start, o - self.onset_pre_n)
            we = min(ws + self.block_n, b)
            if we > a and we - ws >= self.onset_min_n:
                best = (ws, we)
        if best is None:
            return None
        return buf.take(*best), best[0]

    def estimate(self, x: NDArray, start: int) -> Estimate:
        """One analysis block (a batch of one: :meth:`batch`; no fallback window)."""
        return self.batch([(x, start)])[0]

    def batch(self, blocks: list[tuple]) -> list[Estimate]:
        """Estimates of analysis blocks ``(samples, start[, longer[, onset]])``, each on its own.

        ``longer``: None, or a list of ``(samples, start)``, the longer windows ending with the
        block, shortest first, that a block is tried on where its own window finds no source
        or its delays fit no single direction (``fallback_s``; the second window only if the
        block is active, :data:`ACTIVE_DB`); ``onset``: None or ``(samples, start)``, the onset
        window tried after them (docs/method.md sections 8.10 and 8.11).

        Every block goes through the same arithmetic as alone (health, band, GCC,
        fusion); only the solver runs once on the stacked delays of the blocks that
        reach it with the same sensors (its rows are independent), which saves the
        per-call overhead when a reader delivers many blocks at once.
        """
        out: list[Estimate] = []
        pending: dict[tuple[bytes, bool], list] = {}
        integrated: list[Estimate] = []
        onsets: list[Estimate] = []
        #: blocks answered from their own window, to try again where their delays fit no direction
        second: list[tuple[int, tuple]] = []
        for blk in blocks:
            r = self.delays(blk[0], blk[1])
            longer = blk[2] if len(blk) > 2 else None
            onset = blk[3] if len(blk) > 3 else None
            failed = r[1] is None and r[0].reason is not None and r[0].reason.startswith(NO_COHERENT_SOURCE)
            own = r[1] is not None  # answered from the block's own window
            for j, win in enumerate(longer or ()):
                if not failed:
                    break
                if j and not self._active(win[0]):
                    break
                r2 = self.delays(win[0], win[1], pfa=self.setup.o.pfa * FALLBACK_PFA)
                if r2[1] is not None:
                    r, failed = r2, False
                    integrated.append(r2[0])
            if onset is not None and failed:
                # a sound's start is direct sound: its window needs no diffuse-field allowance
                r2 = self.delays(onset[0], onset[1], diffuse=False)
                if r2[1] is not None:
                    r = r2
                    onsets.append(r2[0])
            if own and self.fuse_n and not np.iscomplexobj(blk[0]) and int(r[1].sum()) >= 4:
                r = self._fused(r, blk[1] + blk[0].shape[0])
            if own and (longer or onset is not None):
                second.append((len(out), blk))
            out.append(r[0])
            self._queue(r, blk[0], pending)
        self._solve(pending)
        # A block whose own delays fit no single direction (a reflection as strong as the direct
        # sound in one pair) is tried on its fallback window, then on its onset window, as a block
        # without a detected source is (docs/method.md section 8.10).
        pending = {}
        again: list[tuple[int, Estimate, tuple, tuple | None]] = []
        for i, blk in second:
            if not (out[i].reason or "").startswith(NO_SINGLE_DIRECTION):
                continue
            onset = blk[3] if len(blk) > 3 else None
            passed = False
            for j, win in enumerate(blk[2] if len(blk) > 2 and blk[2] else ()):
                if j and not self._active(win[0]):
                    break
                r2 = self.delays(win[0], win[1], pfa=self.setup.o.pfa * FALLBACK_PFA)
                if r2[1] is not None:  # the first window that passes the test is the one tried
                    again.append((i, r2[0], blk, onset))
                    self._queue(r2, blk[0], pending)
                    passed = True
                    break
            if not passed and onset is not None:
                again.append((i, out[i], blk, onset))
        self._solve(pending)
        pending = {}
        last: list[tuple[int, Estimate]] = []
        for i, est, _, onset in again:
            if est is not out[i] and est.status == "ok":
                out[i] = est
                integrated.append(est)
            elif onset is not None:
                r2 = self.delays(onset[0], onset[1], diffuse=False)
                if r2[1] is not None:
                    last.append((i, r2[0]))
                    self._queue(r2, onset[0], pending)
        self._solve(pending)
        for i, est in last:
            if est.status == "ok":
                out[i] = est
                onsets.append(est)
        for est in integrated:
            if est.status == "ok":
                est.flags = [*est.flags, "integrated"]
        for est in onsets:
            if est.status == "ok":
                est.flags = [*est.flags, "onset"]
        if self.tail_n:
            self._tails(out, blocks)
        if self.fuse_n:
            self._unconfirmed(out)
        return out

    def _unconfirmed(self, out: list[Estimate]) -> None:
        """Widen the std of the located blocks of ``out`` whose delays agreed with none of the earlier
        blocks' (and of those answered from a fallback window) where the latest fused estimate within
        ``fuse_s`` lies far away (:data:`UNCONFIRMED`; docs/method.md section 8.15), in block order.
        A sound's onset window is direct sound: never flagged."""
        lone, self._lone = self._lone, []
        lone_ids = {id(e) for e in lone}  # (``lone`` keeps them alive: no id is reused)
        for est in out:
            if est.status != "ok" or est.mode != "full" or est.azimuth_deg is None or est.elevation_deg is None:
                continue
            end = int(est.samples[1])
            last = self._last_fused
            if (id(est) in lone_ids or "integrated" in est.flags) and last is not None \
                    and end - self.fuse_n < last[0] < end:
                az, el = est.azimuth_deg, est.elevation_deg
                sep = angle_between_deg(az, el, last[1], last[2])
                if sep > max(UNCONFIRMED_SIGMAS * math.hypot(_sphere_std_deg(est), last[3]), TAIL_MIN_DEG):
                    d_az = (last[1] - az + 180.0) % 360.0 - 180.0
                    est.azimuth_std_deg = math.hypot(est.azimuth_std_deg or 0.0, d_az)
                    est.elevation_std_deg = math.hypot(est.elevation_std_deg or 0.0, last[2] - el)
                    est.flags = [*est.flags, UNCONFIRMED]
            if FUSED in est.flags:
                self._last_fused = (end, est.azimuth_deg, est.elevation_deg, _sphere_std_deg(est))

    def _tails(self, out: list[Estimate], blocks: list[tuple]) -> None:
        """Mark "no source" the located blocks of ``out`` that are a louder earlier sound's reverberant
        tail (:data:`TAIL_DB`, :data:`TAIL_SIGMAS`, :data:`TAIL_MIN_DEG`; docs/method.md section 8.14),
        in block order, against the sounds located (this batch's and earlier) that end within the
        estimate's window or ``tail_s`` before it. An onset window's estimate is a sound's start, direct
        sound, and is kept."""
        for est, blk in zip(out, blocks, strict=True):
            if np.iscomplexobj(blk[0]):
                continue
            end = int(blk[1]) + blk[0].shape[0]
            if self._tail_history and self._tail_history[0][0] < end - self.tail_n - self.fallback_n:
                self._tail_history = [h for h in self._tail_history if h[0] >= end - self.tail_n - self.fallback_n]
            if est.status != "ok" or est.azimuth_deg is None or est.elevation_deg is None:
                continue
            ws = int(est.samples[0])
            y = _window_of(blk, ws)
            power = self._window_power.get((ws, y.shape[0]))
            if power is None:
                power = _window_power(y)
            az, el = math.radians(est.azimuth_deg), math.radians(est.elevation_deg)
            u = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
            sd = math.radians(_sphere_std_deg(est))
            if "onset" not in est.flags:
                louder = power * 10.0 ** (TAIL_DB / 10.0)
                for h_end, h_power, h_u, h_sd in reversed(self._tail_history):  # the latest first
                    if h_power < louder or not ws - self.tail_n <= h_end < end:
                        continue
                    dot = u[0] * h_u[0] + u[1] * h_u[1] + u[2] * h_u[2]
                    sep = math.acos(max(-1.0, min(1.0, dot)))
                    if sep > max(TAIL_SIGMAS * math.hypot(sd, h_sd), math.radians(TAIL_MIN_DEG)):
                        self._tail(est, 10.0 * math.log10(h_power / power) if power > 0 else math.inf,
                                   (end - h_end) / self.setup.fs, math.degrees(sep))
                        self._fuse_history = [f for f in self._fuse_history if f[0] != end]  # nor fused with
                        break
            if est.status == "ok":
                self._tail_history.append((end, power, u, sd))
        self._window_power.clear()

    @staticmethod
    def _tail(est: Estimate, db: float, dt_s: float, sep_deg: float) -> None:
        est.status, est.mode = "no_source", None
        est.reason = (f"{REVERBERANT_TAIL} ({db:.0f} dB below the sound located {dt_s:.2f} s before this block's "
                      f"end, {sep_deg:.0f} deg away): its reflections, not a source of its own (--tail-s)")
        est.azimuth_deg = est.elevation_deg = est.range_m = None
        est.azimuth_std_deg = est.elevation_std_deg = None
        est.mirror_azimuth_deg = est.mirror_elevation_deg = None
        est.quality = None

    def _active(self, x: NDArray) -> bool:
        """Whether the block that ends the window ``x`` is :data:`ACTIVE_DB` above the least energy of
        the window's whole blocks (counted back from its end; each channel without its block mean)."""
        bn = self.block_n
        k = x.shape[0] // bn
        if k < 2:
            return False
        y = x[x.shape[0] - k * bn:].reshape(k, bn, -1)
        e = np.abs(y - y.mean(axis=1, keepdims=True)) ** 2 if np.iscomplexobj(y) else \
            (y - y.mean(axis=1, keepdims=True)) ** 2
        e = e.sum(axis=(1, 2))
        return bool(e[-1] >= e.min() * 10.0 ** (ACTIVE_DB / 10.0))

    def _queue(self, r: tuple, x: NDArray, pending: dict) -> None:
        """Queue ``r`` of :meth:`delays` for the batch's solve (4+ sensors), or solve it now."""
        if r[1] is None:
            return
        est, use, delays, sigma, peak, at_bound, spec = r
        if int(use.sum()) >= 4:
            pending.setdefault((use.tobytes(), bool(np.iscomplexobj(x))), []).append(r)
        else:
            _finish(solve(self.setup, delays, use, sigma, est), peak, at_bound)

    def _solve(self, pending: dict) -> None:
        """Solve the queued blocks, one solver call per set of sensors, and finish their estimates."""
        setup = self.setup
        for (_, radio), group in pending.items():
            use = group[0][1]
            d = np.stack([g[2] for g in group])
            sig = np.array([g[3] for g in group])
            method, sol = solve_full(setup, d, use, sig)
            # the curvature profile's floor (ten apertures) is a room's prior; radio emitters are far
            near = near_field(setup, d, use, sig, method, None if radio else sol)
            sol, near = batch_rows(sol, near)
            for i, (est, _, _, _, peak, at_bound, spec) in enumerate(group):
                est = fill_full(est, method, sol, i, near)
                if self.sphere is not None:
                    est = self.sphere.refine(est, spec, use)
                _finish(est, peak, at_bound)

    def _fused(self, r: tuple, end: int) -> tuple:
        """``r`` of :meth:`delays` with its channel delays averaged with the earlier blocks' of the
        last ``fuse_s`` that agree with them (docs/method.md section 8.13); records the block's own.

        An earlier block ``j`` joins when ``|d_j - d| ** 2 / (s_j ** 2 + s ** 2)`` is within the
        chi-square gate (:data:`FUSE_GATE_P`, channels - 1 degrees of freedom: the delays sum to
        zero). The fused delays are the inverse-variance mean; their noise is ``1 / sqrt(sum 1 / s_j ** 2)``
        times the fused set's Birge ratio where the blocks scatter more than their noise, and keeps
        the part of the blocks' errors that is common to them where they scatter less."""
        est, use, delays, sigma = r[0], r[1], r[2], float(r[3])
        key = use.tobytes()
        d = delays.tolist()
        # the earlier blocks only: a block estimated again (its end seen before) replaces its entry
        hist = [h for h in self._fuse_history if end - self.fuse_n < h[0] < end]
        self._fuse_history = [*hist, (end, key, d, sigma)]
        m = len(d)
        gate = _chi2_quantile(m - 1, FUSE_GATE_P)
        # Python floats on a few values, summed in a fixed order: a few microseconds per block
        # (numpy's per-call cost is larger than the arithmetic), the same bits however the
        # samples arrive.
        ds, ws = [d], [1.0 / (sigma * sigma)]
        for _, k, dj, sj in hist:
            if k == key:
                q = 0.0
                for a, b in zip(dj, d, strict=True):
                    q += (a - b) * (a - b)
                if q <= gate * (sj * sj + sigma * sigma):
                    ds.append(dj)
                    ws.append(1.0 / (sj * sj))
        if len(ds) == 1:
            if any(k == key for _, k, _, _ in hist):  # earlier blocks, none of them agreeing
                self._lone.append(est)
            return r
        w_sum = math.fsum(ws)
        mean = []
        for c in range(m):
            acc = 0.0
            for wj, dj in zip(ws, ds, strict=True):
                acc += wj * dj[c]
            mean.append(acc / w_sum)
        chi2 = 0.0
        for wj, dj in zip(ws, ds, strict=True):
            q = 0.0
            for a, b in zip(dj, mean, strict=True):
                q += (a - b) * (a - b)
            chi2 += wj * q
        # The blocks' scatter about their mean measures the part of their errors that differs from
        # block to block: chi2 / dof ~ 1 - rho for errors correlated by rho from block to block (a
        # steady source's reverberation errs alike in every block), and the mean keeps the
        # correlated part: variance (rho N + 1 - rho) / w_sum. rho is read against the scatter's
        # lower quantile (FUSE_SCATTER_P) so that independent blocks' chance low scatter does not
        # count as correlation. Where the blocks scatter more than their noise (a source that
        # moves), the Birge ratio widens the variance instead.
        n_f = len(ds)
        dof = (n_f - 1) * (m - 1)
        ratio = chi2 / dof
        if ratio >= 1.0:
            factor = ratio
        else:
            rho = max(0.0, 1.0 - ratio / (_chi2_quantile(dof, 1.0 - FUSE_SCATTER_P) / dof))
            factor = rho * n_f + 1.0 - rho
        fused_sigma = math.sqrt(factor / w_sum)
        est.flags = [*est.flags, FUSED]
        est.blocks_fused = len(ds)
        return (est, use, np.array(mean), fused_sigma, *r[4:])

    def max_lags_s(self, use: NDArray) -> NDArray:
        """Geometric GCC lag bounds of the sensors ``use``, widened by their channel delay offsets
        (cached per sensor set)."""
        key = use.tobytes()
        b = self._lags.get(key)
        if b is None:
            s = self.setup
            b = dsp.pair_max_lags_s(s.pos[use], gcc_lag_speed(s), margin_s=2.0 / s.fs) + offset_spread_s(s, use)
            b.flags.writeable = False
            self._lags[key] = b
        return b

    def plan(self, n: int, use: NDArray) -> tuple[dsp.GccPlan, NDArray]:
        """The GCC plan of an n-sample block on the sensors ``use``, and their columns (cached).

        The transform has the default 2n - 1 points: one only as long as the bounded lags
        need (n + L + 2, wrap-free there) would halve the work, but its coarser frequency
        grid samples a whitened cross-spectrum too sparsely and loses accuracy.
        """
        key = (n, use.tobytes())
        p = self._plans.get(key)
        if p is None:
            cols = np.flatnonzero(use)
            s = self.setup
            plan = dsp.gcc_plan(n, cols.shape[0], s.fs, max_lag_s=self.max_lags_s(use),
                                weighting=s.o.weighting, half_search=True, joint=True)
            p = self._plans[key] = (plan, cols)
        return p

    def threshold(self, n: int, use: NDArray, band: tuple[float, float], pfa: float | None = None,
                  diffuse: bool = True) -> float:
        """The detection threshold of an n-sample block's mean GCC peak in ``band`` at false-alarm
        rate ``pfa`` (default the options'; cached); ``diffuse``: with the diffuse field's allowance."""
        pfa = self.setup.o.pfa if pfa is None else pfa
        key = (n, use.tobytes(), round(band[0]), round(band[1]), pfa, diffuse)
        t = self._thresholds.get(key)
        if t is None:
            s = self.setup
            if len(self._thresholds) > 4096:
                self._thresholds.clear()
            band = (max(0.0, key[2]), min(s.fs / 2, max(key[3], key[2] + 1)))
            # independent noise, plus what a diffuse field (reverberation) adds at lag 0
            pos = s.pos[use]
            pairs = dsp.channel_pairs(pos.shape[0])
            spacing = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
            t = self._thresholds[key] = dsp.peak_threshold(
                n, s.fs, band, self.max_lags_s(use) * s.fs, weighting=s.o.weighting, pfa=pfa,
            ) + (dsp.diffuse_peak(band, spacing, s.o.speed_m_s, self.max_lags_s(use)) if diffuse else 0.0)
        return t

    def band(self, X: NDArray, nfft: int) -> tuple[float, float]:
        """The analysis band of a block from its GCC spectrum X (the option's band when given)."""
        s = self.setup
        if s.o.band_hz is not None:
            return s.o.band_hz
        return dsp.spectrum_band(X, s.fs, nfft, max_delay_s=s.transit_s)

    def delays(self, x: NDArray, start: int, pfa: float | None = None, diffuse: bool = True):
        """A block's estimate shell and, when it has a source, what the solver needs:
        ``(est, use, delays_s, sigma_s, mean peak, at_bound, spectra)`` (``use`` None: est is final;
        ``spectra``: the band's cross-spectra for a rigid-sphere array's fit, else None).
        ``diffuse``: the detection test allows for a diffuse field (not in an onset window)."""
        s = self.setup
        fs = s.fs
        n = x.shape[0]
        est = Estimate(time_s=(start + n / 2) / fs, status="ok", kind="continuous",
                       method=s.o.method, samples=(start, start + n))
        none = (est, None, None, None, None, None, None)
        est.channels, bad, silent, use, why = assess_channels(s, x)
        if bad:
            self.skipped_nonfinite += 1
            est.status, est.reason = "bad_block", "non-finite samples (NaN or inf): block skipped"
            return none
        if silent:
            est.status, est.reason = "no_source", "silence: no signal on any channel"
            return none
        if why or (self.squelch is not None and (why := self.squelch.closed(x[:, use], start))):
            est.status, est.reason = "no_source", why
            return none
        if np.iscomplexobj(x):  # a radio capture: GCC on complex baseband, carrier phase (method.md section 14)
            return self._baseband_delays(est, x, use, s.o.pfa if pfa is None else pfa)
        # the sensors' samples without their means and times the GCC's taper, in one pass;
        # one transform: the GCC's spectrum (Tukey taper, zero-padded) also gives the band
        plan, cols = self.plan(n, use)
        y, yt = plan.demean_taper(x, cols)
        X = sfft.rfft(yt, plan.nfft, axis=0)
        band = self.band(X, plan.nfft)
        if s.o.limiter:
            y = condition(s, y, band, dc=False)
            X = plan.spectrum(y)
        # else no time-domain band-pass: GCC uses only the band's bins, and a filter that is
        # the same on every channel cancels in the whitened cross-spectrum
        pd = plan.pair_delays(X, band)
        # the detection test, on the pairs' values at the delays chosen jointly: at most their
        # own largest ones, for which the threshold holds (a diffuse field's peaks, scattered
        # over the lags, rarely line up into one set of channel delays)
        peak = mean_of_few(pd.peak)
        threshold = self.threshold(n, use, band, pfa, diffuse)
        if not peak > threshold:
            est.status = "no_source"
            est.reason = (f"{NO_COHERENT_SOURCE} (mean GCC peak {peak:.3f}; noise or a diffuse field alone exceeds "
                          f"{threshold:.3f} in {s.o.pfa:g} of blocks)")
            return none
        d, pk, weighting = pd.delays_s, pd.peak, s.o.weighting
        if self.sphere is None and cols.shape[0] == 4 and peak < LOBE_CHECK_PEAK:
            # a weak, reverberant block: are the pairs' peaks on the steered response's main lobe?
            # (docs/method.md section 8.12)
            lobe = dsp.steered_lobe_check(X, plan.nfft, fs, band, s.pos[use], s.o.speed_m_s, d)
            if lobe is not None:
                d, pk, weighting = lobe.delays_s, lobe.peak, "phat"
                est.flags = [*est.flags, LOBE_RESOLVED]
        if np.isfinite(d).all():
            delays, residual = dsp.fuse_complete_pairs(d)
        else:
            fused = dsp.fuse_pair_delays(d)
            delays, residual = fused.delays_s, float(fused.residual_rms_s)
        sigma = gcc_channel_sigma_s(pk, n, band, fs, residual, weighting)
        if self.tail_n:
            self._window_power[(start, n)] = _window_power(x)
        spec = None
        if self.sphere is not None:
            spec = plan.cross_spectra(y * plan.taper[:, None] if s.o.limiter else yt, band)
        return est, use, delays, sigma, peak, pd.at_bound, spec

    def baseband_plan(self, n: int, use: NDArray) -> tuple[dsp.BasebandGccPlan, NDArray]:
        """The complex-baseband GCC plan of an n-sample block on the sensors ``use`` (cached)."""
        key = ("baseband", n, use.tobytes())
        p = self._plans.get(key)
        if p is None:
            cols = np.flatnonzero(use)
            s = self.setup
            plan = dsp.baseband_gcc_plan(n, cols.shape[0], s.fs, max_lag_s=self.max_lags_s(use),
                                         weighting=s.o.weighting)
            p = self._plans[key] = (plan, cols)
        return p

    def _baseband_delays(self, est: Estimate, x: NDArray, use: NDArray, pfa: float):
        """:meth:`delays` for a complex-baseband block (docs/method.md section 14).

        Limiter (unit modulus for ``hard``: FM capture), the emitter's band from the
        two-sided spectrum, GCC on complex baseband (envelope delays) and its detection
        test; then, with the centre frequency known, the carrier phase differences replace
        the envelope delays: as they are when every pair is closer than half a wavelength,
        with their whole cycles resolved otherwise (:meth:`_whole_cycles`).
        """
        s = self.setup
        fs = s.fs
        none = (est, None, None, None, None, None, None)
        if s.o.gate_s is not None and self.squelch is not None and self.squelch.just_opened \
                and s.o.center_hz is not None:  # the carrier phase over a few microseconds; the envelope has none
            # a key-up: the direct path's first arrival, before later multipath (docs/method.md section 14.9)
            gt = dsp.gate(x[:, np.flatnonzero(use)], fs, s.transit_s, margin_s=2.0 / fs, window_s=s.o.gate_s,
                          smooth_s=max(2.0 / fs, 0.1 * s.o.gate_s))  # the edge within a tenth of the gate
            if gt is not None and gt.stop - gt.start >= GATE_MIN_SAMPLES:
                x = x[gt.start:gt.stop]
                est.flags = [*est.flags, "gated"]
        n = x.shape[0]
        plan, cols = self.baseband_plan(n, use)
        y = x[:, cols]
        if s.o.limiter:
            y = dsp.limit(y, s.o.limiter)
        X = plan.spectrum(y)
        arr = s.o.geometry
        if arr.phase_offsets_rad is not None:  # the phase calibration's equaliser (docs/method.md section 14.8)
            X = dsp.equalise_spectrum(X, plan.freqs_hz, arr.phase_offsets_rad[cols],
                                      None if arr.phase_cal_delays_s is None else arr.phase_cal_delays_s[cols])
        band = s.o.band_hz if s.o.band_hz is not None else plan.band(X, s.o.signal_hz)
        pd = plan.pair_delays(X, band)
        peak = float(np.mean(pd.peak))
        # a complex block of n samples at fs has the degrees of freedom of a real one of 2n at 2 fs
        width = min(band[1] - band[0], fs)
        key = ("baseband", n, use.tobytes(), round(width), pfa)
        threshold = self._thresholds.get(key)
        if threshold is None:
            threshold = self._thresholds[key] = dsp.peak_threshold(
                2 * n, 2 * fs, (0.0, max(float(key[3]), 1.0)), self.max_lags_s(use) * 2 * fs,
                weighting=s.o.weighting, pfa=pfa, envelope=True)  # the peak is the maximum of |GCC|
        if not peak > threshold and "gated" not in est.flags:  # a key-up's gate: the squelch and the edge detected it
            est.status = "no_source"
            est.reason = (f"{NO_COHERENT_SOURCE} (mean GCC peak {peak:.3f}; noise alone exceeds {threshold:.3f} "
                          f"in {s.o.pfa:g} of blocks)")
            return none
        d = pd.delays_s
        env_delays, env_residual = _fuse(d)
        w = band[1] - band[0]
        env_sigma = gcc_channel_sigma_s(pd.peak, n, (-w / 2, w / 2), fs, env_residual, s.o.weighting)
        centre = s.o.center_hz
        if centre is not None:
            cp = plan.carrier_phase(X, band, centre, s.o.signal_hz)
            spans = dsp.pair_max_lags_s(s.pos[use], s.o.speed_m_s) + offset_spread_s(s, use)
            g = float(np.clip(np.mean(cp.coherence), 1e-3, 1.0 - 1e-9))
            var_phase = (1.0 - g * g) / (2.0 * cp.n_independent * g * g)  # per pair, rad^2
            # a channel's phase noise is half its pairs' (docs/method.md section 14.6)
            sigma_phase = float(np.sqrt(var_phase / 2.0)) / (2.0 * np.pi * cp.frequency_hz)
            no_bound = np.zeros(d.shape[0], dtype=bool)
            if float(np.max(spans)) < 0.5 / cp.frequency_hz:
                delays, residual = _fuse(cp.delays_s)
                sigma = max(sigma_phase, residual, 1e-15)
                est.flags = [*est.flags, "carrier_phase"]
                return est, use, delays, sigma, peak, no_bound, None
            resolved = self._whole_cycles(est, cp, use, sigma_phase, env_delays, env_sigma, float(np.max(spans)))
            if resolved is not None:
                delays, sigma = resolved
                return est, use, delays, sigma, peak, no_bound, None
        return est, use, env_delays, env_sigma, peak, pd.at_bound, None

    def _whole_cycles(self, est: Estimate, cp: dsp.CarrierPhase, use: NDArray, sigma_phase_s: float,
                      env_delays_s: NDArray, env_sigma_s: float, span_s: float) -> tuple[NDArray, float] | None:
        """Carrier-phase delays with their whole cycles resolved (docs/method.md section 14.5), and
        their per-channel standard deviation (s); None (``est.reason`` says why) to keep the envelope's.

        The envelope delays are the coarse ones, weighted by their own noise (on a narrow band
        on a large array they weigh nothing and the far-field consistency alone decides). A
        pick that is not unique on its own is retried with the direction of the last unique
        pick of these sensors as a prior (tracking, :data:`CYCLE_TRACK_SIGMA_DEG`); one that
        still is not is flagged ``cycle_ambiguous`` and its standard deviation covers the
        runner-up.
        """
        s = self.setup
        c = s.o.speed_m_s
        f = cp.frequency_hz
        period = 1.0 / f
        pos = s.pos[use]
        off = s.o.geometry.delay_offsets_s
        off = np.zeros(pos.shape[0]) if off is None else off[use]
        phases = dsp.channel_phase_delays(cp.delays_s, pos.shape[0], period)
        sigma = max(sigma_phase_s, float(phases.residual_rms_s), 1e-15)
        fine = phases.delays_s - off  # the propagation's part, modulo one period
        coarse = env_delays_s - off
        sig_c = env_sigma_s
        if not (np.all(np.isfinite(coarse)) and np.isfinite(sig_c) and sig_c > 0):
            coarse, sig_c = np.zeros_like(fine), 1.0
        pinv = np.linalg.pinv(pos - pos.mean(axis=0))
        # the consistency's noise: the slowness's radial part, c |pinv| / sqrt(3) per unit delay noise
        # (exact for the regular tetrahedron), and the floor of what the array's description gets wrong
        k_q = c * float(np.linalg.norm(pinv)) / np.sqrt(3.0)
        sig_q = float(np.hypot(k_q * sigma, CYCLE_CONSISTENCY_FLOOR))
        try:
            res = dsp.resolve_cycles(fine, coarse, f, pos, c, coarse_sigma_s=sig_c, consistency_sigma=sig_q)
        except ValueError as exc:
            est.reason = (f"envelope (GCC) delays: the array spans {span_s * c:.3g} m, "
                          f"{span_s * f:.3g} wavelengths at {f / 1e6:.6g} MHz, and the whole cycles were not "
                          f"resolved ({exc})")
            return None
        key = use.tobytes()
        tracked = False
        track = self._cycle_track.get(key)
        if not res.margin >= CYCLE_AMBIGUOUS_MARGIN and track is not None:
            dt = abs(est.time_s - track[1])
            if dt <= CYCLE_TRACK_MAX_S:
                prior = np.radians(CYCLE_TRACK_SIGMA_DEG + CYCLE_TRACK_RATE_DEG_S * dt)
                res2 = dsp.resolve_cycles(fine, coarse, f, pos, c, coarse_sigma_s=sig_c, consistency_sigma=sig_q,
                                          prior_direction=track[0], prior_sigma_rad=float(prior))
                if res2.margin >= CYCLE_AMBIGUOUS_MARGIN:
                    res, tracked = res2, True
        if not res.n_candidates or not np.isfinite(res.cost):
            est.reason = (f"envelope (GCC) delays: no whole cycles of the carrier phases at {f / 1e6:.6g} MHz "
                          "fit the array's geometry")
            return None
        u = _direction(pinv, res.delays_s)
        est.flags = [*est.flags, "carrier_phase", "cycle_resolved"]
        if res.margin >= CYCLE_AMBIGUOUS_MARGIN:
            self._cycle_track[key] = (u, est.time_s)
            if tracked:
                est.flags = [*est.flags, "cycle_tracked"]
                est.reason = ("whole cycles: not unique by the far-field consistency alone; chosen with the "
                              "direction of the previous blocks as a prior")
        elif res.runner_up_delays_s is not None:
            # not unique: the runner-up is nearly as likely; the std covers it (its mean square
            # angle about this pick, weighted by its likelihood, is added)
            u2 = _direction(pinv, res.runner_up_delays_s)
            angle = float(np.arccos(np.clip(np.dot(u, u2), -1.0, 1.0)))
            p2 = 1.0 / (1.0 + np.exp(0.5 * res.margin))
            k_ang = np.sqrt(2.0 / 3.0) * c * float(np.linalg.norm(pinv))  # total angular RMS per unit delay noise
            sigma = float(np.sqrt(sigma * sigma + p2 * (angle / k_ang) ** 2))
            est.flags = [*est.flags, "cycle_ambiguous"]
            est.reason = (f"whole cycles not unique: the runner-up (score margin {res.margin:.2f}, "
                          f"{CYCLE_AMBIGUOUS_MARGIN:g} needed) points {np.degrees(angle):.1f} deg away, likelihood "
                          f"{p2:.2f}; the std includes it")
        return res.delays_s + off, sigma


def _direction(pinv: NDArray, delays_s: NDArray) -> NDArray:
    """The far-field direction (unit vector towards the source) of per-channel delays."""
    g = pinv @ (delays_s - delays_s.mean())
    return -g / max(float(np.linalg.norm(g)), 1e-300)


def _fuse(pair_delays_s: NDArray) -> tuple[NDArray, float]:
    """Per-channel delays and the fusion residual (s) of one block's pair delays."""
    if np.isfinite(pair_delays_s).all():
        return dsp.fuse_complete_pairs(pair_delays_s)
    fused = dsp.fuse_pair_delays(pair_delays_s)
    return fused.delays_s, float(fused.residual_rms_s)


def _sphere_std_deg(est: Estimate) -> float:
    """A located estimate's std as an angle on the sphere, degrees: ``hypot(az_std cos el, el_std)``."""
    return math.hypot((est.azimuth_std_deg or 0.0) * math.cos(math.radians(est.elevation_deg or 0.0)),
                      est.elevation_std_deg or 0.0)


def _window_power(y: NDArray) -> float:
    """A window's mean power per sample, summed over the channels (each about its own mean)."""
    return float(dsp.block_energy(y, y.shape[0])[0]) / y.shape[0]


def _window_of(blk: tuple, start: int) -> NDArray:
    """The samples of ``blk`` (``(samples, start[, longer[, onset]])``) whose window starts at ``start``
    (the block's own where none does)."""
    if len(blk) > 3 and blk[3] is not None and int(blk[3][1]) == start:
        return blk[3][0]
    for win in (blk[2] if len(blk) > 2 and blk[2] else ()):
        if int(win[1]) == start:
            return win[0]
    return blk[0]


def _finish(est: Estimate, peak: float, at_bound: NDArray) -> None:
    if est.status == "ok" and est.mode == "full" and est.consistency is not None \
            and est.consistency < MIN_CONSISTENCY:
        est.status, est.mode = "no_source", None
        est.reason = (f"{NO_SINGLE_DIRECTION} (far-field consistency {est.consistency:.2f}, "
                      "1 for one source): a diffuse field, or several sources")
        est.azimuth_deg = est.elevation_deg = est.range_m = None
        est.azimuth_std_deg = est.elevation_std_deg = None
        return
    if est.status == "ok":
        est.quality = min(1.0, peak) * consistency_factor(est)
        if np.any(at_bound):
            est.flags = [*est.flags, "delay_at_bound"]
