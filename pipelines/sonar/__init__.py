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
3. **detection**: local maxima of the envelope above a cell-averaging CFAR
   threshold (``pfa`` per independent cell, training and guard cells sized in
   compressed-pulse widths), never below ``-ln(pfa)`` times the channel's
   median noise power nor ``dynamic_range_db`` below its strongest echo;
   peaks that the pulse's own range sidelobes explain (the autocorrelation
   envelope around a stronger peak, plus ``sidelobe_margin_db``) are dropped;
   each peak's time is refined on the band-limited interpolant
   (:func:`dsp.refine_peaks`);
4. **association**: strongest detection first, one arrival per receiver such
   that every pair obeys the geometric bound ``|t_i - t_j| <= |s_i - s_j| / c``
   (plus a margin of two samples and a quarter compressed width); among
   several admissible sets the one whose arrival differences best fit a
   plane wave (``|pinv(S) r'|`` closest to 1) wins;
5. **solve**: the exact round-trip geometry ``c t_k = |p - q| + |p - s_k|``
   (transmitter q, receiver k at s_k; 4 equations, 3 unknowns) by
   :func:`solver.solve_round_trip`, started from the direction of
   :func:`solver.solve_delays` on the arrival differences and the range
   ``c * mean(t) / 2``. Sets whose residual exceeds ``residual_tol_m`` are
   dropped as mis-associated.

Modules
-------
- :mod:`.pulses`: :func:`make_pulse`, :func:`write_pulse`, :func:`load_pulse`,
  and the pulse-length check :func:`check_pulse` (why the *compressed* pulse
  must be shorter than the receiver spacing);
- :mod:`.processor`: :class:`SonarProcessor` (steps 1-5 on one ping),
  :class:`SonarOptions`, :func:`sonar_capture`, :func:`sonar_file` and the
  results :class:`PingMap`, :class:`SonarResult`;
- :mod:`.points`: :class:`PointMap` and its CSV/PLY files;
- :mod:`.plots`: :func:`plot_points` (needs matplotlib, imported only then).

The round-trip geometry itself (:func:`round_trip_times`,
:func:`solve_round_trip`) lives in :mod:`solver.round_trip` and the echo
simulator (:func:`simulate_echoes`) in :mod:`pipelines.simulate.echoes`; both
are re-exported here.

Outputs
-------
A :class:`PointMap` per ping and one for all pings: ``x_m, y_m, z_m`` (array
frame, metres), ``range_m`` (from the transmitter), ``azimuth_deg``,
``elevation_deg`` (seen from the transmitter), ``strength_db`` (echo amplitude
as received, mean over the receivers, dB re the pulse template's amplitude:
0 dB is an echo as strong as the pulse file), ``time_s`` (capture time of the
echo: the transmit instant plus the mean round-trip time). Written as CSV or
PLY (:func:`write_points`), plotted by :func:`plot_points`.

Measured (tests/test_sonar.py): eight simulated point reflectors 2.6-30 m away
in water (0.5 m tetrahedron, 192 kHz, 2 ms 20-60 kHz chirp, noise 1e-3 of the
pulse) come back within 0.002 % of range and 0.32 degree; the six first-order
wall echoes of a pyroomacoustics room (48 kHz, 2-12 kHz chirp, walls 1.2-3.6 m
from the centroid) within 0.06-0.55 % of range and 1.8 degrees -- a wall is an
image source, not a point, and the point model absorbs the difference (about
|s_perp|^2 / 4d in the range differences) as a small tilt. Reflectors whose
echoes arrive within one transit time of each other at different directions
(ranges closer than about half the aperture) are not separated. Throughput is
measured by benchmarks/sonar_speed.py.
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
