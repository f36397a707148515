"""A system: a problem family that the tools can run by name, and what their computation needs of it.

A :class:`System` is the one way to extend the command-line tool. A built-in system
(``ctpg.systems.missile.SYSTEM``) or a user's module provides one; ``PROBLEM`` on the command
line then names it (``missile``, ``package.module:SYSTEM``, ``path/file.py:SYSTEM``). A plain
factory function (``path/file.py:make_problem``) is a system with nothing but its factory.

It holds the factory (called with the config's ``[problem]`` table as keyword arguments, and
``seed`` when it takes one), the default uncertainty model of ``ctpg validate`` (a
``[validation]`` table), and the operating-points function of ``ctpg analyse``. What only the
command-line tool needs of a built-in (its preset cases and optimiser schedules shipped as TOML
files, the cases ``ctpg reproduce`` trains and the paper's table it prints) is recorded one
layer up, in :mod:`ctpg.runs.registry`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from ctpg.errors import SystemDefinitionError
from ctpg.model.checks import require


@dataclasses.dataclass(frozen=True)
class System:
    """A problem family the tools run by name.

    Arguments:
        factory: ``factory(**table) -> ctpg.Problem``; takes plain keyword arguments.
        name: the name it is known by (a built-in's command-line name).
        validation: the default uncertainty model of ``ctpg validate`` (a ``[validation]``
            table; None: every varying training label over its training range).
        operating_points: ``operating_points(problem, p, grid=None) ->
            ctpg.signoff.operating_points.OperatingPoints`` for ``ctpg analyse`` (None: none).

    A user's system has no shipped cases or schedules: its config file (``--config FILE``, merged
    over nothing but the defaults of each section) is its case, and a family of presets is a family
    of such files. Named cases (``--case``), schedules (``--schedule``) and ``ctpg reproduce`` are
    for the built-ins, whose TOML files :mod:`ctpg.runs.registry` lists.

    Raises:
        SystemDefinitionError: a ``factory`` that is not callable.
    """

    factory: Callable[..., Any]
    name: str = ""
    validation: Mapping[str, Any] | None = None
    operating_points: Callable[..., Any] | None = None

    def __post_init__(self) -> None:
        require(callable(self.factory), SystemDefinitionError, "System", "factory", "must be callable", self.factory)
