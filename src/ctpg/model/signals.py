"""Names of the closed-loop signals, for figures, CSV files and reports.

A :class:`ctpg.model.problem.Problem` computes with index vectors (``x``, ``x_c``, ``y``,
``r``, ``u``, ``K``); people read names and units. :class:`SignalNames` gives each
component a name, optionally a unit and a display scale (e.g. rad shown in deg), says
which outputs track which commands (the output-history figure), which scenario label
colours the overlaid scenarios, and over which two scheduling variables (policy inputs)
the gain surfaces are drawn. Every field is optional: missing names default to
``x[0]``, ``y[1]``, ... from the problem's sizes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

from ctpg.errors import SignalError

GROUPS = ("x", "xc", "y", "r", "u", "K", "inputs")


@dataclasses.dataclass(frozen=True)
class Tracking:
    """An output that follows a command: ``output`` and ``command`` (and an optional
    ``reference``, e.g. a reference-model state) are signal names."""

    output: str
    command: str
    reference: str | None = None


@dataclasses.dataclass(frozen=True)
class Surface:
    """Gain surfaces over the scheduling variables ``axes`` (two policy-input names).

    ``ranges`` maps an axis to its ``(low, high)`` (default: the range the simulated
    scenarios visit), ``held`` maps the other inputs to the value they are held at
    (default: their median over the simulated scenarios). Values are in the
    problem's units (not display units).
    """

    axes: tuple[str, str]
    ranges: Mapping[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    held: Mapping[str, float] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True, eq=False)
class SignalNames:
    """Names for the components of ``x, x_c, y, r, u, K`` and the policy inputs.

    ``units`` and ``scales`` map a signal name to its display unit and to the factor
    that converts its value to that unit (``{"alpha": "deg"}``, ``{"alpha": 57.29...}``).
    ``tracking`` lists :class:`Tracking` pairs; ``colour_by`` names the scenario label
    that colours overlaid scenarios (default: the last label that varies);
    ``surface`` chooses the gain-surface axes (default: the first two policy inputs).
    """

    x: Sequence[str] | None = None
    xc: Sequence[str] | None = None
    y: Sequence[str] | None = None
    r: Sequence[str] | None = None
    u: Sequence[str] | None = None
    K: Sequence[str] | None = None
    inputs: Sequence[str] | None = None
    units: Mapping[str, str] = dataclasses.field(default_factory=dict)
    scales: Mapping[str, float] = dataclasses.field(default_factory=dict)
    tracking: Sequence[Tracking] = ()
    colour_by: str | None = None
    surface: Surface | None = None

    def resolved(self, sizes: Mapping[str, int]) -> SignalNames:
        """A copy with every group named (defaults ``x[0]`` ...), checked against ``sizes``.

        Raises :class:`SignalError` for a wrong count, a duplicate within a group, or a
        tracking/surface entry naming an unknown signal.
        """
        names: dict[str, tuple[str, ...]] = {}
        for g in GROUPS:
            given = getattr(self, g)
            n = int(sizes[g])
            if given is None:
                names[g] = tuple(f"{g}[{i}]" for i in range(n))
                continue
            given = tuple(str(v) for v in given)
            if len(given) != n:
                raise SignalError(f"SignalNames.{g}: {len(given)} names for {n} components ({', '.join(given)})")
            dup = sorted({v for v in given if given.count(v) > 1})
            if dup:
                raise SignalError(f"SignalNames.{g}: duplicate names {dup}")
            names[g] = given
        out = dataclasses.replace(self, **names, tracking=tuple(self.tracking))
        for tr in out.tracking:
            for role in ("output", "command", "reference"):
                name = getattr(tr, role)
                if name is not None:
                    out.find(name)
        if out.surface is not None:
            for a in (*out.surface.axes, *out.surface.held):
                if a not in out.inputs:  # type: ignore[operator]
                    raise SignalError(f"SignalNames.surface: {a!r} is not a policy input; inputs: {list(out.inputs)}")
        return out

    def find(self, name: str) -> tuple[str, int]:
        """``(group, index)`` of the signal ``name`` (first match in x, xc, y, r, u, K)."""
        for g in GROUPS[:-1]:
            values = getattr(self, g) or ()
            if name in values:
                return g, list(values).index(name)
        known = [v for g in GROUPS[:-1] for v in (getattr(self, g) or ())]
        raise SignalError(f"unknown signal {name!r}; known: {', '.join(known)}")

    def scale(self, name: str) -> float:
        return float(self.scales.get(name, 1.0))

    def label(self, name: str) -> str:
        unit = self.units.get(name)
        return f"{name} [{unit}]" if unit else name


def column_names(names: SignalNames, groups: Sequence[str] = ("x", "xc", "y", "r", "u", "K"),
                 taken: Sequence[str] = ()) -> list[tuple[str, str, int]]:
    """``(column, group, index)`` for a table of signals: a name that an earlier group, or a column of
    ``taken`` (e.g. the scenario labels beside them), already used gets the group as prefix (``y.h``
    beside ``h``)."""
    out: list[tuple[str, str, int]] = []
    seen: set[str] = set(taken)
    for g in groups:
        for i, n in enumerate(getattr(names, g)):
            col = n if n not in seen else f"{g}.{n}"
            seen.add(col)
            out.append((col, g, i))
    return out


def describe(names: SignalNames) -> dict[str, Any]:
    """A JSON-able description (run directories keep it)."""
    return {
        **{g: list(getattr(names, g)) for g in GROUPS},
        "units": dict(names.units),
        "tracking": [dataclasses.asdict(t) for t in names.tracking],
        "colour_by": names.colour_by,
    }
