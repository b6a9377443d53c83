"""The errors tetraloc raises: one root, two kinds.

Every error that tetraloc raises on purpose is a :class:`TetralocError`:

- :class:`InputError` (also a ``ValueError``): an argument, an array, a capture
  file, an array description or an option that cannot be used. The message
  repeats the bad value and says what is accepted or how to fix it.
- :class:`DeviceError` (also a ``RuntimeError``): a live input device that
  cannot be opened or that stopped delivering samples.

The command line turns every :class:`TetralocError` into one line on stderr and
exit code 2. Subpackages define narrower kinds (``solver.GeometryError``,
``pipelines.LocateError``, ``pipelines.StreamError``, ...) below these two.
"""

from __future__ import annotations

__all__ = ["TetralocError", "InputError", "DeviceError"]


class TetralocError(Exception):
    """Root of every error tetraloc raises on purpose; catch it to catch them all."""


class InputError(TetralocError, ValueError):
    """Bad input: the message says what was wrong and what is accepted."""


class DeviceError(TetralocError, RuntimeError):
    """A live input device that cannot be opened, or that stopped; the message says what to do."""
