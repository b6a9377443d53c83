"""What both estimators share: the set-up, the channels' health, conditioning, the solve.

The per-channel health records come from one function (:func:`assess_channels`),
with ``dsp``'s thresholds (:class:`dsp.HealthLimits`); the solver step that
turns per-channel delays into a filled :class:`Estimate` is :func:`solve` (or
:func:`solve_full` and :func:`fill_full` for a batch).
"""

from __future__ import annotations

import functools
import math
from typing import Any
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tetraloc import dsp, solver

from .options import Estimate, LocateError, LocateOptions, num

__all__ = [
    "CoreSetup",
    "make_setup",
    "assess_channels",
    "condition",
    "solve",
    "solve_full",
    "sensor_geometry",
    "batch_rows",
    "fill_full",
    "near_field",
    "gcc_channel_sigma_s",
    "mean_of_few",
    "consistency_factor",
    "hann",
    "offset_spread_s",
    "SphereRefiner",
    "SPHERE_METHOD",
    "gcc_lag_speed",
    "fill_height_range",
]


@dataclass(frozen=True, eq=False)
class CoreSetup:
    """The options and the capture's layout, as both estimators need them.

    Attributes
    ----------
    o : LocateOptions
    fs : float
        Sampling rate, Hz.
    sensor_channel : list of int
        Capture channel of each sensor; -1 where the capture lacks it.
    available : ndarray of bool
        Sensors with a capture channel.
    pos : ndarray, shape (M, 3)
        Sensor positions about their centroid, metres.
    transit_s : float
        Longest transit time across the array, seconds.
    limits : dsp.HealthLimits
        The channel-health thresholds.
    sensor_names : list
        Each sensor's name in the records (vertex names A-D of a tetrahedron, else indices).
    """

    o: LocateOptions
    fs: float
    sensor_channel: list[int]
    available: NDArray[np.bool_]
    pos: NDArray[np.float64]
    transit_s: float
    limits: dsp.HealthLimits
    sensor_names: list[str | int]


def make_setup(options: LocateOptions, fs_hz: float, n_channels: int) -> CoreSetup:
    """Check the capture against the options (channels, Nyquist) and lay it out."""
    fs = float(fs_hz)
    g = options.geometry
    sensor_channel = [c if c < n_channels else -1 for c in g.channels]
    available = np.array([c >= 0 for c in sensor_channel])
    if int(available.sum()) < 3:
        raise LocateError(
            f"capture has {n_channels} channel(s) but the array needs its sensors on channels "
            f"{list(g.channels)}; a tetrahedral array needs 4 channels (or 3 for the degraded "
            "mode)"
        )
    nyq = fs / 2
    if options.band_hz is not None and options.band_hz[1] > nyq:
        raise LocateError(
            f"band {options.band_hz[0]:g}:{options.band_hz[1]:g} Hz reaches above the Nyquist "
            f"frequency {nyq:g} Hz of this {fs:g} Hz capture; choose HI below {nyq:g}"
        )
    if options.band_hz is not None and options.band_hz[0] < -nyq:
        raise LocateError(
            f"band {options.band_hz[0]:g}:{options.band_hz[1]:g} Hz reaches below -{nyq:g} Hz, the lower edge of "
            f"this {fs:g} Hz capture's baseband; choose LO above -{nyq:g}"
        )
    four = g.n_sensors == 4
    names: list[str | int] = [solver.VERTEX_NAMES[k] if k < 4 and four else k for k in range(len(sensor_channel))]
    return CoreSetup(options, fs, sensor_channel, available, g.centred_m, g.max_transit_s(options.speed_m_s),
                     dsp.HealthLimits(), names)


def assess_channels(setup: CoreSetup, x: NDArray):
    """The health of a block's channels and the sensors to use.

    Returns ``(records, any_nonfinite, all_dead, use, why)``: one record (dict)
    per sensor for the estimate's ``channels``; whether an available channel
    has NaN or inf samples; whether every available channel is dead (silence);
    the sensors to use (bool (M,)): the healthy ones, else, when fewer than
    three are, also the clipped ones (clipping alone does not stop delay
    estimation); ``why`` says why there are too few (else None).
    """
    f = setup.limits.figures(x)
    rms, clip, bad, dead, clipped, good = f.rms, f.clip_fraction, f.n_nonfinite, f.dead, f.clipped, f.ok
    names = setup.sensor_names
    records = []
    ok = []
    usable = []
    any_bad = False
    all_dead = True
    for k, c in enumerate(setup.sensor_channel):
        a = c >= 0
        r = rms[k]
        ok.append(good[k] and a)
        usable.append(not dead[k] and bad[k] == 0 and a)
        if a and bad[k] > 0:
            any_bad = True
        if a and not dead[k]:
            all_dead = False
        records.append(
            {
                "sensor": names[k],
                "channel": c if a else None,
                "rms_dbfs": num(20 * math.log10(r)) if a and r > 0 else None,
                "clip_fraction": num(clip[k]) if a else None,
                "nonfinite": bad[k] if a else 0,
                "ok": bool(good[k] and a),
                "state": "missing" if not a else (
                    "nonfinite" if bad[k] else "dead" if dead[k] else
                    "clipped" if clipped[k] else "ok"),
            }
        )
    if sum(ok) >= 3:
        use, why = np.array(ok), None
    elif sum(usable) >= 3:
        use, why = np.array(usable), None
    else:
        use, why = np.array(ok), f"only {sum(usable)} working channel(s); at least 3 are needed"
    return records, any_bad, all_dead, use, why


def condition(setup: CoreSetup, x: NDArray, band: tuple[float, float], *, dc: bool = True) -> NDArray:
    """Mean removed (``dc``), band-passed where ``band`` is narrower than the capture, limited (option)."""
    y = dsp.remove_dc(x) if dc else x
    lo, hi = band
    if lo > 0 or hi < 0.98 * setup.fs / 2:
        y = dsp.bandpass(y, setup.fs, lo if lo > 0 else None, hi if hi < 0.98 * setup.fs / 2 else None)
    if setup.o.limiter:
        y = dsp.limit(y, setup.o.limiter)
    return y


def _acoustic(setup: CoreSetup, delays_s: NDArray, idx: NDArray) -> NDArray:
    """The measured delays of the sensors ``idx`` without their channels' delay offsets (the array's
    ``delay_offsets_s``; measured = acoustic + offset); unchanged for an array without offsets."""
    off = setup.o.geometry.delay_offsets_s
    return delays_s if off is None else delays_s - off[idx]


def offset_spread_s(setup: CoreSetup, use: NDArray) -> NDArray | float:
    """How far the channel delay offsets can move each pair delay of the sensors ``use``:
    ``|offset_i - offset_j|`` per pair, seconds (0.0 for an array without offsets), added to the lag bounds."""
    off = setup.o.geometry.delay_offsets_s
    if off is None:
        return 0.0
    o = off[np.asarray(use)]
    pr = dsp.channel_pairs(o.shape[0])
    return np.abs(o[pr[:, 0]] - o[pr[:, 1]])


def solve(setup: CoreSetup, delays_s: NDArray, use: NDArray, sigma_s: float, est: Estimate) -> Estimate:
    """Per-channel delays of the sensors ``use`` -> a direction, filled into ``est``."""
    o = setup.o
    c = o.speed_m_s
    idx = np.nonzero(use)[0]
    if len(idx) >= 4:
        method, s = solve_full(setup, delays_s, use, sigma_s)
        return fill_full(est, method, s, None, near_field(setup, delays_s, use, sigma_s, method))
    else:
        d = solver.solve_degraded(_acoustic(setup, delays_s, idx) * c, o.geometry,
                                  (int(idx[0]), int(idx[1]), int(idx[2])), height_sign=o.height_sign)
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
        est.flags = solver.flag_names(int(d.flags))
        if not np.all(np.isfinite(d.direction)):
            est.status = "no_source"
            est.reason = "the three working channels give no direction"
    return est


def sensor_geometry(setup: CoreSetup, idx: NDArray) -> solver.ArrayGeometry:
    """The array of the sensors ``idx`` (indices, ascending): the whole array when all are used."""
    g = setup.o.geometry
    return g if len(idx) == g.n_sensors else g.subset(idx.tolist())


def solve_full(setup: CoreSetup, delays_s: NDArray, use: NDArray, sigma_s):
    """The solver on four or more sensors ``use``: (method, Solution); delays (M,) or (N, M)."""
    o = setup.o
    idx = np.nonzero(use)[0]
    g = sensor_geometry(setup, idx)
    method: solver.Method = o.method if (o.method != "simplex" or g.is_regular_tetrahedron) else "farfield"
    s = solver.solve_delays(_acoustic(setup, delays_s, idx), g, o.speed_m_s, method, sigma_s=sigma_s,
                            min_range_m=o.min_range_m, max_range_m=o.max_range_m)
    return method, s


#: Fixed ranges of the curvature profile, evenly spaced in inverse range (docs/method.md section 4.5).
PROFILE_POINTS = 8
#: A profile fit within this much chi-squared of the best counts in full (the 68 % interval of one
#: parameter), one this far or more not at all (95 %), and one between with a weight falling linearly:
#: a fit just past the interval's edge no longer drops its whole departure from the std
#: (docs/method.md section 4.5).
PROFILE_FULL_CHI2 = 1.0
PROFILE_NONE_CHI2 = 4.0
#: The near-field check looks no nearer than this many apertures (nearer, four sensors admit spurious
#: near solutions a few array sizes away for far sources; docs/method.md section 4.5).
NEAR_CHECK_MIN_APERTURES = 10.0
#: A far-field row whose exact check kept the far field while a near solution at least this many
#: apertures away (and nearer than :data:`NEAR_CHECK_MIN_APERTURES`) fits about as well is flagged
#: ``near_twin``: four sensors cannot tell the two apart, and its std covers only the far answer
#: (docs/method.md section 4.5).
NEAR_TWIN_MIN_APERTURES = 4.0


def near_field(setup: CoreSetup, delays_s: NDArray, use: NDArray, sigma_s, method: str, far=None):
    """The exact solver on the delays a far-field method solved: a near source's answer, or None.

    A source a few tens of array sizes away curves the wavefront, and a far-field
    solve of its delays is biased by up to about ``0.11 aperture / range`` rad; the
    exact solver sees the curvature but also fits a wrong speed of sound with a
    near "source" (docs/method.md section 4.5). :func:`fill_full` says which rows
    curve (flag ``near_field``) and adds the difference of the two directions to
    the far-field row's reported uncertainty, instead of choosing one answer.

    ``far``: the far-field :class:`~tetraloc.solver.Solution` of the same rows. With it the
    answer is a :class:`NearCheck`: also the curvature profile (:func:`_curvature_profile`),
    which covers curvature too weak for the likelihood test (section 4.3) but larger than the
    noise, and the far-field fit's Birge ratio (section 7.3); without it the exact solve alone.
    """
    if method == "exact" or setup.o.geometry.is_rigid_sphere:  # a sphere array's answer is the model fit's
        return None
    o = setup.o
    idx = np.nonzero(use)[0]
    g = sensor_geometry(setup, idx)
    d = _acoustic(setup, delays_s, idx)
    # fill_full reads the test's direction and flags, never its stds (2 M exact-kernel runs)
    test = solver.solve_delays(d, g, o.speed_m_s, "exact", sigma_s=sigma_s,
                               min_range_m=o.min_range_m, max_range_m=o.max_range_m, stds=False)
    if far is None:
        return test
    d_az, d_el, birge = _curvature_profile(o, np.atleast_2d(d), g, sigma_s, far)
    twin = _near_twin(o, g, test)
    if d.ndim == 1:
        return NearCheck(test, float(d_az[0]), float(d_el[0]), float(birge[0]), float(twin[0]))
    return NearCheck(test, d_az, d_el, birge, twin)


def _near_twin(o: LocateOptions, g, test) -> NDArray:
    """Per row, the range (m) of the exact check's other solution where the check kept the far field
    (``FARFIELD_FALLBACK``) while that near solution fits about as well (``AMBIGUOUS``) and lies between
    :data:`NEAR_TWIN_MIN_APERTURES` and :data:`NEAR_CHECK_MIN_APERTURES` apertures (within the options'
    range limits): closer than the curvature profile looks; NaN elsewhere."""
    flags = np.atleast_1d(test.flags)
    alt = np.atleast_1d(np.asarray(test.alt_range_m, dtype=np.float64))
    lo = max(o.min_range_m, NEAR_TWIN_MIN_APERTURES * g.aperture_m)
    hi = min(max(o.min_range_m, NEAR_CHECK_MIN_APERTURES * g.aperture_m), o.max_range_m)
    kept_far = (flags & (solver.flags.AMBIGUOUS | solver.flags.FARFIELD_FALLBACK)) == (
        solver.flags.AMBIGUOUS | solver.flags.FARFIELD_FALLBACK)
    with np.errstate(invalid="ignore"):
        twin = kept_far & (alt >= lo) & (alt < hi)
    return np.where(twin, alt, np.nan)


def _curvature_profile(o: LocateOptions, d: NDArray, g, sigma_s, far) -> tuple[NDArray, NDArray, NDArray]:
    """Per row, how far (azimuth and elevation apart, radians) from the far-field direction the
    exact model's fits lie at fixed ranges from :data:`NEAR_CHECK_MIN_APERTURES` apertures out
    to the far field that fit the delays about as well as the best (a profile likelihood over the
    curvature; docs/method.md section 4.5; 0 where none does): the largest departure, each weighted
    by how well its fit does (1 within :data:`PROFILE_FULL_CHI2` of the best chi-squared, 0 from
    :data:`PROFILE_NONE_CHI2`, linear between); and the Birge ratio ``sqrt(max(1, chi2))`` of the
    far-field fit (one degree of freedom; section 7.3)."""
    n = d.shape[0]
    c = o.speed_m_s
    sig = np.broadcast_to(np.asarray(sigma_s, dtype=np.float64), (n,))
    ok_far = np.atleast_1d(np.asarray(far.ok))
    meas = d * c

    def chi2(model):
        e = meas - model
        e = e - e.mean(axis=1, keepdims=True)
        return np.sum(e * e, axis=1) / (sig * c) ** 2

    u_far = np.nan_to_num(np.atleast_2d(far.direction))
    chi_far = chi2(solver.far_field_range_differences(u_far, g))
    best = np.where(ok_far, chi_far, np.inf)
    r_min = max(o.min_range_m, NEAR_CHECK_MIN_APERTURES * g.aperture_m)
    az_far = np.atleast_1d(far.azimuth)
    el_far = np.atleast_1d(far.elevation)
    ranges = np.array([r_min * PROFILE_POINTS / j for j in range(PROFILE_POINTS, 0, -1)])  # even in 1/range
    ranges = ranges[ranges < o.max_range_m]
    d_az = np.zeros(n)
    d_el = np.zeros(n)
    if ranges.size:  # every range at once, (n, ranges): the same elementwise arithmetic as one by one
        u, rss = solver.fixed_range_fits(meas, g, ranges, u_far)
        x2 = rss / ((sig * c) ** 2)[:, None]
        x2 = np.where(ok_far[:, None] & np.isfinite(x2), x2, np.inf)
        az = np.arctan2(u[:, :, 1], u[:, :, 0])
        el = np.arcsin(np.clip(u[:, :, 2], -1.0, 1.0))
        best = np.minimum(best, np.min(x2, axis=1))
        with np.errstate(invalid="ignore"):  # inf - inf where no fit is finite: weight 0
            w = np.clip((PROFILE_NONE_CHI2 - (x2 - best[:, None])) / (PROFILE_NONE_CHI2 - PROFILE_FULL_CHI2),
                        0.0, 1.0)
        w = np.where(ok_far[:, None] & np.isfinite(x2), w, 0.0)
        d_az = np.max(np.where(w > 0, w * np.abs((az - az_far[:, None] + np.pi) % (2 * np.pi) - np.pi), 0.0), axis=1)
        d_el = np.max(np.where(w > 0, w * np.abs(el - el_far[:, None]), 0.0), axis=1)
    return d_az, d_el, np.sqrt(np.maximum(1.0, np.where(ok_far, chi_far, 1.0)))


@dataclass(frozen=True)
class NearCheck:
    """:func:`near_field`'s answer: ``test`` the exact solve within the options' range limits
    (its near solution flags the row ``near_field``), the curvature profile's widest departures
    from the far-field direction (``d_az``, ``d_el``, radians), which widen the row's
    uncertainty, the far-field fit's Birge ratio ``sqrt(max(1, chi2))``, which scales its
    noise std, and ``twin_m``, the range of a near solution that fits as well (:func:`_near_twin`;
    NaN: none), which flags the row ``near_twin``; arrays per row, or scalars for one row."""

    test: solver.Solution
    d_az: Any
    d_el: Any
    birge: Any
    twin_m: Any = math.nan


#: Flags set before the solve that :func:`fill_full` keeps.
_FRONT_END_FLAGS = ("carrier_phase", "cycle_resolved", "cycle_tracked", "cycle_ambiguous", "gated", "lobe_resolved",
                     "fused")


class _RowLists:
    """The fields of a batch's solution that :func:`fill_full` reads, as Python lists: one
    ``tolist`` per field per batch instead of a numpy scalar per field and row (the same values)."""

    __slots__ = ("flags", "ok", "azimuth", "elevation", "range_m", "azimuth_std", "elevation_std",
                 "consistency")

    def __init__(self, s, fields: tuple[str, ...]):
        for f in fields:
            setattr(self, f, _listed(getattr(s, f)))


def _listed(v):
    return v.tolist() if isinstance(v, np.ndarray) else v


def batch_rows(s, near=None):
    """``(s, near)`` of a batch (arrays per row) with the fields :func:`fill_full` reads as Python
    lists, for many :func:`fill_full` calls on its rows (``near``: None, a solution or a
    :class:`NearCheck`)."""
    rows = _RowLists(s, _RowLists.__slots__)
    if near is None:
        return rows, None
    if isinstance(near, NearCheck):
        test = _RowLists(near.test, ("ok", "flags", "azimuth", "elevation", "range_m"))
        return rows, NearCheck(test, _listed(near.d_az), _listed(near.d_el), _listed(near.birge),  # type: ignore[arg-type]
                               _listed(near.twin_m))
    return rows, _RowLists(near, ("ok", "flags", "azimuth", "elevation", "range_m"))


def fill_full(est: Estimate, method: str, s, i: int | None, near=None) -> Estimate:
    """Fill ``est`` from a solution (row ``i`` of a batch, or the single one for None).

    ``near``: :func:`near_field`'s solution of the same rows, or None.
    """
    def at(v):
        return v if i is None else v[i]

    est.mode = "full"
    est.method = method
    # what the front end said about the delays (a radio block's carrier phase) stays
    flags = [f for f in est.flags if f in _FRONT_END_FLAGS] + solver.flag_names(at(s.flags))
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
    if near is None:
        return est
    if isinstance(near, NearCheck):
        birge = float(at(near.birge))
        est.azimuth_std_deg *= birge  # delays that fit a plane wave worse than their noise says
        est.elevation_std_deg *= birge
        test = near.test
    else:
        test = near
    d_az = d_el = 0.0
    if bool(at(test.ok)) and not int(at(test.flags)) & solver.flags.FARFIELD_FALLBACK:
        d_az = (math.degrees(float(at(test.azimuth))) - est.azimuth_deg + 180.0) % 360.0 - 180.0
        d_el = math.degrees(float(at(test.elevation))) - est.elevation_deg
        if d_az or d_el:
            est.flags = [*flags, "near_field"]
            est.near_check_range_m = num(at(test.range_m))
            est.near_check_shift_deg = angle_between_deg(est.azimuth_deg, est.elevation_deg,
                                                          math.degrees(float(at(test.azimuth))),
                                                          math.degrees(float(at(test.elevation))))
    if isinstance(near, NearCheck):  # curvature too weak for the test but above the noise
        d_az = max(abs(d_az), math.degrees(float(at(near.d_az))))
        d_el = max(abs(d_el), math.degrees(float(at(near.d_el))))
        if math.isfinite(float(at(near.twin_m))):
            est.flags = [*est.flags, "near_twin"]
    est.azimuth_std_deg = math.hypot(est.azimuth_std_deg, d_az)
    est.elevation_std_deg = math.hypot(est.elevation_std_deg, d_el)
    return est


def angle_between_deg(az1: float, el1: float, az2: float, el2: float) -> float:
    """The angle between two directions (azimuth, elevation in degrees; docs/conventions.md), degrees."""
    a1, e1, a2, e2 = (math.radians(v) for v in (az1, el1, az2, el2))
    u = (math.cos(e1) * math.cos(a1), math.cos(e1) * math.sin(a1), math.sin(e1))
    v = (math.cos(e2) * math.cos(a2), math.cos(e2) * math.sin(a2), math.sin(e2))
    cross = math.hypot(u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
    return math.degrees(math.atan2(cross, u[0] * v[0] + u[1] * v[1] + u[2] * v[2]))


def fill_height_range(estimates: list[Estimate], height_m: float | None) -> list[Estimate]:
    """``range_m`` from the source's known height and each located estimate's elevation, where the
    method gave none (:func:`tetraloc.solver.range_from_height`; docs/method.md section 6)."""
    if height_m is None:
        return estimates
    for e in estimates:
        if e.status == "ok" and e.elevation_deg is not None and (e.range_m is None or not math.isfinite(e.range_m)):
            r, obs = solver.range_from_height(height_m, math.radians(e.elevation_deg))
            if bool(obs):
                e.range_m = float(r)
                if "range_from_height" not in e.flags:
                    e.flags = [*e.flags, "range_from_height"]
    return estimates


#: Scale of the coherence-based GCC delay noise of PHAT: PHAT weights every bin alike, so
#: its peak's shortfall ``1 - rho`` is set by the weak bins and overstates its errors by
#: about this factor (calibrated on simulated broadband captures; the error/std ratio is
#: measured by ``python -m benchmarks``). SCOT and the other weightings, which weight a bin
#: by its power, need no scale.
_GCC_SIGMA_CAL_PHAT = 0.65


def gcc_channel_sigma_s(peak: NDArray, n: int, band: tuple[float, float], fs: float,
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
    rho = min(max(mean_of_few(peak), 1e-3), 1.0 - 1e-6)
    lo, hi = band[0] / fs, band[1] / fs
    sum_w2 = max(n * (2.0 * math.pi) ** 2 * (hi**3 - lo**3) / 3.0, 1e-12)
    var_pair = (1.0 - rho * rho) / (rho * rho * sum_w2)  # samples^2
    cal = _GCC_SIGMA_CAL_PHAT if weighting == "phat" else 1.0
    return max(cal * math.sqrt(var_pair / 2.0) / fs, residual_s, 1e-6 / fs)


def mean_of_few(v: NDArray) -> float:
    """The mean of a few values, as ``float(np.mean(v))`` gives for fewer than eight (numpy's
    sum is then sequential), without its per-call overhead."""
    a = v.tolist() if isinstance(v, np.ndarray) else list(v)
    return sum(a) / len(a) if len(a) < 8 else float(np.mean(v))


def consistency_factor(est: Estimate) -> float:
    """Quality factor from the far-field consistency ratio (1 for a plane wave).

    A near source that the exact solver located with a range departs from far-field
    consistency by its curvature, not by an error: no penalty then.
    """
    if est.consistency is None or (est.range_m is not None and math.isfinite(est.range_m)):
        return 1.0
    return math.exp(-abs(est.consistency - 1.0) / 0.2)


@functools.lru_cache(maxsize=16)
def hann(n: int) -> NDArray:
    """A read-only Hann window of n points (cached)."""
    w = np.hanning(n)
    w.flags.writeable = False
    return w


#: A rigid sphere lengthens the delays between capsules up to about 1.5 times the free-field
#: ones (docs/method.md section 12.3): the GCC lag bounds of a sphere array are that much wider.
_SPHERE_LAG_FACTOR = 1.5


def gcc_lag_speed(setup: CoreSetup) -> float:
    """The speed that sets the GCC lag bounds ``|s_i - s_j| / c``: the speed of sound, over
    :data:`_SPHERE_LAG_FACTOR` on a rigid-sphere array (whose delays are longer)."""
    c = setup.o.speed_m_s
    return c / _SPHERE_LAG_FACTOR if setup.o.geometry.is_rigid_sphere else c


#: ``Estimate.method`` of an answer fitted to a rigid sphere's transfer (:class:`SphereRefiner`).
SPHERE_METHOD = "rigid_sphere"
#: Fewest bins in the band for the sphere fit (two angles and a signal per bin).
_SPHERE_MIN_BINS = 4
#: Consistency farther than this from 1 flags the estimate ``inconsistent`` (the solvers' default).
_SPHERE_CONSISTENCY_TOL = 0.25


class SphereRefiner:
    """The direction of a rigid-sphere array fitted to its exact transfer (docs/method.md section 12.4).

    The free-field answer of the GCC delays is the start; ``solver.refine_direction``
    fits the direction to the block's cross-spectra over the band's bins with the
    sphere's scattering model (phase and level), and gives the standard deviations
    from the model's Fisher information and the consistency figure (the fitted scale
    of the frequency axis, 1 when the model holds). The models are cached per sensor
    set and bin grid.

    Parameters
    ----------
    setup : CoreSetup
    """

    def __init__(self, setup: CoreSetup):
        self.setup = setup
        self._models: dict = {}

    def model(self, use: NDArray, freqs_hz: NDArray) -> solver.ArrayModel:
        """The sphere model of the sensors ``use`` at these bins (cached)."""
        f = freqs_hz
        key = (use.tobytes(), f.shape[0], float(f[0]), float(f[-1]))
        m = self._models.get(key)
        if m is None:
            if len(self._models) > 64:
                self._models.clear()
            o = self.setup.o
            idx = np.flatnonzero(use)
            g = sensor_geometry(self.setup, idx)
            m = self._models[key] = solver.array_model(g, f, o.speed_m_s)
        return m

    def refine(self, est: Estimate, spectra: dsp.CrossSpectra | None, use: NDArray) -> Estimate:
        """Replace a located full-mode estimate's direction, std and consistency by the sphere fit's."""
        if (spectra is None or est.status != "ok" or est.mode != "full" or est.azimuth_deg is None
                or est.elevation_deg is None or spectra.freqs_hz.shape[0] < _SPHERE_MIN_BINS):
            return est
        u0 = solver.direction_vector(math.radians(est.azimuth_deg), math.radians(est.elevation_deg))
        fit = solver.refine_direction(spectra.matrices, None, self.model(use, spectra.freqs_hz), None, u0,
                                      independence=spectra.independence)
        flags = [f for f in est.flags if f not in ("near_field", "near_twin", "inconsistent")]
        if not (np.all(np.isfinite(fit.direction)) and math.isfinite(fit.azimuth_std)
                and math.isfinite(fit.consistency)):
            est.flags = [*flags, "sphere_fit_failed"]
            return est
        est.method = SPHERE_METHOD
        est.azimuth_deg = math.degrees(fit.azimuth)
        est.elevation_deg = math.degrees(fit.elevation)
        est.range_m = None
        est.azimuth_std_deg = math.degrees(fit.azimuth_std)
        est.elevation_std_deg = math.degrees(fit.elevation_std)
        est.consistency = fit.consistency
        if abs(fit.consistency - 1.0) > _SPHERE_CONSISTENCY_TOL:
            flags.append("inconsistent")
        est.flags = flags
        return est
