"""The number formatter of every table and report."""

from __future__ import annotations

import math
from typing import Any


def fmt(v: Any, spec: str = ".4g", *, none: str = "-") -> str:
    """``v`` for a table: ``none`` for None, a non-finite float as ``inf``/``nan``, else ``format(v, spec)``.

    ``spec="compact"`` writes ``digits=3`` significant digits below 1e-3 and otherwise 3 decimals with
    trailing zeros dropped (``12.5``, ``0.0012``); booleans as ``True``/``False``; other objects by ``str``.
    """
    if v is None:
        return none
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if spec == "compact":
        if not isinstance(v, float):
            return str(v)
        return f"{v:.3g}" if abs(v) < 1e-3 and v != 0 else f"{v:.3f}".rstrip("0").rstrip(".")
    return format(v, spec)
