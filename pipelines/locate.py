"""The file pipeline: from a multichannel capture to directions.

One block-processing core, :class:`BlockCore`, turns samples into estimates.
It is fed by :func:`locate_file` (soundfile blocks, bounded memory) and by the
live stream, and it cuts its analysis frames by absolute sample index, so the
same samples give the same estimates however they arrive.

Two modes:

- ``continuous``: one estimate per analysis block (``block_s`` long) of a
  continuous source: GCC on all pairs, least-squares fusion, solver.
- ``ping``: pulses are detected (energy detector with hold-off), each is
  gated on its first arrival (paper Section 7.1: later multipath falls
  outside the gate) and gives one estimate. Narrowband pulses (a pinger's
  tone burst) use the carrier phase on the leading edge with the whole-cycle
  ambiguity resolved; broadband pulses use GCC on the gate.

``auto`` decides from the first seconds of the capture (:class:`CoreStarter`).

The pieces live in :mod:`tetraloc.pipelines.core`; this module is their
public face.
"""

from __future__ import annotations

from .core import (
    AUTO_DECIDE_S,
    ECHO_CHI2,
    MIN_CONSISTENCY,
    PING_THRESHOLD_DB,
    BlockCore,
    CoreStarter,
    Estimate,
    LocateError,
    LocateOptions,
    decide_mode,
)

__all__ = [
    "LocateOptions",
    "Estimate",
    "BlockCore",
    "CoreStarter",
    "decide_mode",
    "AUTO_DECIDE_S",
    "LocateError",
    "MIN_CONSISTENCY",
    "PING_THRESHOLD_DB",
    "ECHO_CHI2",
]
