"""Input checks shared by every public function of tetraloc (``dsp``, ``solver``, ``pipelines``).

Every checker returns a contiguous float64 (or complex128) array or a float, and
raises :class:`tetraloc.errors.InputError` (a ``ValueError``) with a message that
repeats the bad value and says what is accepted: one kind of error for one kind of
mistake, whichever package finds it.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError


__all__ = [
    "check_number",
    "check_fs",
    "check_positive",
    "check_speed",
    "check_block",
    "check_signal",
    "check_positions",
    "check_window",
]


def check_number(value: float, name: str, unit: str = "", *, positive: bool = False, nonneg: bool = False) -> float:
    """``value`` as a finite float (``positive``: > 0; ``nonneg``: >= 0); ``unit`` names its unit."""
    in_unit = f" in {unit}" if unit else ""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number{in_unit}; got {value!r}") from None
    if not math.isfinite(v) or (positive and v <= 0) or (nonneg and v < 0):
        need = "a finite positive" if positive else "a finite non-negative" if nonneg else "a finite"
        raise InputError(f"{name} must be {need} number{in_unit}; got {value!r}")
    return v


def check_fs(fs_hz: float) -> float:
    """``fs_hz`` as a float after checking it is a finite positive rate in Hz."""
    try:
        fs = float(fs_hz)
    except (TypeError, ValueError):
        raise InputError(f"fs_hz must be a sampling rate in Hz; got {fs_hz!r}") from None
    if not math.isfinite(fs) or fs <= 0.0:
        raise InputError(f"fs_hz must be a finite positive sampling rate in Hz; got {fs_hz!r}")
    return fs


def check_positive(value: float, name: str, unit: str, *, allow_zero: bool = False) -> float:
    """``value`` as a finite float > 0 (or >= 0 with ``allow_zero``)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number in {unit}; got {value!r}") from None
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        need = ">= 0" if allow_zero else "> 0"
        raise InputError(f"{name} must be a finite number {need} in {unit}; got {value!r}")
    return v


def check_speed(speed_m_s: float) -> float:
    """A finite positive propagation speed in m/s."""
    try:
        c = float(speed_m_s)
    except (TypeError, ValueError):
        raise InputError(f"speed of propagation must be a number in m/s; got {speed_m_s!r}") from None
    if not math.isfinite(c) or c <= 0.0:
        raise InputError(
            "speed of propagation must be a finite positive number in m/s (343 in air at 20 C, "
            f"about 1482 in water, 299792458 for radio); got {speed_m_s!r}"
        )
    return c


def check_block(
    block: ArrayLike,
    *,
    name: str = "block",
    min_samples: int = 1,
    min_channels: int = 1,
    allow_complex: bool = False,
    require_finite: bool = True,
) -> NDArray:
    """A (n_samples, n_channels) block as a C-contiguous float64 (or complex128) array."""
    try:
        a = np.asarray(block)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be an array of samples: {exc}") from None
    if a.ndim != 2:
        raise InputError(
            f"{name} has shape {a.shape}; expected (n_samples, n_channels) as soundfile gives "
            "(use block[:, None] for a single channel)"
        )
    if np.iscomplexobj(a):
        if not allow_complex:
            raise InputError(
                f"{name} is complex; this function takes real samples (use limit() for complex "
                "baseband, or pass block.real)"
            )
        a = np.ascontiguousarray(a, dtype=np.complex128)
    else:
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
            raise InputError(f"{name} must hold numbers; got dtype {a.dtype}")
        a = np.ascontiguousarray(a, dtype=np.float64)
    n, m = a.shape
    if m > n and m > 8:
        raise InputError(
            f"{name} has shape {a.shape}: more channels than samples, so it looks transposed; "
            "blocks are (n_samples, n_channels) -- pass block.T"
        )
    if m < min_channels:
        hint = " (is it transposed? pass block.T)" if n >= min_channels and n < m else ""
        raise InputError(f"{name} has {m} channel(s); this needs at least {min_channels}{hint}")
    if n < min_samples:
        hint = " (is it transposed? pass block.T)" if m >= min_samples else ""
        raise InputError(f"{name} has {n} sample(s) per channel; this needs at least {min_samples}{hint}")
    if require_finite and not np.all(np.isfinite(a)):
        bad = np.flatnonzero(~np.all(np.isfinite(a), axis=0)).tolist()
        raise InputError(
            f"{name} has NaN or inf samples on channel(s) {bad}; check channel_health() and "
            "drop or repair those channels first"
        )
    return a


def check_signal(x: ArrayLike, name: str, min_samples: int = 2) -> NDArray[np.float64]:
    """A finite real 1-D signal as contiguous float64."""
    a = np.asarray(x)
    if np.iscomplexobj(a):
        raise InputError(f"{name} is complex; pass a real signal")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim != 1:
        raise InputError(f"{name} has shape {a.shape}; expected a 1-D signal (one channel)")
    if a.shape[0] < min_samples:
        raise InputError(f"{name} has {a.shape[0]} samples; need at least {min_samples}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} has {int(np.sum(~np.isfinite(a)))} NaN or inf samples")
    return a


def check_positions(positions_m: ArrayLike, n_channels: int | None = None) -> NDArray[np.float64]:
    """Sensor positions (M, 3) in metres, finite and distinct."""
    try:
        p = np.ascontiguousarray(positions_m, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"positions_m must be an (M, 3) array of metres: {exc}") from None
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
        raise InputError(f"positions_m has shape {p.shape}; expected (M, 3) in metres with M >= 2")
    if not np.all(np.isfinite(p)):
        raise InputError(f"positions_m must be finite metres; got {p.tolist()}")
    if n_channels is not None and p.shape[0] != n_channels:
        raise InputError(
            f"positions_m has {p.shape[0]} sensors but the block has {n_channels} channels; "
            "give one position per channel, in channel order"
        )
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    d[np.diag_indices_from(d)] = np.inf
    if d.min() <= 0.0:
        raise InputError(f"positions_m has two sensors at the same place: {p.tolist()}")
    return p


def check_window(start: int | None, stop: int | None, n: int, name: str = "window") -> tuple[int, int]:
    """Clip a sample window [start, stop) to [0, n) and check it is not empty."""
    s = 0 if start is None else int(start)
    e = n if stop is None else int(stop)
    s2, e2 = max(s, 0), min(e, n)
    if e2 - s2 < 2:
        raise InputError(
            f"{name} [{start}, {stop}) holds {max(e2 - s2, 0)} sample(s) of a {n}-sample block; "
            "give start < stop inside the block"
        )
    return s2, e2
