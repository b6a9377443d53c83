"""Room test bench for continuous sources: tetraloc against SRP-PHAT, NormMUSIC and GCC-PHAT + LS.

Scenes (:func:`scene`, seeded): a pyroomacoustics shoebox 4-10 m a side with the
absorption that gives the RT60 asked for (Sabine), a regular tetrahedron at a
random position and rotation, a source ``dist_m`` away and >= 0.5 m from the
walls. The capture is the dry source convolved with the four room responses plus
white sensor noise; SNR is the direct path's power (the dry signal's power over
the blocks that hold it, times the energy of the response's direct part) over
each channel's noise power. The direct-to-reverberant ratio (:func:`drr_db`)
compares the response's energy within +-1 ms of the direct arrival with the rest,
summed over the four microphones.

Sources (:func:`dry_source`): white and pink noise, a speech-like source (noise
with a long-term speech spectrum under a syllable-rate envelope), real speech
(``espeak-ng``, a few fixed sentences, cached under benchmarks/results/cache/),
and impulsive sounds at irregular times (:func:`impulsive_source`: cough, clap,
door slam) for the auto-mode lines. :func:`diffuse_noise` builds a spherically
diffuse field (coherence sin(kd) / (kd)) for the false-alarm line.

Everything is judged per 0.1 s block (tetraloc's default block): a block *holds
the source* when the dry signal, delayed by the direct path, is within 30 dB of
its loudest block, and is *voiced* when within 20 dB. Availability is the
fraction of the evaluated blocks (voiced blocks for speech and the speech-like
source, blocks that hold the source otherwise) with an estimate; the longest gap
is the longest run of blocks holding the source without an estimate, in seconds
of source activity.

Peers, on the STFT frames (512 points, hop 256) of each block, 300 Hz - 12 kHz:
pyroomacoustics SRP-PHAT and NormMUSIC on a coarse azimuth x colatitude grid
refined on a local 0.25 deg grid (:func:`grid_doa`, shared with
benchmarks/peers.py), and GCC-PHAT of the six pairs (16x interpolated, parabolic
peak) with a least-squares far-field fit (:func:`gcc_phat_ls`). They always
return a direction; being slow, they run on at most ``peer_blocks`` evenly
spaced evaluated blocks of a scene, and each comparison with tetraloc uses only
the blocks where both gave a direction. tetraloc *wins* a scene against a peer
when its median error there is below the peer's and its availability is on the
issue's target (95 %, 90 % for voiced blocks); the median-only count is shown in
brackets. Reported-std honesty: RMS over located blocks of (error / reported
std), azimuth (wrapped) and elevation apart (``zaz``, ``zel``).

Truth is the direction of the source from the array centroid; a far-field
estimator (tetraloc's default method and every peer) carries the wavefront
curvature bias of a source only a few tens of edges away, so small errors are
floored by it where ``edge / dist`` is large.

Run: python benchmarks/rooms.py [--quick] [--json OUT]; ``--std-scenes 10`` measures only the
reported std's honesty, on 10 scenes per cell (:func:`std_honesty`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

C = 343.0
FS = 48_000
BLOCK_S = 0.1
NFFT = 512
FREQ_RANGE = (300.0, 12_000.0)
SOURCES = ("white", "pink", "speechlike", "speech")
IMPULSES = ("cough", "clap", "door")
RT60_S = (0.2, 0.4, 0.8)
EDGE_M = (0.05, 0.1, 0.2)
DIST_M = (1.0, 2.0, 4.0)
PEERS = ("SRP", "NormMUSIC", "GCC-LS")
#: dB below the loudest block: "holds the source" and "voiced".
HOLDS_DB = 30.0
VOICED_DB = 20.0
#: +- half-window around the direct arrival that counts as direct energy in the DRR, s.
DIRECT_HALF_S = 1e-3
CACHE_DIR = os.path.join(os.path.dirname(__file__), "results", "cache")
SENTENCES = (
    "The quick brown fox jumps over the lazy dog.",
    "Please call Stella and ask her to bring these things with her from the store.",
    "A large size in stockings is hard to sell, but the shop keeps a few in the back.",
    "We should meet again next week to finish the measurements in the big hall.",
)


# -- geometry and room responses ---------------------------------------------------------
def angle_deg(az1, el1, az2, el2):
    """Great-circle angle between two directions given as (azimuth, elevation) in degrees."""
    from test_locate_room import angle_deg as a

    return a(az1, el1, az2, el2)


def drr_db(rir, direct_index, fs, half_window_s=DIRECT_HALF_S):
    """Direct-to-reverberant ratio, dB, of one or several responses.

    ``rir``: one response (n,) or a list of them; ``direct_index``: the direct
    arrival's sample in each. Direct energy: samples within ``half_window_s`` of
    it; the rest of the response is reverberant. Several responses: the ratio of
    the summed energies. ``inf`` when nothing is outside the window.
    """
    one = isinstance(rir, np.ndarray) and rir.ndim == 1
    rirs = [np.asarray(rir, dtype=float)] if one else [np.asarray(r, float) for r in rir]
    idx = np.atleast_1d(direct_index)
    h = int(round(half_window_s * fs))
    d = r = 0.0
    for x, i in zip(rirs, idx, strict=True):
        a, b = max(0, int(round(i)) - h), min(x.size, int(round(i)) + h + 1)
        e = x ** 2
        d += float(e[a:b].sum())
        r += float(e.sum() - e[a:b].sum())
    return math.inf if r <= 0 else 10 * math.log10(d / r)


def block_masks(dry, fs, delay_n=0, block_s=BLOCK_S):
    """Per-block (holds the source, voiced) masks of the dry signal delayed by ``delay_n`` samples.

    A block holds the source when its power is within :data:`HOLDS_DB` of the
    loudest block's, and is voiced when within :data:`VOICED_DB`.
    """
    n = int(round(block_s * fs))
    y = np.concatenate([np.zeros(int(delay_n)), np.asarray(dry, float)])[:len(dry)]
    nb = len(y) // n
    p = np.mean(y[:nb * n].reshape(nb, n) ** 2, axis=1)
    top = p.max() if nb else 0.0
    if top <= 0:
        return np.zeros(nb, bool), np.zeros(nb, bool)
    return p >= top * 10 ** (-HOLDS_DB / 10), p >= top * 10 ** (-VOICED_DB / 10)


def _room(rng, rt60_s, edge_m, dist_m):
    """(dims, centre, source, e_abs, max_order): a room 4-10 m a side where the RT60 is reachable."""
    import pyroomacoustics as pra

    while True:
        dims = rng.uniform(4.0, 10.0, 3)
        try:
            e_abs, max_order = pra.inverse_sabine(rt60_s, dims)
        except ValueError:  # too large for so short an RT60
            continue
        for _ in range(200):
            centre = rng.uniform(0.5 + edge_m, dims - 0.5 - edge_m)
            u = rng.standard_normal(3)
            src = centre + dist_m * u / np.linalg.norm(u)
            if np.all(src >= 0.5) and np.all(src <= dims - 0.5):
                return dims, centre, src, e_abs, max_order


@dataclasses.dataclass
class Scene:
    """A capture and what is known about it; angles in degrees, the geometry in the array's frame."""

    x: np.ndarray  # (n, 4) capture
    geometry: object  # tetraloc.solver.ArrayGeometry
    azimuth_deg: float
    elevation_deg: float
    drr_db: float
    holds: np.ndarray  # per block
    voiced: np.ndarray  # per block
    fs: int
    room_m: tuple
    events_s: list  # impulsive sources: onset times at the array, s
    source: str = "white"

    @property
    def speech(self) -> bool:
        """Judged on voiced blocks (speech and the speech-like source)."""
        return self.source in ("speech", "speechlike")


def _capture(seed, rt60_s, edge_m, dist_m, dry, active, snr_db, fs):
    """Convolve ``dry`` through a seeded room; return (x, g, az, el, drr, delay_n)."""
    import pyroomacoustics as pra
    from scipy.signal import fftconvolve
    from scipy.spatial.transform import Rotation

    from tetraloc import solver

    rng = np.random.default_rng(seed)
    g = solver.regular_tetrahedron(edge_m)
    rot = Rotation.random(random_state=rng).as_matrix()
    dims, centre, src, e_abs, max_order = _room(rng, rt60_s, edge_m, dist_m)
    mics = centre + g.centred_m @ rot.T  # the centroid is at ``centre``
    room = pra.ShoeBox(dims, fs=fs, materials=pra.Material(e_abs), max_order=max_order)
    room.add_source(src)
    room.add_microphone_array(mics.T)
    room.compute_rir()
    rirs = [np.asarray(room.rir[k][0], float) for k in range(4)]
    offset = pra.constants.get("frac_delay_length") // 2  # pra's fractional-delay filter centre
    d_k = np.linalg.norm(mics - src, axis=1)
    idx = d_k / C * fs + offset
    n = len(dry)
    x = np.stack([fftconvolve(dry, r)[:n] for r in rirs], axis=1)
    h = int(round(DIRECT_HALF_S * fs))
    e_direct = np.mean([np.sum(r[max(0, int(round(i)) - h):int(round(i)) + h + 1] ** 2)
                        for r, i in zip(rirs, idx, strict=True)])
    p_dry = float(np.mean(dry[active] ** 2)) if np.any(active) else float(np.mean(dry ** 2))
    sigma = math.sqrt(p_dry * e_direct / 10 ** (snr_db / 10))
    x = x + sigma * np.random.default_rng(seed + 10_000).standard_normal(x.shape)
    d = rot.T @ (src - centre)
    az = math.degrees(math.atan2(d[1], d[0])) % 360.0
    el = math.degrees(math.asin(d[2] / np.linalg.norm(d)))
    scale = 0.5 / np.max(np.abs(x))
    return x * scale, g, az, el, drr_db(rirs, idx, fs), int(round(float(np.mean(idx)))), tuple(dims)


def scene(seed, rt60_s, edge_m, dist_m, source, snr_db=20.0, fs=FS, duration_s=3.0) -> Scene:
    """A seeded room scene with one source of kind ``source`` (:data:`SOURCES` or :data:`IMPULSES`)."""
    n = int(round(duration_s * fs))
    rng = np.random.default_rng(seed + 20_000)
    events = []
    if source in IMPULSES:
        dry, events = impulsive_source(source, n, fs, rng)
    else:
        dry = dry_source(source, n, fs, rng)
    holds0, _ = block_masks(dry, fs)
    bn = int(round(BLOCK_S * fs))
    active = np.repeat(holds0, bn)
    active = np.concatenate([active, np.zeros(n - active.size, bool)])
    x, g, az, el, drr, delay, dims = _capture(seed, rt60_s, edge_m, dist_m, dry, active, snr_db, fs)
    holds, voiced = block_masks(dry, fs, delay)
    return Scene(x, g, az, el, drr, holds, voiced, fs, dims, [t + delay / fs for t in events], source)


# -- sources -------------------------------------------------------------------------------
def _shaped_noise(n, fs, rng, gain):
    """White noise shaped in frequency by ``gain(f)`` (amplitude), unit power."""
    f = np.fft.rfftfreq(n, 1 / fs)
    y = np.fft.irfft(np.fft.rfft(rng.standard_normal(n)) * gain(f), n)
    return y / np.sqrt(np.mean(y ** 2))


def _speech_spectrum(f):
    """Long-term speech spectrum (amplitude): high-pass at 100 Hz, -6 dB / octave above 500 Hz."""
    return (f / 100) ** 2 / (1 + (f / 100) ** 2) / np.sqrt(1 + (f / 500) ** 2)


def dry_source(kind, n, fs, rng):
    """A dry source signal of ``n`` samples: white, pink, speechlike or speech."""
    if kind == "white":
        return rng.standard_normal(n)
    if kind == "pink":
        return _shaped_noise(n, fs, rng, lambda f: 1 / np.sqrt(np.maximum(f, 20.0)))
    if kind == "speechlike":
        y = _shaped_noise(n, fs, rng, _speech_spectrum)
        env = np.zeros(n)
        t = rng.uniform(0.0, 0.1)
        while t < n / fs:  # syllables of 0.1-0.3 s with 0.03-0.15 s gaps, phrase pauses
            d = rng.uniform(0.1, 0.3)
            a, b = int(t * fs), min(n, int((t + d) * fs))
            if b > a:
                env[a:b] = 10 ** (rng.uniform(-12, 0) / 20) * np.sin(np.pi * np.arange(b - a) / (b - a)) ** 2
            t += d + (rng.uniform(0.3, 0.6) if rng.random() < 0.12 else rng.uniform(0.03, 0.15))
        return y * env
    if kind == "speech":
        s = espeak_speech(fs)
        reps = int(math.ceil(n / s.size))
        return np.tile(s, reps)[:n] if reps > 1 else s[:n]
    raise ValueError(f"unknown source kind {kind!r}; one of {', '.join(SOURCES)}")


def espeak_speech(fs):
    """The :data:`SENTENCES` spoken by espeak-ng at 22.05 kHz, resampled to ``fs``; cached as WAV."""
    import soundfile as sf
    from scipy.signal import resample_poly

    os.makedirs(CACHE_DIR, exist_ok=True)
    path = os.path.join(CACHE_DIR, "espeak_sentences_22050.wav")
    if not os.path.exists(path):
        parts = []
        for i, s in enumerate(SENTENCES):
            p = os.path.join(CACHE_DIR, f"_sentence{i}.wav")
            subprocess.run(["espeak-ng", "-w", p, s], check=True, capture_output=True)
            y, r = sf.read(p)
            os.remove(p)
            parts += [y, np.zeros(int(0.3 * r))]
        sf.write(path, np.concatenate(parts), 22050)
    y, r = sf.read(path)
    g = math.gcd(int(fs), int(r))
    return resample_poly(y, int(fs) // g, int(r) // g)


def impulsive_source(kind, n, fs, rng):
    """(signal, onset times in s): cough, clap or door-slam sounds at irregular times 0.4-1.2 s apart."""
    from scipy import signal as ss

    y = np.zeros(n)
    onsets = []
    t = rng.uniform(0.15, 0.3)
    while t < n / fs - 0.3:
        if kind == "cough":  # 300 Hz - 4 kHz burst, 3 ms attack, decays to -40 dB in 50-150 ms
            attack, decay, band = 3e-3, rng.uniform(0.05, 0.15), ("bandpass", (300.0, 4000.0))
        elif kind == "clap":  # broadband above 500 Hz, 0.5 ms attack, 10-20 ms decay
            attack, decay, band = 5e-4, rng.uniform(0.01, 0.02), ("highpass", 500.0)
        elif kind == "door":  # low thump below 200 Hz, 2 ms attack, 150-300 ms decay
            attack, decay, band = 2e-3, rng.uniform(0.15, 0.3), ("lowpass", 200.0)
        else:
            raise ValueError(f"unknown impulsive kind {kind!r}; one of {', '.join(IMPULSES)}")
        m = int((attack + decay) * fs)
        tt = np.arange(m) / fs
        env = np.where(tt < attack, tt / attack, np.exp(-(tt - attack) * math.log(100) / decay))
        sos = ss.butter(4, band[1], btype=band[0], fs=fs, output="sos")
        burst = ss.sosfilt(sos, rng.standard_normal(m)) * env
        if kind == "door":
            burst += 0.5 * np.std(burst) * np.sin(2 * np.pi * rng.uniform(50, 80) * tt) * env * 3
        a = int(t * fs)
        b = min(n, a + m)
        y[a:b] += burst[:b - a] * 10 ** (rng.uniform(-6, 0) / 20)
        onsets.append(a / fs)
        t += rng.uniform(0.4, 1.2)
    return y, onsets


def diffuse_noise(seed, edge_m, fs=FS, duration_s=2.0, spectrum="pink", snr_db=20.0):
    """A spherically diffuse noise field at a regular tetrahedron: (capture (n, 4), geometry).

    Each frequency bin mixes four independent Gaussian spectra so that the
    channels' coherence is sin(kd) / (kd) for sensors d apart; white sensor noise
    ``snr_db`` below the field is added.
    """
    from tetraloc import solver

    rng = np.random.default_rng(seed)
    g = solver.regular_tetrahedron(edge_m)
    n = int(round(duration_s * fs))
    p = g.centred_m
    dist = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    f = np.fft.rfftfreq(n, 1 / fs)
    gam = np.sinc(2 * f[:, None, None] * dist[None] / C)  # np.sinc(x) = sin(pi x) / (pi x)
    w, v = np.linalg.eigh(gam)
    mix = v * np.sqrt(np.maximum(w, 0.0))[:, None, :]
    z = rng.standard_normal((f.size, 4)) + 1j * rng.standard_normal((f.size, 4))
    amp = 1 / np.sqrt(np.maximum(f, 20.0)) if spectrum == "pink" else np.ones_like(f)
    spec = np.einsum("fij,fj->fi", mix, z) * amp[:, None]
    x = np.fft.irfft(spec, n, axis=0)
    x /= np.sqrt(np.mean(x ** 2))
    x += 10 ** (-snr_db / 20) * rng.standard_normal(x.shape)
    return 0.5 * x / np.max(np.abs(x)), g


# -- the estimators ------------------------------------------------------------------------
#: ``exact`` runs: the source is known to be within this distance (a room's size) and at least
#: this far from the array (which rules out the second, near solution four sensors allow), metres
ROOM_MAX_RANGE_M = 15.0
ROOM_MIN_RANGE_M = 0.5


def run_tetraloc(x, g, fs, mode="auto"):
    """(resolved mode, estimates) of tetraloc's default options: ``auto`` (decide_mode) or ``continuous``;
    ``exact``: continuous mode with the exact solver, the speed of sound known and the source between
    :data:`ROOM_MIN_RANGE_M` and :data:`ROOM_MAX_RANGE_M` (``--method exact --min-range-m 0.5
    --max-range-m 15``)."""
    from tetraloc.pipelines.locate import BlockCore, LocateOptions, decide_mode

    if mode == "auto":
        o = LocateOptions(g, C)
    elif mode == "exact":
        o = LocateOptions(g, C, mode="continuous", method="exact", min_range_m=ROOM_MIN_RANGE_M,
                          max_range_m=ROOM_MAX_RANGE_M)
    else:
        o = LocateOptions(g, C, mode="continuous")
    resolved = decide_mode(x, fs) if mode == "auto" else "continuous"
    core = BlockCore(o, fs, x.shape[1], resolved)
    return resolved, core.feed(x) + core.flush()


def per_block(estimates, n_blocks, block_n):
    """Per block: (located, az, el, az_std, el_std) from the first ``ok`` estimate ending in it."""
    out = np.full((n_blocks, 4), np.nan)
    ok = np.zeros(n_blocks, bool)
    for e in estimates:
        k = (int(e.samples[1]) - 1) // block_n  # the block it ends with (an integrated window starts earlier)
        if e.status == "ok" and 0 <= k < n_blocks and not ok[k]:
            ok[k] = True
            out[k] = [e.azimuth_deg, e.elevation_deg,
                      np.nan if e.azimuth_std_deg is None else e.azimuth_std_deg,
                      np.nan if e.elevation_std_deg is None else e.elevation_std_deg]
    return ok, out


def grid_doa(name, X, centred_m, fs, grid_deg, refine_deg=0.25, t0=None, nfft=NFFT, freq_range=FREQ_RANGE):
    """pyroomacoustics ``name`` on STFT frames X (mics, bins, frames): coarse grid, then a local refinement.

    Returns ((az, el, t_coarse), (az, el, t_fine)): degrees, and seconds since
    ``t0`` (``time.perf_counter()`` at the call when None) at the end of each
    stage. The refinement runs the same algorithm on a ``refine_deg`` grid within
    1.5 coarse steps of the coarse peak, so a peer is not held to its coarse
    grid's quantisation.
    """
    import pyroomacoustics as pra

    t = time.perf_counter() if t0 is None else t0

    def locate(az, col):
        algo = pra.doa.algorithms[name](centred_m.T, fs, nfft, c=C, num_src=1, dim=3,
                                        azimuth=az, colatitude=col)
        algo.locate_sources(X, freq_range=list(freq_range))
        return float(algo.azimuth_recon[0]), float(algo.colatitude_recon[0])

    a, c = locate(np.radians(np.arange(0.0, 360.0, grid_deg)),
                  np.radians(np.arange(0.0, 180.0 + grid_deg / 2, grid_deg)))
    t1 = time.perf_counter() - t
    half = 1.5 * grid_deg
    cd = math.degrees(c)
    col = np.arange(max(0.0, cd - half), min(180.0, cd + half) + 1e-9, refine_deg)
    az_half = min(180.0, half / max(math.sin(math.radians(cd)), 1e-3))
    az = (math.degrees(a) + np.arange(-az_half, az_half + 1e-9, refine_deg)) % 360.0
    a2, c2 = locate(np.radians(az), np.radians(col))
    t2 = time.perf_counter() - t
    return ((math.degrees(a), 90.0 - math.degrees(c), t1), (math.degrees(a2), 90.0 - math.degrees(c2), t2))


def stft(x, nfft=NFFT):
    """STFT frames of every channel, (mics, bins, frames), as pyroomacoustics' DOA expects."""
    import pyroomacoustics as pra

    return np.array([pra.transform.stft.analysis(x[:, k], nfft, nfft // 2).T for k in range(x.shape[1])])


def gcc_phat_ls(x, centred_m, fs, band_hz=FREQ_RANGE, upsample=16):
    """Plain GCC-PHAT of the six pairs + least-squares far-field direction: (az, el) in degrees.

    Each pair's PHAT cross-spectrum (band-limited to ``band_hz``) is inverted on a
    grid ``upsample`` times finer than the sampling (zero padding), the peak
    within the pair's largest delay refined by a parabola; the unit vector u
    minimising sum (tau_ij - (p_j - p_i) . u / c)^2 is normalised.
    """
    n = x.shape[0]
    nf = 1 << int(math.ceil(math.log2(2 * n)))
    X = np.fft.rfft(x, nf, axis=0)
    f = np.fft.rfftfreq(nf, 1 / fs)
    inband = (f >= band_hz[0]) & (f <= band_hz[1])
    N = upsample * nf
    rows, taus = [], []
    m = x.shape[1]
    for i in range(m):
        for j in range(i + 1, m):
            cs = X[:, i] * np.conj(X[:, j])
            cs = np.where(inband, cs / np.maximum(np.abs(cs), 1e-30), 0.0)
            r = np.fft.irfft(cs, N)
            lim = int(math.ceil(np.linalg.norm(centred_m[i] - centred_m[j]) / C * fs * upsample * 1.05)) + 2
            lags = np.arange(-lim, lim + 1)
            v = r[lags % N]
            k = int(np.argmax(v))
            dk = 0.0
            if 0 < k < v.size - 1:
                den = v[k - 1] - 2 * v[k] + v[k + 1]
                dk = 0.5 * (v[k - 1] - v[k + 1]) / den if den < 0 else 0.0
            taus.append((lags[k] + dk) / (upsample * fs))  # t_i - t_j
            rows.append((centred_m[j] - centred_m[i]) / C)
    u = np.linalg.lstsq(np.array(rows), np.array(taus), rcond=None)[0]
    u = u / np.linalg.norm(u)
    return math.degrees(math.atan2(u[1], u[0])) % 360.0, math.degrees(math.asin(np.clip(u[2], -1, 1)))


def run_peers(x, g, fs, blocks, grid_deg=4.0):
    """{peer: (n_blocks, 2) az, el} on the listed 0.1 s blocks (NaN elsewhere)."""
    bn = int(round(BLOCK_S * fs))
    nb = x.shape[0] // bn
    out = {p: np.full((nb, 2), np.nan) for p in PEERS}
    for k in blocks:
        blk = x[k * bn:(k + 1) * bn]
        X = stft(blk)
        for name in ("SRP", "NormMUSIC"):
            out[name][k] = grid_doa(name, X, g.centred_m, fs, grid_deg)[1][:2]
        out["GCC-LS"][k] = gcc_phat_ls(blk, g.centred_m, fs)
    return out


# -- metrics ---------------------------------------------------------------------------------
def longest_gap_s(located, holds, block_s=BLOCK_S):
    """Longest run of blocks that hold the source with no estimate, seconds of source activity."""
    run = best = 0
    for ok, h in zip(located, holds, strict=True):
        if not h:
            continue
        run = 0 if ok else run + 1
        best = max(best, run)
    return best * block_s


def _wrap(d):
    return (np.asarray(d) + 180.0) % 360.0 - 180.0


def evaluate(sc: Scene, peer_blocks=8, grid_deg=4.0, modes=("auto", "continuous", "exact")):
    """One scene's figures: per tetraloc mode and per peer (see the module docstring)."""
    fs = sc.fs
    bn = int(round(BLOCK_S * fs))
    nb = sc.x.shape[0] // bn
    holds, voiced = sc.holds[:nb], sc.voiced[:nb]
    evalm = voiced if sc.speech else holds
    res = {"drr_db": sc.drr_db, "n_eval": int(evalm.sum()), "tetraloc": {}, "peers": {}}
    err_t = {}
    for mode in modes:
        resolved, est = run_tetraloc(sc.x, sc.geometry, fs, mode)
        ok, v = per_block(est, nb, bn)
        err = np.array([angle_deg(a, e, sc.azimuth_deg, sc.elevation_deg) if o else np.nan
                        for o, (a, e) in zip(ok, v[:, :2], strict=True)])
        sel = ok & evalm
        za = _wrap(v[sel, 0] - sc.azimuth_deg) / v[sel, 2]
        ze = (v[sel, 1] - sc.elevation_deg) / v[sel, 3]
        # the reported std as an angle on the sphere, beside the error
        sd = np.hypot(v[sel, 2] * np.cos(np.radians(v[sel, 1])), v[sel, 3])
        res["tetraloc"][mode] = {
            "resolved": resolved, "n_located": int(sel.sum()),
            "availability": float(sel.sum() / max(1, evalm.sum())),
            "longest_gap_s": longest_gap_s(ok, holds), "errors": err[sel].tolist(),
            "z_az": za[np.isfinite(za)].tolist(), "z_el": ze[np.isfinite(ze)].tolist(),
            "std_deg": sd.tolist(),
        }
        err_t[mode] = (ok, err)
    idx = np.flatnonzero(evalm)
    if peer_blocks and idx.size:
        blocks = idx[np.unique(np.linspace(0, idx.size - 1, min(peer_blocks, idx.size)).round().astype(int))]
        pv = run_peers(sc.x, sc.geometry, fs, blocks, grid_deg)
        ok, err = err_t[modes[0]]
        for p in PEERS:
            pe = np.array([angle_deg(a, e, sc.azimuth_deg, sc.elevation_deg) for a, e in pv[p][blocks]])
            both = ok[blocks]
            res["peers"][p] = {"errors": pe.tolist(),
                               "tetraloc_on_same": err[blocks][both].tolist(),
                               "peer_on_same": pe[both].tolist()}
            if "exact" in err_t:
                okx, errx = err_t["exact"]
                bx = okx[blocks]
                res["peers"][p]["exact_on_same"] = errx[blocks][bx].tolist()
                res["peers"][p]["peer_on_same_exact"] = pe[bx].tolist()
    return res


def _stats(v):
    v = np.asarray(v, float)
    return (float(np.median(v)), float(np.percentile(v, 95))) if v.size else (math.nan, math.nan)


def summarise(results, speech):
    """Pool one cell's scene results into one table row (a dict)."""
    target = 0.90 if speech else 0.95
    row = {"n_scenes": len(results), "drr_db": float(np.mean([r["drr_db"] for r in results])),
           "n_blocks": int(sum(r["n_eval"] for r in results))}
    for mode in results[0]["tetraloc"]:
        t = [r["tetraloc"][mode] for r in results]
        n_loc = sum(x["n_located"] for x in t)
        med, p95 = _stats([e for x in t for e in x["errors"]])
        za = np.array([z for x in t for z in x["z_az"]])
        ze = np.array([z for x in t for z in x["z_el"]])
        row[mode] = {"availability": n_loc / max(1, row["n_blocks"]),
                     "longest_gap_s": max(x["longest_gap_s"] for x in t), "median_deg": med, "p95_deg": p95,
                     "rms_z_az": float(np.sqrt(np.mean(za ** 2))) if za.size else math.nan,
                     "rms_z_el": float(np.sqrt(np.mean(ze ** 2))) if ze.size else math.nan,
                     "resolved": sorted({x["resolved"] for x in t})}
    for p in PEERS:
        if not all(p in r["peers"] for r in results):
            continue
        med, p95 = _stats([e for r in results for e in r["peers"][p]["errors"]])
        wins = 0
        wins_median = 0
        for r in results:
            a, b = r["peers"][p]["tetraloc_on_same"], r["peers"][p]["peer_on_same"]
            mw = bool(a) and float(np.median(a)) < float(np.median(b))
            wins_median += mw
            wins += mw and r["tetraloc"]["auto"]["availability"] >= target
        row[p] = {"median_deg": med, "p95_deg": p95, "wins": wins / len(results),
                  "wins_median": wins_median / len(results)}
        if "exact" in results[0]["tetraloc"] and all("exact_on_same" in r["peers"][p] for r in results):
            wx = 0
            for r in results:
                a, b = r["peers"][p]["exact_on_same"], r["peers"][p]["peer_on_same_exact"]
                wx += bool(a) and float(np.median(a)) < float(np.median(b)) \
                    and r["tetraloc"]["exact"]["availability"] >= target
            row[p]["wins_exact"] = wx / len(results)
    return row


def _fmt(v, f="{:.2f}"):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f.format(v)


def print_table(kind, rows, log=print):
    log(f"\n== {kind}: tetraloc default (auto) | continuous | exact (speed known, --min-range-m "
        f"{ROOM_MIN_RANGE_M:g} --max-range-m {ROOM_MAX_RANGE_M:g}) | peers median/p95 deg | "
        "wins % of default and of exact "
        "(median over tetraloc's located blocks lower AND availability on target; median only in ())")
    hdr = (f"{'RT60':>4s} {'edge':>4s} {'dist':>4s} {'DRR':>6s} {'n':>4s} {'avail%':>6s} {'gap s':>5s} "
           f"{'med':>6s} {'p95':>6s} {'zaz':>5s} {'zel':>5s} | {'c.av%':>5s} {'c.med':>6s} | "
           f"{'x.av%':>5s} {'x.med':>6s} {'x.p95':>6s} |"
           + "".join(f" {p:>15s}" for p in PEERS) + " |" + "".join(f" {'win ' + p:>16s}" for p in PEERS)
           + " |" + "".join(f" {'xwin ' + p:>14s}" for p in PEERS))
    log(hdr)
    for (rt, edge, dist), r in rows:
        a, c, x = r["auto"], r.get("continuous", {}), r.get("exact", {})
        s = (f"{rt:4.1f} {edge:4.2f} {dist:4.1f} {r['drr_db']:6.1f} {r['n_blocks']:4d} "
             f"{100 * a['availability']:6.1f} {a['longest_gap_s']:5.1f} {_fmt(a['median_deg']):>6s} "
             f"{_fmt(a['p95_deg']):>6s} {_fmt(a['rms_z_az']):>5s} {_fmt(a['rms_z_el']):>5s} | "
             f"{_fmt(100 * c.get('availability', math.nan), '{:.1f}'):>5s} {_fmt(c.get('median_deg')):>6s} | "
             f"{_fmt(100 * x.get('availability', math.nan), '{:.1f}'):>5s} {_fmt(x.get('median_deg')):>6s} "
             f"{_fmt(x.get('p95_deg')):>6s} |")
        s += "".join(f" {_fmt(r[p]['median_deg']):>7s}/{_fmt(r[p]['p95_deg']):>7s}" if p in r else f" {'-':>15s}"
                     for p in PEERS) + " |"
        s += "".join(f" {100 * r[p]['wins']:>8.0f} ({100 * r[p]['wins_median']:3.0f}%)" if p in r
                     else f" {'-':>16s}" for p in PEERS) + " |"
        s += "".join(f" {_fmt(100 * r[p].get('wins_exact', math.nan), '{:.0f}'):>14s}" if p in r
                     else f" {'-':>14s}" for p in PEERS)
        if a["resolved"] != ["continuous"]:
            s += f"  auto picked {a['resolved']}"
        log(s)


def false_alarms(seeds, edges, duration_s, fs=FS):
    """Fraction of blocks located in diffuse noise alone, per spectrum and tetraloc mode."""
    out = {}
    for spectrum in ("white", "pink"):
        for mode in ("auto", "continuous"):
            n = located = 0
            picked = set()
            for s in seeds:
                for edge in edges:
                    x, g = diffuse_noise(s, edge, fs, duration_s, spectrum)
                    resolved, est = run_tetraloc(x, g, fs, mode)
                    picked.add(resolved)
                    bn = int(round(BLOCK_S * fs))
                    ok, _ = per_block(est, x.shape[0] // bn, bn)
                    n += ok.size
                    located += int(ok.sum())
            out[f"{spectrum}/{mode}"] = {"blocks": n, "false_alarm": located / max(1, n), "resolved": sorted(picked)}
    return out


def impulsive(seeds, cells, duration_s, fs=FS):
    """Per impulsive kind: the mode decide_mode picks, events, estimates and their errors (auto mode)."""
    out = {}
    for kind in IMPULSES:
        picked, errs, n_events, n_est = [], [], 0, 0
        for s in seeds:
            for rt, edge, dist in cells:
                sc = scene(s, rt, edge, dist, kind, fs=fs, duration_s=duration_s)
                resolved, est = run_tetraloc(sc.x, sc.geometry, fs, "auto")
                picked.append(resolved)
                ok = [e for e in est if e.status == "ok"]
                n_events += len(sc.events_s)
                n_est += len(ok)
                errs += [angle_deg(e.azimuth_deg, e.elevation_deg, sc.azimuth_deg, sc.elevation_deg) for e in ok]
        med, p95 = _stats(errs)
        out[kind] = {"picked": {m: picked.count(m) for m in sorted(set(picked))}, "events": n_events,
                     "estimates": n_est, "median_deg": med, "p95_deg": p95}
    return out


#: The cells (RT60 s, edge m, distance m) of the full run, and of ``--quick``.
CELLS = [(rt, e, d) for rt in RT60_S for e in EDGE_M for d in DIST_M]
QUICK_CELLS = [(0.2, 0.1, 1.0), (0.4, 0.2, 2.0), (0.8, 0.1, 2.0), (0.8, 0.05, 4.0)]


#: An honest std fails the per-cell test (RMS error/std within 0.5-2 on azimuth and on elevation)
#: by chance in this fraction of cells where each scene's blocks share one error (a room's
#: reflections and the curvature bias are the scene's, not the block's): RMS z^2 is then the mean of
#: n_scenes chi-square(1) per angle. With the main run's 2 scenes, P(0.25 <= chi2(2) / 2 <= 4) =
#: e^-0.25 - e^-4 = 0.760 per angle, 0.58 for both: 42 % of cells fail with a perfect std.
#: A gross error, degrees, and how many of its reported stds (as an angle) cover it (:func:`std_honesty`).
GROSS_DEG = 10.0
GROSS_SIGMAS = 3.0


def chance_failure(n_scenes: int, draws: int = 200_000, seed: int = 0) -> float:
    """Fraction of cells failing the 0.5-2 test with an exact std when each of ``n_scenes`` scenes
    contributes one shared Gaussian error per angle (Monte Carlo, seeded)."""
    rng = np.random.default_rng(seed)
    z2 = rng.chisquare(1, (draws, 2, n_scenes)).mean(axis=2)
    ok = ((z2 >= 0.25) & (z2 <= 4.0)).all(axis=1)
    return float(1.0 - ok.mean())


def std_honesty(n_scenes=10, kinds=SOURCES, cells=None, duration_s=3.0, log=print):
    """The reported std's honesty per cell on ``n_scenes`` scenes (tetraloc's default only, no peers):
    RMS error/std of azimuth and elevation over every located evaluated block of the cell's scenes
    (seeds as :func:`run`'s, which uses the first two). Per scene the blocks share most of their
    error, so a cell's figure is worth about ``n_scenes`` draws per angle (:func:`chance_failure`)."""
    cells = cells or CELLS
    t_start = time.perf_counter()
    out = {"n_scenes": n_scenes, "duration_s": duration_s, "chance_failure": chance_failure(n_scenes),
           "chance_failure_2_scenes": chance_failure(2), "tables": {}, "gross": {}}
    gross = {k: [0, 0, 0] for k in kinds}  # per source: located rows, more than GROSS_DEG off, of them covered
    for kind in kinds:
        rows = []
        for rt, edge, dist in cells:
            ci = CELLS.index((rt, edge, dist))  # the full run's cell index, as its seeds use
            za, ze, drr = [], [], []
            for s in range(n_scenes):
                sc = scene(1000 * ci + s, rt, edge, dist, kind, duration_s=duration_s)
                res = evaluate(sc, 0, modes=("auto",))["tetraloc"]["auto"]
                za += res["z_az"]
                ze += res["z_el"]
                drr.append(sc.drr_db)
                for e, sd in zip(res["errors"], res["std_deg"], strict=True):
                    gross[kind][0] += 1
                    if e > GROSS_DEG:
                        gross[kind][1] += 1
                        gross[kind][2] += bool(sd > e / GROSS_SIGMAS)
            zaz = float(np.sqrt(np.mean(np.square(za)))) if za else math.nan
            zel = float(np.sqrt(np.mean(np.square(ze)))) if ze else math.nan
            rows.append({"rt60_s": rt, "edge_m": edge, "dist_m": dist, "drr_db": float(np.mean(drr)),
                         "n_located": len(za), "rms_z_az": zaz, "rms_z_el": zel,
                         "honest": bool(0.5 <= zaz <= 2.0 and 0.5 <= zel <= 2.0)})
        out["tables"][kind] = rows
        n_ok = sum(r["honest"] for r in rows)
        log(f"\n== {kind}: reported std, RMS error/std over {n_scenes} scenes per cell (honest: both in 0.5-2)")
        log(f"{'RT60':>4s} {'edge':>4s} {'dist':>4s} {'DRR':>6s} {'n':>5s} {'zaz':>5s} {'zel':>5s}")
        for r in rows:
            log(f"{r['rt60_s']:4.1f} {r['edge_m']:4.2f} {r['dist_m']:4.1f} {r['drr_db']:6.1f} {r['n_located']:5d} "
                f"{_fmt(r['rms_z_az']):>5s} {_fmt(r['rms_z_el']):>5s}{'' if r['honest'] else '  <-'}")
        log(f"  honest in {n_ok} of {len(rows)} cells ({time.perf_counter() - t_start:.0f} s)")
        n, n_gross, n_cov = gross[kind]
        out["gross"][kind] = {"located": n, "gross": n_gross, "gross_within_std": n_cov}
        log(f"  {n_gross} of {n} located rows more than {GROSS_DEG:g} deg off ({100 * n_gross / max(1, n):.2f} %); "
            f"of them {n_cov} within {GROSS_SIGMAS:g} of their reported std (the rest: confidently wrong)")
    log(f"\nan exact std fails the per-cell test by chance in {100 * out['chance_failure']:.0f} % of cells with "
        f"{n_scenes} scenes each ({100 * out['chance_failure_2_scenes']:.0f} % with 2), where a scene's blocks share "
        "one error")
    out["wall_s"] = time.perf_counter() - t_start
    return out


def run(quick=False, log=print):
    if quick:
        cells = QUICK_CELLS
        n_scenes, duration_s, peer_blocks, grid_deg = 1, 2.0, 5, 4.0
    else:
        cells = CELLS
        n_scenes, duration_s, peer_blocks, grid_deg = 2, 3.0, 8, 4.0
    t_start = time.perf_counter()
    # compile (or load from numba's cache) tetraloc's kernels before anything runs
    x, g = diffuse_noise(0, 0.1, FS, 0.3)
    run_tetraloc(x, g, FS, "continuous")
    out = {"quick": quick, "cells": cells, "n_scenes": n_scenes, "duration_s": duration_s,
           "peer_blocks": peer_blocks, "grid_deg": grid_deg, "tables": {}}
    for kind in SOURCES:
        rows = []
        for ci, (rt, edge, dist) in enumerate(cells):
            res = []
            for s in range(n_scenes):
                sc = scene(1000 * ci + s, rt, edge, dist, kind, duration_s=duration_s)
                res.append(evaluate(sc, peer_blocks, grid_deg))
            rows.append(((rt, edge, dist), summarise(res, kind in ("speech", "speechlike"))))
            log(f"  {kind} RT60 {rt} edge {edge} dist {dist}: done ({time.perf_counter() - t_start:.0f} s)")
        print_table(kind, rows, log)
        out["tables"][kind] = [{"rt60_s": c[0], "edge_m": c[1], "dist_m": c[2], **r} for c, r in rows]
    fa = false_alarms(range(2 if quick else 4), (0.05, 0.1, 0.2), duration_s)
    out["false_alarm"] = fa
    log("\n== diffuse noise, no source: fraction of blocks with an estimate (target <= 1 %)")
    for k, v in fa.items():
        log(f"  {k:18s} blocks {v['blocks']:4d} false alarms {100 * v['false_alarm']:5.1f} %  mode {v['resolved']}")
    imp = impulsive(range(1 if quick else 2), cells[:2] if quick else cells[::4], duration_s)
    out["impulsive"] = imp
    log("\n== impulsive sounds (auto mode): mode picked, events, estimates, error median/p95 deg")
    for k, v in imp.items():
        log(f"  {k:6s} picked {v['picked']} events {v['events']:3d} estimates {v['estimates']:3d} "
            f"median {_fmt(v['median_deg'])} p95 {_fmt(v['p95_deg'])}")
    out["wall_s"] = time.perf_counter() - t_start
    log(f"\nwall time {out['wall_s']:.0f} s")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few cells, short scenes (a few minutes)")
    ap.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    ap.add_argument("--std-scenes", type=int, metavar="N",
                    help="only the reported std's honesty, per cell on N scenes (tetraloc's default, no peers; "
                         "with --quick the quick cells)")
    a = ap.parse_args(argv)
    log = lambda s: print(s, flush=True)  # noqa: E731
    if a.std_scenes:
        out = std_honesty(a.std_scenes, cells=QUICK_CELLS if a.quick else None,
                          duration_s=2.0 if a.quick else 3.0, log=log)
    else:
        out = run(a.quick, log=log)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1, default=float)


if __name__ == "__main__":
    main()
