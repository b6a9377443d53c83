"""numba kernels of the front end. They check nothing: the public functions of
the other ``dsp`` modules validate shapes, dtypes and units first.

Each kernel is written once as a plain Python function and compiled with
``njit(...)(f)``; the plain function stays available as ``f.py_func`` and runs
the very same source under ``NUMBA_DISABLE_JIT=1``. Independent numpy
references live in ``tests/``.

Samples are indexed ``x[n, k]``: sample n of channel k (soundfile's layout).
"""

from __future__ import annotations

import math

import numpy as np
from .._numba import njit

from .._numba import CACHE, FASTMATH


def _health_stats(x, clip_level, out):
    """Per-channel sums for :func:`dsp.channel_health`.

    x : (N, M) float64.  clip_level : samples with ``|x| >= clip_level`` count
    as clipped.  out : (M, 5) float64, per channel: sum of squares of the finite
    samples, number of finite samples, number clipped, number non-finite, peak
    ``|x|`` over the finite samples.
    """
    n, m = x.shape
    # fast path, row by row (the array's memory order) and branch-free: valid when every
    # sample is finite, which a finite sum of squares shows; otherwise the careful loop
    s2v = np.zeros(m)
    ncv = np.zeros(m)
    pkv = np.zeros(m)
    for i in range(n):
        for k in range(m):
            v = x[i, k]
            a = abs(v)
            s2v[k] += v * v
            ncv[k] += 1.0 if a >= clip_level else 0.0
            pkv[k] = max(pkv[k], a)
    for k in range(m):
        fin = s2v[k] - s2v[k] == 0.0
        if fin:
            out[k, 0] = s2v[k]
            out[k, 1] = float(n)
            out[k, 2] = ncv[k]
            out[k, 3] = 0.0
            out[k, 4] = pkv[k]
            continue
        s2 = 0.0
        nf = 0.0
        nc = 0.0
        nbad = 0.0
        peak = 0.0
        for i in range(n):
            v = x[i, k]
            if not (v - v == 0.0):  # NaN or inf, also under fastmath without nnan
                nbad += 1.0
                continue
            a = abs(v)
            s2 += v * v
            nf += 1.0
            if a >= clip_level:
                nc += 1.0
            if a > peak:
                peak = a
        out[k, 0] = s2
        out[k, 1] = nf
        out[k, 2] = nc
        out[k, 3] = nbad
        out[k, 4] = peak


def _detect_onsets(env, ratio, low_ratio, noise0, alpha, holdoff, period, guard, max_back, out):
    """Adaptive-threshold onset detector with hold-off and periodic re-arm.

    env : (N,) smoothed power envelope (>= 0).  A detection fires at the first
    armed sample with ``env > ratio * noise``; the onset reported is the start
    of the run of samples above ``low_ratio * noise`` that leads up to it (at
    most ``max_back`` samples back).  ``noise`` starts at ``noise0`` and follows
    the envelope with weight ``alpha`` while armed and below threshold. After
    an onset j the detector is closed until ``j + period - guard`` when
    ``period > 0`` (re-armed just before the next expected pulse), else until
    ``j + holdoff``. Writes onsets into ``out`` and returns how many.
    """
    # the one-shot case of the block detector: the envelope fires it and is traced
    # back, from the first sample, with a fresh state
    state = np.empty(2)
    state[0] = noise0
    state[1] = 0.0
    return detect_blocks(env, env, 0, ratio, low_ratio, alpha, holdoff, period, guard, max_back,
                         state, out)


def _first_crossings(env, level, start, stop, out):
    """First upward crossing of ``level[k]`` by ``env[:, k]`` in [start, stop).

    A crossing needs a sample below the level before it (a channel that starts
    above the level, e.g. inside a pulse or a filter's edge transient, has to
    drop below first). Writes the crossing as a fractional sample index
    (linear interpolation between the samples either side) or NaN when there
    is none.
    """
    m = env.shape[1]
    for k in range(m):
        out[k] = np.nan
        lv = level[k]
        below = False
        for i in range(start, stop):
            if env[i, k] < lv:
                below = True
            elif below:
                a = env[i - 1, k]
                b = env[i, k]
                out[k] = (i - 1) + (lv - a) / (b - a) if b > a else float(i)
                break


def _zero_crossings_after(x, after, stop, out):
    """First zero crossing of ``x[:, k]`` at or after the fractional index ``after[k]``.

    Linear interpolation between the two samples of opposite sign (or the
    sample that is exactly zero); NaN when ``after[k]`` is NaN or none is found
    before ``stop``.
    """
    m = x.shape[1]
    for k in range(m):
        out[k] = np.nan
        a = after[k]
        if not (a == a):
            continue
        i0 = int(math.floor(a))
        if i0 < 0:
            i0 = 0
        for i in range(i0 + 1, stop):
            p = x[i - 1, k]
            q = x[i, k]
            if q == 0.0:
                out[k] = float(i)
                break
            if (p < 0.0 and q > 0.0) or (p > 0.0 and q < 0.0):
                t = (i - 1) + p / (p - q)
                if t >= a:
                    out[k] = t
                    break


#: Bins between exact cos/sin evaluations when the bins are evenly spaced; the
#: rotation recurrence in between adds at most a few ulps per bin.
_RESEED = 32
#: The same for the four-chain :func:`_interp_corr4` (each chain's phasor takes a
#: quarter of the steps between reseeds, and a cos and a sin cost many bins' work).
_RESEED4 = 128


def _interp_corr(psi_re, psi_im, omega, coef, tau, step):
    """Band-limited interpolated correlation and its two derivatives at lag ``tau`` (samples).

    f(tau) = sum_k coef_k Re(psi_k exp(j omega_k tau)). With ``step > 0`` the
    bins are evenly spaced by ``step`` (radians per sample): exp(j omega_k tau)
    is then advanced by a rotation from bin to bin and recomputed exactly
    every ``_RESEED`` bins (a cos and a sin per bin cost most of the time
    otherwise); with ``step = 0`` every bin's cos and sin are evaluated.
    """
    f0 = 0.0
    f1 = 0.0
    f2 = 0.0
    nk = omega.shape[0]
    if step > 0.0:
        rc = math.cos(step * tau)
        rs = math.sin(step * tau)
        for k0 in range(0, nk, _RESEED):
            ph = omega[k0] * tau
            cs = math.cos(ph)
            sn = math.sin(ph)
            k1 = min(k0 + _RESEED, nk)
            for k in range(k0, k1):
                w = omega[k]
                re = psi_re[k] * cs - psi_im[k] * sn
                im = psi_re[k] * sn + psi_im[k] * cs
                c = coef[k]
                f0 += c * re
                f1 -= c * w * im
                f2 -= c * w * w * re
                cs, sn = cs * rc - sn * rs, sn * rc + cs * rs
        return f0, f1, f2
    for k in range(nk):
        w = omega[k]
        ph = w * tau
        cs = math.cos(ph)
        sn = math.sin(ph)
        re = psi_re[k] * cs - psi_im[k] * sn
        im = psi_re[k] * sn + psi_im[k] * cs
        c = coef[k]
        f0 += c * re
        f1 -= c * w * im
        f2 -= c * w * w * re
    return f0, f1, f2


def _even_step(omega):
    """The spacing of ``omega`` if its entries are evenly spaced (to 1e-9 of a step), else 0."""
    nk = omega.shape[0]
    if nk < 2:
        return 0.0
    d = (omega[nk - 1] - omega[0]) / (nk - 1)
    if not d > 0.0:
        return 0.0
    for k in range(1, nk):
        if abs(omega[k] - omega[k - 1] - d) > 1e-9 * d:
            return 0.0
    return d


def _gcc_refine(psi_re, psi_im, omega, coef, tau0, lo, hi, iters, out_tau, out_val):
    """Maximise the band-limited interpolated GCC of each pair near its integer peak.

    psi_re, psi_im : (P, K) weighted cross-spectrum on the rfft bins.
    omega : (K,) bin frequencies in radians per sample.  coef : (K,) bin
    weights (2 for interior bins, 1 at DC, 0 at Nyquist).  tau0 : (P,) integer
    peak lags (samples).  lo, hi : (P,) lag bounds (samples).  Safeguarded
    Newton iterations on f'(tau) = 0, kept within one sample of ``tau0`` and
    within [lo, hi]. Writes the lag and f at the lag.
    """
    npair = psi_re.shape[0]
    dw = _even_step(omega)
    for p in range(npair):
        a = tau0[p] - 1.0
        b = tau0[p] + 1.0
        if a < lo[p]:
            a = lo[p]
        if b > hi[p]:
            b = hi[p]
        tau = tau0[p]
        if tau < a:
            tau = a
        if tau > b:
            tau = b
        for _ in range(iters):
            f0, f1, f2 = _interp_corr(psi_re[p], psi_im[p], omega, coef, tau, dw)
            if f2 < 0.0:
                step = -f1 / f2
            else:
                step = 0.25 if f1 > 0.0 else -0.25
            if step > 0.5:
                step = 0.5
            elif step < -0.5:
                step = -0.5
            new = tau + step
            if new < a:
                new = a
            if new > b:
                new = b
            done = abs(new - tau) < 1e-10
            tau = new
            if done:
                break
        f0, f1, f2 = _interp_corr(psi_re[p], psi_im[p], omega, coef, tau, dw)
        out_tau[p] = tau
        out_val[p] = f0


def _interp_corr4(psi_re, psi_im, omega, coef, cw, cw2, tau, step, reseed):
    """:func:`_interp_corr` for evenly spaced bins (``step`` > 0), as four interleaved chains.

    Bin k0 + c + 4 t of each reseed block belongs to chain c: its phasor advances
    by four bins' rotation and it has its own sums, so the four recurrences run in
    parallel (one chain is bound by its multiply-add latency). The same sums up to
    their order of addition (round-off). ``cw`` = coef * omega and ``cw2`` = cw * omega
    are precomputed (the same products as ``c * w * im`` and ``c * w * w * re``); cos
    and sin are evaluated exactly every ``reseed`` bins.
    """
    nk = omega.shape[0]
    rc = math.cos(step * tau)
    rs = math.sin(step * tau)
    r2c = rc * rc - rs * rs
    r2s = 2.0 * rs * rc
    qc = r2c * r2c - r2s * r2s
    qs = 2.0 * r2s * r2c
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    c0 = 0.0
    c1 = 0.0
    c2 = 0.0
    d0 = 0.0
    d1 = 0.0
    d2 = 0.0
    for k0 in range(0, nk, reseed):
        k1 = min(k0 + reseed, nk)
        ph = omega[k0] * tau
        ca = math.cos(ph)
        sa = math.sin(ph)
        cb = ca * rc - sa * rs
        sb = sa * rc + ca * rs
        cc = ca * r2c - sa * r2s
        sc = sa * r2c + ca * r2s
        cd = cb * r2c - sb * r2s
        sd = sb * r2c + cb * r2s
        k = k0
        while k + 3 < k1:
            re = psi_re[k] * ca - psi_im[k] * sa
            im = psi_re[k] * sa + psi_im[k] * ca
            a0 += coef[k] * re
            a1 -= cw[k] * im
            a2 -= cw2[k] * re
            re = psi_re[k + 1] * cb - psi_im[k + 1] * sb
            im = psi_re[k + 1] * sb + psi_im[k + 1] * cb
            b0 += coef[k + 1] * re
            b1 -= cw[k + 1] * im
            b2 -= cw2[k + 1] * re
            re = psi_re[k + 2] * cc - psi_im[k + 2] * sc
            im = psi_re[k + 2] * sc + psi_im[k + 2] * cc
            c0 += coef[k + 2] * re
            c1 -= cw[k + 2] * im
            c2 -= cw2[k + 2] * re
            re = psi_re[k + 3] * cd - psi_im[k + 3] * sd
            im = psi_re[k + 3] * sd + psi_im[k + 3] * cd
            d0 += coef[k + 3] * re
            d1 -= cw[k + 3] * im
            d2 -= cw2[k + 3] * re
            ca, sa = ca * qc - sa * qs, sa * qc + ca * qs
            cb, sb = cb * qc - sb * qs, sb * qc + cb * qs
            cc, sc = cc * qc - sc * qs, sc * qc + cc * qs
            cd, sd = cd * qc - sd * qs, sd * qc + cd * qs
            k += 4
        while k < k1:  # the block's last bins (fewer than four): chain a, one bin at a time
            re = psi_re[k] * ca - psi_im[k] * sa
            im = psi_re[k] * sa + psi_im[k] * ca
            a0 += coef[k] * re
            a1 -= cw[k] * im
            a2 -= cw2[k] * re
            ca, sa = ca * rc - sa * rs, sa * rc + ca * rs
            k += 1
    return (a0 + b0) + (c0 + d0), (a1 + b1) + (c1 + d1), (a2 + b2) + (c2 + d2)


def _gcc_refine_fast(psi_re, psi_im, omega, coef, tau0, start, lo, hi, iters, tol, out_tau, out_val):
    """:func:`_gcc_refine` from a sub-sample start, with a step tolerance, on :func:`_interp_corr4`.

    ``start`` (P,) is where the Newton steps begin (a parabolic fit of the integer
    peak: within a few hundredths of a sample of the maximum for a broadband
    peak); the bracket is still one sample either side of ``tau0``. The steps stop
    when one is below ``tol`` samples: Newton converges quadratically, so the lag
    reached is then within about ``tol**2`` of the maximum (the maximum itself, not
    a biased point). The value at the last lag is the Taylor expansion of the last
    evaluation (f0 + f1 h + f2 h^2 / 2 for the last step h), which saves an
    evaluation. Needs evenly spaced bins (else :func:`_gcc_refine`).
    """
    dw = _even_step(omega)
    if not dw > 0.0:
        gcc_refine(psi_re, psi_im, omega, coef, tau0, lo, hi, iters, out_tau, out_val)
        return
    cw = coef * omega
    cw2 = cw * omega
    for p in range(psi_re.shape[0]):
        a = tau0[p] - 1.0
        b = tau0[p] + 1.0
        if a < lo[p]:
            a = lo[p]
        if b > hi[p]:
            b = hi[p]
        tau = start[p]
        if not (tau >= a):
            tau = a
        if tau > b:
            tau = b
        val = np.nan
        done = False
        for _ in range(iters):
            f0, f1, f2 = _interp_corr4(psi_re[p], psi_im[p], omega, coef, cw, cw2, tau, dw, _RESEED4)
            if f2 < 0.0:
                step = -f1 / f2
            else:
                step = 0.25 if f1 > 0.0 else -0.25
            if step > 0.5:
                step = 0.5
            elif step < -0.5:
                step = -0.5
            new = tau + step
            if new < a:
                new = a
            if new > b:
                new = b
            h = new - tau
            done = abs(h) < tol
            tau = new
            if done:
                val = f0 + h * (f1 + 0.5 * h * f2)
                break
        if not done:
            f0, f1, f2 = _interp_corr4(psi_re[p], psi_im[p], omega, coef, cw, cw2, tau, dw, _RESEED4)
            val = f0
        out_tau[p] = tau
        out_val[p] = val

def _whitened_spectra(X, pi, pj, k_lo, k_hi, zero_last, reg, psi, ps_re, ps_im, norm, step=1, smooth=0):
    """PHAT- or SCOT-weighted cross-spectra of the pairs (pi[p], pj[p]) on the bins k_lo..k_hi.

    X : (K, M) complex rfft of the channels. Writes psi (P, K) (zero outside the
    bins, and at the last bin when ``zero_last``), its bins k_lo..k_hi into
    ps_re / ps_im (P, k_hi - k_lo + 1), and norm[p] = sum of coef * |psi| (coef 1
    at DC, 2 inside, 0 at a zeroed last bin). With ``step`` > 1, psi has every
    step-th bin only: psi[p, q] is bin q * step, shape (P, ceil(K / step)).

    ``smooth`` = 0: PHAT, psi = G / (|G| + eps), G = X_i conj(X_j), eps = ``reg``
    times the mean |G| over all K bins. ``smooth`` = w >= 1: SCOT,
    psi = G / sqrt((A_i + e_i) (A_j + e_j)), A_c the power |X_c|^2 averaged over
    w bins about each bin (k - w // 2 .. k + (w - 1) // 2, edges repeated:
    scipy's uniform_filter1d with mode="nearest"), e_c = ``reg`` times the mean
    of |X_c|^2 over all K bins.
    """
    nk = X.shape[0]
    nc = X.shape[1]
    npair = pi.shape[0]
    tiny = np.finfo(np.float64).tiny
    scot = smooth >= 1
    top = k_hi - 1 if zero_last and k_hi == nk - 1 else k_hi  # the last bin used
    nb = k_hi - k_lo + 1
    if scot:
        # SCOT divides per channel: Y_c = X_c / sqrt(A_c + e_c) once, psi = Y_i conj(Y_j)
        yr = np.empty((nc, nb))
        yi = np.empty((nc, nb))
        ya = np.empty((nc, nb))
        _scot_channels(X, smooth, reg, k_lo, k_hi, yr, yi, ya)
        xr = xi = am = yr  # unused (one type for numba)
    else:
        xr = np.empty((nc, nk))
        xi = np.empty((nc, nk))
        am = np.empty((nc, nk))
        for k in range(nk):
            for c in range(nc):
                a = X[k, c].real
                b = X[k, c].imag
                xr[c, k] = a
                xi[c, k] = b
                am[c, k] = math.sqrt(a * a + b * b)
        yr = yi = ya = am  # unused
    gr = np.empty(nk)
    gi = np.empty(nk)
    mag = np.empty(nk)
    for p in range(npair):
        i = pi[p]
        j = pj[p]
        acc = 0.0
        if scot:
            for q in range(top - k_lo + 1):
                ps_re[p, q] = yr[i, q] * yr[j, q] + yi[i, q] * yi[j, q]
                ps_im[p, q] = yi[i, q] * yr[j, q] - yr[i, q] * yi[j, q]
                acc += 2.0 * (ya[i, q] * ya[j, q])  # |psi_k|
            psi0 = ya[i, 0] * ya[j, 0]
        else:
            s = 0.0
            for k in range(nk):
                gr[k] = xr[i, k] * xr[j, k] + xi[i, k] * xi[j, k]
                gi[k] = xi[i, k] * xr[j, k] - xr[i, k] * xi[j, k]
                m = am[i, k] * am[j, k]  # |X_i conj(X_j)| = |X_i| |X_j|: one sqrt per channel, not per pair
                mag[k] = m
                s += m
            m = s / nk
            if m < tiny:
                m = tiny
            eps = reg * m
            for k in range(k_lo, top + 1):
                u = 1.0 / (mag[k] + eps)
                ps_re[p, k - k_lo] = gr[k] * u
                ps_im[p, k - k_lo] = gi[k] * u
                acc += 2.0 * (mag[k] * u)  # |psi_k| = |G_k| / (|G_k| + eps)
            psi0 = mag[k_lo] / (mag[k_lo] + eps)
        if top < k_hi:
            ps_re[p, k_hi - k_lo] = 0.0
            ps_im[p, k_hi - k_lo] = 0.0
        if k_lo == 0 and top >= 0:
            acc -= psi0
        norm[p] = acc if acc > 0.0 else 1.0
        q0 = (k_lo + step - 1) // step  # the bins that are multiples of step: q0 * step .. q1 * step
        q1 = top // step if top >= 0 else -1
        for q in range(psi.shape[1]):
            if q < q0 or q > q1:
                psi[p, q] = 0.0
        for q in range(q0, q1 + 1):
            k = q * step - k_lo
            psi[p, q] = complex(ps_re[p, k], ps_im[p, k])


def _scot_channels(X, smooth, reg, k_lo, k_hi, yr, yi, ya):
    """SCOT's whitened channels on the bins k_lo..k_hi (see :func:`_whitened_spectra`):
    Y_c = X_c / sqrt(A_c + e_c) into yr / yi (real, imaginary) and |Y_c| into ya, (M, nb)."""
    nk, nc = X.shape
    tiny = np.finfo(np.float64).tiny
    h = smooth // 2  # the window is k - h .. k + r (scipy's for even widths too)
    r = smooth - 1 - h
    pw = np.empty(nk)
    xr = np.empty(nk)
    xi = np.empty(nk)
    inv = 1.0 / smooth
    for c in range(nc):
        tot = 0.0
        for k in range(nk):  # the channel's bins into contiguous rows
            a = X[k, c].real
            b = X[k, c].imag
            xr[k] = a
            xi[k] = b
        for k in range(nk):
            v = xr[k] * xr[k] + xi[k] * xi[k]
            pw[k] = v
            tot += v
        e = reg * tot / nk
        if e < tiny:
            e = tiny
        s = 0.0  # running sum over the clamped window k - h .. k + r
        for d in range(k_lo - h, k_lo + r + 1):
            s += pw[min(max(d, 0), nk - 1)]
        for k in range(k_lo, k_hi + 1):  # the sums first (a sequential chain), into ya
            ya[c, k - k_lo] = s
            s += pw[min(k + r + 1, nk - 1)] - pw[max(k - h, 0)]
        for k in range(k_lo, k_hi + 1):  # then the square roots and divisions, which vectorise
            u = 1.0 / math.sqrt(ya[c, k - k_lo] * inv + e)
            yr[c, k - k_lo] = xr[k] * u
            yi[c, k - k_lo] = xi[k] * u
            ya[c, k - k_lo] = math.sqrt(pw[k]) * u


def _vertex(r, p, arg, n):
    """The vertex of the parabola through row p of r at lags arg - 1, arg, arg + 1 (wrapped
    at n), within half a sample of arg (arg itself where the three points are not concave)."""
    ym = r[p, (arg - 1) % n]
    y0 = r[p, arg % n]
    yp = r[p, (arg + 1) % n]
    den = ym - 2.0 * y0 + yp
    d = 0.5 * (ym - yp) / den if den < 0.0 else 0.0
    if d > 0.5:
        d = 0.5
    elif d < -0.5:
        d = -0.5
    return arg + d


def _lag_peaks(r, bounds, out, start):
    """Integer lag of each row's largest value within +-(floor(bounds[p]) + 1) (first on ties),
    and the vertex of the parabola through it and its neighbours (within half a sample)."""
    nfft = r.shape[1]
    for p in range(r.shape[0]):
        L = int(math.floor(bounds[p])) + 1
        if L > nfft // 2 - 1:
            L = nfft // 2 - 1
        best = -np.inf
        arg = -L
        for lag in range(-L, L + 1):
            v = r[p, lag % nfft]
            if v > best:
                best = v
                arg = lag
        out[p] = arg
        start[p] = _vertex(r, p, arg, nfft)


def _pair_window_max(r, p, a, b, n):
    """Largest value of row p of r over lags a..b (wrapped at n) and its lag."""
    m = -np.inf
    arg = a
    for lag in range(a, b + 1):
        v = r[p, lag % n]
        if v > m:
            m = v
            arg = lag
    return m, arg


def _pairs_sum(v, w, d1, d2, d3):
    """The six pairs' values ``v`` (6, 2 w + 1; lag 0 at column w) at the lags of channel delays
    (0, d1, d2, d3), added in pair order."""
    t = 0.0
    t += v[0, w - d1]
    t += v[1, w - d2]
    t += v[2, w - d3]
    t += v[3, w + d1 - d2]
    t += v[4, w + d1 - d3]
    t += v[5, w + d2 - d3]
    return t


def _joint_peaks(r, bounds, tau0, start):
    """Choose the six pairs' integer peaks of four channels jointly.

    r : (6, n) the pairs' correlations over lags (lag l at column l % n), pairs in
    ``channel_pairs(4)`` order; bounds : (6,) largest |lag| of each pair, samples.
    Searches the channels' delays (0, d1, d2, d3) in whole samples, every pair's lag
    within its bound, for the largest sum of the pairs' correlations at the lags the
    delays give: coarse steps (the correlations max-pooled over a step) when the bounds
    are long, then single samples about the best. A pair whose own largest peak
    (``tau0``) is more than one sample from that lag (a reflection's peak) takes the
    largest value within one sample of it, with the parabola's vertex as ``start``.
    Peaks that already agree are left as they are. Returns the number of pairs moved.
    """
    n = r.shape[1]
    lim = np.empty(6, np.int64)
    for p in range(6):
        L = int(math.floor(bounds[p])) + 1
        if L > n // 2 - 1:
            L = n // 2 - 1
        lim[p] = L
    big = max(lim[0], max(lim[1], lim[2]))
    step = 1 + big // 12
    h = step - 1
    # each pair's correlation over the lags -w..w the search reads, unwrapped (``direct``), and
    # max-pooled over +-h (``pooled``): the same values as a window maximum at every visit
    w = max(max(lim[3], lim[4]), lim[5]) + step
    w = max(w, big)
    direct = np.empty((6, 2 * w + 1))
    pooled = np.empty((6, 2 * w + 1))
    for p in range(6):
        for c in range(-w, w + 1):
            direct[p, c + w] = r[p, c % n]
        for c in range(-w, w + 1):
            m = -np.inf
            for lag in range(c - h, c + h + 1):
                v = direct[p, lag + w] if -w <= lag <= w else r[p, lag % n]
                if v > m:
                    m = v
            pooled[p, c + w] = m
    best = -np.inf
    b1 = b2 = b3 = 0
    for q1 in range(-(lim[0] // step), lim[0] // step + 1):
        d1 = q1 * step
        for q2 in range(-(lim[1] // step), lim[1] // step + 1):
            d2 = q2 * step
            if abs(d1 - d2) > lim[3] + step:
                continue
            for q3 in range(-(lim[2] // step), lim[2] // step + 1):
                d3 = q3 * step
                if abs(d1 - d3) > lim[4] + step or abs(d2 - d3) > lim[5] + step:
                    continue
                t = _pairs_sum(pooled, w, d1, d2, d3)  # the pairs' window maxima
                if t > best:
                    best = t
                    b1, b2, b3 = d1, d2, d3
    if step > 1:
        c1, c2, c3 = b1, b2, b3
        best = -np.inf
        for d1 in range(max(-lim[0], c1 - step), min(lim[0], c1 + step) + 1):
            for d2 in range(max(-lim[1], c2 - step), min(lim[1], c2 + step) + 1):
                if abs(d1 - d2) > lim[3]:
                    continue
                for d3 in range(max(-lim[2], c3 - step), min(lim[2], c3 + step) + 1):
                    if abs(d1 - d3) > lim[4] or abs(d2 - d3) > lim[5]:
                        continue
                    t = _pairs_sum(direct, w, d1, d2, d3)
                    if t > best:
                        best = t
                        b1, b2, b3 = d1, d2, d3
    lags = (-b1, -b2, -b3, b1 - b2, b1 - b3, b2 - b3)
    moved = 0
    for p in range(6):
        c = lags[p]
        if abs(tau0[p] - c) <= 1.0:
            continue
        a = max(c - 1, -lim[p])
        b = min(c + 1, lim[p])
        if a > b:
            continue
        _, arg = _pair_window_max(r, p, a, b, n)
        tau0[p] = arg
        start[p] = _vertex(r, p, arg, n)
        moved += 1
    return moved

def _demean_taper(x, cols, taper, y, yt):
    """Columns ``cols`` of x (N, M) without their means into y (N, C), and times the
    window ``taper`` (N,) into yt (N, C). The mean is the sequential sum / N."""
    n = x.shape[0]
    nc = cols.shape[0]
    mu = np.zeros(nc)
    for i in range(n):  # the columns gathered row by row (x is C-ordered), each channel summed in order
        for c in range(nc):
            v = x[i, cols[c]]
            y[i, c] = v
            mu[c] += v
    for c in range(nc):
        mu[c] = mu[c] / n
    for i in range(n):  # contiguous rows of y: vectorises
        t = taper[i]
        for c in range(nc):
            v = y[i, c] - mu[c]
            y[i, c] = v
            yt[i, c] = v * t


def _band_edges(X, w, cut, out):
    """Auto band of a block from its rfft X (K, M): the bins where the channels' summed
    power, averaged over w bins centred on each (the window clipped at the ends, still
    divided by w), is at least 1e-3 of its largest value, bins below ``cut`` excluded.
    Writes (largest average, first bin, last bin); bins -1 when the largest is not > 0.
    """
    nk = X.shape[0]
    m = X.shape[1]
    c = np.empty(nk + 1)
    c[0] = 0.0
    acc = 0.0
    for k in range(nk):
        s = 0.0
        for ch in range(m):
            v = X[k, ch]
            s += v.real * v.real + v.imag * v.imag
        acc += s
        c[k + 1] = acc
    sm = np.empty(nk)
    top = 0.0
    h0 = (w - 1) // 2
    h1 = w // 2 + 1
    for k in range(nk):
        if k < cut:
            v = 0.0
        else:
            lo = k - h0
            if lo < 0:
                lo = 0
            hi = k + h1
            if hi > nk:
                hi = nk
            v = (c[hi] - c[lo]) / w
        sm[k] = v
        if v > top:
            top = v
    out[0] = top
    out[1] = -1.0
    out[2] = -1.0
    if not top > 0.0:
        return
    thr = top * 1e-3
    for k in range(nk):
        if sm[k] >= thr:
            out[1] = k
            break
    for k in range(nk - 1, -1, -1):
        if sm[k] >= thr:
            out[2] = k
            break


def _coherent_band(X, w, cut, rel, floor, out):
    """First and last bin where neighbouring channels are coherent.

    The bins are summed in cells of ``b = max(1, w // 4)``; a window is ``q = ceil(w / b)``
    consecutive cells. A window's coherence is the mean over the pairs (c, c + 1) of
    |sum G|^2 / (sum A_c sum A_c+1) over its bins (G = X_c conj(X_c+1), A_c = |X_c|^2);
    it is coherent when that is at least ``max(rel * largest, floor)``, the largest over
    the windows at or above bin ``cut``. X (K, M) rfft of the channels, M >= 2. Writes
    (first bin, last bin, largest coherence) into out, the bins being the centres of the
    first and last coherent windows; -1 when there is none.
    """
    nk, m = X.shape
    npair = m - 1
    out[0] = -1.0
    out[1] = -1.0
    out[2] = 0.0
    b = max(1, w // 4)
    q = (w + b - 1) // b
    ncell = nk // b
    if ncell < q or w < 1:
        return
    aa = np.zeros((ncell, m))
    gr = np.zeros((ncell, npair))
    gi = np.zeros((ncell, npair))
    for j in range(ncell):
        for k in range(j * b, j * b + b):
            for c in range(m):
                v = X[k, c]
                aa[j, c] += v.real * v.real + v.imag * v.imag
            for p in range(npair):
                u = X[k, p]
                v = X[k, p + 1]
                gr[j, p] += u.real * v.real + u.imag * v.imag
                gi[j, p] += u.imag * v.real - u.real * v.imag
    half = (q * b) // 2
    nwin = ncell - q + 1
    coh = np.zeros(nwin)
    top = 0.0
    for j0 in range(nwin):  # window: cells j0 .. j0 + q - 1
        if j0 * b + half < cut:
            continue
        acc = 0.0
        for p in range(npair):
            sa = 0.0
            sb = 0.0
            sr = 0.0
            si = 0.0
            for j in range(j0, j0 + q):
                sa += aa[j, p]
                sb += aa[j, p + 1]
                sr += gr[j, p]
                si += gi[j, p]
            d = sa * sb
            if d > 0.0:
                acc += (sr * sr + si * si) / d
        coh[j0] = acc / npair
        if coh[j0] > top:
            top = coh[j0]
    out[2] = top
    level = max(rel * top, floor)
    for j0 in range(nwin):
        if coh[j0] >= level and j0 * b + half >= cut:
            if out[0] < 0:
                out[0] = j0 * b + half
            out[1] = j0 * b + half


def _cycle_search(fine, coarse, period, pinv, bound, speed, w_coarse, w_q, kmax, out_n, out_stats, qref=1.0,
                  ncen=None, prior_u=None, w_prior=0.0, out_n2=None):
    """Whole-cycle choice for carrier-phase delays (one channel is the reference).

    fine : (M,) per-channel phase delays in seconds, known modulo ``period``.
    coarse : (M,) envelope (group) delays in seconds.  pinv : (3, M)
    pseudo-inverse of the sensor positions about their centroid.  bound :
    (M, M) largest admissible |tau_i - tau_j| in seconds.  kmax : (M,) integer
    search half-range per channel (entry 0 unused: channel 0 is the reference).

    For every integer vector n (n_0 = 0, |n_k| <= kmax_k) whose delays
    ``fine_k - fine_0 + n_k period`` respect all pair bounds, the cost is
    ``w_coarse * sum (tau'_k - coarse'_k)^2 + w_q * (q - qref)^2`` (primes: mean
    removed; q = speed * |pinv tau'|, the far-field consistency, 1 for a plane
    wave at the given speed; ``qref`` what is expected, e.g. learnt from earlier
    pings). Writes the best n into ``out_n`` and (best cost, runner-up cost, q of
    the best, number of admissible vectors) into ``out_stats``.

    Optional: ``ncen`` (M,) integer centres of the search (n_k in ncen_k +- kmax_k;
    default 0); ``prior_u`` (3,) a unit direction expected, which adds
    ``w_prior * |u - prior_u|^2`` with ``u = -g / |g|`` the direction of the delays;
    ``out_n2`` (M,) receives the runner-up vector.
    """
    m = fine.shape[0]
    n = np.zeros(m, dtype=np.int64)
    tau = np.empty(m)
    cm = 0.0
    for k in range(m):
        cm += coarse[k]
    cm /= m
    cen = np.zeros(m, dtype=np.int64)
    if ncen is not None:
        for k in range(1, m):
            cen[k] = ncen[k]
    for k in range(1, m):
        n[k] = cen[k] - kmax[k]
    best = np.inf
    second = np.inf
    bq = np.nan
    count = 0.0
    for k in range(m):
        out_n[k] = 0
    while True:
        for k in range(m):
            tau[k] = fine[k] - fine[0] + n[k] * period
        ok = True
        for i in range(m):
            for j in range(i + 1, m):
                if abs(tau[i] - tau[j]) > bound[i, j]:
                    ok = False
        if ok:
            count += 1.0
            tm = 0.0
            for k in range(m):
                tm += tau[k]
            tm /= m
            chi = 0.0
            for k in range(m):
                d = (tau[k] - tm) - (coarse[k] - cm)
                chi += d * d
            g2 = 0.0
            for r in range(3):
                g = 0.0
                for k in range(m):
                    g += pinv[r, k] * (tau[k] - tm)
                g2 += g * g
            q = speed * math.sqrt(g2)
            cost = w_coarse * chi + w_q * (q - qref) * (q - qref)
            if prior_u is not None and g2 > 0.0:
                du2 = 0.0
                for r in range(3):
                    g = 0.0
                    for k in range(m):
                        g += pinv[r, k] * (tau[k] - tm)
                    du = -g / math.sqrt(g2) - prior_u[r]
                    du2 += du * du
                cost += w_prior * du2
            if cost < best:
                if out_n2 is not None:
                    for k in range(m):
                        out_n2[k] = out_n[k]
                second = best
                best = cost
                bq = q
                for k in range(m):
                    out_n[k] = n[k]
            elif cost < second:
                second = cost
                if out_n2 is not None:
                    for k in range(m):
                        out_n2[k] = n[k]
        k = 1
        while k < m:
            n[k] += 1
            if n[k] <= cen[k] + kmax[k]:
                break
            n[k] = cen[k] - kmax[k]
            k += 1
        if k >= m:
            break
    out_stats[0] = best
    out_stats[1] = second
    out_stats[2] = bq
    out_stats[3] = count


def _sos_init(zi0, ext, i, z):
    """Initial states of the cascade: ``zi0`` scaled by each channel's sample ``ext[i]``."""
    for s in range(zi0.shape[0]):
        for k in range(z.shape[2]):
            z[s, 0, k] = zi0[s, 0] * ext[i, k]
            z[s, 1, k] = zi0[s, 1] * ext[i, k]


def _sos_step(sos, z, cur):
    """One sample of every channel (``cur``, in place) through the biquad cascade, states ``z``
    (scipy's sosfilt, direct form II transposed)."""
    for s in range(sos.shape[0]):
        b0 = sos[s, 0]
        b1 = sos[s, 1]
        b2 = sos[s, 2]
        a1 = sos[s, 4]
        a2 = sos[s, 5]
        for k in range(cur.shape[0]):
            xc = cur[k]
            xn = b0 * xc + z[s, 0, k]
            z[s, 0, k] = b1 * xc - a1 * xn + z[s, 1, k]
            z[s, 1, k] = b2 * xc - a2 * xn
            cur[k] = xn


def _mix(x, re, im, y):
    """``y[:, :M] = x * re`` and ``y[:, M:] = x * im`` for x (N, M), re and im (N, 1): numpy's
    broadcast products into the halves of y (one product each, the same values), without its
    ~40 us of short inner loops on a ping."""
    n, m = x.shape
    for i in range(n):
        r = re[i, 0]
        q = im[i, 0]
        for k in range(m):
            v = x[i, k]
            y[i, k] = v * r
            y[i, m + k] = v * q


def _to_complex(y, b):
    """``b.real = y[:, :M]; b.imag = y[:, M:]`` for b (N, M) complex: the same values copied."""
    n, m = b.shape
    for i in range(n):
        for k in range(m):
            b[i, k] = complex(y[i, k], y[i, m + k])


def _sosfiltfilt(sos, zi0, x, padlen, ext, out):
    """Forward-backward second-order-section filter of every channel, as ``scipy.signal.sosfiltfilt``.

    sos : (S, 6) sections with a0 = 1.  zi0 : (S, 2) steady-state state for a
    unit step (``scipy.signal.sosfilt_zi``).  x : (N, M) samples, N > padlen.
    padlen : odd-extension length at each end (``padtype="odd"``).  ext :
    (N + 2 padlen, M) work space.  out : (N, M) the filtered samples.

    The same arithmetic, in the same order, as scipy's ``sosfilt`` on the
    odd-extended signal with initial states ``zi0 * ext[0]`` forward and
    ``zi0 * y[-1]`` backward; the channels of one sample are filtered together
    (they are independent), so the inner loop runs over contiguous memory.
    """
    n, m = x.shape
    ns = sos.shape[0]
    ne = n + 2 * padlen
    for j in range(padlen):
        for k in range(m):
            ext[j, k] = 2.0 * x[0, k] - x[padlen - j, k]
    for i in range(n):
        for k in range(m):
            ext[padlen + i, k] = x[i, k]
    for j in range(padlen):
        for k in range(m):
            ext[padlen + n + j, k] = 2.0 * x[n - 1, k] - x[n - 2 - j, k]
    z = np.empty((ns, 2, m))
    cur = np.empty(m)
    # forward, in place on ext
    _sos_init(zi0, ext, 0, z)
    for i in range(ne):
        for k in range(m):
            cur[k] = ext[i, k]
        _sos_step(sos, z, cur)
        for k in range(m):
            ext[i, k] = cur[k]
    # backward from the end; keep the middle N samples
    _sos_init(zi0, ext, ne - 1, z)
    for i in range(ne - 1, padlen - 1, -1):
        for k in range(m):
            cur[k] = ext[i, k]
        _sos_step(sos, z, cur)
        if i < padlen + n:
            for k in range(m):
                out[i - padlen, k] = cur[k]


def _block_energy(x, length, out):
    """Energy of each block of ``length`` samples about the block's own mean, summed over channels.

    x : (N, M) float64 with N >= out.shape[0] * length.  out : (B,) the energies:
    block b holds rows [b * length, (b + 1) * length). Non-finite samples are left
    out (a NaN or inf neither fires nor blinds a detector on the envelope).
    """
    nb = out.shape[0]
    m = x.shape[1]
    s1 = np.empty(m)
    s2 = np.empty(m)
    cnt = np.empty(m)
    for b in range(nb):
        # fast path without a finiteness test per sample (it vectorises); a block whose
        # sums are not finite is summed again, leaving the non-finite samples out
        tot = 0.0
        bad = False
        if m == 4:
            # four channels (a tetrahedron): the rows in memory order, the channels' eight sums
            # side by side (one row's four samples are one vector), 2.8x the column-wise loop
            # below; each channel's sums still run in sample order
            a0 = a1 = a2 = a3 = 0.0
            q0 = q1 = q2 = q3 = 0.0
            for i in range(b * length, (b + 1) * length):
                v0 = x[i, 0]
                v1 = x[i, 1]
                v2 = x[i, 2]
                v3 = x[i, 3]
                a0 += v0
                a1 += v1
                a2 += v2
                a3 += v3
                q0 += v0 * v0
                q1 += v1 * v1
                q2 += v2 * v2
                q3 += v3 * v3
            bad = not (q0 - q0 == 0.0 and q1 - q1 == 0.0 and q2 - q2 == 0.0 and q3 - q3 == 0.0)
            if not bad:
                for e in (q0 - a0 * a0 / length, q1 - a1 * a1 / length, q2 - a2 * a2 / length,
                          q3 - a3 * a3 / length):
                    if e > 0.0:
                        tot += e
        else:
            for k in range(m):
                a1 = 0.0
                a2 = 0.0
                for i in range(b * length, (b + 1) * length):
                    v = x[i, k]
                    a1 += v
                    a2 += v * v
                if not (a2 - a2 == 0.0):
                    bad = True
                e = a2 - a1 * a1 / length
                if e > 0.0:
                    tot += e
        if not bad:
            out[b] = tot
            continue
        for k in range(m):
            s1[k] = 0.0
            s2[k] = 0.0
            cnt[k] = 0.0
        for i in range(b * length, (b + 1) * length):
            for k in range(m):
                v = x[i, k]
                if v - v == 0.0:
                    s1[k] += v
                    s2[k] += v * v
                    cnt[k] += 1.0
        tot = 0.0
        for k in range(m):
            if cnt[k] > 0.0:
                e = s2[k] - s1[k] * s1[k] / cnt[k]
                if e > 0.0:
                    tot += e
        out[b] = tot


def _detect_blocks(env, med, start, ratio, low_ratio, alpha, hold, period, guard, max_back, state, out):
    """Onset detector on a block envelope, its state carried from one call to the next.

    env : (B,) block energies; med : (B,) their three-block running median (what
    fires the detector: an impulse shorter than a block cannot).  Blocks from
    ``start`` on are scanned.  state : [noise floor, re-arm block index into env]
    (updated).  A detection at block i (``med[i] > ratio * noise`` while armed)
    is traced back over the blocks above ``low_ratio * noise`` (at most
    ``max_back``, not before the re-arm block); the detector is then closed for
    ``period - guard`` blocks when ``period > 0``, else ``hold`` blocks. The
    noise floor follows ``med`` with weight ``alpha`` while armed and below the
    threshold. Writes onset block indices into ``out``; returns how many.
    """
    noise = state[0]
    rearm = int(state[1])
    count = 0
    for i in range(start, med.shape[0]):
        if i < rearm:
            continue
        e = med[i]
        if e > ratio * noise:
            low = low_ratio * noise
            j = i
            lim = i - max_back
            if lim < rearm:
                lim = rearm
            if lim < 0:
                lim = 0
            while j > lim and env[j - 1] > low:
                j -= 1
            if count < out.shape[0]:
                out[count] = j
                count += 1
            if period > 0:
                rearm = j + period - guard
            else:
                rearm = j + hold
            if rearm <= i:
                rearm = i + 1
        else:
            noise += alpha * (e - noise)
    state[0] = noise
    state[1] = rearm
    return count


def _gate_sums(b, start, stop, pi, pj, z, pw, coh):
    """Sums over the rows [start, stop) of a finite complex baseband b (N, M): ``z[p] = sum
    b[n, pi[p]] conj(b[n, pj[p]])`` for the pairs p, ``pw[k] = sum |b[n, k]|^2`` (as re^2 + im^2),
    and the pairs' coherence ``coh[p] = |z[p]| / sqrt(pw[pi[p]] pw[pj[p]])`` (0 where a channel's
    energy is 0, and then z[p] = 0 too).

    z : (P,) complex128, pw : (M,), coh : (P,) float64, overwritten. One pass over the gate,
    every pair's and channel's sums side by side, the four-channel case unrolled (numpy's
    products and axis-0 sums took ~70 us a ping).
    """
    m = b.shape[1]
    npair = pi.shape[0]
    zr = np.zeros(npair)
    zi = np.zeros(npair)
    for k in range(m):
        pw[k] = 0.0
    if (m == 4 and npair == 6 and pi[0] == 0 and pi[1] == 0 and pi[2] == 0 and pi[3] == 1 and pi[4] == 1
            and pi[5] == 2 and pj[0] == 1 and pj[1] == 2 and pj[2] == 3 and pj[3] == 2 and pj[4] == 3
            and pj[5] == 3):
        # the pairs in channel_pairs order, unrolled
        p0 = p1 = p2 = p3 = 0.0
        r01 = r02 = r03 = r12 = r13 = r23 = 0.0
        i01 = i02 = i03 = i12 = i13 = i23 = 0.0
        for n in range(start, stop):
            a0 = b[n, 0].real
            c0 = b[n, 0].imag
            a1 = b[n, 1].real
            c1 = b[n, 1].imag
            a2 = b[n, 2].real
            c2 = b[n, 2].imag
            a3 = b[n, 3].real
            c3 = b[n, 3].imag
            p0 += a0 * a0 + c0 * c0
            p1 += a1 * a1 + c1 * c1
            p2 += a2 * a2 + c2 * c2
            p3 += a3 * a3 + c3 * c3
            r01 += a0 * a1 + c0 * c1
            i01 += c0 * a1 - a0 * c1
            r02 += a0 * a2 + c0 * c2
            i02 += c0 * a2 - a0 * c2
            r03 += a0 * a3 + c0 * c3
            i03 += c0 * a3 - a0 * c3
            r12 += a1 * a2 + c1 * c2
            i12 += c1 * a2 - a1 * c2
            r13 += a1 * a3 + c1 * c3
            i13 += c1 * a3 - a1 * c3
            r23 += a2 * a3 + c2 * c3
            i23 += c2 * a3 - a2 * c3
        pw[0] = p0
        pw[1] = p1
        pw[2] = p2
        pw[3] = p3
        zr[0] = r01
        zr[1] = r02
        zr[2] = r03
        zr[3] = r12
        zr[4] = r13
        zr[5] = r23
        zi[0] = i01
        zi[1] = i02
        zi[2] = i03
        zi[3] = i12
        zi[4] = i13
        zi[5] = i23
    else:
        for n in range(start, stop):
            for k in range(m):
                v = b[n, k]
                pw[k] += v.real * v.real + v.imag * v.imag
            for p in range(npair):
                u = b[n, pi[p]]
                w = b[n, pj[p]]
                zr[p] += u.real * w.real + u.imag * w.imag
                zi[p] += u.imag * w.real - u.real * w.imag
    for p in range(npair):
        z[p] = complex(zr[p], zi[p])
        den = math.sqrt(pw[pi[p]] * pw[pj[p]])
        coh[p] = math.sqrt(zr[p] * zr[p] + zi[p] * zi[p]) / den if den > 0.0 else 0.0


def _phase_fuse(wrapped, period, pinv, pi, pj, ij, jk, ik, tau, clos, out):
    """Per-channel delays modulo the period from wrapped pair delays, every pair finite.

    Channel 0 is the reference of the cycles: pair p = (i, j) is unwrapped about
    ``f_i - f_j``, f_0 = 0 and f_k = -wrapped[k - 1] (the pairs (0, k) come first), into
    [-period / 2, period / 2) about it; then the complete, equally weighted least squares
    (``pinv`` (M, P) of the incidence matrix), its mean removed. Writes ``tau`` (M,), the
    triangles' loop closures ``clos`` (T,), and ``out[0]`` the RMS residual, ``out[1]`` the
    largest |closure| (NaN without a triangle). Returns False (nothing written) when a
    wrapped delay is not finite.
    """
    m = tau.shape[0]
    npair = wrapped.shape[0]
    half = 0.5 * period
    for p in range(npair):
        # NaN or inf in: tested on the input (under fast-math a NaN that went through ``%`` passes
        # both this test and math.isfinite); finite pairs give finite unwrapped ones
        if not (wrapped[p] - wrapped[p] == 0.0):
            return False
    un = np.empty(npair)
    for p in range(npair):
        fi = 0.0 if pi[p] == 0 else -wrapped[pi[p] - 1]
        fj = 0.0 if pj[p] == 0 else -wrapped[pj[p] - 1]
        fd = fi - fj
        un[p] = fd + (((wrapped[p] - fd) + half) % period - half)
    mean = 0.0
    for k in range(m):
        acc = 0.0
        for p in range(npair):
            acc += pinv[k, p] * un[p]
        tau[k] = acc
        mean += acc
    mean /= m
    for k in range(m):
        tau[k] -= mean
    r2 = 0.0
    for p in range(npair):
        r = un[p] - (tau[pi[p]] - tau[pj[p]])
        r2 += r * r
    out[0] = math.sqrt(r2 / npair)
    mx = np.nan
    for t in range(ij.shape[0]):
        clos[t] = un[ij[t]] + un[jk[t]] - un[ik[t]]
        a = abs(clos[t])
        if t == 0 or a > mx:
            mx = a
    out[1] = mx
    return True


def _compile(fn):
    return njit(fastmath=FASTMATH, cache=CACHE, nogil=True)(fn)


def _compile_vec(fn, **options):
    """:func:`_compile` with numpy's error model: a float division by zero gives inf or NaN
    instead of raising, so that loops with a division or a square root vectorise (numba's
    Python error model guards every ``/`` with a branch). For kernels whose divisors are
    positive by construction: the results are the same."""
    return njit(fastmath=FASTMATH, cache=CACHE, nogil=True, error_model="numpy", **options)(fn)


_interp_corr = njit(fastmath=FASTMATH, cache=CACHE, inline="always")(_interp_corr)
_even_step = njit(fastmath=FASTMATH, cache=CACHE)(_even_step)
_interp_corr4 = njit(fastmath=FASTMATH, cache=CACHE, inline="always")(_interp_corr4)
_pair_window_max = njit(fastmath=FASTMATH, cache=CACHE, inline="always")(_pair_window_max)
_pairs_sum = njit(fastmath=FASTMATH, cache=CACHE, inline="always", error_model="numpy")(_pairs_sum)
_vertex = njit(fastmath=FASTMATH, cache=CACHE, inline="always")(_vertex)
# inlined into its one caller: compiled apart (numpy's error model in both), the pair gave
# results one ulp apart between a process that compiled them and one that loaded numba's cache
_scot_channels = njit(fastmath=FASTMATH, cache=CACHE, inline="always", error_model="numpy")(_scot_channels)
_sos_init = njit(fastmath=FASTMATH, cache=CACHE, inline="always")(_sos_init)
_sos_step = njit(fastmath=FASTMATH, cache=CACHE, inline="always")(_sos_step)

health_stats = _compile_vec(_health_stats)
detect_onsets = _compile(_detect_onsets)
first_crossings = _compile(_first_crossings)
zero_crossings_after = _compile(_zero_crossings_after)
gcc_refine = _compile(_gcc_refine)
gcc_refine_fast = _compile_vec(_gcc_refine_fast)
whitened_spectra = _compile_vec(_whitened_spectra)
lag_peaks = _compile_vec(_lag_peaks)
joint_peaks = _compile_vec(_joint_peaks)
band_edges = _compile_vec(_band_edges)
coherent_band = _compile_vec(_coherent_band)
demean_taper = _compile_vec(_demean_taper)
cycle_search = _compile(_cycle_search)
block_energy = _compile(_block_energy)
gate_sums = _compile(_gate_sums)
phase_fuse = _compile(_phase_fuse)
detect_blocks = _compile(_detect_blocks)
# no fast-math: one product or copy per value, as numpy's
mix = njit(cache=CACHE, nogil=True)(_mix)
to_complex = njit(cache=CACHE, nogil=True)(_to_complex)
# no fast-math: the same rounding as scipy's sosfilt, so results do not move
sosfiltfilt = njit(cache=CACHE, nogil=True)(_sosfiltfilt)

__all__: list[str] = []


def _echo_split(u0, m, n0, chunk, s0, chi2, backoff):
    """Chunks of a ping's baseband before the first change of the channels' relative carrier phases.

    u0 : (M,) complex, the sum of the gate [start, open_end) (n0 samples).  m : (C, M) complex,
    the sums of the C chunks of ``chunk`` samples after it.  s0 : (M,) the noise level near the
    carrier.  Binary segmentation: for each split t of chunks [0, end), the phase of the sum
    after it against the sum before it (the gate included), each channel weighted by the
    inverse variance of that difference, the weighted common phase removed, gives a chi-square
    statistic; while the best exceeds ``chi2``, ``end`` becomes ``t - backoff`` and the part
    before is searched again. Returns ``end`` (the chunks kept). The arithmetic of the numpy
    loop it replaces (``pipelines.core.pinger``), in IEEE order (no fast-math).
    """
    c_n, nm = m.shape
    end = c_n
    cum = np.empty((c_n, nm), dtype=np.complex128)
    stat = np.empty(c_n)
    w = np.empty(nm)
    d = np.empty(nm)
    while end > 0:
        for k in range(nm):
            acc = m[0, k]
            cum[0, k] = acc
            for t in range(1, end):
                acc = acc + m[t, k]
                cum[t, k] = acc
        for t in range(end):
            nu = float(n0 + chunk * t)
            nv = float(chunk * (end - t))
            for k in range(nm):
                before = cum[t - 1, k] if t > 0 else 0.0j
                u = u0[k] + before
                v = cum[end - 1, k] - (u - u0[k])
                av = abs(v)
                au = abs(u)
                var = s0[k] * nv / (2.0 * (av * av)) + s0[k] * nu / (2.0 * (au * au))
                w[k] = 1.0 / var if (math.isfinite(var) and var > 0) else 0.0
                z = v * u.conjugate()
                d[k] = math.atan2(z.imag, z.real)
            sr = 0.0
            si = 0.0
            for k in range(nm):
                sr += w[k] * math.cos(d[k])
                si += w[k] * math.sin(d[k])
            common = math.atan2(si, sr)
            st = 0.0
            for k in range(nm):
                e = d[k] - common
                r = math.atan2(math.sin(e), math.cos(e))
                st += w[k] * r * r
            stat[t] = st
        best = 0
        for t in range(end):
            if math.isnan(stat[t]):  # np.argmax: the first NaN
                best = t
                break
            if stat[t] > stat[best]:
                best = t
        if not stat[best] > chi2:
            break
        end = best - backoff
        if end < 0:
            end = 0
    return end


def _chunk_sums(b, start, open_end, chunk, u0, out):
    """``u0 = b[start:open_end].sum(axis=0)`` and ``out[t] = b[open_end + t chunk:][:chunk].sum(axis=0)``
    for the chunks t of ``out`` (C, M): the echo test's sums, each in row order (numpy's own
    order for these axis sums, so the same values; its reshape and sum took ~25 us a ping)."""
    m = b.shape[1]
    for k in range(m):
        acc = 0.0j
        for i in range(start, open_end):
            acc = b[i, k] if i == start else acc + b[i, k]
        u0[k] = acc
    for t in range(out.shape[0]):
        a = open_end + t * chunk
        for k in range(m):
            acc = b[a, k]
            for i in range(a + 1, a + chunk):
                acc = acc + b[i, k]
            out[t, k] = acc


# no fast-math: the numpy loop's rounding (the split found does not move); numpy's error model: a
# zero sum gives an infinite variance (weight 0), as under np.errstate there
echo_split = njit(cache=CACHE, nogil=True, error_model="numpy")(_echo_split)
# no fast-math: adds in row order, as numpy's
chunk_sums = njit(cache=CACHE, nogil=True)(_chunk_sums)
