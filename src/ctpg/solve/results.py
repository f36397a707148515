"""Per-scenario outcomes as an enumeration (like diffrax's ``RESULTS``).

A scenario's status is an integer inside JAX (``ScenarioResult.status``); :class:`Status` names
the codes, and its :attr:`Status.label` is the text the command-line tool and the files show.
"""

from __future__ import annotations

import enum
import math


class Status(enum.IntEnum):
    """How one scenario's solve ended."""

    OK = 0
    #: terminating event: state non-finite or outside the valid region
    LEFT_VALID_REGION = 1
    #: max_steps reached, step size collapsed, or another solver failure
    SOLVER_FAILED = 2
    #: the backward (costate) solve failed or gave a non-finite gradient
    BACKWARD_FAILED = 3
    #: the cost itself is not finite
    NONFINITE_COST = 4

    @property
    def label(self) -> str:
        """The status as the tool writes it (``"left valid region"``)."""
        return _LABELS[self]


_LABELS = {
    Status.OK: "ok",
    Status.LEFT_VALID_REGION: "left valid region",
    Status.SOLVER_FAILED: "solver failed",
    Status.BACKWARD_FAILED: "backward solve failed",
    Status.NONFINITE_COST: "non-finite cost",
}

#: Status code -> label (for the edges: tables, CSV, JSON).
STATUS_NAMES = {int(s): s.label for s in Status}


def finite_or_none(v: float) -> float | None:
    """``v`` as a float, or ``None`` (JSON ``null``) when it is not finite: strict JSON has no NaN/Inf."""
    v = float(v)
    return v if math.isfinite(v) else None
