"""The examples in the docstrings run and print what they say.

Every module of the installed package is imported by its ``tetraloc`` name (the
folders are mapped into the package, so the files' own paths are not importable)
and its doctests are run; modules that need an optional system library they cannot
find here are reported, not hidden.
"""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import tetraloc


def _modules() -> list[str]:
    names = ["tetraloc", "tetraloc.errors", "tetraloc._validate", "tetraloc._numba"]
    for sub in ("solver", "dsp", "pipelines"):
        pkg = importlib.import_module(f"tetraloc.{sub}")
        names.append(pkg.__name__)
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, prefix=pkg.__name__ + ".")
                  if not m.name.endswith("__main__")]
    return sorted(set(names))


MODULES = _modules()


def test_every_subpackage_is_walked():
    assert {"tetraloc.solver.geometry", "tetraloc.dsp.fusion", "tetraloc.pipelines.cli"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name):
    module = importlib.import_module(name)
    flags = doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS
    result = doctest.testmod(module, optionflags=flags, verbose=False, extraglobs={"tetraloc": tetraloc})
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} doctest examples failed"
