"""Radio carrier phase, part 2 (issue 15): whole cycles on arrays larger than half a wavelength,
the non-unique pick, tracking, and the Cramer-Rao bound of the carrier-phase direction
(docs/method.md sections 14.5 and 14.6)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from tetraloc import dsp, solver
from tetraloc.pipelines.files import locate_file
from tetraloc.pipelines.locate import LocateOptions
from tetraloc.pipelines.simulate.radio import Emitter, simulate_radio, write_sigmf

C = 299_792_458.0
FC, OFF = 121.5e6, 2000.0
F = FC + OFF
LAM = C / F
FS = 25_000.0


def _err_deg(e, az_deg, el_deg) -> float:
    u = solver.direction_vector(math.radians(e.azimuth_deg), math.radians(e.elevation_deg))
    v = solver.direction_vector(math.radians(az_deg), math.radians(el_deg))
    return math.degrees(math.acos(min(1.0, float(np.dot(u, v)))))


def _locate(tmp_path, edge, az_deg, el_deg, *, kind="am", fc=FC, off=OFF, dur=0.5, snr=10.0, seed=3):
    g = solver.load_array(f"tetra:{edge!r}")
    cap = simulate_radio(g, Emitter(kind, off, math.radians(az_deg), math.radians(el_deg)), center_hz=fc,
                         fs_hz=FS, duration_s=dur, snr_db=snr, seed=seed)
    write_sigmf(cap, tmp_path / "x.sigmf-meta")
    est = list(locate_file(tmp_path / "x.sigmf-meta", LocateOptions(g, C, mode="continuous")))
    return [e for e in est if e.samples[1] - e.samples[0] == int(0.1 * FS)]


def _bound_deg(edge, n, snr_db, f=F):
    """The carrier-phase bound of section 14.6 on the regular tetrahedron: lambda / (pi l sqrt(2 N SNR))."""
    return math.degrees(C / f / (math.pi * edge * math.sqrt(2.0 * n * 10.0 ** (snr_db / 10.0))))


def test_two_wavelength_tetra_resolves(tmp_path):
    """AM voice on a tetrahedron of edge 2 wavelengths: the envelope (3 kHz) cannot tell the cycles
    apart; the far-field consistency does, every block on its own, at about the bound."""
    est = _locate(tmp_path, 2.0 * LAM, 40.0, 20.0)
    assert len(est) == 5
    for e in est:
        assert e.status == "ok" and {"carrier_phase", "cycle_resolved"} <= set(e.flags), (e.flags, e.reason)
        assert "cycle_ambiguous" not in e.flags
    errs = [_err_deg(e, 40.0, 20.0) for e in est]
    bound = _bound_deg(2.0 * LAM, 2500, 10.0)  # 0.041 deg
    assert max(errs) < 4.0 * bound, (errs, bound)
    # the std is the phase noise's (a wrong cycle would be tens of degrees off)
    assert all(0.3 * bound < e.elevation_std_deg < 3.0 * bound for e in est)


def test_edge_direction_is_ambiguous(tmp_path):
    """Along an edge of a 2-wavelength tetrahedron (azimuth 0, elevation 0: the edge bc) the two
    ends of that edge are two periods apart and the others in phase: every channel's phase is the
    same, as for eleven other directions (the other edges' two senses). The pick is flagged, and
    its std covers the runner-up."""
    est = _locate(tmp_path, 2.0 * LAM, 0.0, 0.0, dur=0.3)
    assert est
    for e in est:
        assert e.status == "ok" and "cycle_ambiguous" in e.flags, e.flags
        assert "not unique" in e.reason and "runner-up" in e.reason
        assert max(e.azimuth_std_deg, e.elevation_std_deg) > 30.0  # not the 0.04 deg of the phase noise


def test_half_wavelength_unchanged(tmp_path):
    """Edge 1 m at 121.5 MHz (0.41 wavelength): the wrapped phases are the delays (section 14.3),
    no cycle search; the answer is the far-field solve of the fused carrier-phase delays."""
    est = _locate(tmp_path, 1.0, 40.0, 20.0, dur=0.3)
    assert len(est) == 3
    for e in est:
        assert e.flags == ["carrier_phase"], e.flags
        assert _err_deg(e, 40.0, 20.0) < 4.0 * _bound_deg(1.0, 2500, 10.0)


def test_resolve_cycles_prior_and_runner_up():
    """The direction prior decides between exactly tied candidates, and the runner-up is the second
    best of a brute-force search (a reference in numpy)."""
    pos = solver.load_array(f"tetra:{2.0 * LAM!r}").centred_m
    period = 1.0 / F
    u = solver.direction_vector(0.0, 0.0)
    tau = -(pos @ u) / C
    fine = (tau + 0.5 * period) % period - 0.5 * period
    alone = dsp.resolve_cycles(fine, np.zeros(4), F, pos, C, coarse_sigma_s=1.0, consistency_sigma=1e-3)
    assert alone.margin < 1e-3 and alone.runner_up_delays_s is not None
    with_prior = dsp.resolve_cycles(fine, np.zeros(4), F, pos, C, coarse_sigma_s=1.0, consistency_sigma=1e-3,
                                    prior_direction=u, prior_sigma_rad=math.radians(3.0))
    assert with_prior.margin > 100.0
    assert np.allclose(with_prior.delays_s, tau - tau.mean(), atol=1e-3 * period)
    # brute force: every cycle vector within the bounds, its cost
    rng = np.random.default_rng(4)
    noisy = fine + rng.normal(0, 2e-3 * period, 4)
    sig_q = 2e-3
    r = dsp.resolve_cycles(noisy, np.zeros(4), F, pos, C, coarse_sigma_s=1.0, consistency_sigma=sig_q)
    pinv = np.linalg.pinv(pos - pos.mean(axis=0))
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    costs = []
    for n in itertools.product(range(-4, 5), repeat=3):
        t = noisy - noisy[0] + np.r_[0, n] * period
        if np.all(np.abs(t[:, None] - t[None]) <= dist / C + period / 10):
            t = t - t.mean()
            costs.append((1.0 / 1.0**2 * np.sum(t * t) + ((C * np.linalg.norm(pinv @ t) - 1.0) / sig_q) ** 2, t))
    costs.sort(key=lambda x: x[0])
    assert r.n_candidates == len(costs)
    assert r.cost == pytest.approx(costs[0][0], rel=1e-9, abs=1e-12)
    assert r.runner_up_cost == pytest.approx(costs[1][0], rel=1e-9, abs=1e-12)
    assert np.allclose(r.delays_s, costs[0][1], atol=1e-15)
    assert np.allclose(r.runner_up_delays_s, costs[1][1], atol=1e-15)


def test_resolve_cycles_centred_search():
    """An array of many wavelengths: the search is centred on the coarse delays (max_vectors) and
    finds the same cycles as the full search; one that cannot be narrowed is refused."""
    pos = solver.load_array("tetra:60").centred_m
    f = 125e6
    period = 1.0 / f
    u = solver.direction_vector(0.7, 0.35)
    tau = -(pos @ u) / C
    rng = np.random.default_rng(5)
    fine = (tau + rng.normal(0, 1e-3 * period, 4) + 0.5 * period) % period - 0.5 * period
    coarse = tau + rng.normal(0, 0.1 * period, 4)
    full = dsp.resolve_cycles(fine, coarse, f, pos, C, coarse_sigma_s=0.1 * period, consistency_sigma=1e-3)
    narrow = dsp.resolve_cycles(fine, coarse, f, pos, C, coarse_sigma_s=0.1 * period, consistency_sigma=1e-3,
                                max_vectors=1000)
    assert np.allclose(full.delays_s, tau - tau.mean(), atol=0.01 * period)
    assert np.array_equal(full.cycles, narrow.cycles) and narrow.n_candidates < full.n_candidates
    with pytest.raises(ValueError, match="max_vectors"):
        dsp.resolve_cycles(fine, coarse, f, pos, C, coarse_sigma_s=100 * period, max_vectors=1000)


def test_carrier_phase_bound_monte_carlo():
    """Section 14.6's bound by Monte Carlo: a tone of unknown phase on four channels in white circular
    noise, SNR 10 dB, N samples; each pair's phase from the sum of its products, fused and solved in
    the far field. The per-channel phase variance is 1 / (2 N SNR) and the direction's angular RMS
    lambda / (pi l sqrt(2 N SNR)) (= solver.angular_rms_bound of the delay noise)."""
    rng = np.random.default_rng(11)
    edge, f, n, snr_db, trials = 2.0 * LAM, F, 200, 10.0, 3000
    g = solver.load_array(f"tetra:{edge!r}")
    pos = g.centred_m
    u = solver.direction_vector(math.radians(40.0), math.radians(20.0))
    tau = -(pos @ u) / C
    rho = 10.0 ** (snr_db / 10.0)
    theta = rng.uniform(0, 2 * np.pi, trials)
    clean = np.exp(1j * (theta[:, None] - 2 * np.pi * f * tau[None, :]))  # (trials, 4), unit amplitude
    noise = (rng.standard_normal((trials, n, 4)) + 1j * rng.standard_normal((trials, n, 4))) * math.sqrt(0.5 / rho)
    x = clean[:, None, :] + noise
    pairs = dsp.channel_pairs(4)
    z = np.sum(x[:, :, pairs[:, 0]] * np.conj(x[:, :, pairs[:, 1]]), axis=1)
    period = 1.0 / f
    wrapped = -np.angle(z) / (2 * np.pi * f)
    # the channels' phase errors (the truth's cycles: the pick is not what is tested here)
    truth_pair = tau[pairs[:, 0]] - tau[pairs[:, 1]]
    pair_err = (wrapped - truth_pair + 0.5 * period) % period - 0.5 * period
    fused = dsp.fuse_pair_delays(truth_pair[None, :] + pair_err)
    d = fused.delays_s
    err_ch = (d - d.mean(axis=1, keepdims=True)) - (tau - tau.mean())
    var_phi = float(np.mean(err_ch**2)) * (2 * np.pi * f) ** 2 * 4.0 / 3.0  # mean removal keeps 3/4 of it
    assert var_phi == pytest.approx(1.0 / (2 * n * rho), rel=0.06), var_phi * 2 * n * rho
    sol = solver.solve_delays(d, g, C, method="farfield")
    v = solver.direction_vector(sol.azimuth, sol.elevation)
    rms = math.degrees(math.sqrt(np.mean(np.arccos(np.clip(v @ u, -1.0, 1.0)) ** 2)))
    bound = _bound_deg(edge, n, snr_db, f)
    sigma_m = C * math.sqrt(1.0 / (2 * n * rho)) / (2 * math.pi * f)
    assert math.degrees(solver.angular_rms_bound(g, sigma_m)) == pytest.approx(bound, rel=1e-9)
    assert rms == pytest.approx(bound, rel=0.06), (rms, bound)


def test_tracking_carries_a_unique_pick(tmp_path, monkeypatch):
    """Near an edge's direction (azimuth 10 deg) a 40 dB start gives unique picks; at 5 dB later blocks
    are not unique on their own. Tracking (the last unique pick's direction as a prior) keeps them
    right and says so; without it they are flagged and some are wrong."""
    import tetraloc.pipelines.core.continuous as cc

    g = solver.load_array(f"tetra:{2.0 * LAM!r}")
    cap = simulate_radio(g, Emitter("am", OFF, math.radians(10.0), 0.0), center_hz=FC, fs_hz=FS, duration_s=0.8,
                         seed=2)
    x = cap.samples
    rng = np.random.default_rng(1)
    level = np.where(np.arange(x.shape[0]) < 5000, 1e-4, 10 ** -0.5) * np.mean(np.abs(x) ** 2)  # 40 then 5 dB
    cap.samples = x + np.sqrt(level / 2)[:, None] * (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape))
    write_sigmf(cap, tmp_path / "t.sigmf-meta")

    def run():
        return list(locate_file(tmp_path / "t.sigmf-meta", LocateOptions(g, C, mode="continuous")))

    est = run()
    assert all("cycle_ambiguous" not in e.flags for e in est[:2])
    assert sum("cycle_tracked" in e.flags for e in est) >= 3
    assert all(_err_deg(e, 10.0, 0.0) < 1.0 for e in est), [(e.azimuth_deg, e.flags) for e in est]
    monkeypatch.setattr(cc, "CYCLE_TRACK_MAX_S", -1.0)  # no tracking: each block on its own
    alone = run()
    assert not any("cycle_tracked" in e.flags for e in alone)
    assert sum("cycle_ambiguous" in e.flags for e in alone) >= 3
    assert any(_err_deg(e, 10.0, 0.0) > 30.0 for e in alone)  # measured: two blocks at azimuth 269 deg
