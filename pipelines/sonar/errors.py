"""The error the sonar pipeline raises for a capture, pulse or option it cannot use."""

from __future__ import annotations

from tetraloc.errors import InputError

__all__ = ["SonarError"]


class SonarError(InputError):
    """A capture, pulse or option the sonar cannot use; the message says why and how to fix it."""
