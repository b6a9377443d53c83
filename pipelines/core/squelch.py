"""The continuous estimator's squelch (``squelch_db``): closed blocks are "no source" before any GCC.

One :class:`tetraloc.dsp.Squelch` decision per analysis block, in the order of the
blocks: a window that starts no later than the last one decided (the fallback window
of a block, docs/method.md section 8.10) takes that block's decision instead of
updating the noise floor a second time.
"""

from __future__ import annotations

import math

from numpy.typing import NDArray

from tetraloc import dsp

from .shared import CoreSetup

__all__ = ["BlockSquelch", "SQUELCH_HISTORY_S", "SQUELCH_HYSTERESIS_DB"]

#: The noise floor is the least block power over this many seconds of blocks (minimum statistics).
SQUELCH_HISTORY_S = 30.0
#: How far below ``squelch_db`` an open squelch closes, dB (at most half of ``squelch_db``).
SQUELCH_HYSTERESIS_DB = 3.0


def _db(p: float) -> str:
    return f"{10.0 * math.log10(p):.1f} dB" if p > 0 else "-inf dB"


class BlockSquelch:
    """The squelch of ``setup.o.squelch_db`` over the analysis blocks of a continuous estimator."""

    def __init__(self, setup: CoreSetup, block_n: int):
        o = setup.o
        assert o.squelch_db is not None
        self.squelch = dsp.Squelch(
            o.squelch_db, hysteresis_db=min(SQUELCH_HYSTERESIS_DB, 0.5 * o.squelch_db),
            history=max(1, int(round(SQUELCH_HISTORY_S * setup.fs / block_n))))
        self._last_start = -1
        self._last: dsp.SquelchDecision | None = None
        #: the block decided last opened the squelch (the one before it was closed): a key-up
        self.just_opened = False

    def closed(self, x: NDArray, start: int) -> str | None:
        """None when the squelch is open for the window ``x`` (samples of the sensors in use) starting at
        sample ``start``; else the reason of its "no source" estimate."""
        if start > self._last_start or self._last is None:
            was_open = self._last is not None and self._last.open
            self._last = self.squelch.update(x)
            self._last_start = start
            self.just_opened = self._last.open and not was_open
        d = self._last
        if d.open:
            return None
        return (f"squelch closed: block power {d.level_db:+.1f} dB over the noise floor ({_db(d.power)} against "
                f"{_db(d.noise_power)} re full scale); it opens at {self.squelch.open_db:+g} dB (--squelch-db)")
