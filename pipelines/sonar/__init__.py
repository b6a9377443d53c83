"""Spherical sonar: pulse echoes of a centroid transmitter into a 3D point map (docs/method.md section 9.2).

A transmitter at the array centroid sends a pulse; sample 0 of a capture is the
transmit instant (or ``t0_s``), and with a repetition ``period_s`` every period
holds one ping. For each ping the four receive buffers go through

1. **matched filter** against the pulse (FFT, analytic output, normalised so
   that an echo ``a * pulse`` peaks at ``a``; :class:`dsp.MatchedFilter`);
2. **blanking** of the direct blast: lags before ``blank_s`` (default: the
   pulse length plus the transit from the transmitter to the farthest
   receiver plus two compressed widths, when the blast's correlation has
   died away) and after the ``max_range_m`` round trip are not searched and
   do not train the CFAR;
3. **detection** (CLEAN): per receiver, envelope peaks above the noise floor
   (``-ln(pfa)`` times the median-estimated noise power; ``cfar`` adds a CFAR)
   are taken strongest first, timed (:func:`dsp.refine_peaks`), and the whole
   compressed pulse at that delay subtracted before the next; then each is
   timed again with the others subtracted;
4. **association**: every combination of one detection per receiver within
   the pairwise transit bounds (plus two samples and a quarter compressed
   width) is solved on a flat-surface (mirror image) and a point-reflector
   model (:func:`solver.solve_round_trip`); combinations within
   ``residual_tol_m`` compete in a weighted set packing that chooses the set
   of echoes explaining the detections best (a detection shared by two echoes
   only at a cost, never two);
5. **classification**: ``surface``, ``point`` or ``multipath`` (an echo whose
   mirror image is a found surface's mirror of an earlier one,
   :func:`classify_echoes`); with ``poses`` each ping's points go to the world
   frame, and :meth:`SonarResult.planes` fits planes to the merged map.

Modules
-------
- :mod:`.pulses`: :func:`make_pulse`, :func:`write_pulse`, :func:`load_pulse`,
  and the pulse-length check :func:`check_pulse` (why the *compressed* pulse
  must be shorter than the receiver spacing);
- :mod:`.processor`: :class:`SonarProcessor` (steps 1-5 on one ping),
  :class:`SonarOptions`, :func:`sonar_capture`, :func:`sonar_file` and the
  results :class:`PingMap`, :class:`SonarResult`;
- :mod:`.points`: :class:`PointMap` and its CSV/PLY files;
- :mod:`.poses`: :class:`Poses`, :func:`load_poses` (a pose per ping);
- :mod:`.surfaces`: :func:`classify_echoes`, :func:`fit_planes`, :class:`Plane`;
- :mod:`.plots`: :func:`plot_points` (needs matplotlib, imported only then).

The round-trip geometry itself (:func:`round_trip_times`,
:func:`solve_round_trip`) lives in :mod:`solver.round_trip` and the echo
simulator (:func:`simulate_echoes`) in :mod:`pipelines.simulate.echoes`; both
are re-exported here.

Outputs
-------
A :class:`PointMap` per ping and one for all pings: ``x_m, y_m, z_m``
(array frame, or the world frame with poses, metres), ``range_m`` (from the
transmitter), ``azimuth_deg``, ``elevation_deg`` (seen from the transmitter,
array frame), ``strength_db`` (echo amplitude as received, mean over the
receivers, dB re the pulse template's amplitude), ``time_s`` (capture time
of the echo: the transmit instant plus the mean round-trip time), ``ping``,
the echo direction, ``residual_m``, ``kind`` and ``surfaces``. Written as CSV
or PLY (:func:`write_points`), plotted by :func:`plot_points`.

Tests: simulated point reflectors in water come back exactly to within their
timing noise (tests/test_sonar.py); in random pyroomacoustics rooms the
first-order walls' specular points are in the map from one ping, and a moving
array's merged map gives a room's six walls as planes (tests/test_sonar_rooms.py).
How many walls and how fast is measured by benchmarks/sonar_speed.py and the
sonar part of ``python -m benchmarks``.
"""

from tetraloc.solver import round_trip_times, solve_round_trip

from ..simulate import simulate_echoes
from .errors import SonarError
from .plots import plot_points
from .points import POINT_COLUMNS, POINT_KINDS, PointMap, read_points, write_points
from .poses import POSE_COLUMNS, Poses, load_poses, quaternion_matrix
from .processor import (
    CFAR_CHOICES,
    PingMap,
    SonarOptions,
    SonarProcessor,
    SonarResult,
    sonar_capture,
    sonar_file,
)
from .surfaces import Plane, classify_echoes, fit_planes, write_planes
from .pulses import PULSE_KINDS, PulseCheck, check_pulse, load_pulse, make_pulse, write_pulse

__all__ = [
    "PULSE_KINDS",
    "POINT_COLUMNS",
    "POINT_KINDS",
    "POSE_COLUMNS",
    "CFAR_CHOICES",
    "SonarError",
    "make_pulse",
    "write_pulse",
    "load_pulse",
    "PulseCheck",
    "check_pulse",
    "SonarOptions",
    "PointMap",
    "PingMap",
    "SonarResult",
    "SonarProcessor",
    "sonar_capture",
    "sonar_file",
    "round_trip_times",
    "solve_round_trip",
    "simulate_echoes",
    "write_points",
    "read_points",
    "plot_points",
    "Poses",
    "load_poses",
    "quaternion_matrix",
    "Plane",
    "classify_echoes",
    "fit_planes",
    "write_planes",
]
