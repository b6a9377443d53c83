"""tetraloc pipelines: files, live input, simulation, sonar, the paper's sweep, and the CLI.

Data flows one way: capture -> ``dsp`` -> ``solver`` -> ``pipelines``.

Main entry points
-----------------
locate_file, LocateOptions, Estimate, BlockCore
    A capture file to directions (``tetraloc locate``); the block core shared with live input.
open_capture, open_wav, WavReader
    The readers ``locate_file`` uses: a PCM or float WAV memory-mapped (``open_wav``; None for a file
    it does not take), anything else through soundfile.
locate_blocks
    Any iterable of (real or complex) sample blocks to directions: an SDR library's reader.
open_sigmf, open_iq, RadioCapture, RadioError
    Radio captures: SigMF recordings and raw interleaved IQ, read in blocks.
LiveStream, listen
    Live input from a four-input device (``tetraloc listen``); imported on first use, so
    file-only use needs no PortAudio.
simulate_capture, write_capture
    Simulated captures (``tetraloc synth``).
run_sweep, plot_sweep
    The paper's simulation protocol (``tetraloc sweep``).
batch, BatchError
    An archive of captures on a Dask cluster, resumable (``tetraloc batch``; needs ``tetraloc[batch]``).
calibrate_captures, Calibration
    Channel order, delay offsets and scale from captures of known sources (``tetraloc calibrate``).
"""

from .batch import BatchError, batch
from .calibrate import Calibration, CalibrationError, calibrate_captures
from .files import locate_blocks, locate_file, open_capture
from .locate import BlockCore, Estimate, LocateError, LocateOptions
from .radio import RadioCapture, RadioError, open_iq, open_sigmf
from .simulate import simulate_capture, write_capture
from .sweep import PAPER_DISTANCES_M, SweepResult, SweepRow, plot_sweep, run_sweep
from .wavfile import WavReader, open_wav

__version__ = "0.1.0"

_LAZY = {"LiveStream": "stream", "listen": "stream", "LiveEstimate": "stream", "input_devices": "stream"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "locate_file",
    "locate_blocks",
    "open_capture",
    "open_wav",
    "WavReader",
    "open_sigmf",
    "open_iq",
    "RadioCapture",
    "RadioError",
    "LocateOptions",
    "Estimate",
    "BlockCore",
    "LocateError",
    "LiveStream",
    "LiveEstimate",
    "listen",
    "input_devices",
    "simulate_capture",
    "write_capture",
    "run_sweep",
    "plot_sweep",
    "SweepResult",
    "SweepRow",
    "PAPER_DISTANCES_M",
    "batch",
    "BatchError",
    "calibrate_captures",
    "Calibration",
    "CalibrationError",
    "__version__",
]
