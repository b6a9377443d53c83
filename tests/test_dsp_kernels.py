"""Each dsp numba kernel against a plain, obviously correct numpy reference."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tetraloc.dsp import _kernels as K

#: float64 round-off allowance for sums of a few thousand terms
SUM_RTOL = 1e-12


def test_health_stats_matches_numpy():
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.2, 1.2, (500, 4))
    x[3, 1] = np.nan
    x[7, 1] = np.inf
    x[9, 2] = -np.inf
    out = np.empty((4, 5))
    K.health_stats(x, 0.999, out)
    for k in range(4):
        col = x[:, k]
        fin = col[np.isfinite(col)]
        ref = [np.sum(fin**2), fin.size, np.sum(np.abs(fin) >= 0.999), np.sum(~np.isfinite(col)),
               np.max(np.abs(fin))]
        np.testing.assert_allclose(out[k], ref, rtol=SUM_RTOL, err_msg=f"channel {k}")


def _ref_detect(env, ratio, low_ratio, noise0, alpha, holdoff, period, guard, max_back):
    """The documented detector, written as a plain loop."""
    noise, rearm, onsets = noise0, 0, []
    for i, e in enumerate(env):
        if i < rearm:
            continue
        if e > ratio * noise:
            j = i
            lim = max(i - max_back, rearm, 0)
            while j > lim and env[j - 1] > low_ratio * noise:
                j -= 1
            onsets.append(j)
            rearm = j + (period - guard if period > 0 else holdoff)
            rearm = max(rearm, i + 1)
        else:
            noise += alpha * (e - noise)
    return onsets


@pytest.mark.parametrize("period,guard,holdoff", [(0, 0, 150), (400, 40, 0)])
def test_detect_onsets_matches_reference(period, guard, holdoff):
    rng = np.random.default_rng(2)
    env = rng.exponential(1.0, 3000)
    for s in (100, 520, 900, 1300, 1320, 2100):
        env[s : s + 60] += 40.0
    out = np.empty(100, dtype=np.int64)
    n = K.detect_onsets(env, 10.0, 2.0, 1.0, 0.01, holdoff, period, guard, 20, out)
    ref = _ref_detect(env, 10.0, 2.0, 1.0, 0.01, holdoff, period, guard, 20)
    assert out[:n].tolist() == ref


def test_first_crossings_matches_reference():
    rng = np.random.default_rng(3)
    env = np.abs(rng.standard_normal((400, 3))).cumsum(axis=0) / 50.0
    env[:5, 2] = 100.0  # starts above the level: must drop below before counting
    level = np.array([1.0, 2.0, 3.0])
    out = np.empty(3)
    K.first_crossings(env, level, 0, 400, out)
    for k in range(3):
        e = env[:, k]
        below = np.flatnonzero(e < level[k])
        first_below = below[0]
        i = first_below + np.argmax(e[first_below:] >= level[k])
        ref = (i - 1) + (level[k] - e[i - 1]) / (e[i] - e[i - 1])
        assert out[k] == pytest.approx(ref, abs=1e-12), k


def test_zero_crossings_after_matches_reference():
    t = np.arange(300)
    x = np.stack([np.sin(2 * np.pi * t / 37.3 + p) for p in (0.1, 1.0, 2.0)], axis=1)
    after = np.array([10.2, 55.0, np.nan])
    out = np.empty(3)
    K.zero_crossings_after(x, after, 300, out)
    for k in range(2):
        s = np.sign(x[:, k])
        idx = np.flatnonzero(s[1:] != s[:-1])
        cross = idx + x[idx, k] / (x[idx, k] - x[idx + 1, k])
        assert out[k] == pytest.approx(cross[cross >= after[k]][0], abs=1e-12)
    assert np.isnan(out[2])


def _ref_f(psi, omega, coef, tau):
    return np.sum(coef * np.real(psi * np.exp(1j * omega * tau)))


def test_gcc_refine_finds_the_maximum_of_the_interpolated_correlation():
    rng = np.random.default_rng(4)
    nb = 257
    omega = np.pi * np.arange(nb) / (nb - 1)
    coef = np.full(nb, 2.0)
    coef[0], coef[-1] = 1.0, 0.0
    true = np.array([3.37, -1.81, 0.05])
    amp = rng.uniform(0.5, 1.5, nb)
    psi = amp[None, :] * np.exp(-1j * omega[None, :] * true[:, None])
    psi += 0.05 * (rng.standard_normal(psi.shape) + 1j * rng.standard_normal(psi.shape))
    tau0 = np.round(true)
    lo = np.full(3, -10.0)
    hi = np.full(3, 10.0)
    out_t = np.empty(3)
    out_v = np.empty(3)
    K.gcc_refine(psi.real.copy(), psi.imag.copy(), omega, coef, tau0, lo, hi, 30, out_t, out_v)
    for p in range(3):
        # reference: dense grid, then a finer grid around its best point
        g = np.linspace(tau0[p] - 1, tau0[p] + 1, 2001)
        v = np.array([_ref_f(psi[p], omega, coef, t) for t in g])
        g2 = np.linspace(g[np.argmax(v)] - 1e-3, g[np.argmax(v)] + 1e-3, 2001)
        v2 = np.array([_ref_f(psi[p], omega, coef, t) for t in g2])
        assert out_t[p] == pytest.approx(g2[np.argmax(v2)], abs=2e-6), p
        assert out_v[p] == pytest.approx(v2.max(), rel=1e-9)


def test_gcc_refine_respects_bounds():
    nb = 129
    omega = np.pi * np.arange(nb) / (nb - 1)
    coef = np.full(nb, 2.0)
    psi = np.exp(-1j * omega * 2.6)[None, :]
    out_t, out_v = np.empty(1), np.empty(1)
    K.gcc_refine(psi.real.copy(), psi.imag.copy(), omega, coef, np.array([3.0]), np.array([-2.2]),
                 np.array([2.2]), 30, out_t, out_v)
    assert out_t[0] == pytest.approx(2.2)


def test_cycle_search_matches_brute_force():
    rng = np.random.default_rng(5)
    m = 4
    pos = rng.uniform(-0.03, 0.03, (m, 3))
    c = 1482.0
    period = 1 / 37_500
    fine = rng.uniform(-period / 2, period / 2, m)
    coarse = rng.normal(0.0, period / 2, m)
    pc = pos - pos.mean(axis=0)
    pinv = np.linalg.pinv(pc)
    bound = np.linalg.norm(pos[:, None] - pos[None], axis=-1) / c + period / 10
    kmax = np.ceil(bound[0] / period).astype(np.int64) + 1
    out_n = np.zeros(m, dtype=np.int64)
    stats = np.empty(4)
    K.cycle_search(fine, coarse, period, pinv, bound, c, 3.0, 400.0, kmax, out_n, stats)
    costs = []
    for n in itertools.product(*[range(-k, k + 1) for k in kmax[1:]]):
        nv = np.array((0, *n))
        tau = fine - fine[0] + nv * period
        d = np.abs(tau[:, None] - tau[None, :])
        if np.any(d > bound):
            continue
        tc = tau - tau.mean()
        q = c * np.linalg.norm(pinv @ tc)
        cost = 3.0 * np.sum((tc - (coarse - coarse.mean())) ** 2) + 400.0 * (q - 1) ** 2
        costs.append((cost, nv, q))
    costs.sort(key=lambda r: r[0])
    assert stats[3] == len(costs)
    assert out_n.tolist() == costs[0][1].tolist()
    assert stats[0] == pytest.approx(costs[0][0], rel=1e-9)
    assert stats[1] == pytest.approx(costs[1][0], rel=1e-9)
    assert stats[2] == pytest.approx(costs[0][2], rel=1e-9)


def _ref_joint_peaks(r, bounds, tau0, start):
    """The documented joint search of four channels' six pair peaks, each window maximum
    taken afresh at every candidate (plain Python): coarse steps over max-pooled
    correlations, then single samples about the best; pairs more than a sample away move."""
    n = r.shape[1]
    lim = [min(int(np.floor(b)) + 1, n // 2 - 1) for b in bounds]
    step = 1 + max(lim[:3]) // 12

    def value(p, c, h):
        return max(r[p, lag % n] for lag in range(c - h, c + h + 1))

    def total(d1, d2, d3, h):
        return sum(value(p, c, h) for p, c in enumerate((-d1, -d2, -d3, d1 - d2, d1 - d3, d2 - d3)))

    best, b = -np.inf, (0, 0, 0)
    for d1, d2, d3 in itertools.product(*(range(-(lim[k] // step) * step, lim[k] // step * step + 1, step)
                                          for k in range(3))):
        if abs(d1 - d2) > lim[3] + step or abs(d1 - d3) > lim[4] + step or abs(d2 - d3) > lim[5] + step:
            continue
        t = total(d1, d2, d3, step - 1)
        if t > best:
            best, b = t, (d1, d2, d3)
    if step > 1:
        c, best = b, -np.inf
        for d1, d2, d3 in itertools.product(*(range(max(-lim[k], c[k] - step), min(lim[k], c[k] + step) + 1)
                                              for k in range(3))):
            if abs(d1 - d2) > lim[3] or abs(d1 - d3) > lim[4] or abs(d2 - d3) > lim[5]:
                continue
            t = total(d1, d2, d3, 0)
            if t > best:
                best, b = t, (d1, d2, d3)
    d1, d2, d3 = b
    tau0, start = tau0.copy(), start.copy()
    for p, c in enumerate((-d1, -d2, -d3, d1 - d2, d1 - d3, d2 - d3)):
        if abs(tau0[p] - c) <= 1.0:
            continue
        lags = list(range(max(c - 1, -lim[p]), min(c + 1, lim[p]) + 1))
        if not lags:
            continue
        arg = lags[int(np.argmax([r[p, lag % n] for lag in lags]))]
        ym, y0, yp = (r[p, (arg + k) % n] for k in (-1, 0, 1))
        den = ym - 2.0 * y0 + yp
        tau0[p], start[p] = arg, arg + (float(np.clip(0.5 * (ym - yp) / den, -0.5, 0.5)) if den < 0 else 0.0)
    return tau0, start


@pytest.mark.parametrize("seed,bound", [(1, 3.5), (2, 14.2), (3, 25.0)])
def test_joint_peaks_matches_reference(seed, bound):
    """The kernel's pooled window maxima choose what re-scanning every window chooses."""
    rng = np.random.default_rng(seed)
    n = 128
    r = 0.2 * rng.standard_normal((6, n))
    d = rng.integers(-int(bound) // 2, int(bound) // 2 + 1, 3)
    for p, c in enumerate((-d[0], -d[1], -d[2], d[0] - d[1], d[0] - d[2], d[1] - d[2])):
        r[p, c % n] += 1.0
    r[1, 5 % n] += 2.5  # one pair's stronger reflection, away from the consistent lag
    bounds = np.full(6, bound)
    tau0 = np.empty(6)
    start = np.empty(6)
    K.lag_peaks(r, bounds, tau0, start)
    ref_tau0, ref_start = _ref_joint_peaks(r, bounds, tau0, start)
    K.joint_peaks(r, bounds, tau0, start)
    np.testing.assert_array_equal(tau0, ref_tau0)
    np.testing.assert_allclose(start, ref_start, rtol=0, atol=1e-12)


@pytest.mark.parametrize("m,seed", [(2, 1), (4, 2), (5, 3)])
def test_gate_sums_matches_numpy(m, seed):
    """The pinger's pair products and channel energies of a gate: numpy's sums to round-off."""
    rng = np.random.default_rng(seed)
    b = (rng.standard_normal((700, m)) + 1j * rng.standard_normal((700, m))) * 1e-3
    pr = np.array(list(itertools.combinations(range(m), 2)))
    b[:, -1] *= 0.01  # coherences well below 1 too
    z = np.empty(pr.shape[0], dtype=np.complex128)
    pw = np.empty(m)
    coh = np.empty(pr.shape[0])
    for order in (pr, pr[::-1]):  # channel_pairs order (unrolled for four channels), and another
        for s, e in ((0, 700), (123, 456), (300, 300)):
            K.gate_sums(b, s, e, order[:, 0], order[:, 1], z, pw, coh)
            seg = b[s:e]
            ref_z = np.sum(seg[:, order[:, 0]] * np.conj(seg[:, order[:, 1]]), axis=0)
            ref_pw = np.sum(np.abs(seg) ** 2, axis=0)
            np.testing.assert_allclose(z, ref_z, rtol=1e-13, atol=1e-300)
            np.testing.assert_allclose(pw, ref_pw, rtol=1e-13, atol=1e-300)
            with np.errstate(invalid="ignore"):
                ref_coh = np.nan_to_num(np.abs(ref_z) / np.sqrt(ref_pw[order[:, 0]] * ref_pw[order[:, 1]]))
            np.testing.assert_allclose(coh, ref_coh, rtol=1e-13, atol=0)


def test_chunk_sums_equal_numpy():
    """The echo test's gate and chunk sums are numpy's, to the bit (the same adds in the same order)."""
    rng = np.random.default_rng(7)
    for m, n, s, oe, ch in ((4, 1543, 373, 480, 13), (3, 200, 0, 0, 7), (8, 90, 10, 89, 1)):
        b = rng.standard_normal((n, m)) + 1j * rng.standard_normal((n, m))
        nc = (n - oe) // ch
        u0 = np.empty(m, dtype=np.complex128)
        out = np.empty((nc, m), dtype=np.complex128)
        K.chunk_sums(b, s, oe, ch, u0, out)
        np.testing.assert_array_equal(u0, b[s:oe].sum(axis=0))
        np.testing.assert_array_equal(out, b[oe:oe + nc * ch].reshape(nc, ch, m).sum(axis=1))


@pytest.mark.parametrize("m", [2, 3, 4, 6])
def test_phase_fuse_matches_the_numpy_steps(m):
    """Unwrapping about channel 0 and the complete least squares: the numpy formulation to round-off."""
    from tetraloc.dsp.fusion import _complete_design

    rng = np.random.default_rng(m)
    pr = np.array(list(itertools.combinations(range(m), 2)))
    a, pinv, tri, ij, jk, ik = _complete_design(m)
    period = 1.0 / 37_500.0
    for _ in range(50):
        tau_true = rng.uniform(-3, 3, m) * period
        d = tau_true[pr[:, 0]] - tau_true[pr[:, 1]] + 0.05 * period * rng.standard_normal(pr.shape[0])
        wrapped = (d + 0.5 * period) % period - 0.5 * period
        f = np.zeros(m)
        f[1:] = -wrapped[: m - 1]
        fd = f[pr[:, 0]] - f[pr[:, 1]]
        un = fd + ((wrapped - fd + 0.5 * period) % period - 0.5 * period)
        ref = pinv @ un
        ref -= ref.mean()
        tau = np.empty(m)
        clos = np.empty(tri.shape[0])
        fig = np.empty(2)
        assert K.phase_fuse(wrapped, period, pinv, pr[:, 0], pr[:, 1], ij, jk, ik, tau, clos, fig)
        np.testing.assert_allclose(tau, ref, rtol=0, atol=1e-12 * period)
        assert fig[0] == pytest.approx(np.sqrt(np.mean((un - a @ ref) ** 2)), rel=1e-9, abs=1e-15 * period)
        ref_clos = un[ij] + un[jk] - un[ik]
        np.testing.assert_allclose(clos, ref_clos, rtol=0, atol=1e-15 * period)
        if tri.shape[0]:
            assert fig[1] == pytest.approx(np.max(np.abs(ref_clos)), rel=1e-12, abs=1e-15 * period)
        else:
            assert np.isnan(fig[1])
    wrapped[-1] = np.nan
    assert not K.phase_fuse(wrapped, period, pinv, pr[:, 0], pr[:, 1], ij, jk, ik, tau, clos, fig)


def test_mix_and_to_complex_are_numpys_steps():
    """The baseband's mixing and its complex assembly give numpy's broadcast products and copies,
    to the bit."""
    rng = np.random.default_rng(4)
    x = rng.standard_normal((301, 4))
    ph = 2 * np.pi * 0.19 * np.arange(301)
    re, im = (2 * np.cos(ph))[:, None], (-2 * np.sin(ph))[:, None]
    y = np.empty((301, 8))
    K.mix(x, re, im, y)
    np.testing.assert_array_equal(y[:, :4], x * re)
    np.testing.assert_array_equal(y[:, 4:], x * im)
    b = np.empty((301, 4), dtype=np.complex128)
    K.to_complex(y, b)
    ref = np.empty_like(b)
    ref.real = y[:, :4]
    ref.imag = y[:, 4:]
    np.testing.assert_array_equal(b, ref)
