"""Shared test configuration: a deterministic Hypothesis profile, so a failing example reproduces."""

from hypothesis import HealthCheck, settings

# derandomize: the same examples on every run and every machine, so a failure
# reproduces; no deadline because the first call of a numba kernel compiles it.
settings.register_profile(
    "tetraloc",
    derandomize=True,
    deadline=None,
    max_examples=60,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("tetraloc")
