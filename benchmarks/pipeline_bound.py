"""Part 2: the whole file pipeline (simulated capture -> BlockCore -> direction) against the bound.

Two signals, each over SNR -10..30 dB (``snr_db`` as in
:data:`pipelines.simulate.SNR_DEFINITION`: source power over the full-band
white-noise variance per channel):

- ``broadband``: Gaussian noise flat over [F1, F2] = [300, 12000] Hz in air
  (c = 343 m/s), 48 kHz, tetra:0.1, continuous mode, 0.1 s blocks, band given,
  block fusion off (``fuse_s=None``): the bound below is that of one block, and a
  fused estimate (the default ``fuse_s`` of 0.5 s, docs/method.md section 8.13)
  draws on up to five blocks' samples, so it may go below it (measured with
  fusion on, 2026-12-24: RMS / bound 0.71 from -10 dB up);
- ``broadband_auto``: the same captures located without the band: the
  pipeline's own band finder, as ``tetraloc locate`` does by default (the
  bound is the same: the source's band);
- ``broadband_phat``: the band given, GCC-PHAT instead of the default SCOT
  weighting (PHAT gives every bin of the block the same weight, so for a
  random source the weak bins count as much as the strong ones);
- ``pinger``: 37.5 kHz tone bursts of 4 ms every 50 ms in water (c = 1482 m/s),
  192 kHz, tetra:0.05, ping mode.

Per-estimate bound (the delay-estimation CRLB propagated through the geometry
with ``solver.angular_rms_bound``, range-difference sigma = c * per-channel
delay sigma):

- broadband, Gaussian signal in white noise, M channels observed for T seconds
  (one block): the Fisher matrix of the delays is
  J = 8 pi^2 T int_F1^F2 f^2 s(f)^2 / (1 + M s(f)) df * (M I - 1 1^T), s(f) the
  per-bin SNR (signal over noise spectral density). Its pseudo-inverse is
  independent per-channel noise of variance
  sigma_tau^2 = 1 / (M * 8 pi^2 T int f^2 s^2 / (1 + M s) df)
  (the common delay is unobservable and the direction does not see it). For
  M = 2 the pair difference has variance 2 sigma_tau^2 =
  1 / (8 pi^2 T int f^2 s^2 / (1 + 2 s) df): Carter's bound (G. C. Carter,
  "Coherence and time delay estimation", Proc. IEEE 75(2), 1987; Knapp & Carter
  1976), which this generalises (Hahn & Tretter 1973, delay-vector estimation).
  At high SNR sigma_tau^2 -> 1 / (8 pi^2 T int f^2 s df) whatever M. Flat
  spectrum: s = snr * (fs / 2) / (F2 - F1).
- pinger (known carrier, phase-based): per channel
  sigma_tau^2 = 1 / ((2 pi f0)^2 * 2 E / N0), E the pulse energy and N0 the
  one-sided noise density; with the SNR definition above 2 E / N0 = snr * T * fs
  (T the pulse length).

:func:`check_bounds` verifies both bounds by Monte Carlo of ideal estimators
(local ML of the delays, M = 2 and 4; the tone's quadrature phase): the ratio
of their standard deviation to the bound is recorded in ``bound_check``.

The measured RMS is over the located estimates (gross errors included); a
point whose located fraction is below :data:`MIN_LOCATED` counts as off the
bound. Every capture has its own seed (noise and a random direction), so
neighbouring SNRs are independent draws. Threshold SNR: the lowest SNR from which on ratio <= 1.5 at every higher
SNR of the sweep (None when the highest SNR is itself above the floor: an error
floor, not a threshold); ``low_snr_threshold_db`` is the lowest SNR at which the
ratio is within the floor, ``snr_db_over_floor`` the SNRs above it where it is not.
"""

from __future__ import annotations

import math

import numpy as np

from tetraloc import solver
from tetraloc.pipelines.locate import BlockCore, LocateOptions
from tetraloc.pipelines.simulate import BandNoise, Ping, simulate_capture

M = 4
FLOOR = 1.5
MIN_LOCATED = 0.5

CASES = {
    "broadband": dict(array="tetra:0.1", c=343.0, fs=48_000.0, lo=300.0, hi=12_000.0, block_s=0.1,
                      duration_s=1.0),
    # the same captures without --band: the pipeline's own band finder (what `tetraloc locate` does by default)
    "broadband_auto": dict(array="tetra:0.1", c=343.0, fs=48_000.0, lo=300.0, hi=12_000.0, block_s=0.1,
                           duration_s=1.0, auto_band=True),
    # the same captures with the band given and PHAT weighting (the default before SCOT)
    "broadband_phat": dict(array="tetra:0.1", c=343.0, fs=48_000.0, lo=300.0, hi=12_000.0, block_s=0.1,
                           duration_s=1.0, weighting="phat"),
    "pinger": dict(array="tetra:0.05", c=1482.0, fs=192_000.0, f0=37_500.0, pulse_s=0.004,
                   period_s=0.05, duration_s=1.0),
}


def delay_sigma_s(case: str, snr_db: float) -> float:
    """Per-channel delay standard deviation bound, seconds (module docstring)."""
    p = CASES[case]
    snr = 10.0 ** (snr_db / 10.0)
    if case.startswith("broadband"):
        s = snr * (p["fs"] / 2.0) / (p["hi"] - p["lo"])
        integral = s * s / (1.0 + M * s) * (p["hi"] ** 3 - p["lo"] ** 3) / 3.0
        return 1.0 / math.sqrt(M * 8.0 * math.pi**2 * p["block_s"] * integral)
    two_e_n0 = snr * p["pulse_s"] * p["fs"]
    return 1.0 / math.sqrt((2.0 * math.pi * p["f0"]) ** 2 * two_e_n0)


def bound_deg(case: str, snr_db: float) -> float:
    p = CASES[case]
    g = solver.load_array(p["array"])
    return math.degrees(float(solver.angular_rms_bound(g, p["c"] * delay_sigma_s(case, snr_db))))


def _signal(case: str):
    p = CASES[case]
    if case.startswith("broadband"):
        return BandNoise(lo_hz=p["lo"], hi_hz=p["hi"])
    return Ping(f0_hz=p["f0"], pulse_s=p["pulse_s"], period_s=p["period_s"])


def _options(case: str, g) -> LocateOptions:
    p = CASES[case]
    if case.startswith("broadband"):
        band = None if p.get("auto_band") else (p["lo"], p["hi"])
        return LocateOptions(g, p["c"], mode="continuous", band_hz=band, block_s=p["block_s"],
                             weighting=p.get("weighting", "scot"), fuse_s=None)
    return LocateOptions(g, p["c"], mode="ping", period_s=p["period_s"], carrier_hz=p["f0"])


def errors(case: str, snr_db: float, seed: int) -> tuple[list[float], int]:
    """Angular errors (deg) of the located estimates of one capture, and the number expected."""
    p = CASES[case]
    g = solver.load_array(p["array"])
    rng = np.random.default_rng(1000 + seed)
    az = rng.uniform(0.0, 2 * math.pi)
    el = math.asin(rng.uniform(-0.9, 0.9))
    cap = simulate_capture(g, p["c"], _signal(case), azimuth=az, elevation=el, fs_hz=p["fs"],
                           duration_s=p["duration_s"], snr_db=snr_db, seed=seed)
    core = BlockCore(_options(case, g), p["fs"], 4, "continuous" if case.startswith("broadband") else "ping")
    est = core.feed(cap.samples) + core.flush()
    u = solver.direction_vector(az, el)
    out = []
    for e in est:
        if e.status != "ok" or e.azimuth_deg is None:
            continue
        v = solver.direction_vector(math.radians(e.azimuth_deg), math.radians(e.elevation_deg))
        out.append(math.degrees(2.0 * math.asin(min(1.0, 0.5 * float(np.linalg.norm(u - v))))))
    if case.startswith("broadband"):
        expected = int(p["duration_s"] / p["block_s"])
    else:
        expected = int(p["duration_s"] / p["period_s"])
    return out, expected


def threshold(snrs, ratios) -> float | None:
    """Lowest SNR from which on every ratio is <= FLOOR (None if the highest one is not)."""
    th = None
    for s, r in sorted(zip(snrs, ratios, strict=False), reverse=True):
        if r is not None and math.isfinite(r) and r <= FLOOR:
            th = s
        else:
            break
    return th


def run(quick: bool = False) -> dict:
    snrs = list(range(-10, 31, 2)) if quick else list(range(-10, 31, 1))
    n_seeds = 8 if quick else 24
    res = {"floor": FLOOR, "min_located": MIN_LOCATED, "snr_db": snrs, "seeds": n_seeds,
           "cases": {k: dict(v) for k, v in CASES.items()},
           "bound_check": {f"{snr:g}dB": check_bounds(snr, 200 if quick else 1000) for snr in (0.0, 20.0)}}
    for case in CASES:
        rows = []
        for i, snr in enumerate(snrs):
            errs, exp = [], 0
            for seed in range(n_seeds):  # fresh noise and directions at every SNR
                e, n = errors(case, snr, 1000 * i + seed)
                errs += e
                exp += n
            b = bound_deg(case, snr)
            frac = len(errs) / exp if exp else 0.0
            rms = float(np.sqrt(np.mean(np.square(errs)))) if errs else None
            ratio = rms / b if (rms is not None and frac >= MIN_LOCATED) else None
            rows.append({"snr_db": snr, "bound_deg": b, "rms_deg": rms,
                         "median_deg": float(np.median(errs)) if errs else None,
                         "located": len(errs), "expected": exp, "ratio": ratio,
                         "delay_sigma_s": delay_sigma_s(case, snr)})
        ratios = [r["ratio"] for r in rows]
        th = threshold(snrs, ratios)
        above = [r["ratio"] for r in rows if th is not None and r["snr_db"] >= th]
        # where the estimator first reaches the floor from below, and the worst ratio from there on
        ok = [s for s, r in zip(snrs, ratios, strict=True) if r is not None and r <= FLOOR]
        low = min(ok) if ok else None
        from_low = [r for s, r in zip(snrs, ratios, strict=True) if low is not None and s >= low and r is not None]
        within = [s for s in snrs if low is not None and s >= low]
        res[case] = {"threshold_snr_db": th,
                     "low_snr_threshold_db": low,
                     "max_ratio_above_low_threshold": float(max(from_low)) if from_low else None,
                     "snr_db_over_floor": [s for s, r in zip(snrs, ratios, strict=True)
                                           if s in within and (r is None or r > FLOOR)],
                     "ratio_above_threshold": float(max(above)) if above else None,
                     "mean_ratio_above_threshold": float(np.mean(above)) if above else None,
                     "rows": rows}
    return res


def plot(res: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = [c for c in CASES if c in res]
    fig, ax = plt.subplots(1, len(cases), figsize=(5.5 * len(cases), 4.2))
    for a, case in zip(ax, cases, strict=True):
        rows = res[case]["rows"]
        s = [r["snr_db"] for r in rows]
        a.semilogy(s, [r["bound_deg"] for r in rows], "k-", label="CRLB (delay CRLB through geometry)")
        a.semilogy(s, [FLOOR * r["bound_deg"] for r in rows], "k:", label=f"{FLOOR:g} x CRLB")
        a.semilogy(s, [r["rms_deg"] if r["rms_deg"] else np.nan for r in rows], "o-", label="tetraloc RMS")
        a.semilogy(s, [r["median_deg"] if r["median_deg"] else np.nan for r in rows], "s--", ms=4,
                   label="tetraloc median")
        th = res[case]["threshold_snr_db"]
        if th is not None:
            a.axvline(th, color="r", lw=0.8, label=f"threshold {th:g} dB")
        c = res["cases"][case]
        a.set_title(f"{case}: {c['array']}, c = {c['c']:g} m/s, fs = {c['fs'] / 1e3:g} kHz")
        a.set_xlabel("SNR, dB")
        a.set_ylabel("angular error, deg")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    import time
    for case in CASES:
        for snr in (-10, 0, 10, 20, 30):
            t = time.perf_counter()
            e, n = errors(case, snr, 0)
            rms = float(np.sqrt(np.mean(np.square(e)))) if e else float("nan")
            print(case, snr, len(e), n, f"rms {rms:.4g} bound {bound_deg(case, snr):.4g} "
                  f"ratio {rms / bound_deg(case, snr):.3g}  {time.perf_counter() - t:.2f}s", flush=True)


# -- Monte-Carlo check of the delay bounds with ideal (local maximum-likelihood) estimators ---------
def _ml_delays(X, f):
    """Local ML delays of M channels (Gaussian signal, equal white noise): maximise the steered power."""
    from scipy.optimize import minimize

    m = X.shape[0]
    w = 2j * math.pi * f

    def neg(t):
        tau = np.concatenate([[0.0], t])
        y = np.sum(X * np.exp(w[None, :] * tau[:, None]), axis=0)
        val = -np.sum(np.abs(y) ** 2)
        dy = X * np.exp(w[None, :] * tau[:, None]) * w[None, :]  # d y / d tau_k
        grad = -2.0 * np.real(np.conj(y)[None, :] * dy[1:]).sum(axis=1)
        return val, grad

    r = minimize(neg, np.zeros(m - 1), jac=True, method="BFGS", options={"gtol": 1e-12})
    return r.x


def check_bounds(snr_db: float = 10.0, trials: int = 300, seed: int = 0) -> dict:
    """Monte-Carlo standard deviation of ideal estimators over the bound (1 = the bound is attained).

    broadband: circular frequency-domain captures of one block (the case's band,
    fs and T) with a Gaussian flat-spectrum signal and white noise at ``snr_db``;
    the local ML estimate of the delays (started at the truth, so only the
    asymptotic accuracy is checked, not the threshold), for M = 2 (Carter's
    bound) and M = 4 (the M-channel bound used here). pinger: per-channel phase
    of the known-frequency tone (rectangular 4 ms burst) by quadrature correlation.
    """
    rng = np.random.default_rng(seed)
    out = {"snr_db": snr_db, "trials": trials}
    p = CASES["broadband"]
    n = int(round(p["block_s"] * p["fs"]))
    f = np.fft.rfftfreq(n, 1.0 / p["fs"])
    band = (f >= p["lo"]) & (f <= p["hi"])
    f = f[band]
    snr = 10.0 ** (snr_db / 10.0)
    s = snr * (p["fs"] / 2.0) / (p["hi"] - p["lo"])  # per-bin SNR
    for m in (2, 4):
        est = []
        for _ in range(trials):
            sig = rng.standard_normal(f.size) + 1j * rng.standard_normal(f.size)
            X = math.sqrt(s) * sig[None, :] + rng.standard_normal((m, f.size)) + 1j * rng.standard_normal((m, f.size))
            est.append(_ml_delays(X, f))  # true delays 0 (delay-invariant problem)
        est = np.array(est)
        sigma_mc = math.sqrt(np.mean(est**2) / 2.0)  # var(tau_k - tau_0) = 2 sigma^2
        integral = s * s / (1.0 + m * s) * (p["hi"] ** 3 - p["lo"] ** 3) / 3.0
        sigma_b = 1.0 / math.sqrt(m * 8.0 * math.pi**2 * p["block_s"] * integral)
        out[f"broadband_M{m}"] = sigma_mc / sigma_b
    q = CASES["pinger"]
    n = int(round(q["pulse_s"] * q["fs"]))
    t = np.arange(n) / q["fs"]
    amp = math.sqrt(2.0 * snr)  # noise variance 1, mean square of the tone = snr
    est = []
    for _ in range(trials):
        x = amp * np.sin(2 * math.pi * q["f0"] * t) + rng.standard_normal(n)
        z = np.sum(x * np.exp(-2j * math.pi * q["f0"] * t))
        est.append((np.angle(z) + math.pi / 2) / (2 * math.pi * q["f0"]))
    out["pinger"] = float(np.std(est)) / delay_sigma_s("pinger", snr_db)
    return out
