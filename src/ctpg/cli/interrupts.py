"""Ctrl-C and SIGTERM stop a command at any moment.

Python turns SIGINT into ``KeyboardInterrupt`` at the next bytecode of the main thread. When that
bytecode belongs to a destructor or a weak-reference callback (JAX runs many while it compiles),
Python prints "Exception ignored" and carries on: the interrupt is lost and the run finishes. The
handler here also sets a flag, which the long jobs check at their safe points (every committed
iterate, every Monte-Carlo chunk): a lost interrupt still stops the run there.
"""

from __future__ import annotations

import signal
from typing import Any

_pending = False


def _handler(signum: int, frame: Any) -> None:
    global _pending
    _pending = True
    raise KeyboardInterrupt


def install() -> None:
    """SIGINT and SIGTERM (what a cluster scheduler sends) raise ``KeyboardInterrupt`` and set the
    flag; SIGINT also where the process was started with it ignored (a shell's background job)."""
    global _pending
    _pending = False
    signal.signal(signal.SIGTERM, _handler)
    signal.signal(signal.SIGINT, _handler)


def pending() -> bool:
    """Whether an interrupt arrived since :func:`install`."""
    return _pending


def check() -> None:
    """Raise ``KeyboardInterrupt`` when an interrupt arrived (and was perhaps swallowed)."""
    if _pending:
        raise KeyboardInterrupt
