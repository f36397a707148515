"""One policy for keeping compiled functions: per owner object (a problem), by a key, for as long as
the owner lives.

Every jitted helper outside the ensemble (linearisation, trims, simulations) is built by
:func:`compiled`: the first call for an ``(owner, key)`` builds and keeps it, later calls reuse it,
and it goes when the owner is garbage-collected (a weak reference), so repeated analyses of one
problem compile once and nothing outlives the problems in use. The parameters ``p`` must be an
argument of the compiled function, not a constant of its trace; whatever else the trace closes over
belongs in the key.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable
from typing import Any

_CACHE: weakref.WeakKeyDictionary[Any, dict[Hashable, Callable[..., Any]]] = weakref.WeakKeyDictionary()


def compiled(owner: Any, key: Hashable, build: Callable[[], Callable[..., Any]]) -> Callable[..., Any]:
    """The function ``build()`` made once for ``owner`` and ``key`` and kept while ``owner`` lives."""
    per = _CACHE.setdefault(owner, {})
    if key not in per:
        per[key] = build()
    return per[key]
