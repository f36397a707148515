"""A record of SIGINT from the moment ctpg is imported.

JAX runs a garbage-collection callback; a SIGINT that lands in it raises ``KeyboardInterrupt``
there, which Python prints as "Exception ignored" and drops. ``import ctpg`` therefore replaces
Python's default SIGINT handler (only that one, and only in the main thread) by one that behaves
the same, raising ``KeyboardInterrupt``, and also notes that it fired, so that the command-line
tool (:mod:`ctpg.cli.interrupts`) can stop a run whose interrupt was dropped while it imported.
"""

from __future__ import annotations

import signal
from typing import Any

#: Whether SIGINT (or, under the command-line tool, SIGTERM) arrived and has not been dealt with.
seen = False


def handler(signum: int, frame: Any) -> None:
    global seen
    seen = True
    raise KeyboardInterrupt


def install_if_default() -> None:
    """Take SIGINT over where Python's own default handler has it (nothing else is replaced)."""
    try:
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread: leave signals alone
        pass


install_if_default()  # at import: ``import ctpg`` imports this module before JAX
