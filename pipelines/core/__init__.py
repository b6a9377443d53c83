"""The block core, split by what it does.

- :mod:`.buffer`: :class:`SampleBuffer`, the samples by absolute index;
- :mod:`.continuous`: :class:`ContinuousEstimator`, one estimate per analysis block;
- :mod:`.ping`: :class:`PingEstimator`, the pulse detector and broadband pulses;
  :mod:`.pinger`: :class:`PingerPhase`, tone bursts by carrier phase with the
  whole-cycle prior;
- :mod:`.shared`: what both estimators use (channel health records, the solve);
- :mod:`.block`: :class:`BlockCore`, the buffer and one estimator behind ``feed`` / ``flush``;
- :mod:`.auto`: :func:`decide_mode` and :class:`CoreStarter`, ``auto`` mode in one place;
- :mod:`.options`: :class:`LocateOptions`, :class:`Estimate`, :class:`LocateError`.
"""

from .auto import AUTO_DECIDE_S, CoreStarter, decide_mode
from .block import BlockCore
from .buffer import SampleBuffer
from .continuous import MIN_CONSISTENCY, ContinuousEstimator
from .options import Estimate, LocateError, LocateOptions
from .ping import PING_THRESHOLD_DB, PingEstimator
from .pinger import ECHO_CHI2, PingerPhase
from .shared import CoreSetup

__all__ = [
    "BlockCore",
    "CoreStarter",
    "decide_mode",
    "AUTO_DECIDE_S",
    "SampleBuffer",
    "ContinuousEstimator",
    "PingEstimator",
    "PingerPhase",
    "CoreSetup",
    "LocateOptions",
    "Estimate",
    "LocateError",
    "MIN_CONSISTENCY",
    "PING_THRESHOLD_DB",
    "ECHO_CHI2",
]
