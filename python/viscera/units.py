"""Length units at the edge of the program.

Everything inside viscera is SI (m, kg, s, N, Pa). Files and command-line options may be in mm, cm
or m; they are converted here, once, when read or written.
"""

from __future__ import annotations

from typing import Literal

LengthUnit = Literal["mm", "cm", "m"]

#: metres per unit
LENGTH_SCALE: dict[str, float] = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


def length_scale(unit: str) -> float:
    """Metres per ``unit`` (``"mm"``, ``"cm"`` or ``"m"``).

    Raises ``ValueError`` naming the accepted units for anything else.
    """
    try:
        return LENGTH_SCALE[unit]
    except KeyError:
        raise ValueError(f"unknown length unit {unit!r}; use one of mm, cm, m") from None
