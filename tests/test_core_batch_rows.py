"""fill_full on a batch's rows: through batch_rows (Python lists) the same estimates as on the arrays."""

from __future__ import annotations

import copy

import numpy as np

from tetraloc import solver
from tetraloc.pipelines.core import continuous, shared
from tetraloc.pipelines.core.options import Estimate
from tetraloc.pipelines.locate import BlockCore, LocateOptions


def _setup():
    o = LocateOptions(geometry=solver.load_array("tetra:0.1"), speed_m_s=343.0, mode="continuous")
    core = BlockCore(o, 48000, 4, "continuous")
    ce = [v for v in vars(core).values() if isinstance(v, continuous.ContinuousEstimator)][0]
    return ce.setup


def _rows(setup, n=12, seed=3):
    """Channel delays of sources near and far (some rows curved, one unsolvable)."""
    rng = np.random.default_rng(seed)
    pos = setup.pos
    rows = []
    for k in range(n):
        az, el = rng.uniform(-np.pi, np.pi), rng.uniform(-1.2, 1.2)
        rng_m = [0.3, 0.6, 2.0, 50.0][k % 4]
        src = rng_m * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        t = np.linalg.norm(pos - src, axis=1) / 343.0
        rows.append(t - t.mean() + rng.normal(0, 2e-7, 4))
    d = np.array(rows)
    d[5, 2] = np.nan  # a row the solver flags INVALID: no direction
    return d, rng.uniform(5e-8, 5e-7, n)


def test_fill_full_from_batch_rows_equals_arrays():
    s = _setup()
    use = np.ones(4, bool)
    d, sig = _rows(s)
    method, sol = shared.solve_full(s, d, use, sig)
    shell = Estimate(time_s=0.0, status="ok", kind="continuous", method="farfield", samples=(0, 4800))
    for near in (shared.near_field(s, d, use, sig, method, sol), shared.near_field(s, d, use, sig, method),
                 None):
        rows, near_rows = shared.batch_rows(sol, near)
        a = [shared.fill_full(copy.deepcopy(shell), method, sol, i, near).to_dict() for i in range(len(d))]
        b = [shared.fill_full(copy.deepcopy(shell), method, rows, i, near_rows).to_dict() for i in range(len(d))]
        assert a == b
        assert len({e["status"] for e in a}) == 2  # rows that solve and one that does not
    flags = [e["flags"] for e in a]
    near = shared.near_field(s, d, use, sig, method, sol)
    a = [shared.fill_full(copy.deepcopy(shell), method, sol, i, near).to_dict() for i in range(len(d))]
    assert any("near_field" in e["flags"] for e in a), flags
