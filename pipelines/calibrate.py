"""Calibration from captures of known sources: channel order, channel delay offsets, array scale.

Each capture holds one source whose direction (or position) is known. Its per-channel
delays are measured by GCC over the capture's blocks (lag searches widened by the
offsets allowed), fused per block, and reduced to a robust median with its standard
error. One model is then fitted to every capture at once (docs/method.md section 13):

    measured tau_{d,k} = scale-model delay of the sensor on channel k for source d
                         + offset of channel k + a common offset of capture d

over the channel orders allowed (all M! of them by default), the per-channel offsets
(M - 1 independent: the first channel is the reference) and a scale (the array's size
factor; it absorbs an error of the speed of sound alike). One direction gives M - 1 = 3
independent delays: enough for the order and the scale (offsets taken as zero, or
as the array already gives them), or for the offsets with the scale fixed, not for all
three; two or three well-separated directions give order, offsets and scale jointly.
:func:`fit_calibration` refuses a fit that the data do not determine.

A phase calibration of coherent radio receivers (:func:`measure_phase_cal`, docs/method.md
section 14.8) measures each channel's phase and delay from a capture of one reference fed
to every channel.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import fft as sfft

from tetraloc import dsp, solver
from tetraloc._validate import check_number
from tetraloc.errors import InputError
from tetraloc.solver.geometry import MAX_DELAY_OFFSET_S, VERTEX_NAMES, ArrayGeometry

from .files import open_capture
from .radio import RadioCapture, RadioError, is_sigmf_path, open_sigmf

__all__ = [
    "CalibrationError",
    "KnownSource",
    "CaptureDelays",
    "Calibration",
    "Fit",
    "FITS",
    "DEFAULT_MAX_OFFSET_S",
    "ORDER_MIN_DELTA_CHI2",
    "known_direction",
    "known_position",
    "measure_delays",
    "fit_calibration",
    "calibrate_captures",
    "identifiable",
    "PhaseCalibration",
    "measure_phase_cal",
    "with_phase_cal",
    "DEFAULT_PHASE_CAL_NPERSEG",
]

#: What a calibration can fit.
Fit = Literal["order", "offsets", "scale"]
FITS: tuple[Fit, ...] = ("order", "offsets", "scale")

#: Default largest channel delay offset difference searched for, seconds (1 ms).
DEFAULT_MAX_OFFSET_S = 1e-3
#: The channel order counts as identified when the runner-up order's chi-square exceeds the
#: best one's by at least this much (in units of the delays' variances, after scaling by the
#: best fit's reduced chi-square when that exceeds 1): five standard deviations.
ORDER_MIN_DELTA_CHI2 = 25.0
#: The lag search allows an array this much larger than nominal (a free-field array's size
#: error, a speed of sound error), and a rigid sphere's low-frequency lengthening of 1.5.
_SIZE_ALLOWANCE = 1.25
_SPHERE_ALLOWANCE = 1.6
#: Fewest located blocks per capture (the median's standard error needs a spread).
_MIN_BLOCKS = 3
#: Floor of a median delay's standard error, samples (noise-free simulations).
_MIN_SE_SAMPLES = 1e-3
#: Relative singular value below which a fit's unknowns count as undetermined.
_RANK_RTOL = 1e-6


class CalibrationError(InputError):
    """A calibration the captures or truths cannot support; the message says why and what to give."""


# -- known sources --------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class KnownSource:
    """The known source of one capture: a far direction or a position.

    Attributes
    ----------
    direction : ndarray, shape (3,), or None
        Unit vector towards a far source, array frame (docs/conventions.md section 3).
    position_m : ndarray, shape (3,), or None
        Source position in metres, array frame (the exact spherical model is fitted).
    """

    direction: NDArray[np.float64] | None = None
    position_m: NDArray[np.float64] | None = None

    def unit(self, centroid_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Unit vector from the array centroid towards the source."""
        if self.direction is not None:
            return self.direction
        assert self.position_m is not None
        v = self.position_m - centroid_m
        return v / np.linalg.norm(v)

    def label(self) -> str:
        if self.position_m is not None:
            return "xyz " + ",".join(f"{v:g}" for v in self.position_m) + " m"
        assert self.direction is not None
        u = self.direction
        az = math.degrees(math.atan2(u[1], u[0])) % 360.0
        el = math.degrees(math.atan2(u[2], math.hypot(u[0], u[1])))
        return f"az {az:.1f} el {el:.1f} deg"

    def to_dict(self) -> dict:
        if self.position_m is not None:
            return {"position_m": self.position_m.tolist()}
        assert self.direction is not None
        u = self.direction
        return {"azimuth_deg": math.degrees(math.atan2(u[1], u[0])) % 360.0,
                "elevation_deg": math.degrees(math.atan2(u[2], math.hypot(u[0], u[1])))}


def known_direction(azimuth: float, elevation: float) -> KnownSource:
    """A far source in the direction (``azimuth``, ``elevation``), radians (docs/conventions.md section 3).

    Raises
    ------
    CalibrationError
        For a non-finite angle or an elevation outside [-pi/2, pi/2].
    """
    try:
        az = check_number(azimuth, "the known source's azimuth", "radians")
        el = check_number(elevation, "the known source's elevation", "radians")
    except InputError as exc:
        raise CalibrationError(str(exc)) from None
    if abs(el) > math.pi / 2 + 1e-12:
        raise CalibrationError(f"the known source's elevation must lie in -90..90 degrees; got "
                               f"{math.degrees(el):g} degrees")
    u = solver.direction_vector(az, el)
    u.setflags(write=False)
    return KnownSource(direction=u)


def known_position(position_m: ArrayLike) -> KnownSource:
    """A source at ``position_m`` (x, y, z metres, array frame): a near source, fitted with the exact model."""
    try:
        p = np.array(position_m, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        p = np.full(1, np.nan)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise CalibrationError(f"a known source position must be three finite numbers x, y, z in metres; "
                               f"got {position_m!r}")
    p.setflags(write=False)
    return KnownSource(position_m=p)


# -- measurement --------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CaptureDelays:
    """The per-channel delays of one capture: the median over its located blocks.

    Attributes
    ----------
    path : str
    fs_hz : float
    channels : tuple of int
        The capture channels measured, in the order of the nominal array's sensors.
    delays_s : ndarray, shape (M,)
        Median per-channel delay of each of those channels, seconds, sum zero (conventions section 4.1).
    stderr_s : ndarray, shape (M,)
        Standard error of each median, seconds (from the blocks' spread).
    n_blocks : int
        Complete blocks in the capture.
    n_located : int
        Blocks in which GCC found a source above the noise (and no pair at its lag bound).
    band_hz : (float, float)
        Median analysis band of the located blocks, Hz.
    """

    path: str
    fs_hz: float
    channels: tuple[int, ...]
    delays_s: NDArray[np.float64]
    stderr_s: NDArray[np.float64]
    n_blocks: int
    n_located: int
    band_hz: tuple[float, float]

    def to_dict(self) -> dict:
        return {"path": self.path, "fs_hz": self.fs_hz, "channels": list(self.channels),
                "delays_s": self.delays_s.tolist(), "stderr_s": self.stderr_s.tolist(),
                "blocks": self.n_blocks, "located_blocks": self.n_located, "band_hz": list(self.band_hz)}


def _check_max_offset(max_offset_s: float) -> float:
    try:
        v = check_number(max_offset_s, "the largest channel offset searched for", "seconds", nonneg=True)
    except InputError as exc:
        raise CalibrationError(f"{exc} (--max-offset-s)") from None
    if v > MAX_DELAY_OFFSET_S:
        raise CalibrationError(f"the largest channel offset searched for must be at most {MAX_DELAY_OFFSET_S:g} s "
                               f"(a channel delay offset, not a separate device); got {v:g} s")
    return v


def measure_delays(
    path: str | os.PathLike,
    geometry: ArrayGeometry | str,
    speed_m_s: float,
    *,
    max_offset_s: float = DEFAULT_MAX_OFFSET_S,
    block_s: float = 0.1,
    band_hz: tuple[float, float] | None = None,
    weighting: dsp.Weighting = "scot",
    pfa: float = 1e-3,
) -> CaptureDelays:
    """Per-channel delays of a capture of one source: GCC per block, fused, median over the blocks.

    Parameters
    ----------
    path : str or path
        The capture (WAV, FLAC, ...): a broadband source (noise, speech, chirps, clicks)
        from one known direction; narrowband pingers are not supported (their GCC is
        ambiguous by whole carrier cycles).
    geometry : ArrayGeometry or str
        The nominal array; its channel map says which capture channels are measured.
    speed_m_s : float > 0
        Speed of propagation, m/s.
    max_offset_s : float >= 0
        Largest difference of two channels' delay offsets searched for, seconds; every
        pair's lag bound is widened by it (and by 25 % of the geometry, 60 % on a rigid
        sphere, for a size or speed error).
    block_s : float > 0
        Analysis block length, seconds.
    band_hz : (low_hz, high_hz), optional
        Analysis band; default found per block from its spectrum.
    weighting : {"scot", "phat", "roth", "ht", "none"}
        GCC weighting.
    pfa : float in (0, 0.5)
        A block is located when its mean GCC peak exceeds what noise alone (and a diffuse
        field) exceeds in this fraction of blocks.

    Returns
    -------
    CaptureDelays

    Raises
    ------
    CalibrationError
        For a capture with too few channels, too short, or with fewer than 3 located blocks.
    """
    g = solver.load_array(geometry)
    c = solver.check_speed(speed_m_s)
    off = _check_max_offset(max_offset_s)
    try:
        bs = check_number(block_s, "block length", "seconds", positive=True)
    except InputError as exc:
        raise CalibrationError(str(exc)) from None
    p = os.fspath(path)
    cols = list(g.channels)
    m = len(cols)
    with open_capture(p) as f:
        fs = float(f.samplerate)
        if max(cols) >= f.channels:
            raise CalibrationError(f"capture {p!r} has {f.channels} channel(s) but the array reads channels "
                                   f"{cols}; give the capture of all {m} sensors")
        if band_hz is not None and not (0 <= band_hz[0] < band_hz[1] <= fs / 2):
            raise CalibrationError(f"band {band_hz[0]:g}:{band_hz[1]:g} Hz must lie within 0..{fs / 2:g} Hz "
                                   f"(the Nyquist frequency of {p!r})")
        n = int(round(bs * fs))
        allowance = _SPHERE_ALLOWANCE if g.is_rigid_sphere else _SIZE_ALLOWANCE
        bounds = dsp.pair_max_lags_s(g.centred_m * allowance, c, margin_s=2.0 / fs + off)
        if n < 64 or float(np.max(bounds)) * fs > n / 4:
            raise CalibrationError(f"blocks of {bs:g} s ({n} samples at {fs:g} Hz) are too short for lags up to "
                                   f"{1e3 * float(np.max(bounds)):.3g} ms (the array's transit plus "
                                   f"{1e3 * off:g} ms of offsets); give a longer block_s or a smaller max_offset_s")
        plan = dsp.gcc_plan(n, m, fs, max_lag_s=bounds, weighting=weighting)
        pairs = dsp.channel_pairs(m)
        spacing = np.linalg.norm(g.centred_m[pairs[:, 0]] - g.centred_m[pairs[:, 1]], axis=1)
        transit = g.max_transit_s(c)
        thresholds: dict[tuple[int, int], float] = {}
        cols_all = np.arange(m)
        rows, bands = [], []
        n_blocks = 0
        while True:
            blk = f.read(n, dtype="float64", always_2d=True)
            if blk.shape[0] < n:
                break
            n_blocks += 1
            x = blk[:, cols]
            if not np.all(np.isfinite(x)) or np.any(np.ptp(x, axis=0) == 0.0):
                continue
            _, yt = plan.demean_taper(x, cols_all)
            X = sfft.rfft(yt, plan.nfft, axis=0)
            band = band_hz or dsp.spectrum_band(X, fs, plan.nfft, max_delay_s=transit)
            pd = plan.pair_delays(X, band)
            key = (round(band[0]), round(band[1]))
            thr = thresholds.get(key)
            if thr is None:
                b2 = (max(0.0, float(key[0])), min(fs / 2, float(max(key[1], key[0] + 1))))
                thr = thresholds[key] = dsp.peak_threshold(n, fs, b2, plan.lag_bounds, weighting=weighting,
                                                           pfa=pfa) + dsp.diffuse_peak(b2, spacing, c, bounds)
            if not float(np.mean(pd.peak)) > thr or np.any(pd.at_bound) or not np.all(np.isfinite(pd.delays_s)):
                continue
            d, _ = dsp.fuse_complete_pairs(pd.delays_s)
            rows.append(d)
            bands.append(band)
    if n_blocks == 0:
        raise CalibrationError(f"capture {p!r} is shorter than one block of {bs:g} s; record longer")
    if len(rows) < _MIN_BLOCKS:
        raise CalibrationError(f"capture {p!r}: only {len(rows)} of {n_blocks} blocks of {bs:g} s hold a source "
                               f"the GCC finds above the noise (at least {_MIN_BLOCKS} are needed): no usable signal; "
                               "record longer or with the source louder, or check the band and the speed")
    D = np.array(rows)
    med = np.median(D, axis=0)
    mad = 1.4826 * np.median(np.abs(D - med), axis=0)
    se = np.maximum(1.2533 * mad / math.sqrt(D.shape[0]), _MIN_SE_SAMPLES / fs)
    med = med - med.mean()
    med.setflags(write=False)
    se.setflags(write=False)
    bb = np.median(np.array(bands), axis=0)
    return CaptureDelays(p, fs, tuple(cols), med, se, n_blocks, len(rows), (float(bb[0]), float(bb[1])))


# -- the fit -----------------------------------------------------------------------------------
def identifiable(n_sensors: int, n_sources: int, fit: Sequence[str]) -> str | None:
    """Why the ``fit`` cannot be determined from ``n_sources`` known sources, or None when it can be counted.

    Each source gives ``n_sensors - 1`` independent delays; the offsets are ``n_sensors - 1``
    unknowns and the scale one; the order, a discrete choice, needs at least one degree of
    freedom left over (otherwise every order fits exactly). This counts only: sources in
    nearly the same direction make the fit singular too (:func:`fit_calibration` checks that).
    """
    m1 = n_sensors - 1
    data = m1 * n_sources
    n_cont = (m1 if "offsets" in fit else 0) + (1 if "scale" in fit else 0)
    dirs = f"{n_sources} known source{'s' if n_sources != 1 else ''} give{'s' if n_sources == 1 else ''} {data} " \
           "independent delays"
    if n_cont > data:
        return (f"{dirs}, fewer than the {n_cont} unknowns of --fit {','.join(fit)} ({m1} offsets"
                + (" and the scale" if "scale" in fit else "") + "): with one direction fit order,scale (offsets "
                "taken as zero) or offsets alone (scale fixed); offsets and scale together need two or three "
                "well-separated directions")
    if "order" in fit and n_cont == data:
        return (f"{dirs}, as many as the {n_cont} unknowns of --fit {','.join(fit)}: every channel order would "
                "fit them exactly; leave out order (keep the array's) or give another well-separated direction")
    return None


@dataclass
class Calibration:
    """What :func:`fit_calibration` found (offsets in the corrected array's sensor order).

    Attributes
    ----------
    fit : tuple of str
        What was fitted (of :data:`FITS`).
    nominal : ArrayGeometry
    corrected : ArrayGeometry
        The array with the channel map, ``delay_offsets_s`` and size found.
    order : tuple of int
        ``order[k]``: the sensor that the nominal array's channel of sensor k really feeds.
    channels : tuple of int
        The corrected channel map (capture channel of each sensor).
    runner_up_channels : tuple of int or None
        The next best channel map.
    order_delta_chi2 : float or None
        Chi-square of the runner-up order minus the best's (scaled when the best fits worse
        than its noise); None when the order was not fitted.
    order_identifiable : bool or None
        ``order_delta_chi2 >= ORDER_MIN_DELTA_CHI2``.
    offsets_s, offsets_std_s : ndarray, shape (M,)
        Channel delay offset of each sensor relative to sensor a (a: 0), and its standard
        deviation (None when not fitted: the nominal array's, or zero).
    scale, scale_std : float
        Array size factor (1: as nominal) and its standard deviation (None when not fitted).
    residual_rms_s : float
        RMS of the delays' misfit, seconds.
    chi2 : float
        Sum of squared misfits in units of the delays' standard errors.
    dof : int
        Degrees of freedom of the fit (independent delays minus unknowns).
    residuals_s : ndarray, shape (D, M)
        Each capture's misfit, seconds.
    captures : list of CaptureDelays or None
    sources : list of KnownSource
    notes : list of str
        What the fit identifies and what to watch.
    """

    fit: tuple[str, ...]
    nominal: ArrayGeometry
    corrected: ArrayGeometry
    order: tuple[int, ...]
    channels: tuple[int, ...]
    runner_up_channels: tuple[int, ...] | None
    order_delta_chi2: float | None
    order_identifiable: bool | None
    offsets_s: NDArray[np.float64]
    offsets_std_s: NDArray[np.float64] | None
    scale: float
    scale_std: float | None
    residual_rms_s: float
    chi2: float
    dof: int
    residuals_s: NDArray[np.float64]
    sources: list[KnownSource]
    captures: list[CaptureDelays] | None = None
    notes: list[str] = field(default_factory=list)

    def order_text(self) -> str:
        """``"channels 0,2,1,3 feed sensors a,b,c,d: sensors b and c were swapped"``."""
        m = len(self.channels)
        names = _names(m)
        text = f"channels {','.join(map(str, self.channels))} feed sensors {','.join(names)}"
        nominal = tuple(self.nominal.channels)
        if self.channels == nominal:
            return text + " (as the array gives)"
        perm = self.order
        seen: set[int] = set()
        parts = []
        for k in range(m):
            if k in seen or perm[k] == k:
                continue
            cyc = [k]
            while perm[cyc[-1]] != k:
                cyc.append(perm[cyc[-1]])
            seen.update(cyc)
            if len(cyc) == 2:
                parts.append(f"sensors {names[cyc[0]]} and {names[cyc[1]]} were swapped")
            else:
                parts.append("sensors " + ", ".join(names[i] for i in cyc) + " were rotated (the channel of "
                             + ", ".join(f"{names[i]} fed {names[perm[i]]}" for i in cyc) + ")")
        return text + ": " + "; ".join(parts)

    def to_dict(self) -> dict:
        m = len(self.channels)
        d: dict = {
            "fit": list(self.fit),
            "channels": list(self.channels),
            "nominal_channels": list(self.nominal.channels),
            "order_text": self.order_text(),
            "runner_up_channels": None if self.runner_up_channels is None else list(self.runner_up_channels),
            "order_delta_chi2": self.order_delta_chi2,
            "order_identifiable": self.order_identifiable,
            "delay_offsets_s": self.offsets_s.tolist(),
            "delay_offsets_std_s": None if self.offsets_std_s is None else self.offsets_std_s.tolist(),
            "scale": self.scale,
            "scale_std": self.scale_std,
            "residual_rms_s": self.residual_rms_s,
            "chi2": self.chi2,
            "dof": self.dof,
            "sensors": list(_names(m)),
            "sources": [s.to_dict() for s in self.sources],
            "residuals_s": self.residuals_s.tolist(),
            "notes": list(self.notes),
            "corrected_array": self.corrected.to_dict(),
        }
        if self.captures is not None:
            d["captures"] = [c.to_dict() for c in self.captures]
        return d

    def describe(self) -> str:
        """A table for people: captures, order, offsets in microseconds, scale, goodness of fit."""
        m = len(self.channels)
        names = _names(m)
        lines = []
        if self.captures is not None:
            lines.append(f"{'capture':<28} {'known source':<26} {'blocks':>9} {'misfit_us':>9}")
            for cap, src, r in zip(self.captures, self.sources, self.residuals_s, strict=True):
                lines.append(f"{os.path.basename(cap.path):<28} {src.label():<26} "
                             f"{f'{cap.n_located}/{cap.n_blocks}':>9} {1e6 * math.sqrt(np.mean(r ** 2)):9.2f}")
        if "order" in self.fit:
            ru = "" if self.runner_up_channels is None else (
                f"; runner-up channels {','.join(map(str, self.runner_up_channels))}: chi2 "
                f"{self.order_delta_chi2:.3g} worse, "
                + ("identified" if self.order_identifiable else "NOT identified by these sources"))
            lines.append(f"order:   {self.order_text()}{ru}")
        else:
            lines.append(f"order:   {self.order_text()} (not fitted)")
        if "offsets" in self.fit:
            assert self.offsets_std_s is not None
            parts = [f"{names[0]} 0 (reference)"] + [
                f"{names[k]} {1e6 * self.offsets_s[k]:+.2f} +- {1e6 * self.offsets_std_s[k]:.2f}" for k in range(1, m)]
            lines.append("offsets: " + ", ".join(parts) + " us")
        else:
            lines.append("offsets: not fitted (" + ("the array's" if self.nominal.delay_offsets_s is not None
                                                    else "taken as zero") + ")")
        if "scale" in self.fit:
            assert self.scale_std is not None
            lines.append(f"scale:   {self.scale:.5f} +- {self.scale_std:.5f} (the array "
                         f"{100 * (self.scale - 1):+.2f} % in size, or the speed of sound "
                         f"{100 * (1 / self.scale - 1):+.2f} %)")
        else:
            lines.append("scale:   not fitted (1)")
        lines.append(f"fit:     residual RMS {1e6 * self.residual_rms_s:.3f} us, chi2 {self.chi2:.3g} for "
                     f"{self.dof} degree(s) of freedom")
        lines += [f"note:    {n}" for n in self.notes]
        return "\n".join(lines)


def _names(m: int) -> tuple[str, ...]:
    return VERTEX_NAMES if m == 4 else tuple(str(k) for k in range(m))


def _model(q: NDArray, src: KnownSource, centroid: NDArray, scale: float, c: float) -> tuple[NDArray, NDArray]:
    """Acoustic delays of sensors at centred positions ``q`` scaled by ``scale``, and their derivative
    in ``scale``; seconds, up to a common offset."""
    if src.position_m is None:
        assert src.direction is not None
        a = -(q @ src.direction) / c
        return scale * a, a
    p = src.position_m - centroid
    v = p[None, :] - scale * q
    r = np.linalg.norm(v, axis=1)
    return r / c, -np.sum(v * q, axis=1) / (c * r)


def _fit_one(q, perm, sources, centroid, c, meas, se, known_off, fit_offsets, fit_scale):
    """Weighted Gauss-Newton fit for one channel order; returns (chi2, theta, cov, resid (D, M), J rank ok)."""
    m = q.shape[0]
    nd = len(sources)
    qp = q[list(perm)]
    n_t = (1 if fit_scale else 0) + (m - 1 if fit_offsets else 0)
    w = 1.0 / se  # (D, M)
    scale = 1.0
    off = np.zeros(m)
    t = np.array([np.mean(meas[d] - known_off - _model(qp, sources[d], centroid, 1.0, c)[0]) for d in range(nd)])
    J = np.zeros((nd * m, n_t + nd))
    for _ in range(30):
        r = np.empty((nd, m))
        J[:] = 0.0
        for d in range(nd):
            mod, dmod = _model(qp, sources[d], centroid, scale, c)
            r[d] = meas[d] - (mod + off + known_off + t[d])
            rows = slice(d * m, (d + 1) * m)
            col = 0
            if fit_scale:
                J[rows, col] = dmod * w[d]
                col += 1
            if fit_offsets:
                J[rows, col:col + m - 1] = np.eye(m)[:, 1:] * w[d][:, None]
                col += m - 1
            J[rows, n_t + d] = w[d]
        rw = (r * w).reshape(-1)
        step, *_ = np.linalg.lstsq(J, rw, rcond=None)
        col = 0
        if fit_scale:
            scale += step[0]
            col = 1
        if fit_offsets:
            off[1:] += step[col:col + m - 1]
        t += step[n_t:]
        if np.max(np.abs(step[:n_t]) if n_t else [0.0]) < 1e-12 and np.max(np.abs(step[n_t:])) < 1e-13:
            break
    r = np.empty((nd, m))
    for d in range(nd):
        mod, _ = _model(qp, sources[d], centroid, scale, c)
        r[d] = meas[d] - (mod + off + known_off + t[d])
    chi2 = float(np.sum((r * w) ** 2))
    sv = np.linalg.svd(J, compute_uv=False)
    ok = bool(sv[-1] > _RANK_RTOL * sv[0])
    cov = np.linalg.pinv(J.T @ J)[:n_t, :n_t] if ok else None
    return chi2, scale, off, cov, r, ok



def _checked_fit(n_sensors: int, n_captures: int, n_sources: int, fit) -> tuple[Fit, ...]:
    """The unknowns to fit, in :data:`FITS` order, once the counts are checked: one known source
    per capture, known names, and no more unknowns than the sources determine (:func:`identifiable`).
    ``fit`` None: order and scale from one source, everything from more."""
    if not n_sources or n_captures != n_sources:
        raise CalibrationError(f"give one known source per capture: {n_captures} capture(s) but {n_sources} known "
                               "source(s) (--truth AZ,EL or --truth-xyz X,Y,Z once per capture, in order)")
    if fit is None:
        fit = ("order", "scale") if n_sources == 1 else FITS
    fit_t = tuple(f for f in FITS if f in fit)
    unknown = [f for f in fit if f not in FITS]
    if unknown or not fit_t:
        raise CalibrationError(f"--fit must name one or more of {', '.join(FITS)} (comma-separated); got "
                               f"{','.join(fit) or 'nothing'}")
    why = identifiable(n_sensors, n_sources, fit_t)
    if why:
        raise CalibrationError(why)
    return fit_t

def fit_calibration(
    captures: Sequence[CaptureDelays],
    sources: Sequence[KnownSource],
    geometry: ArrayGeometry | str,
    speed_m_s: float,
    *,
    fit: Sequence[str] | None = None,
    orders: Sequence[Sequence[int]] | None = None,
) -> Calibration:
    """Fit channel order, channel delay offsets and scale to the delays of captures of known sources.

    Parameters
    ----------
    captures : sequence of CaptureDelays
        One per known source (:func:`measure_delays`), channels in the nominal sensor order.
    sources : sequence of KnownSource
        The known source of each capture (:func:`known_direction`, :func:`known_position`).
    geometry : ArrayGeometry or str
        The nominal array. Its ``delay_offsets_s`` are kept when the offsets are not fitted;
        fitted offsets replace them.
    speed_m_s : float > 0
        Speed of propagation, m/s (a scale error and a speed error look alike).
    fit : sequence of {"order", "offsets", "scale"}, optional
        What to fit. Default: order and scale from one source, order, offsets and scale from
        two or more.
    orders : sequence of permutations, optional
        The channel orders allowed (``order[k]``: the sensor that the channel of nominal sensor
        k feeds); default all ``M!`` of them (M <= 6).

    Returns
    -------
    Calibration

    Raises
    ------
    CalibrationError
        When the counts differ, the fit has more unknowns than the sources determine
        (:func:`identifiable`), or the sources are too close in direction to separate
        offsets from scale.
    """
    g = solver.load_array(geometry)
    c = solver.check_speed(speed_m_s)
    caps = list(captures)
    srcs = list(sources)
    m = g.n_sensors
    fit_t = _checked_fit(m, len(caps), len(srcs), fit)
    for cap in caps:
        if cap.delays_s.shape != (m,):
            raise CalibrationError(f"capture {cap.path!r} has {cap.delays_s.shape[0]} channel delays but the array "
                                   f"has {m} sensors")
    if "order" in fit_t:
        if orders is None:
            if m > 6:
                raise CalibrationError(f"the channel order of {m} sensors has {math.factorial(m)} candidates; give "
                                       "the orders allowed, or leave out order")
            perms = [tuple(p) for p in itertools.permutations(range(m))]
        else:
            perms = [tuple(int(k) for k in p) for p in orders]
            bad = [p for p in perms if sorted(p) != list(range(m))]
            if bad or not perms:
                raise CalibrationError(f"each allowed order must be a permutation of 0..{m - 1}; got {bad or perms}")
    else:
        perms = [tuple(range(m))]
    q = g.centred_m
    centroid = g.centroid_m
    for s in srcs:
        if s.position_m is not None and np.linalg.norm(s.position_m - centroid) <= 2.0 * float(
                np.max(np.linalg.norm(q, axis=1))):
            raise CalibrationError(f"the known source at {s.label()} is within the array; put it at least twice the "
                                   "array's radius from its centroid")
    meas = np.array([cap.delays_s for cap in caps])
    se = np.array([cap.stderr_s for cap in caps])
    fit_off, fit_scale = "offsets" in fit_t, "scale" in fit_t
    nominal_off = g.delay_offsets_s if g.delay_offsets_s is not None else np.zeros(m)
    known_off = np.zeros(m) if fit_off else nominal_off
    results = []
    for perm in perms:
        chi2, scale, off, cov, r, ok = _fit_one(q, perm, srcs, centroid, c, meas, se, known_off, fit_off, fit_scale)
        if not ok:
            raise CalibrationError(
                f"the known sources do not separate the unknowns of --fit {','.join(fit_t)}: "
                + ("their directions are too close to tell the channel offsets from the scale; give two or three "
                   "directions well apart (e.g. 60 degrees or more)" if fit_off and fit_scale else
                   "the fit is singular for these sources"))
        if fit_scale and not scale > 0:
            chi2 = math.inf
        results.append((chi2, perm, scale, off, cov, r))
    results.sort(key=lambda x: x[0])
    chi2, perm, scale, off, cov, r = results[0]
    if not math.isfinite(chi2):
        raise CalibrationError("no channel order gives a positive array scale; check the known directions, the "
                               "speed of sound and the array")
    n_t = (1 if fit_scale else 0) + (m - 1 if fit_off else 0)
    dof = (m - 1) * len(srcs) - n_t
    birge = math.sqrt(chi2 / dof) if dof > 0 else 1.0
    inflate = max(1.0, birge)
    cov = cov * inflate**2
    perm_inv = np.argsort(perm)
    nominal_ch = tuple(g.channels)
    channels = tuple(nominal_ch[int(perm_inv[j])] for j in range(m))
    notes = []
    runner, delta, ident = None, None, None
    if "order" in fit_t and len(results) > 1:
        chi2_2, perm_2 = results[1][0], results[1][1]
        runner = tuple(nominal_ch[int(k)] for k in np.argsort(perm_2))
        delta = (chi2_2 - chi2) / inflate**2 if math.isfinite(chi2_2) else math.inf
        ident = bool(delta >= ORDER_MIN_DELTA_CHI2)
        if not ident:
            notes.append("the channel order is not identified: the runner-up fits nearly as well, as it does when "
                         "every known direction lies on a symmetry plane or axis of the array (a swap of two "
                         "channels of a regular tetrahedron mirrors every direction in a plane, a cyclic change "
                         "rotates it); add a direction off them")
        elif g.is_regular_tetrahedron and channels != nominal_ch:
            even = _parity(perm) == 0
            notes.append("on a regular tetrahedron this channel order "
                         + ("rotates" if even else "mirrors")
                         + " every direction: without the correction each answer is a well-fitting but wrong "
                           "direction, which only a known source shows")
    # offsets in the corrected sensor order, relative to sensor a
    P = np.zeros((m, m))
    P[np.arange(m), perm_inv] = 1.0  # sensor j <- slot perm_inv[j]
    R = np.eye(m) - np.outer(np.ones(m), np.eye(m)[0])
    col = 1 if fit_scale else 0
    if fit_off:
        E = np.eye(m)[:, 1:]
        A = R @ P @ E
        offsets = A @ off[1:]
        C = cov[col:col + m - 1, col:col + m - 1]
        offsets_std = np.sqrt(np.maximum(np.diag(A @ C @ A.T), 0.0))
    else:
        offsets = P @ nominal_off
        offsets_std = None
    scale_std = math.sqrt(max(float(cov[0, 0]), 0.0)) if fit_scale else None
    # the corrected array: channels re-mapped, offsets, positions scaled about the centroid
    pos = g.positions_m
    centre = g.sphere_centre_m
    radius = g.rigid_sphere_radius_m
    if fit_scale and not g.is_rigid_sphere:
        pos = centroid + scale * (pos - centroid)
    elif fit_scale:
        notes.append(f"on a rigid sphere the scale is a delay scale over the capsules' free-field delays (about 1.5 "
                     f"at low frequency, docs/method.md section 12.3); the corrected array keeps the sphere's "
                     f"positions and radius (its effective free-field radius is {scale * radius:.4g} m)")
    if fit_off and fit_scale and len(srcs) >= 2:
        notes.append("order, offsets and scale fitted jointly; their uncertainties include their correlation")
    elif fit_scale and not fit_off:
        notes.append("scale fitted with the channel offsets taken as "
                     + ("the array's" if g.delay_offsets_s is not None else "zero")
                     + "; an offset would bias it: fit offsets too from two or three well-separated directions")
    if dof > 0 and birge > 3.0:
        notes.append(f"the delays misfit the model by {birge:.1f} times their noise: a reflection, a near source "
                     "given as a direction (use --truth-xyz), or a wrong known direction")
    has_off = fit_off or g.delay_offsets_s is not None
    corrected = ArrayGeometry(pos, channels, (g.name + " calibrated") if g.name else "calibrated", radius,
                              centre, offsets if has_off else None, *_carried_phase_cal(g, channels))
    rms = float(np.sqrt(np.mean(r**2)))
    return Calibration(fit_t, g, corrected, tuple(int(k) for k in perm), channels, runner, delta, ident,
                       offsets, offsets_std, float(scale), scale_std, rms, float(chi2), int(dof), r, srcs,
                       caps, notes)


def _parity(perm: Sequence[int]) -> int:
    p = list(perm)
    n = 0
    for i in range(len(p)):
        while p[i] != i:
            j = p[i]
            p[i], p[j] = p[j], p[i]
            n += 1
    return n % 2


def calibrate_captures(
    paths: Sequence[str | os.PathLike],
    geometry: ArrayGeometry | str,
    speed_m_s: float,
    sources: Sequence[KnownSource],
    *,
    fit: Sequence[str] | None = None,
    orders: Sequence[Sequence[int]] | None = None,
    max_offset_s: float = DEFAULT_MAX_OFFSET_S,
    block_s: float = 0.1,
    band_hz: tuple[float, float] | None = None,
    weighting: dsp.Weighting = "scot",
) -> Calibration:
    """Measure each capture's delays (:func:`measure_delays`) and fit them (:func:`fit_calibration`).

    The counts and the fit are checked before any capture is read.
    """
    g = solver.load_array(geometry)
    paths = list(paths)
    srcs = list(sources)
    f = _checked_fit(g.n_sensors, len(paths), len(srcs), fit)
    caps = [measure_delays(p, g, speed_m_s, max_offset_s=max_offset_s, block_s=block_s, band_hz=band_hz,
                           weighting=weighting) for p in paths]
    return fit_calibration(caps, srcs, g, speed_m_s, fit=f, orders=orders)


# -- phase calibration of coherent receivers (docs/method.md section 14.8) -------------------------
#: Samples per segment of the reference's cross spectra (its frequency resolution is fs / this).
DEFAULT_PHASE_CAL_NPERSEG = 1024


def _carried_phase_cal(g: ArrayGeometry, channels: Sequence[int]):
    """The nominal array's phase calibration for the sensors of a new channel map: per capture channel it is
    the same response, re-referenced to the new sensor a; (None, None, None) without one."""
    if g.phase_offsets_rad is None:
        return None, None, None
    at = {c: k for k, c in enumerate(g.channels)}
    idx = [at[c] for c in channels]
    ph = g.phase_offsets_rad[idx]
    ph = np.angle(np.exp(1j * (ph - ph[0])))
    d = None if g.phase_cal_delays_s is None else g.phase_cal_delays_s[idx] - g.phase_cal_delays_s[idx[0]]
    return ph, d, g.phase_cal_center_hz


@dataclass
class PhaseCalibration:
    """Each channel's response to a common reference (docs/method.md section 14.8), per sensor.

    Attributes
    ----------
    path : str
        The reference capture.
    fs_hz : float
    center_hz : float or None
        The capture's centre frequency, Hz (where the phases hold).
    channels : tuple of int
        The capture channel of each sensor (the array's channel map).
    response : dsp.ChannelResponse
        Phases, delays (None for a CW reference), their standard deviations, band, coherence;
        relative to sensor a.
    nominal, corrected : ArrayGeometry
        The array given, and with the phase calibration (and offsets adjusted, see ``notes``).
    notes : list of str
    """

    path: str
    fs_hz: float
    center_hz: float | None
    channels: tuple[int, ...]
    response: dsp.ChannelResponse
    nominal: ArrayGeometry
    corrected: ArrayGeometry
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        r = self.response
        return {
            "path": self.path, "fs_hz": self.fs_hz, "center_hz": self.center_hz, "channels": list(self.channels),
            "sensors": list(_names(len(self.channels))),
            "phase_offsets_deg": np.degrees(r.phase_rad).tolist(),
            "phase_offsets_std_deg": np.degrees(r.phase_std_rad).tolist(),
            "phase_cal_delays_s": None if r.delay_s is None else r.delay_s.tolist(),
            "phase_cal_delays_std_s": None if r.delay_std_s is None else r.delay_std_s.tolist(),
            "delay_measured": r.delay_s is not None,
            "band_hz": list(r.band_hz), "at_hz": r.at_hz, "coherence": r.coherence.tolist(),
            "residual_deg": np.degrees(r.residual_rad).tolist(), "segments": r.n_segments, "bins": r.n_bins,
            "notes": list(self.notes), "corrected_array": self.corrected.to_dict(),
        }

    def describe(self) -> str:
        """A table for people: per sensor, its channel, phase and delay with their standard deviations."""
        r = self.response
        names = _names(len(self.channels))
        where = "no centre frequency" if self.center_hz is None else f"{self.center_hz / 1e6:.6g} MHz"
        lines = [f"phase calibration from {os.path.basename(self.path)} ({where}, {self.fs_hz:g} Hz): "
                 f"{r.n_segments} segments, band {r.band_hz[0] / 1e3:.4g}..{r.band_hz[1] / 1e3:.4g} kHz "
                 f"({r.n_bins} bins)",
                 f"{'sensor':<7} {'channel':>7} {'phase_deg':>10} {'std_deg':>8} {'delay_ns':>10} {'std_ns':>8} "
                 f"{'coherence':>9}"]
        for k, nm in enumerate(names):
            if r.delay_s is None or r.delay_std_s is None:
                dl, ds = "-", "-"
            else:
                dl, ds = f"{1e9 * r.delay_s[k]:+.3f}", f"{1e9 * r.delay_std_s[k]:.3f}"
            ref = " (reference)" if k == 0 else ""
            lines.append(f"{nm:<7} {self.channels[k]:>7} {math.degrees(r.phase_rad[k]):>+10.3f} "
                         f"{math.degrees(r.phase_std_rad[k]):>8.3f} {dl:>10} {ds:>8} {r.coherence[k]:>9.3f}{ref}")
        lines += [f"note:    {n}" for n in self.notes]
        return "\n".join(lines)


def measure_phase_cal(
    path: str | os.PathLike | RadioCapture,
    geometry: ArrayGeometry | str,
    *,
    nperseg: int = DEFAULT_PHASE_CAL_NPERSEG,
    band_hz: tuple[float, float] | None = None,
) -> PhaseCalibration:
    """Each channel's phase and delay from a capture of one reference fed to every channel.

    Parameters
    ----------
    path : str or path, or RadioCapture
        A complex-baseband SigMF recording (``.sigmf-meta``) or an open capture
        (:func:`~.radio.open_iq` for raw IQ) of a common reference split to all channels:
        wideband (noise, a chirp: phase and delay) or a CW (phase only).
    geometry : ArrayGeometry or str
        The array; its channel map says which capture channel feeds each sensor. Sensor a is
        the reference (its phase and delay are 0).
    nperseg : int >= 16
        Samples per segment of the averaged cross spectra.
    band_hz : (low_hz, high_hz), optional
        Baseband band fitted, Hz; default where the reference has power.

    Returns
    -------
    PhaseCalibration
        With ``corrected``, the array carrying the calibration (:func:`with_phase_cal`).

    Raises
    ------
    CalibrationError
        Not a complex radio capture, too few channels, too short, or no common reference in it.
    """
    g = solver.load_array(geometry)
    if isinstance(path, RadioCapture):
        f = path
    else:
        p = os.fspath(path)
        if not is_sigmf_path(p):
            raise CalibrationError(f"--phase-cal {p!r} is not a radio capture: a phase calibration needs the complex "
                                   "baseband of a coherent receiver, a SigMF recording (NAME.sigmf-meta); a sound "
                                   "file holds real samples")
        try:
            f = open_sigmf(p)
        except RadioError as exc:
            raise CalibrationError(f"--phase-cal: {exc}") from None
    cols = list(g.channels)
    with f:
        name = f.name if isinstance(path, RadioCapture) else os.fspath(path)
        if not f.is_complex:
            raise CalibrationError(f"--phase-cal {name!r} holds real samples ({f.datatype}); a phase calibration "
                                   "needs complex baseband (cf32_le, ci16_le, ci8, ...)")
        if max(cols) >= f.n_channels:
            raise CalibrationError(f"--phase-cal {name!r} has {f.n_channels} channel(s) but the array reads channels "
                                   f"{cols}; record the reference on all {len(cols)} channels")
        try:
            meter = dsp.ResponseMeter(len(cols), f.fs_hz, nperseg=nperseg, reference=0)
            while True:
                blk = f.read(64 * meter.n)
                if blk.shape[0] == 0:
                    break
                meter.add(blk[:, cols])
            resp = meter.result(band_hz)
        except InputError as exc:
            raise CalibrationError(f"--phase-cal {name!r}: {exc}") from None
        fs, fc = f.fs_hz, f.center_hz
    corrected, notes = with_phase_cal(g, resp, fc)
    if resp.delay_s is None:
        notes.insert(0, f"the reference fills {resp.n_bins} bin(s) of {fs / meter.n:.4g} Hz (a CW, fewer than "
                        f"{dsp.PHASE_CAL_MIN_BINS}): the phases are measured at its frequency "
                        f"({resp.at_hz:+.6g} Hz baseband), the delays are NOT measured (taken as 0); a wideband "
                        "reference (noise) measures both")
    if fc is None:
        notes.append("the capture gives no centre frequency: the phases hold at the frequency it was tuned to; "
                     "locate cannot warn when a capture is tuned elsewhere")
    return PhaseCalibration(name, fs, fc, tuple(cols), resp, g, corrected, notes)


def with_phase_cal(geometry: ArrayGeometry, response: dsp.ChannelResponse,
                   center_hz: float | None) -> tuple[ArrayGeometry, list[str]]:
    """The array carrying a phase calibration, and notes on what changed.

    A delay the equaliser removes must not be subtracted again as a channel delay offset:
    the array's ``delay_offsets_s`` (measured through its earlier phase calibration, or
    without one) keep the same total delay correction, ``offsets + old_cal_delays -
    new_cal_delays``, relative to sensor a.
    """
    g = geometry
    notes: list[str] = []
    offsets = g.delay_offsets_s
    new_d = np.zeros(g.n_sensors) if response.delay_s is None else response.delay_s
    if offsets is not None:
        old_d = np.zeros(g.n_sensors) if g.phase_cal_delays_s is None else g.phase_cal_delays_s
        moved = old_d - new_d
        if np.any(moved != 0.0):
            offsets = offsets + moved
            offsets = offsets - offsets[0]
            notes.append("the array's delay_offsets_s are reduced by the delays the phase calibration now removes "
                         f"(by {', '.join(f'{1e9 * v:+.3f}' for v in -moved)} ns), so that no delay is corrected "
                         "twice")
    name = g.name if g.name.endswith("calibrated") or not g.name else g.name + " phase-calibrated"
    corrected = ArrayGeometry(g.positions_m, g.channels, name or "phase-calibrated", g.rigid_sphere_radius_m,
                              g.sphere_centre_m, offsets, response.phase_rad, response.delay_s, center_hz)
    return corrected, notes
