"""tetraloc: where a signal comes from, seen by four receivers at the corners of a tetrahedron.

The everyday API is here; the three subpackages hold the rest::

    import tetraloc

    opts = tetraloc.LocateOptions(tetraloc.regular_tetrahedron(0.1), speed_m_s=343.0)
    for e in tetraloc.locate_file("capture.wav", opts):
        print(e.time_s, e.azimuth_deg, e.elevation_deg)

Subpackages (data flows capture -> ``dsp`` -> ``solver`` -> ``pipelines``):

``tetraloc.solver``
    Array geometry and the numba-compiled direction solvers (far-field least squares,
    the paper's simplex method, the exact near-field solver, the degraded 3-sensor mode).
``tetraloc.dsp``
    The front end: limiter, filters, channel health, gating, GCC delays, carrier phase,
    fusion, matched filter and CFAR.
``tetraloc.pipelines``
    Files and live input through one block core, simulation, sonar, the paper's sweep
    and the ``tetraloc`` command.

This folder itself holds only what ``solver`` and ``dsp`` both need (errors,
validators, numba settings) and the names below, which are imported on first use,
so ``import tetraloc.solver`` loads neither ``dsp`` nor ``pipelines``. Conventions
(frames, signs, units, angles) are in the repository's ``docs/conventions.md``.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

# Installed, the subpackages sit inside this folder. In a source checkout they are its
# siblings (setuptools maps them in with package-dir), and a plain ``python -m tetraloc`` or
# ``import tetraloc`` run from the checkout's root finds this folder before the installed
# package: let the package look beside itself too, so the checkout behaves as installed.
_here = os.path.dirname(os.path.abspath(__file__))
_root = os.path.dirname(_here)
if not os.path.isdir(os.path.join(_here, "solver")) and all(
    os.path.isfile(os.path.join(_root, sub, "__init__.py")) for sub in ("solver", "dsp", "pipelines", "data")
):
    __path__.append(_root)

from .errors import DeviceError, InputError, TetralocError  # noqa: E402 (after the path set-up)

__version__ = "0.1.0"

#: Everyday names -> the subpackage that defines them (imported on first use).
_API = {
    # arrays and solvers
    "ArrayGeometry": "solver",
    "regular_tetrahedron": "solver",
    "load_array": "solver",
    "solve": "solver",
    "solve_delays": "solver",
    "solve_degraded": "solver",
    "range_from_height": "solver",
    "angular_rms_bound": "solver",
    "direction_vector": "solver",
    "GeometryError": "solver",
    # files, live input, simulation
    "LocateOptions": "pipelines",
    "Estimate": "pipelines",
    "locate_file": "pipelines",
    "locate_blocks": "pipelines",
    "open_capture": "pipelines",
    "LocateError": "pipelines",
    "LiveStream": "pipelines",
    "LiveEstimate": "pipelines",
    "listen": "pipelines",
    "input_devices": "pipelines",
    "StreamError": "pipelines",
    "DeviceLostError": "pipelines",
    "simulate_capture": "pipelines",
    "write_capture": "pipelines",
    "run_sweep": "pipelines",
    "batch": "pipelines",
}
_SUBPACKAGES = ("solver", "dsp", "pipelines")

__all__ = [  # written out (not built from _API) so that linters and type checkers read it
    "TetralocError", "InputError", "DeviceError", "__version__", "solver", "dsp", "pipelines",
    "ArrayGeometry", "regular_tetrahedron", "load_array", "solve", "solve_delays", "solve_degraded",
    "range_from_height", "angular_rms_bound", "direction_vector", "GeometryError",
    "LocateOptions", "Estimate", "locate_file", "locate_blocks", "open_capture", "LocateError", "LiveStream",
    "LiveEstimate", "listen", "input_devices", "StreamError", "DeviceLostError",
    "simulate_capture", "write_capture", "run_sweep", "batch",
]

if TYPE_CHECKING:
    from . import dsp, pipelines, solver
    from .pipelines import (
        DeviceLostError,
        Estimate,
        LiveEstimate,
        LiveStream,
        LocateError,
        LocateOptions,
        StreamError,
        input_devices,
        listen,
        locate_blocks,
        locate_file,
        open_capture,
        run_sweep,
        simulate_capture,
        write_capture,
    )
    from .pipelines.batch import batch
    from .solver import (
        ArrayGeometry,
        GeometryError,
        angular_rms_bound,
        direction_vector,
        load_array,
        range_from_height,
        regular_tetrahedron,
        solve,
        solve_degraded,
        solve_delays,
    )


def __getattr__(name: str) -> Any:
    if name in _SUBPACKAGES:
        return importlib.import_module(f".{name}", __name__)
    sub = _API.get(name)
    if sub is None:
        raise AttributeError(f"module 'tetraloc' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{sub}", __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
