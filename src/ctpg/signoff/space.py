"""The search space of sign-off: which scenario quantities vary, over what, and where the rest is held.

``ctpg validate`` samples it, ``ctpg falsify`` searches it, and scenario mining adds what it finds
there to the training ensemble; all three take one :class:`SearchSpace`, checked once, with the key
path of the table it came from (``validation.ranges``, ``mining.ranges``, ``falsify.ranges``).

A name resolves, in this order, to
- a **plant parameter** (``theta``, :class:`ctpg.PlantParameters`),
- a **scenario label** of the problem's training set (passed through the set's ``build``, which
  makes ``x_0`` and ``r``; a plant parameter that is also a label, as the template's
  ``mass_scale``, is a parameter here and the set's ``build`` still sees it, as every label),
- a **plant-state** name (that entry of ``x_0``), or
- a **reference** name (that entry of ``r``).

Anything else is refused, naming the known names. The training labels a space does not search
are **held** (:attr:`SearchSpace.held`): a label at the median of its training values, a label that
is a plant parameter at the plant's nominal value (where a space does not vary a parameter, the
search flies the nominal plant). :meth:`SearchSpace.full_point` gives a point with them, so that a
scenario found in the space is named by every label at the value the search used and can be
rebuilt from its labels alone (the replay lines of the command-line tool, the rows mining adds).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ctpg.errors import ValidationError
from ctpg.model.checks import require
from ctpg.model.problem import Problem, ProblemError
from ctpg.model.scenarios import Scenarios

#: The roles a name of a search space can have.
ROLES = ("param", "label", "x", "r")


def check_ranges(ranges: Mapping[str, Any], where: str) -> dict[str, tuple[float, float]]:
    """``ranges`` (name -> ``[low, high]``) as bounds, each two finite numbers with ``low < high``.

    Raises:
        ValidationError: naming ``where.name`` and the bad value. Its owner is the first part of
        ``where`` (the section), its field the rest (``ranges.theta0``), so that a config section
        that re-words the error with its own key path (:func:`ctpg.model.checks.section_from_dict`)
        keeps ``.ranges``: ``mining.ranges.theta0``, not ``mining.theta0``.
    """
    out = {}
    for name, rng in ranges.items():
        ok = (isinstance(rng, Sequence) and not isinstance(rng, str) and len(rng) == 2
              and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in rng))
        _require(ok, where, name, "must be [low, high], two finite numbers", rng)
        _require(rng[0] < rng[1], where, name, "is empty: needs low < high", list(rng))
        out[name] = (float(rng[0]), float(rng[1]))
    return out


def key_path(where: str, name: str) -> str:
    """The key of the entry ``name`` of the table at ``where``: ``mining.ranges.theta0``; after a
    command-line option, ``--scenario theta0``."""
    return f"{where} {name}" if where.startswith("-") else f"{where}.{name}"


def _require(ok: bool, where: str, name: str, reason: str, value: Any) -> None:
    """:func:`ctpg.model.checks.require` for the entry ``name`` of the table at the key path ``where``:
    owner the section (``where``'s first part), field the rest and ``name`` (``ranges.theta0``)."""
    if ok:
        return
    if where.startswith("-"):
        raise ValidationError(f"{key_path(where, name)}: {reason}, got {value!r}")
    owner, _, rest = where.partition(".")
    require(ok, ValidationError, owner, f"{rest}.{name}" if rest else name, reason, value)


def roles(problem: Problem, names: Sequence[str], where: str) -> dict[str, tuple[str, int]]:
    """``name -> (role, index)``, the role one of :data:`ROLES` (module docstring).

    Raises:
        ValidationError: an unknown name, naming ``where`` and the names known.
    """
    sc, params = problem.scenarios, problem.parameters.names
    n_r = sc.r.shape[1]
    r_names = list(problem.names.r) if len(problem.names.r) == n_r else []
    out: dict[str, tuple[str, int]] = {}
    for name in names:
        if name in params:
            out[name] = ("param", params.index(name))
        elif name in sc.labels and sc.build is not None:
            out[name] = ("label", 0)
        elif name in problem.names.x:
            out[name] = ("x", list(problem.names.x).index(name))
        elif name in r_names:
            out[name] = ("r", r_names.index(name))
        else:
            labels = [k for k in sc.labels if k not in params] if sc.build is not None else []
            raise ValidationError(
                f"{where}: unknown name {name!r}; known: scenario labels {labels}, plant parameters {list(params)}, "
                f"states {list(problem.names.x)}, references {r_names}")
    return out


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """The scenario quantities that vary (``bounds``: name -> ``(low, high)``) for ``problem``.

    Build it with :meth:`of` from a table: every range is checked there (two finite numbers, ``low <
    high``); the object itself checks, once, that every name is known (module docstring) and that
    plant-parameter bounds lie inside the plant's own, with errors naming ``where``. (A space over
    given points, :func:`scenarios_at`, may have ``low == high``.)

    Attributes:
        problem: the problem whose scenarios the space describes.
        bounds: name -> ``(low, high)``, in the order given.
        where: the key path of the table the space came from, for error messages.
        roles: name -> ``(role, index)`` (:func:`roles`).
        held: the training labels the space does not search -> the value the search holds them at: the
            median of their training values, or for a plant parameter, its nominal value.
    """

    problem: Problem
    bounds: Mapping[str, tuple[float, float]]
    where: str = "validation.ranges"
    roles: Mapping[str, tuple[str, int]] = dataclasses.field(init=False)
    held: Mapping[str, float] = dataclasses.field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "bounds", {k: (float(lo), float(hi)) for k, (lo, hi) in self.bounds.items()})
        for k, (lo, hi) in self.bounds.items():
            _require(math.isfinite(lo) and math.isfinite(hi) and lo <= hi, self.where, k,
                     "must be [low, high], two finite numbers with low <= high", [lo, hi])
        role_of = roles(self.problem, list(self.bounds), self.where)
        object.__setattr__(self, "roles", role_of)
        for k in (k for k in self.bounds if role_of[k][0] == "param"):
            try:
                self.problem.parameters.check({k: list(self.bounds[k])})
            except ProblemError as exc:  # "plant parameter mass_scale: must be > 0, got -1", as the key path
                raise ValidationError(f"{key_path(self.where, k)}: {str(exc).partition(': ')[2]}") from None
        object.__setattr__(self, "held", self._held())

    @classmethod
    def of(cls, problem: Problem, ranges: Mapping[str, Any], where: str) -> SearchSpace:
        """The space of the table ``ranges`` (name -> ``[low, high]``) found at the key path ``where``.

        Raises:
            ValidationError: an empty table, a bad range, an unknown name, a parameter bound outside the plant's.
        """
        if not ranges:
            raise ValidationError(f"{where}: no scenario variables (give name = [low, high])")
        return cls(problem, check_ranges(ranges, where), where)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.bounds)

    @property
    def params(self) -> tuple[str, ...]:
        """The names that are plant parameters."""
        return tuple(k for k in self.bounds if self.roles[k][0] == "param")

    def _held(self) -> dict[str, float]:
        """The training labels not in the space, at their held values (class docstring), in the set's order.
        (A set without ``build`` has no labels to hold: its scenarios are not rebuilt from them.)"""
        sc, pars = self.problem.scenarios, self.problem.parameters
        if sc.build is None:
            return {}
        nominal = dict(zip(pars.names, (float(v) for v in pars.nominal)))
        return {k: nominal[k] if k in nominal else float(np.median(sc.labels[k])) for k in sc.labels if k not in self.bounds}

    def full_point(self, point: Mapping[str, float]) -> dict[str, float]:
        """``point`` with every held training label added at its held value (so that the scenario is
        named by every label, at the value the search used), the space's names first."""
        return {**{k: float(v) for k, v in point.items()}, **{k: v for k, v in self.held.items() if k not in point}}

    def build(self, point: Mapping[str, float]) -> tuple[list[float], list[float]]:
        """``(x0, r)`` of the scenario at ``point`` (the space's names; the held labels at their values)."""
        sc = self.problem.scenarios
        if sc.build is not None and sc.labels:  # every label, as the set's grid passes them (plant parameters too)
            x0, r = sc.build({k: float(point[k]) if k in point else self.held[k] for k in sc.labels})
        else:
            x0, r = sc.x0[0], sc.r[0]
        x0, r = [float(v) for v in x0], [float(v) for v in np.ravel(r)]
        for name, (role, i) in self.roles.items():
            if role == "x":
                x0[i] = float(point[name])
            elif role == "r":
                r[i] = float(point[name])
        return x0, r

    def sample(self, n: int, seed: int, start: int = 0, stop: int | None = None) -> Scenarios:
        """``n`` scenarios drawn uniformly over the bounds with generator ``seed``
        (:meth:`ctpg.model.scenarios.Scenarios.sample`; the same seed, the same scenarios);
        ``start``/``stop``: scenarios ``start..stop-1`` of those ``n`` alone (the same numbers)."""
        return Scenarios.sample(int(n), dict(self.bounds), self.build, int(seed), params=self.params, start=int(start),
                                stop=None if stop is None else int(stop))


def scenarios_at(problem: Problem, points: Mapping[str, np.ndarray], where: str = "validation.ranges") -> Scenarios:
    """The scenarios of ``problem`` at the given points (name -> ``(N,)`` values), each name resolved
    as in a :class:`SearchSpace` (the labels not given held at their median).

    Raises:
        ValidationError: an unknown name, or plant-parameter values outside the plant's bounds.
    """
    cols = {k: np.atleast_1d(np.asarray(v, float)) for k, v in points.items()}
    space = SearchSpace(problem, {k: (float(np.min(v)), float(np.max(v))) for k, v in cols.items()}, where)
    params = {k: cols[k] for k in space.params}
    n = len(next(iter(cols.values())))
    x0s, rs = zip(*(space.build({k: float(v[j]) for k, v in cols.items()}) for j in range(n)))
    return Scenarios(np.array(x0s), np.array(rs), cols, params, space.build)
