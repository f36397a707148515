"""Per-scenario outcomes as an enumeration that carries its messages (like diffrax's ``RESULTS``).

A scenario's status is an integer inside JAX (``ScenarioResult.status``); :class:`Status` names
the codes, and :attr:`Status.message` is the text the command-line tool and the files show.
"""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """How one scenario's solve ended: ``Status(code).message`` is its text."""

    message: str

    def __new__(cls, code: int, message: str) -> Status:
        obj = int.__new__(cls, code)
        obj._value_ = code
        obj.message = message
        return obj

    OK = 0, "ok"
    #: terminating event: state non-finite or outside the valid region
    LEFT_VALID_REGION = 1, "left valid region"
    #: max_steps reached, step size collapsed, or another solver failure
    SOLVER_FAILED = 2, "solver failed"
    #: the backward (costate) solve failed or gave a non-finite gradient
    BACKWARD_FAILED = 3, "backward solve failed"
    #: the cost itself is not finite
    NONFINITE_COST = 4, "non-finite cost"
