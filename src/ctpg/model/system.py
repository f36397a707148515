"""A system: a problem family that the tools can run by name, and what they need to know about it.

A :class:`System` is the one way to extend the command-line tool. A built-in system
(``ctpg.systems.missile.SYSTEM``) or a user's module provides one; ``PROBLEM`` on the command
line then names it (``missile``, ``package.module:SYSTEM``, ``path/file.py:SYSTEM``). A plain
factory function (``path/file.py:make_problem``) is a system with nothing but its factory.

It holds the factory (called with the config's ``[problem]`` table as keyword arguments, and
``seed`` when it takes one), the preset cases and optimiser schedules shipped as TOML files,
the default uncertainty model of ``ctpg validate`` (a ``[validation]`` table), the paper's table
for ``ctpg reproduce``, and the operating-points function of ``ctpg analyse``.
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
        cases: preset names; each is ``configs/CASE.toml`` (a non-default case's file holds its
            differences to the default case's).
        default_case: the case used when none is named (the first of ``cases`` when empty).
        schedules: optimiser schedules, ``configs/schedules/SCHEDULE.toml`` merged over the
            case; the first is the default.
        reproduced: the cases ``ctpg reproduce`` trains by default (empty: all).
        configs: the folder of the TOML files (an ``importlib.resources`` traversable or path).
        validation: the default uncertainty model of ``ctpg validate`` (a ``[validation]``
            table; None: every varying training label over its training range).
        paper_table: published results by case for ``ctpg reproduce`` (None: none).
        operating_points: ``operating_points(problem, p, grid=None) ->
            ctpg.signoff.operating_points.OperatingPoints`` for ``ctpg analyse`` (None: none).

    Raises:
        ValueError: a ``default_case`` or ``reproduced`` case that ``cases`` does not list, or
            cases without a ``configs`` folder.
    """

    factory: Callable[..., Any]
    name: str = ""
    cases: tuple[str, ...] = ()
    default_case: str = ""
    schedules: tuple[str, ...] = ()
    reproduced: tuple[str, ...] = ()
    configs: Any = None
    validation: Mapping[str, Any] | None = None
    paper_table: Mapping[str, Mapping[str, Any]] | None = None
    operating_points: Callable[..., Any] | None = None

    def __post_init__(self) -> None:
        require(callable(self.factory), SystemDefinitionError, "System", "factory", "must be callable", self.factory)
        if self.cases and not self.default_case:
            object.__setattr__(self, "default_case", self.cases[0])
        require(not self.default_case or self.default_case in self.cases, SystemDefinitionError, "System", "default_case",
                f"must be one of the cases {list(self.cases)}", self.default_case)
        bad = [c for c in self.reproduced if c not in self.cases]
        require(not bad, SystemDefinitionError, "System", "reproduced", f"must be cases of {list(self.cases)}", bad)
        require(self.configs is not None or not (self.cases or self.schedules), SystemDefinitionError, "System", "configs",
                "is needed where cases or schedules are shipped", None)

    def config_text(self, *parts: str) -> str:
        """The text of a shipped TOML file, e.g. ``config_text("base.toml")``."""
        path = self.configs
        for part in parts:
            path = path.joinpath(part) if hasattr(path, "joinpath") else path / part
        return path.read_text()
