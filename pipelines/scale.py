"""The capture's own scale: what the far-field consistency of a whole run says about c or the array size.

Each estimate's far-field consistency (docs/method.md section 7.1) is the ratio
``q = sum_k r'_k^2 / (u^T S_c^T S_c u)`` of the measured range differences to those a plane wave
at the stated speed c gives on the stated array: with the true speed c_true and an array s times
its stated size, ``q = (s c / c_true)^2``. Over a whole capture of a far source the median of q
therefore measures the product of the two: the capture implies ``c_true = c / sqrt(q)`` if the
array is as stated, or ``s = sqrt(q)`` if c is right (docs/method.md, "Speed of sound").
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable
from dataclasses import dataclass

from tetraloc._validate import check_speed

from .locate import Estimate

__all__ = ["CaptureScale", "capture_scale", "MIN_ESTIMATES", "SCALE_METHODS", "CURVATURE_Q_PER_APERTURE"]

#: Fewest usable estimates for a capture scale: below this the median's spread is not measured.
MIN_ESTIMATES = 5
#: A plane-wave fit of a source at range R moves the consistency by at most this many times
#: aperture / R (noise-free, every direction of a regular tetrahedron, R from 1.5 to 20 apertures:
#: 0.410-0.418), the limit of what a near source's curvature can explain.
CURVATURE_Q_PER_APERTURE = 0.42
#: Solvers whose consistency measures the scale: the plane-wave ones. The exact solver fits a near
#: source's curvature (and fits a wrong c with a near "source"), so its rows do not.
SCALE_METHODS = ("farfield", "simplex")


@dataclass(frozen=True)
class CaptureScale:
    """The median far-field consistency of a run and the speed or array scale it implies.

    Attributes
    ----------
    speed_m_s : float
        The stated speed of sound, m/s.
    n : int
        Estimates used (located, all sensors, a plane-wave solver, not at the delay bound).
    consistency, consistency_std : float
        Median consistency q and its standard error (1.2533 x 1.4826 x MAD x sqrt(F / n), F the
        mean number of blocks a fused estimate averaged, 1 without fusion); NaN when
        not reported.
    implied_speed_m_s, implied_speed_std_m_s : float
        ``c / sqrt(q)`` and its standard error, m/s: the speed the capture implies at the stated
        array size.
    array_scale, array_scale_std : float
        ``sqrt(q)`` and its standard error: the array's size over its stated size, at the stated c.
    reason : str or None
        Why no scale is reported (None when it is).
    near_field : int
        Of the ``n`` estimates used, those flagged ``near_field``: a near source's curvature moves
        the consistency as a wrong speed or array size does, and four sensors cannot tell the two
        apart (docs/method.md section 4.5).
    near_range_m : float
        Where they are half or more and the array's aperture was given: the farthest range at
        which curvature alone could move the consistency that far from 1,
        ``CURVATURE_Q_PER_APERTURE * aperture / |1 - q|`` (NaN otherwise). The summary names it
        when it is beyond the aperture (a source outside the array).
    """

    speed_m_s: float
    n: int
    consistency: float = math.nan
    consistency_std: float = math.nan
    implied_speed_m_s: float = math.nan
    implied_speed_std_m_s: float = math.nan
    array_scale: float = math.nan
    array_scale_std: float = math.nan
    reason: str | None = None
    near_field: int = 0
    near_range_m: float = math.nan
    aperture_m: float = math.nan

    @property
    def reported(self) -> bool:
        return self.reason is None

    def describe(self) -> str:
        """One phrase for the run's summary, e.g. ``the capture implies c = 343.0 +- 0.1 m/s ...``."""
        if self.reason is not None:
            return f"no capture scale: {self.reason}"
        text = (f"the capture implies c = {_pm(self.implied_speed_m_s, self.implied_speed_std_m_s, 1)} m/s, or an "
                f"array {_pm(self.array_scale, self.array_scale_std, 4)} times its stated size at {self.speed_m_s:.1f} "
                f"m/s (median consistency {self.consistency:.4f} of {self.n} estimates)")
        if 2 * self.near_field >= self.n and not self.near_range_m < self.aperture_m:
            where = f" within about {self.near_range_m:.2g} m" if math.isfinite(self.near_range_m) else ""
            text += (f", or a source{where}: {self.near_field} of them are flagged near_field, and a wavefront's "
                     "curvature moves the consistency as a wrong speed does")
        return text

    def to_dict(self) -> dict:
        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {"speed_m_s": self.speed_m_s, "n": self.n, "consistency": num(self.consistency),
                "consistency_std": num(self.consistency_std), "implied_speed_m_s": num(self.implied_speed_m_s),
                "implied_speed_std_m_s": num(self.implied_speed_std_m_s), "array_scale": num(self.array_scale),
                "array_scale_std": num(self.array_scale_std), "reason": self.reason, "near_field": self.near_field,
                "near_range_m": num(self.near_range_m)}


def _pm(value: float, std: float, least: int) -> str:
    """``value +- std`` with two significant digits of ``std`` (at least ``least`` decimals, at most 6)."""
    d = least if not std > 0 else min(6, max(least, 1 - math.floor(math.log10(std))))
    return f"{value:.{d}f} +- {std:.{d}f}"


def _usable(e: Estimate) -> bool:
    q = e.consistency
    return (e.status == "ok" and e.mode == "full" and e.method in SCALE_METHODS and q is not None
            and math.isfinite(q) and q > 0 and "delay_at_bound" not in e.flags)


def capture_scale(estimates: Iterable[Estimate], speed_m_s: float, method: str = "farfield",
                  aperture_m: float | None = None) -> CaptureScale:
    """The capture's own scale from the far-field consistency of its located estimates.

    Parameters
    ----------
    estimates : iterable of Estimate
        The run's estimates; those located with all sensors by a plane-wave solver and not at the
        delay bound are used.
    speed_m_s : float
        The speed of sound the run used, m/s.
    method : {"farfield", "simplex", "exact"}
        The run's solver; with ``exact`` no scale is reported (see :data:`SCALE_METHODS`).
    aperture_m : float, optional
        The array's aperture (``ArrayGeometry.aperture_m``), m: with it, estimates flagged
        ``near_field`` are weighed against the range at which curvature could explain the
        consistency (``CaptureScale.near_range_m``).

    Returns
    -------
    CaptureScale
        With ``reason`` set (and NaN figures) when fewer than :data:`MIN_ESTIMATES` estimates can
        be used or the solver is not a plane-wave one.

    Notes
    -----
    Meaningful for a far source only: a near source's curvature, multipath and reverberation
    all move the consistency away from the scale (in a reverberant room it is biased).

    Examples
    --------
    >>> from tetraloc.pipelines import Estimate
    >>> rows = [Estimate(time_s=0.1 * i, status="ok", mode="full", consistency=q)
    ...         for i, q in enumerate((0.53, 0.531, 0.529, 0.532, 0.53))]
    >>> s = capture_scale(rows, 250.0)
    >>> round(s.implied_speed_m_s, 1), round(s.array_scale, 3)
    (343.4, 0.728)
    >>> capture_scale(rows[:3], 250.0).reason
    '3 usable estimates, 5 needed'
    """
    c = check_speed(speed_m_s)
    if method not in SCALE_METHODS:
        return CaptureScale(c, 0, reason=f"the {method} solver fits a near source's curvature, which its "
                                         "consistency then does not measure")
    used = [(e, float(e.consistency)) for e in estimates if _usable(e) and e.consistency is not None]
    qs = [q for _, q in used]
    n = len(qs)
    if n < MIN_ESTIMATES:
        return CaptureScale(c, n, reason=f"{n} usable estimate{'' if n == 1 else 's'}, {MIN_ESTIMATES} needed")
    q = statistics.median(qs)
    mad = statistics.median(abs(v - q) for v in qs)
    # fused estimates (Estimate.blocks_fused) share blocks: their scatter is that of averages of
    # that many blocks, and n of them hold about n blocks' worth of information, not n * blocks_fused
    fused = statistics.fmean(max(1, int(e.blocks_fused)) for e, _ in used)
    dq = 1.2533 * 1.4826 * mad * math.sqrt(fused / n)
    root = math.sqrt(q)
    near = sum(1 for e, _ in used if "near_field" in e.flags)
    near_range = math.nan
    if aperture_m is not None and 2 * near >= n:
        near_range = CURVATURE_Q_PER_APERTURE * float(aperture_m) / abs(1.0 - q) if q != 1.0 else math.inf
    return CaptureScale(c, n, consistency=q, consistency_std=dq, implied_speed_m_s=c / root,
                        implied_speed_std_m_s=0.5 * c * dq / (q * root), array_scale=root,
                        array_scale_std=0.5 * dq / root, near_field=near, near_range_m=near_range,
                        aperture_m=math.nan if aperture_m is None else float(aperture_m))
