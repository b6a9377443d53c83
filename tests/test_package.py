"""The package as a user installs it: one name, the everyday API, one error root, a cache
outside the package, complete metadata."""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tetraloc
from tetraloc import dsp, solver
from tetraloc.errors import DeviceError, InputError, TetralocError


def _run(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True,
                          env={**os.environ, **env}, cwd="/")


def test_everyday_api_is_at_the_top():
    for name in ("locate_file", "LocateOptions", "solve", "solve_delays", "regular_tetrahedron",
                 "load_array", "LiveStream", "simulate_capture", "run_sweep", "Estimate"):
        assert callable(getattr(tetraloc, name)), name
    assert set(tetraloc.__all__) <= set(dir(tetraloc))
    g = tetraloc.regular_tetrahedron(0.1)
    s = tetraloc.solve(solver.far_field_range_differences(solver.direction_vector(0.3, 0.2), g), g)
    assert abs(float(s.azimuth) - 0.3) < 1e-9 and abs(float(s.elevation) - 0.2) < 1e-9
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        tetraloc.nonsense  # noqa: B018


def test_importing_one_subpackage_does_not_load_the_others():
    p = _run("import sys, tetraloc.solver; print(sorted(m for m in sys.modules if m.startswith('tetraloc.')"
             " and m.count('.') == 1))")
    assert p.returncode == 0, p.stderr
    loaded = eval(p.stdout)
    assert "tetraloc.dsp" not in loaded and "tetraloc.pipelines" not in loaded, loaded
    p = _run("import sys, tetraloc.dsp; print('tetraloc.solver' in sys.modules)")
    assert p.returncode == 0 and p.stdout.strip() == "False", p.stdout + p.stderr


def test_the_old_top_level_names_are_not_importable():
    for name in ("dsp", "solver", "pipelines"):
        p = _run(f"import {name}")
        assert p.returncode != 0 and "No module named" in p.stderr, (name, p.stderr)


def test_one_error_root():
    assert issubclass(InputError, TetralocError) and issubclass(InputError, ValueError)
    assert issubclass(DeviceError, TetralocError) and issubclass(DeviceError, RuntimeError)
    from tetraloc.pipelines import LocateError
    from tetraloc.pipelines.stream import DeviceLostError, StreamError

    assert issubclass(solver.GeometryError, InputError) and issubclass(LocateError, InputError)
    assert issubclass(StreamError, DeviceError) and issubclass(DeviceLostError, StreamError)


@pytest.mark.parametrize("bad", ["fast", -343.0, float("nan")])
def test_the_same_mistake_raises_the_same_error_in_dsp_and_solver(bad):
    g = solver.regular_tetrahedron(0.1)
    with pytest.raises(InputError) as in_solver:
        solver.solve_delays(np.zeros(4), g, bad)
    with pytest.raises(InputError) as in_dsp:
        dsp.far_field_consistency(np.zeros(4), g.positions_m, bad)
    assert str(in_solver.value) == str(in_dsp.value)
    assert "speed of propagation" in str(in_dsp.value) and repr(bad) in str(in_dsp.value)


def test_numba_cache_goes_to_the_user_cache_folder(tmp_path):
    src = Path(solver.__file__).parent
    before = set(src.rglob("*.nbi"))
    code = ("import numpy as np, tetraloc.solver as s\n"
            "g = s.regular_tetrahedron(0.5); r = np.zeros((3, 4)); r[:, 0] = 0.1\n"
            "s.solve(r, g, 'farfield')\n")
    p = _run(code, TETRALOC_CACHE_DIR=str(tmp_path))
    assert p.returncode == 0, p.stderr
    cached = list((tmp_path / "numba").rglob("*.nbi"))
    assert cached, f"no numba index files under {tmp_path}"
    assert set(src.rglob("*.nbi")) == before, "a kernel was cached beside its source"


def test_metadata_is_complete():
    md = importlib.metadata.metadata("tetraloc")
    assert md["Name"] == "tetraloc" and md["Version"] == tetraloc.__version__
    assert "<" in md["Requires-Python"], md["Requires-Python"]  # numba supports a bounded range
    classifiers = md.get_all("Classifier") or []
    assert any(c.startswith("Programming Language :: Python :: 3.1") for c in classifiers), classifiers
    assert md["License-Expression"] == "BSD-3-Clause" or md["License"], md
    assert md["Summary"] and md["Author"]


def test_a_checkout_behaves_as_installed_from_its_root():
    # ``python -m tetraloc`` in the repository root finds the root's tetraloc/ folder first
    # (cwd is on sys.path); its subpackages are beside it there, and must still be found
    root = Path(__file__).resolve().parent.parent
    p = subprocess.run([sys.executable, "-m", "tetraloc", "sweep", "--distances-m", "10", "--json"],
                       capture_output=True, text=True, cwd=root)
    assert p.returncode == 0, p.stderr
    assert '"up_vertex": "d"' in p.stdout
