"""Forward models: the range differences a source produces at an array."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .geometry import ArrayGeometry

__all__ = ["range_differences", "far_field_range_differences", "direction_vector"]


def direction_vector(azimuth: ArrayLike, elevation: ArrayLike) -> NDArray[np.float64]:
    """Unit vectors u = (cos el cos az, cos el sin az, sin el); angles in radians.

    Returns an array of shape ``broadcast(azimuth, elevation).shape + (3,)``.
    """
    az = np.asarray(azimuth, dtype=np.float64)
    el = np.asarray(elevation, dtype=np.float64)
    ce = np.cos(el)
    return np.stack(np.broadcast_arrays(ce * np.cos(az), ce * np.sin(az), np.sin(el)), axis=-1)


def range_differences(source_m: ArrayLike, geometry: ArrayGeometry) -> NDArray[np.float64]:
    """Exact (near-field) range differences r_k = |p - s_k| - |p - centroid|, metres.

    Parameters
    ----------
    source_m : array_like, shape (..., 3)
        Source positions in metres, array frame.
    geometry : ArrayGeometry

    Returns
    -------
    ndarray, shape (..., M)
        Computed without cancellation, as a difference of squares over a sum, so
        that they stay accurate to round-off for sources millions of metres away.
    """
    p = np.asarray(source_m, dtype=np.float64) - geometry.centroid_m
    s = geometry.centred_m
    dist_c = np.linalg.norm(p, axis=-1)[..., None]
    diff = p[..., None, :] - s
    dist_k = np.linalg.norm(diff, axis=-1)
    # |p - s|^2 - |p|^2 = |s|^2 - 2 p.s
    num = np.sum(s * s, axis=-1) - 2.0 * np.einsum("...j,kj->...k", p, s)
    return num / (dist_k + dist_c)


def far_field_range_differences(direction: ArrayLike, geometry: ArrayGeometry) -> NDArray[np.float64]:
    """Plane-wave range differences r_k = -(u . s_k) about the centroid, metres, shape (..., M)."""
    u = np.asarray(direction, dtype=np.float64)
    return -np.einsum("...j,kj->...k", u, geometry.centred_m)
