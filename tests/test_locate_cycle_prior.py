"""The pinger's whole-cycle prior: BlockCore learns the far-field consistency of
unambiguous pings (speed of sound and array-scale errors move it alike for every
ping) and holds later pings' cycle choice to it."""

import math

import numpy as np
import pytest

from tetraloc import solver
from tetraloc.pipelines.core import pinger as L
from tetraloc.pipelines.locate import BlockCore, LocateOptions
from tetraloc.pipelines.simulate import Ping, simulate_capture

FS = 192_000.0
F0 = 37_500.0
C_GIVEN = 1482.0


def _errors(c_true, snr_db, seeds, learn=True, duration_s=1.5):
    g = solver.load_array("tetra:0.05")
    errs, priors = [], []
    for seed in seeds:
        rng = np.random.default_rng(1000 + seed)
        az = rng.uniform(0.0, 2 * math.pi)
        el = math.asin(rng.uniform(-0.9, 0.9))
        cap = simulate_capture(g, c_true, Ping(f0_hz=F0, pulse_s=0.004, period_s=0.05), azimuth=az, elevation=el,
                               fs_hz=FS, duration_s=duration_s, snr_db=snr_db, seed=seed)
        core = BlockCore(LocateOptions(g, C_GIVEN, mode="ping", period_s=0.05, carrier_hz=F0), FS, 4, "ping")
        if not learn:
            core.estimator.pinger.cycle_prior = lambda use: (1.0, L._CYCLE_PRIOR_SIGMA_MAX)
        u = solver.direction_vector(az, el)
        for e in core.feed(cap.samples) + core.flush():
            if e.status == "ok":
                v = solver.direction_vector(math.radians(e.azimuth_deg), math.radians(e.elevation_deg))
                errs.append(math.degrees(2 * math.asin(min(1.0, 0.5 * float(np.linalg.norm(u - v))))))
        priors.append(core.estimator.pinger.cycle_prior(np.ones(4, dtype=bool)))
    return np.array(errs), priors


@pytest.mark.parametrize("c_true", [1440.0, 1520.0])
def test_prior_learns_the_speed_error(c_true):
    errs, priors = _errors(c_true, 20.0, [0, 1])
    for ref, sigma in priors:
        # consistency = c_given |slowness| = c_given / c_true for a plane wave
        assert abs(ref - C_GIVEN / c_true) < 0.003, (ref, C_GIVEN / c_true)
        assert sigma == L._CYCLE_PRIOR_SIGMA_MIN
    assert np.all(errs < 0.5), errs.max()  # a 2.6 % speed error costs no cycles


def test_prior_lowers_cycle_slips_at_low_snr():
    seeds = range(6)
    learnt, _ = _errors(C_GIVEN, 14.0, seeds)
    fixed, _ = _errors(C_GIVEN, 14.0, seeds, learn=False)
    slips_learnt, slips_fixed = int(np.sum(learnt > 1.0)), int(np.sum(fixed > 1.0))
    print(f"14 dB: gross errors {slips_learnt} of {learnt.size} with the prior, {slips_fixed} of {fixed.size} without")
    assert slips_learnt < slips_fixed


def test_prior_median_is_numpys():
    """The cycle prior's median of the last consistencies (sorted in Python) is numpy's, to the bit."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 6, 31, 32):
        q = (1.0 + 0.01 * rng.standard_normal(n)).tolist()
        ref = float(np.median(np.asarray(q)))
        assert L._median(q) == ref
        assert L._median([abs(v - ref) for v in q]) == float(np.median(np.abs(np.asarray(q) - ref)))
