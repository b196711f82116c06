"""The benchmark mesh: re-exported from :mod:`viscera.phantom` (kept here so benchmark scripts can
``from liver_mesh import liver_like_mesh, fixed_region``)."""

from viscera.phantom import *  # noqa: F401,F403
from viscera.phantom import __all__  # noqa: F401

if __name__ == "__main__":
    from viscera.phantom import _main

    _main()
