"""tetraloc front end: from four-channel sample blocks to per-channel delays.

``dsp`` takes plain numpy arrays (blocks of shape (n_samples, n_channels),
float64, as soundfile gives; sensor positions (M, 3) in metres; speeds in
m/s) and returns plain numpy arrays. It imports nothing from ``pipelines``
and does not need ``solver``.

Delay sign convention
---------------------
``tau_k`` is the arrival time at channel k minus a reference (the fused
delays have ``sum_k tau_k = 0``). A pair delay ``tau_ij = tau_i - tau_j`` is
positive when channel i receives *later* than channel j. Pairs come in
``numpy.triu_indices(M, 1)`` order: (0,1), (0,2), (0,3), (1,2), (1,3), (2,3).
For a far source in direction u, ``tau_k = -(u . s_k) / c + const``.

The front-end chain (docs/method.md section 8) and the functions for each step
--------------------------------------------------------------
Health      :func:`channel_health` -- RMS, clipping, dead and non-finite
            channels (choose the 3-sensor mode from ``ok``);
            :class:`HealthLimits` (its thresholds, checked once) and
            :meth:`HealthLimits.figures` (the same figures as Python lists,
            block after block).
Conditioning :func:`remove_dc`, :func:`bandpass` (zero-phase by default),
            :class:`StreamingBandpass` (causal, state across blocks),
            :func:`design_bandpass`.
Limiter     :func:`limit` -- hard (sign) or soft (tanh) limiting of IF-band
            signals, unit modulus for complex baseband (FM capture, impulse
            suppression); :func:`robust_scale`.
Gating      :func:`detect_pings` -- onsets of a pulse train (adaptive
            threshold, hold-off, re-arm before the next expected pulse);
            :func:`first_arrivals`, :func:`gate`, :func:`gate_window` -- the
            Section 7.1 gate from the first event on any channel;
            :func:`energy_envelope`; :func:`block_energy` and
            :func:`detect_block_onsets` (the detector on a decimated envelope,
            its state carried from one piece of input to the next);
            :class:`Squelch`, :func:`squelch_blocks`, :func:`block_power` -- whether
            a block of a keyed (push-to-talk) channel carries a signal.
Broadband   :func:`pair_delays` -- GCC (PHAT, SCOT, Roth, HT, none) on all
            pairs, lags bounded by :func:`pair_max_lags_s`, unbiased
            sub-sample refinement; :func:`gcc_delay`, :func:`gcc` for one pair;
            :func:`gcc_plan` -- the same in steps for many blocks of one length
            (one transform shared with :func:`spectrum_band`, the band where
            a block's signal is); a plan can choose four channels' pair peaks
            jointly (reverberant rooms).
Narrowband  :func:`pinger_delays` -- carrier phase on the leading edge with
            whole-cycle resolution; its steps :func:`pinger_gate`, :func:`baseband`,
            :func:`echo_free_stop` (the window up to the first echo),
            :func:`estimate_carrier_hz`, :func:`phase_pair_delays`,
            :func:`leading_edge_times`, :func:`resolve_cycles` (also for radio
            carrier phases, :func:`channel_phase_delays`, with an optional
            direction prior).
Fusion      :func:`fuse_pair_delays` -- six pair delays to four channel
            delays, with residual RMS and loop closures;
            :func:`fuse_complete_pairs` (one complete set, no closures);
            :func:`far_field_consistency` (docs/method.md section 7.1);
            :func:`channel_pairs`, :func:`loop_closures`.

A broadband block, end to end::

    from tetraloc import dsp
    x = dsp.bandpass(dsp.remove_dc(block), fs_hz, 300.0, 12_000.0)
    pd = dsp.pair_delays(x, fs_hz, max_lag_s=dsp.pair_max_lags_s(pos_m, c, margin_s=2 / fs_hz),
                         weighting="scot", band_hz=(300.0, 12_000.0))
    fused = dsp.fuse_pair_delays(pd.delays_s)   # fused.delays_s -> solver.solve_delays

Call :func:`warmup` once before a live stream opens so that no numba
compilation lands in the first block.
"""

from __future__ import annotations

import numpy as np

from .filters import StreamingBandpass, bandpass, design_bandpass, remove_dc
from .band import spectrum_band
from .detection import diffuse_peak, effective_frequencies, peak_false_alarm, peak_threshold
from .fusion import FusedDelays, far_field_consistency, fuse_complete_pairs, fuse_pair_delays, loop_closures
from .gating import (
    BlockOnsets,
    Gate,
    Squelch,
    SquelchDecision,
    block_energy,
    block_power,
    detect_block_onsets,
    detect_pings,
    energy_envelope,
    first_arrivals,
    gate,
    gate_window,
    squelch_blocks,
)
from .crosscorr import (
    WEIGHTINGS,
    CrossSpectra,
    GccPlan,
    PairDelays,
    Refine,
    Weighting,
    channel_pairs,
    cross_spectra,
    gcc,
    gcc_delay,
    gcc_plan,
    pair_delays,
    pair_max_lags_s,
)
from .health import ChannelFigures, ChannelHealth, HealthLimits, channel_health
from .limiter import LimiterMode, limit, robust_scale
from .phase import (
    CycleResolution,
    PingerDelays,
    baseband,
    channel_phase_delays,
    echo_free_stop,
    estimate_carrier_hz,
    leading_edge_times,
    phase_pair_delays,
    pinger_delays,
    pinger_gate,
    resolve_cycles,
)

__all__ = [
    # detection
    "peak_threshold",
    "peak_false_alarm",
    "effective_frequencies",
    "diffuse_peak",
    # health
    "ChannelHealth",
    "channel_health",
    "HealthLimits",
    "ChannelFigures",
    # conditioning
    "remove_dc",
    "design_bandpass",
    "bandpass",
    "StreamingBandpass",
    # limiter
    "LimiterMode",
    "limit",
    "robust_scale",
    # gating
    "energy_envelope",
    "block_energy",
    "detect_pings",
    "BlockOnsets",
    "detect_block_onsets",
    "first_arrivals",
    "Gate",
    "gate_window",
    "block_power",
    "Squelch",
    "SquelchDecision",
    "squelch_blocks",
    "gate",
    # broadband delays
    "Weighting",
    "WEIGHTINGS",
    "Refine",
    "channel_pairs",
    "pair_max_lags_s",
    "PairDelays",
    "pair_delays",
    "gcc_delay",
    "CrossSpectra",
    "cross_spectra",
    "gcc",
    "GccPlan",
    "gcc_plan",
    "spectrum_band",
    # narrowband delays
    "baseband",
    "estimate_carrier_hz",
    "phase_pair_delays",
    "channel_phase_delays",
    "leading_edge_times",
    "CycleResolution",
    "resolve_cycles",
    "PingerDelays",
    "pinger_delays",
    "pinger_gate",
    "echo_free_stop",
    # fusion
    "FusedDelays",
    "fuse_pair_delays",
    "fuse_complete_pairs",
    "loop_closures",
    "far_field_consistency",
    "warmup",
]


def warmup() -> None:
    """Compile every numba kernel of ``dsp`` now (a few seconds the first time; cached)."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((256, 4))
    channel_health(x)
    detect_pings(x, 1000.0, holdoff_s=0.01)
    first_arrivals(x, 1000.0, mode="zero_crossing")
    pair_delays(x, 1000.0, max_lag_s=0.005)
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64) * 0.05
    resolve_cycles(np.zeros(4), np.zeros(4), 10_000.0, pos, 343.0)


# -- sonar: pulse compression and echo detection (dsp/sonar.py) ------------------------------
from .sonar import (  # noqa: E402
    CFAR_MODES,
    CfarMode,
    MatchedFilter,
    autocorrelation_envelope,
    center_frequency_hz,
    cfar_alpha,
    cfar_threshold,
    compressed_width_s,
    matched_filter,
    refine_peaks,
)

__all__ += [
    "MatchedFilter",
    "matched_filter",
    "autocorrelation_envelope",
    "compressed_width_s",
    "center_frequency_hz",
    "CfarMode",
    "CFAR_MODES",
    "cfar_alpha",
    "cfar_threshold",
    "refine_peaks",
]


# -- complex baseband: GCC over both sides of 0 Hz, carrier phase (dsp/baseband_gcc.py) ----------
from .baseband_gcc import (  # noqa: E402
    BASEBAND_BAND_DB,
    BasebandGccPlan,
    CarrierPhase,
    baseband_gcc_plan,
    baseband_pair_delays,
)

__all__ += [
    "BasebandGccPlan",
    "baseband_gcc_plan",
    "baseband_pair_delays",
    "CarrierPhase",
    "BASEBAND_BAND_DB",
]


# -- phase calibration of coherent receivers: each channel's response, and its inverse (dsp/equalise.py) --
from .equalise import (  # noqa: E402
    PHASE_CAL_BAND_DB,
    PHASE_CAL_MIN_BINS,
    PHASE_CAL_MIN_COHERENCE,
    ChannelResponse,
    ResponseMeter,
    equalise_spectrum,
)

__all__ += [
    "ChannelResponse",
    "ResponseMeter",
    "equalise_spectrum",
    "PHASE_CAL_MIN_BINS",
    "PHASE_CAL_MIN_COHERENCE",
    "PHASE_CAL_BAND_DB",
]

from .steered import LOBE_LOW_HZ, LOBE_MIN_SEPARATION_DEG, LOBE_RATIO, LobeCheck, steered_lobe_check  # noqa: E402

__all__ += ["LobeCheck", "steered_lobe_check", "LOBE_RATIO", "LOBE_MIN_SEPARATION_DEG", "LOBE_LOW_HZ"]
