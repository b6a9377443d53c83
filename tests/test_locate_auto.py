"""auto mode knows a ping from an impulsive sound: pings repeat or are tone bursts; coughs,
claps and door slams do neither and go the continuous way."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal as ss

from tetraloc.pipelines.locate import decide_mode

FS = 48_000


def _capture(events, fs=FS, seconds=2.0, seed=0):
    """Four channels: the events (start s, waveform) on each, plus noise 50 dB down."""
    rng = np.random.default_rng(seed)
    x = 1e-3 * rng.standard_normal((int(seconds * fs), 4)) * 0.003
    for t, w in events:
        i = int(t * fs)
        x[i:i + w.size] += w[: x.shape[0] - i, None]
    return x


def _burst(kind, rng, fs=FS):
    """Cough (300 Hz - 4 kHz, decays over ~0.1 s), clap (above 500 Hz, ~15 ms), door (below 200 Hz)."""
    decay, sos = {
        "cough": (0.1, ss.butter(4, (300.0, 4000.0), "bandpass", fs=fs, output="sos")),
        "clap": (0.015, ss.butter(4, 500.0, "highpass", fs=fs, output="sos")),
        "door": (0.2, ss.butter(4, 200.0, "lowpass", fs=fs, output="sos")),
    }[kind]
    n = int(5 * decay * fs)
    t = np.arange(n) / fs
    return ss.sosfilt(sos, rng.standard_normal(n)) * np.exp(-t / decay) * np.minimum(1.0, t / 2e-3)


@pytest.mark.parametrize("kind", ["cough", "clap", "door"])
def test_irregular_impulsive_sounds_go_continuous(kind):
    rng = np.random.default_rng(3)
    x = _capture([(t, _burst(kind, rng)) for t in (0.21, 0.74, 1.46)])
    assert decide_mode(x, FS) == "continuous"


def test_broadband_pulses_at_a_steady_period_are_pings():
    rng = np.random.default_rng(4)
    clap = _burst("clap", rng)
    t = np.arange(int(0.005 * FS)) / FS
    chirp = ss.chirp(t, 2000.0, t[-1], 12_000.0) * ss.windows.tukey(t.size, 0.2)
    for w in (clap, chirp):
        assert decide_mode(_capture([(0.1 + 0.45 * k, w) for k in range(4)]), FS) == "ping"


def test_a_single_tone_burst_is_a_ping():
    fs = 192_000
    t = np.arange(int(0.004 * fs)) / fs
    tone = np.sin(2 * np.pi * 37_500.0 * t) * ss.windows.tukey(t.size, 0.1)
    x = _capture([(0.7, tone)], fs=fs, seconds=2.0)
    assert decide_mode(x, fs) == "ping"


def test_continuous_noise_stays_continuous():
    x = np.random.default_rng(5).standard_normal((2 * FS, 4))
    assert decide_mode(x, FS) == "continuous"


def test_impulsive_sounds_at_a_steady_period_by_chance_go_continuous():
    """Claps or coughs whose intervals happen to agree (here exactly) are new noise each time,
    unlike an emitter's pulses: the waveform test keeps them continuous."""
    rng = np.random.default_rng(6)
    for kind in ("clap", "cough"):
        x = _capture([(0.1 + 0.45 * k, _burst(kind, rng)) for k in range(4)])
        assert decide_mode(x, FS) == "continuous", kind


def test_pulse_similarity_tells_a_repeated_pulse_from_new_noise():
    from tetraloc.pipelines.core.auto import pulse_similarity

    rng = np.random.default_rng(7)
    clap = _burst("clap", rng)
    starts = [0.1 + 0.45 * k for k in range(4)]
    onsets = np.array([int(t * FS) for t in starts])
    same = _capture([(t, clap) for t in starts])
    assert pulse_similarity(same, onsets, FS, 0.015) > 0.99
    # an onset found a little late (the envelope's threshold) is within the lag searched
    assert pulse_similarity(same, onsets + np.array([0, 40, -30, 10]), FS, 0.015) > 0.99
    new = _capture([(t, _burst("clap", rng)) for t in starts])
    assert pulse_similarity(new, onsets, FS, 0.015) < 0.5
    # a long low thump is compared over the pulse's length, not a few of its cycles
    doors = _capture([(t, _burst("door", rng)) for t in starts], seconds=2.2)
    assert pulse_similarity(doors, onsets, FS, 0.2) < 0.6
    # no two pulses inside the capture: nothing measured
    assert np.isnan(pulse_similarity(same, onsets[:1], FS))
    assert np.isnan(pulse_similarity(same[: onsets[1] + 100], onsets[:2], FS, 0.015))
