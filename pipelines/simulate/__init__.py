"""Simulators: captures of a source seen by an array, and sonar echoes of point reflectors.

- :mod:`.capture`: free-field source plus reflecting planes (image sources),
  with position, gain and delay errors and noise of a given SNR;
  :func:`simulate_capture`, :func:`write_capture` and the waveforms.
- :mod:`.echoes`: a transmitter's pulse returned by point reflectors to the
  receivers; :func:`simulate_echoes`.

Both apply every delay exactly (phase factors on an odd-length FFT grid of the
band-limited interpolant); see the module docstrings for the physics.
"""

from .capture import (
    PEAK_DBFS,
    SIGNAL_KINDS,
    SNR_DEFINITION,
    SUBTYPES,
    WINDOWS,
    BandNoise,
    Capture,
    Chirp,
    Ping,
    Plane,
    SourceSignal,
    Waveform,
    bundled_captures,
    check_output,
    fractional_delay,
    load_waveform,
    odd_fast_length,
    parse_channel_values,
    pulse_window,
    simulate_capture,
    truth_path,
    write_capture,
)
from .echoes import simulate_echoes

__all__ = [
    "Capture",
    "Plane",
    "simulate_capture",
    "write_capture",
    "check_output",
    "truth_path",
    "bundled_captures",
    "fractional_delay",
    "odd_fast_length",
    "parse_channel_values",
    "Ping",
    "Chirp",
    "BandNoise",
    "Waveform",
    "SourceSignal",
    "load_waveform",
    "pulse_window",
    "SIGNAL_KINDS",
    "WINDOWS",
    "SUBTYPES",
    "SNR_DEFINITION",
    "PEAK_DBFS",
    "simulate_echoes",
]
