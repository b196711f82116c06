"""The examples in the package docstrings run and print what they claim."""

from __future__ import annotations

import doctest

import viscera


def test_package_docstring_examples() -> None:
    result = doctest.testmod(viscera, verbose=False)
    assert result.attempted >= 5
    assert result.failed == 0
