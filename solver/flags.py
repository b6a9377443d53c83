"""Public names of the per-row flag bits (see :mod:`solver._flags`)."""

from ._flags import *  # noqa: F403
from ._flags import __all__  # noqa: F401
