"""numba kernels of the WAV reader (:mod:`tetraloc.pipelines.wavfile`). They check nothing.

Each takes the raw little-endian samples of a data chunk, flattened (frame-major, channels
interleaved as stored), and writes the normalised samples into ``out``, flattened the same
way, in place. The scales are powers of two, so every value is exactly libsndfile's
(``soundfile.read(dtype="float64")``): PCM_16 / 2**15, PCM_24 / 2**23 (three bytes unpacked
here), PCM_32 / 2**31, FLOAT and DOUBLE as stored. No fast-math: the products must round as
libsndfile's do. One thread, ``nogil``.

Written as plain functions and compiled with ``njit(...)(f)``, so the plain function runs the
same source under ``NUMBA_DISABLE_JIT=1`` (``f.py_func``).
"""

from __future__ import annotations

import sys

import numpy as np

from .._numba import CACHE, njit

__all__: list[str] = []

_SCALE_16 = 1.0 / 32768.0
_SCALE_32 = 1.0 / 2147483648.0


def _pcm16(src, out):
    """int16 samples -> out (float64 or float32), / 2**15 (exact in both)."""
    for i in range(out.size):
        out[i] = src[i] * _SCALE_16


def _pcm24(src, out):
    """Three little-endian bytes per sample -> out, / 2**23.

    The bytes go to the top of an int32 (the sign comes with the top byte), which is scaled by
    2**-31: libsndfile's own way, and exact in float64 and float32 (24 significant bits).
    """
    for i in range(out.size):
        j = 3 * i
        v = np.int32((np.uint32(src[j]) << 8) | (np.uint32(src[j + 1]) << 16) | (np.uint32(src[j + 2]) << 24))
        out[i] = v * _SCALE_32


def _pcm24_words(src, out):
    """:func:`_pcm24` four samples at a time from three 32-bit words (a little-endian host only).

    Four samples are 12 bytes: three little-endian words w0, w1, w2 whose bytes are the samples'
    bytes in order; each sample's three bytes are shifted to the top of an int32 as in
    :func:`_pcm24` (the same int32, so the same value to the bit) with shifts and masks of whole
    words instead of three byte loads, which the compiler turns into SIMD code (2-3x on data in
    cache). The words may be unaligned (a data chunk starts at any even offset). The last
    samples, fewer than four, as :func:`_pcm24`.
    """
    nq = out.size // 4
    w = src[: 12 * nq].view(np.uint32)
    for q in range(nq):
        w0 = w[3 * q]
        w1 = w[3 * q + 1]
        w2 = w[3 * q + 2]
        out[4 * q] = np.int32(w0 << np.uint32(8)) * _SCALE_32
        out[4 * q + 1] = np.int32(((w0 >> np.uint32(16)) & np.uint32(0xFF00)) | (w1 << np.uint32(16))) * _SCALE_32
        out[4 * q + 2] = np.int32(((w1 >> np.uint32(8)) & np.uint32(0xFFFF00)) | (w2 << np.uint32(24))) * _SCALE_32
        out[4 * q + 3] = np.int32(w2 & np.uint32(0xFFFFFF00)) * _SCALE_32
    for i in range(4 * nq, out.size):
        j = 3 * i
        v = np.int32((np.uint32(src[j]) << 8) | (np.uint32(src[j + 1]) << 16) | (np.uint32(src[j + 2]) << 24))
        out[i] = v * _SCALE_32


def _pcm32(src, out):
    """int32 samples -> out, / 2**31.

    The product is exact in float64; stored into float32 it rounds once, which gives libsndfile's
    value (it rounds the int to float32 and scales by the power of two).
    """
    for i in range(out.size):
        out[i] = src[i] * _SCALE_32


def _copy(src, out):
    """float32 or float64 samples -> out, as stored (float64 -> float32 rounds to nearest)."""
    for i in range(out.size):
        out[i] = src[i]


def _compile(fn):
    return njit(cache=CACHE, nogil=True)(fn)


pcm16 = _compile(_pcm16)
#: the word kernel where the host's words are little-endian, as the file's
pcm24 = _compile(_pcm24_words if sys.byteorder == "little" else _pcm24)
pcm24_bytes = _compile(_pcm24)
pcm32 = _compile(_pcm32)
copy = _compile(_copy)
