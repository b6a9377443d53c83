"""Bits of the per-row ``flags`` of a solution. Zero means a clean solve."""

from __future__ import annotations

import numpy as np

INVALID = 1  #: the row had NaN or inf: nothing was solved
DEGENERATE = 2  #: the delays give no direction (all equal, or a zero vector)
CLIPPED = 4  #: a reading exceeded its physical limit (|r'_k| > R) and was clipped
FARFIELD_FALLBACK = 8  #: exact solver: no near source fits better than the noise explains; far-field direction
AMBIGUOUS = 16  #: two solutions fit the delays (near-field pair, or degraded-mode mirrors)
DEGRADED = 32  #: three-sensor solve (docs/method.md section 5)
INCONSISTENT = 64  #: far-field consistency ratio far from 1 (multipath, noise, wrong c or order)
NO_RANGE = 128  #: exact solver: the range is not observable here (range_m is NaN)

FLAG_NAMES = {
    INVALID: "invalid_input",
    DEGENERATE: "degenerate",
    CLIPPED: "clipped",
    FARFIELD_FALLBACK: "farfield_fallback",
    AMBIGUOUS: "ambiguous",
    DEGRADED: "degraded",
    INCONSISTENT: "inconsistent",
    NO_RANGE: "no_range",
}

#: flags after which the direction is not a number
NO_DIRECTION = INVALID | DEGENERATE


def flag_names(flags: int | np.integer) -> list[str]:
    """Names of the bits set in one flags value, e.g. ``['clipped', 'inconsistent']``."""
    f = int(flags)
    return [name for bit, name in FLAG_NAMES.items() if f & bit]


__all__ = [
    "INVALID",
    "DEGENERATE",
    "CLIPPED",
    "FARFIELD_FALLBACK",
    "AMBIGUOUS",
    "DEGRADED",
    "INCONSISTENT",
    "NO_RANGE",
    "NO_DIRECTION",
    "FLAG_NAMES",
    "flag_names",
]
