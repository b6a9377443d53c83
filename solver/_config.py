"""numba settings shared by every kernel of the project (one place, as in stumpy).

fastmath is on, but without ``nnan`` and ``ninf``: a degenerate solve must still
come out as NaN so that the checked public function can flag it.
"""

from __future__ import annotations

import os

#: LLVM fast-math flags: reassociation, contraction, reciprocals, no signed zeros,
#: approximate functions -- but NaN and inf keep their meaning.
FASTMATH = {"reassoc", "contract", "arcp", "nsz", "afn"}

#: Cache compiled kernels on disk so that the compile cost is paid once per machine.
CACHE = os.environ.get("TETRALOC_NUMBA_CACHE", "1") != "0"

__all__ = ["FASTMATH", "CACHE"]
