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

#: Whether SIGINT or SIGTERM arrived and has not been dealt with.
_seen = False


def _handler(signum: int, frame: Any) -> None:
    global _seen
    _seen = True
    raise KeyboardInterrupt


def install() -> None:
    """SIGINT and SIGTERM (what a cluster scheduler sends) raise ``KeyboardInterrupt`` and set the
    flag; SIGINT also where the process was started with it ignored (a shell's background job).
    :func:`ctpg.cli.main.main` calls it first, before JAX is imported, so an interrupt during the
    imports is noted too. An interrupt noted earlier in the process is kept."""
    signal.signal(signal.SIGTERM, _handler)
    signal.signal(signal.SIGINT, _handler)


def clear() -> None:
    """Forget the interrupt (a command has dealt with it; the next one in this process starts afresh)."""
    global _seen
    _seen = False


def pending() -> bool:
    """Whether an interrupt arrived and was not yet dealt with."""
    return _seen


def check() -> None:
    """Raise ``KeyboardInterrupt`` when an interrupt arrived (and was perhaps swallowed)."""
    if _seen:
        raise KeyboardInterrupt
