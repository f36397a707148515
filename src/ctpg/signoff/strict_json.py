"""Numbers for strict JSON, which has no NaN or infinity: every result's ``to_json`` writes through this."""

from __future__ import annotations

import math


def finite_or_none(v: float) -> float | None:
    """``v`` as a float, or ``None`` (JSON ``null``) when it is not finite."""
    v = float(v)
    return v if math.isfinite(v) else None
