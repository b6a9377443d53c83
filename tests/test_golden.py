"""``tetraloc locate --json`` reproduces the recorded estimates to round-off.

The captures and the reference lines were made by ``tests/golden/make_golden.py``
with the code before the package was reorganised: the bundled captures and
simulated ones in both modes, with the exact and simplex solvers, the limiters,
every GCC weighting, the degraded three-sensor mode, non-finite samples,
clipping, an 8-channel file with a channel map and a wrong speed of sound. A
refactoring must not move an estimate; a change that is meant to re-runs the
script and says so.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import shlex
from pathlib import Path

import pytest

from tetraloc.pipelines.cli import main

HERE = Path(__file__).resolve().parent / "golden"
ROOT = HERE.parent.parent
CASES = json.loads((HERE / "cases.json").read_text())["cases"]
#: Round-off: the same arithmetic in another order moves a float64 result by ~1e-13 relative;
#: the figures printed (degrees, metres, ratios) are O(1e-3 .. 1e3).
REL_TOL = 1e-9
ABS_TOL = 1e-11
#: Standard deviations come out of iterative fits (the curvature profile's fixed-range
#: Gauss-Newton with step halving, docs/method.md section 4.5) that stop where a step no longer
#: lowers the residual: an ulp in their inputs moves where they stop. numba compiles for the host
#: CPU (vector width, fused multiply-adds), so the same code on another processor moves a
#: reported std by up to ~3e-9 relative (measured on an AMD EPYC host against the recording's,
#: estimates within 1e-12 there). A std is a figure of uncertainty, printed to a few digits:
#: it is held to 1e-7, the estimates themselves to REL_TOL.
STD_REL_TOL = 1e-7


def _argv(case: dict) -> list[str]:
    cap = case["capture"]
    path = ROOT / cap if cap.startswith("data/") else HERE / "captures" / cap
    argv = shlex.split(case["args"])
    for i, a in enumerate(argv):
        if a == "--array" and argv[i + 1].endswith(".json"):
            argv[i + 1] = str(HERE / "captures" / argv[i + 1])
    return ["locate", str(path), *argv, "--json", "--no-progress"]


def _compare(got, want, where: str) -> None:
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) >= set(want), f"{where}: keys {sorted(got)} lack {sorted(want)}"
        for k, v in want.items():
            _compare(got[k], v, f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{where}: {got!r} != {want!r}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            _compare(g, w, f"{where}[{i}]")
    elif isinstance(want, float) and not isinstance(want, bool):
        rel = STD_REL_TOL if "_std" in where.rsplit(".", 1)[-1] else REL_TOL
        assert isinstance(got, (int, float)) and math.isclose(got, want, rel_tol=rel, abs_tol=ABS_TOL), (
            f"{where}: {got!r} != {want!r} (difference {got - want:.3g})")
    else:
        assert got == want, f"{where}: {got!r} != {want!r}"


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_locate_reproduces_golden(case):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(_argv(case)) == 0
    rows = [json.loads(line) for line in out.getvalue().splitlines() if line.strip()]
    assert len(rows) == len(case["rows"]), f"{case['name']}: {len(rows)} rows, recorded {len(case['rows'])}"
    for i, (got, want) in enumerate(zip(rows, case["rows"], strict=True)):
        _compare(got, want, f"{case['name']} row {i}")
