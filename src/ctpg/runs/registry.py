"""The built-in systems by their command-line names (``ctpg train missile``)."""

from __future__ import annotations

from ctpg.model.system import System
from ctpg.systems import missile, pendulum, wing_rock

#: The systems shipped with ctpg, by name.
BUILTIN: dict[str, System] = {s.name: s for s in (missile.SYSTEM, pendulum.SYSTEM, wing_rock.SYSTEM)}

#: The problem of a config that names none, and of ``ctpg reproduce`` and ``ctpg bench`` without one: the paper's example.
DEFAULT = "missile"
