"""The built-in systems by their command-line names (``ctpg train missile``), and what the
command-line tool knows of each: the preset cases and optimiser schedules it ships as TOML files,
the cases ``ctpg reproduce`` trains and the published table it prints beside them.

Importing this module imports neither JAX nor a system: the cases and schedules are the TOML
files of each built-in's ``configs/`` folder, listed through :mod:`importlib.resources`, so that
``ctpg --help`` can name them cheaply. The :class:`ctpg.System` itself (factory, uncertainty
model, operating points) is imported on first use by :func:`system`.

A built-in's folder is ``ctpg/systems/<package>/configs/``: ``CASE.toml`` per case (a
non-default case's file holds its differences to the default case's) and
``schedules/SCHEDULE.toml`` per optimiser schedule (merged over the case). A TOML file added
there is a case (or schedule) of the built-in; :attr:`Builtin.cases` lists the default case
first, then the reproduced ones in their order, then the rest by name (:attr:`Builtin.schedules`
likewise, the default schedule first).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Mapping
from importlib import resources
from importlib.resources.abc import Traversable
from typing import TYPE_CHECKING, Any

from ctpg.errors import ConfigError, SystemDefinitionError

if TYPE_CHECKING:
    from ctpg.model.system import System


@dataclasses.dataclass(frozen=True)
class Builtin:
    """A built-in system as the command-line tool knows it.

    Arguments:
        name: the command-line name (``ctpg train NAME``).
        module: the package that defines ``SYSTEM``, a :class:`ctpg.System` (imported by :func:`system`).
        configs: the folder of the TOML files (an :mod:`importlib.resources` traversable).
        cases: the preset names, ``configs/CASE.toml``; the default first.
        default_case: the case used when none is named.
        schedules: the optimiser schedules, ``configs/schedules/SCHEDULE.toml``; the default first
            (empty: it ships none).
        reproduced: the cases ``ctpg reproduce`` trains by default (empty: all).
        paper_table: published results by case for ``ctpg reproduce``'s table (empty: none):
            ``J``, ``iterations``, ``time_s``, ``per_iter_s``, ``failure``.

    Raises:
        SystemDefinitionError: a default, reproduced or tabled case that ``cases`` does not list.
    """

    name: str
    module: str
    configs: Traversable
    cases: tuple[str, ...]
    default_case: str
    schedules: tuple[str, ...] = ()
    reproduced: tuple[str, ...] = ()
    paper_table: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        for field, given in (("default_case", (self.default_case,)), ("reproduced", self.reproduced),
                             ("paper_table", tuple(self.paper_table))):
            bad = [c for c in given if c not in self.cases]
            if bad:
                raise SystemDefinitionError(f"built-in {self.name}: {field} {bad} not among its cases {list(self.cases)} "
                                            f"(the TOML files of its configs folder)")

    def config_text(self, *parts: str) -> str:
        """The text of a shipped TOML file, e.g. ``config_text("base.toml")``, ``config_text("schedules", "fast.toml")``."""
        path = self.configs
        for part in parts:
            path = path.joinpath(part)
        return path.read_text()

    def system(self) -> System:
        """The :class:`ctpg.System` (imports its module, and with it JAX): :func:`system`."""
        return system(self.name)


def _stems(folder: Traversable) -> list[str]:
    """The names of the ``*.toml`` files in ``folder`` (none where there is no such folder)."""
    if not folder.is_dir():
        return []
    return sorted(f.name[: -len(".toml")] for f in folder.iterdir() if f.is_file() and f.name.endswith(".toml"))


def _ordered(found: list[str], first: tuple[str, ...]) -> tuple[str, ...]:
    """``found`` with the names of ``first`` first, in that order (each once), then the rest."""
    lead = [c for c in dict.fromkeys(first) if c in found]
    return (*lead, *[c for c in found if c not in lead])


def _builtin(name: str, package: str, default_case: str, *, default_schedule: str = "", reproduced: tuple[str, ...] = (),
             paper_table: Mapping[str, Mapping[str, Any]] | None = None) -> Builtin:
    """The record of ``ctpg.systems.<package>``, its cases and schedules listed from its ``configs/`` folder."""
    configs = resources.files("ctpg.systems").joinpath(package, "configs")
    schedules = _stems(configs.joinpath("schedules"))
    if schedules and default_schedule not in schedules:
        raise SystemDefinitionError(f"built-in {name}: default schedule {default_schedule!r} not among its schedules {schedules}")
    return Builtin(name=name, module=f"ctpg.systems.{package}", configs=configs,
                   cases=_ordered(_stems(configs), (default_case, *reproduced)), default_case=default_case,
                   schedules=_ordered(schedules, (default_schedule,)), reproduced=reproduced, paper_table=dict(paper_table or {}))


#: The paper's Table 4 (Julia, float32, quad-core 2.8 GHz laptop), for ``ctpg reproduce missile``.
MISSILE_PAPER_TABLE: dict[str, dict[str, Any]] = {
    "base": {"J": 1.993292, "iterations": "1238", "time_s": 5888.4, "per_iter_s": 4.756, "failure": "none"},
    "unscaled": {"J": 0.866841, "iterations": "2002 (cap)", "time_s": 18419.3, "per_iter_s": 9.200, "failure": "frequent divergence"},
    "discrete": {"J": 1.744865, "iterations": "2002 (cap)", "time_s": 20293.3, "per_iter_s": 10.137, "failure": "frequent failure"},
}

#: The systems shipped with ctpg, by name (the missile first).
BUILTIN: dict[str, Builtin] = {b.name: b for b in (
    _builtin("missile", "missile", "base", default_schedule="paper", reproduced=("base", "unscaled", "discrete"),  # Table 3
             paper_table=MISSILE_PAPER_TABLE),
    _builtin("pendulum", "pendulum", "default"),
    _builtin("wing_rock", "wing_rock", "default"),
)}

#: The built-in names, the missile first.
NAMES: tuple[str, ...] = tuple(BUILTIN)

#: The problem of a config that names none, and of ``ctpg reproduce`` and ``ctpg bench`` without one: the paper's example.
DEFAULT = "missile"


def builtin(name: str) -> Builtin:
    """The record of the built-in ``name``; :class:`ctpg.errors.ConfigError` for another name."""
    try:
        return BUILTIN[name]
    except KeyError:
        raise ConfigError(f"{name!r} is not a built-in problem; known: {', '.join(NAMES)}") from None


def system(name: str) -> System:
    """The :class:`ctpg.System` of the built-in ``name``, its module imported on first use."""
    from ctpg.model.system import System

    entry = builtin(name)
    found = getattr(importlib.import_module(entry.module), "SYSTEM", None)
    if not isinstance(found, System) or found.name != name:
        raise SystemDefinitionError(f"built-in {name}: {entry.module}.SYSTEM must be a ctpg.System named {name!r}, got {found!r}")
    return found
