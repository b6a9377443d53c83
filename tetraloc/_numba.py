"""numba settings shared by every kernel of tetraloc (one place), and where its cache lives.

fastmath is on, but without ``nnan`` and ``ninf``: a degenerate solve must still
come out as NaN so that the checked public function can flag it.

Compiled kernels are cached on disk so that the compile cost is paid once per
machine. numba's default writes the cache next to the source files, which inside
site-packages leaves ``__pycache__`` folders behind after ``pip uninstall``; the
cache of tetraloc's kernels goes to the user's cache directory instead
(:func:`cache_dir`): ``$TETRALOC_CACHE_DIR``, else ``$XDG_CACHE_HOME/tetraloc/numba``
(``~/.cache`` by default; ``%LOCALAPPDATA%`` on Windows, ``~/Library/Caches`` on
macOS). A ``NUMBA_CACHE_DIR`` the user set is respected. ``TETRALOC_NUMBA_CACHE=0``
turns caching off. Only tetraloc's own kernels are affected: numba's cache setting
is changed just while they are declared (:func:`njit`).
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from typing import Any

import numba
from numba.core import config as _numba_config

__all__ = ["FASTMATH", "CACHE", "cache_dir", "njit"]

#: LLVM fast-math flags: reassociation, contraction, reciprocals, no signed zeros,
#: approximate functions -- but NaN and inf keep their meaning.
FASTMATH = {"reassoc", "contract", "arcp", "nsz", "afn"}

#: Cache compiled kernels on disk (``TETRALOC_NUMBA_CACHE=0`` turns it off).
CACHE = os.environ.get("TETRALOC_NUMBA_CACHE", "1") != "0"


def cache_dir() -> str:
    """The folder of tetraloc's numba cache (see the module notes)."""
    own = os.environ.get("TETRALOC_CACHE_DIR")
    if own:
        return os.path.join(own, "numba")
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or os.path.expanduser("~\\AppData\\Local")
    elif sys.platform == "darwin":
        base = os.path.expanduser("~/Library/Caches")
    else:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    return os.path.join(base, "tetraloc", "numba")


@contextlib.contextmanager
def _cache_location() -> Iterator[None]:
    """numba's cache folder set to :func:`cache_dir` while a kernel is declared.

    numba picks a kernel's cache locator when ``cache=True`` is applied (reading
    ``config.CACHE_DIR`` then), so setting it for that moment moves this kernel's
    cache and nobody else's. A ``NUMBA_CACHE_DIR`` set by the user wins.
    """
    if getattr(_numba_config, "CACHE_DIR", ""):
        yield
        return
    setattr(_numba_config, "CACHE_DIR", cache_dir())  # noqa: B010 (numba's config has no stubs)
    try:
        yield
    finally:
        setattr(_numba_config, "CACHE_DIR", "")  # noqa: B010


def njit(fn: Callable[..., Any] | None = None, **options: Any) -> Any:
    """``numba.njit`` with tetraloc's cache location; ``cache`` defaults to :data:`CACHE`.

    Use as ``njit(fn, fastmath=FASTMATH)`` or ``njit(fastmath=FASTMATH)(fn)``.
    """
    options.setdefault("cache", CACHE)

    def build(f: Callable[..., Any]) -> Any:
        with _cache_location():
            return numba.njit(**options)(f)

    return build if fn is None else build(fn)
