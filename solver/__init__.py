"""tetraloc solvers: array geometry and the numba-jitted direction solvers.

``solver`` imports nothing from ``dsp`` or ``pipelines`` (docs/conventions.md section 8).

Main entry points
-----------------
regular_tetrahedron, ArrayGeometry, load_array
    Arrays: the paper's Table 1 tetrahedron, or measured positions from JSON.
solve, solve_delays
    Batch of range differences (or delays) -> directions, with quality and flags.
solve_degraded
    Three working sensors -> the two mirror solutions (docs/method.md section 5).
range_from_height, angular_rms_bound
    Range from a height difference; the far-field Cramer-Rao bound.
rigid_sphere_response, rigid_sphere_delays (module ``sphere``)
    Arrays on a rigid sphere (``mic:em32``, ``sphere-tetra:RADIUS``): the exact
    scattered pressure at the capsules and their frequency-dependent delays.
array_model, refine_direction, direction_bound (module ``sphere_fit``)
    A direction fitted to a block's cross-spectra with the array's exact transfer
    (rigid sphere or free field), and its Cramer-Rao bound.
solve_round_trip, round_trip_times
    Sonar: echo positions from the round-trip times of a transmitter's pulse
    (a point reflector, or a flat wall's mirror image).
speed_of_sound_air, speed_of_sound_water
    The speed of sound c from the medium: air (Cramer 1993), sea water (Mackenzie 1981),
    fresh water (Marczak 1997); docs/method.md, "Speed of sound".
"""

from . import flags
from ._flags import flag_names
from ._forward import direction_vector, far_field_range_differences, range_differences
from ._solve import (
    METHODS,
    DegradedSolution,
    Method,
    Solution,
    angular_rms_bound,
    fixed_range_fits,
    range_from_height,
    solve,
    solve_degraded,
    solve_delays,
    warmup,
)
from .geometry import (
    VERTEX_NAMES,
    ArrayGeometry,
    GeometryError,
    check_speed,
    em32_mic_array,
    load_array,
    regular_tetrahedron,
    sphere_tetrahedron,
    tetrahedral_rotations,
    vertex_up_rotation,
)
from .medium import speed_of_sound_air, speed_of_sound_water, water_formula
from .sphere import SeriesError, free_field_response, rigid_sphere_delays, rigid_sphere_response
from .sphere_fit import ArrayModel, DirectionFit, array_model, direction_bound, refine_direction
from .round_trip import ECHO_MODELS, EchoModel, round_trip_times, solve_round_trip, transmitter_position

__all__ = [
    "ArrayGeometry",
    "GeometryError",
    "VERTEX_NAMES",
    "regular_tetrahedron",
    "load_array",
    "sphere_tetrahedron",
    "em32_mic_array",
    "rigid_sphere_response",
    "rigid_sphere_delays",
    "free_field_response",
    "SeriesError",
    "ArrayModel",
    "array_model",
    "DirectionFit",
    "refine_direction",
    "direction_bound",
    "check_speed",
    "tetrahedral_rotations",
    "vertex_up_rotation",
    "direction_vector",
    "range_differences",
    "far_field_range_differences",
    "Method",
    "METHODS",
    "Solution",
    "DegradedSolution",
    "solve",
    "solve_delays",
    "fixed_range_fits",
    "solve_degraded",
    "range_from_height",
    "angular_rms_bound",
    "warmup",
    "transmitter_position",
    "EchoModel",
    "ECHO_MODELS",
    "round_trip_times",
    "solve_round_trip",
    "flags",
    "flag_names",
    "speed_of_sound_air",
    "speed_of_sound_water",
    "water_formula",
]
