"""What the radio tests share: the speed of light, the emitter's direction, and the angle of an estimate from it."""

from __future__ import annotations

import math

import numpy as np

from tetraloc import solver

C = 299_792_458.0
AZ, EL = math.radians(40.0), math.radians(20.0)


def angle_err(e, az_deg: float = 40.0, el_deg: float = 20.0) -> float:
    """Angle (deg) between an estimate's direction and (az_deg, el_deg)."""
    u = solver.direction_vector(math.radians(e.azimuth_deg), math.radians(e.elevation_deg))
    v = solver.direction_vector(math.radians(az_deg), math.radians(el_deg))
    return math.degrees(math.acos(min(1.0, float(np.dot(u, v)))))
