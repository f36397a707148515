"""Time-domain requirements on the simulated response: bounds on a signal over a time window.

A frozen-point requirement (:mod:`ctpg.model.requirements`) judges linearisations; a control
engineer also states what the nonlinear response must do: overshoot, settling, rise, bounds on the
fin angle and rate. Here such a requirement is a formula of Signal Temporal Logic (STL) over one
signal ``g(t) = signal(t, x, x_c, y, u, r)`` (the running cost's signature, ``r`` the reference at
``t``), judged by its *robustness* ``rho``, the quantitative semantics of STL (Fainekos & Pappas
2009; Donze & Maler 2010). With the margin to the band,

.. math::

    m(t) = \\min\\big(\\mathrm{upper} - g(t),\\; g(t) - \\mathrm{lower}\\big)

(a missing bound gives ``+inf`` to its term),

- :class:`Always` (``G_[t_a, t_b] (lower <= g <= upper)``): ``rho = min_{t in [t_a, t_b]} m(t)``;
- :class:`Eventually` (``F_[t_a, t_b] (lower <= g <= upper)``): ``rho = max_{t in [t_a, t_b]} m(t)``.

``rho >= 0`` means the requirement holds, and ``|rho|`` is by how much (in the signal's units) it
holds or fails. It is a function of the policy parameters ``p`` and of the scenario, differentiated
in both (:mod:`ctpg.solve.robustness`), so the same object is a constraint or penalty in the
tuning (:mod:`ctpg.optimise.constrained`), a pass/fail count in Monte Carlo and an objective of
the falsifier (:mod:`ctpg.signoff`).

The bounds and ``where`` may depend on the scenario: each is a number or a function
``(r, theta) -> value`` of the scenario's reference parameters ``r`` (its command) and plant
parameters ``theta`` (traced by JAX: use ``jnp``, and ``jnp.where`` for a choice), so that a bound
can be relative to the command with an absolute floor for small commands. ``where(r, theta)``
selects the scenarios the requirement covers (default: all).

The step-response helpers (:func:`overshoot`, :func:`settling`, :func:`rise`,
:func:`steady_state_error`, :func:`magnitude`) build these two for the usual terms; ``command``
(default: the first reference parameter, ``r[0]``) is the value the signal should reach.

References: G. E. Fainekos, G. J. Pappas, "Robustness of temporal logic specifications for
continuous-time signals", Theoretical Computer Science 410(42) (2009) 4262-4291. A. Donze,
O. Maler, "Robust satisfaction of temporal logic over real-valued signals", FORMATS 2010, LNCS 6246,
92-106.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from ctpg.errors import RequirementError
from ctpg.model.checks import require
from ctpg.model.requirements import AbstractRequirement

#: A bound: a number, or a function ``(r, theta) -> value`` of the scenario (JAX-traced).
ScenarioValue = float | Callable[[Any, Any], Any]
#: The signal: ``(t, x, x_c, y, u, r) -> scalar``, the running cost's signature.
Signal = Callable[..., Any]


def _first_reference(r: Any, theta: Any) -> Any:
    """The default command of the helpers: the scenario's first reference parameter."""
    return r[0]


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float | np.floating | np.integer) and not isinstance(v, bool)


class AbstractTimeRequirement(AbstractRequirement):
    """``lower <= g(t) <= upper`` for ``t`` in ``during``, quantified by :attr:`quantifier`, in every
    scenario ``where`` selects (module docstring).

    ``during``: ``(t_a, t_b)``; ``t_a = None`` is the horizon's start, ``t_b = None`` its end (default: the whole
    horizon; checked against the problem's ``t_span`` when the problem is built). ``label``: the
    signal's name in reports and figures (the config's ``signal``).
    """

    signal: Signal
    upper: ScenarioValue | None
    lower: ScenarioValue | None
    during: tuple[float | None, float | None] | None
    where: Callable[[Any, Any], Any] | None
    label: str | None

    #: ``"always"`` (the minimum of the margin over the window) or ``"eventually"`` (the maximum).
    quantifier: str

    def constraint_names(self) -> tuple[str, ...]:
        return ("robustness",)

    def _check_time(self) -> None:
        owner = type(self).__name__
        self._check_common()
        require(callable(self.signal), RequirementError, owner, "signal",
                "must be a function (t, x, x_c, y, u, r) -> scalar", self.signal)
        require(self.upper is not None or self.lower is not None, RequirementError, owner, "upper/lower",
                "give at least one bound", None)
        for key in ("upper", "lower"):
            v = getattr(self, key)
            require(v is None or callable(v) or (_is_number(v) and not math.isnan(v)), RequirementError, owner, key,
                    "must be a number or a function (r, theta) -> value", v)
        if _is_number(self.upper) and _is_number(self.lower):
            require(float(self.lower) <= float(self.upper), RequirementError, owner, "lower", "must be <= upper", self.lower)
        require(self.where is None or callable(self.where), RequirementError, owner, "where",
                "must be a function (r, theta) -> bool", self.where)
        require(self.label is None or isinstance(self.label, str), RequirementError, owner, "label", "must be a string",
                self.label)
        d = self.during
        if d is not None:
            ok = isinstance(d, tuple | list) and len(d) == 2 and all(v is None or (_is_number(v) and math.isfinite(v)) for v in d)
            require(ok, RequirementError, owner, "during", "must be (t_a, t_b): two finite times (None: the horizon's start or end)", d)
            if d[0] is not None and d[1] is not None:
                require(float(d[0]) <= float(d[1]), RequirementError, owner, "during", "needs t_a <= t_b", tuple(d))
            object.__setattr__(self, "during", tuple(None if v is None else float(v) for v in d))

    def window(self, t_span: tuple[float, float]) -> tuple[float, float]:
        """``(t_a, t_b)`` on the horizon ``t_span`` (``None`` ends resolved).

        Raises:
            RequirementError: the window does not lie in ``t_span``.
        """
        t0, tf = (float(v) for v in t_span)
        if self.during is None:
            return t0, tf
        a, b = (t0 if self.during[0] is None else self.during[0]), (tf if self.during[1] is None else self.during[1])
        if not (t0 <= a <= b <= tf):
            raise RequirementError(f"{type(self).__name__}.during: ({a:g}, {b:g}) must lie in the horizon "
                                   f"t_span = ({t0:g}, {tf:g})")
        return a, b

    @property
    def signal_name(self) -> str:
        """The signal's label, else the function's name."""
        return self.label or getattr(self.signal, "__name__", "signal")


@dataclasses.dataclass(frozen=True, eq=False)
class Always(AbstractTimeRequirement):
    """``G_during (lower <= g <= upper)``: the signal stays in the band throughout the window;
    ``rho = min_t m(t)`` (module docstring)."""

    signal: Signal
    _: dataclasses.KW_ONLY
    upper: ScenarioValue | None = None
    lower: ScenarioValue | None = None
    during: tuple[float | None, float | None] | None = None
    where: Callable[[Any, Any], Any] | None = None
    hard: bool = True
    weight: float = 1.0
    name: str | None = None
    label: str | None = None

    quantifier = "always"

    def __post_init__(self) -> None:
        self._check_time()

    @property
    def kind(self) -> str:
        return "always"


@dataclasses.dataclass(frozen=True, eq=False)
class Eventually(AbstractTimeRequirement):
    """``F_during (lower <= g <= upper)``: the signal reaches the band at some time in the window;
    ``rho = max_t m(t)`` (module docstring)."""

    signal: Signal
    _: dataclasses.KW_ONLY
    upper: ScenarioValue | None = None
    lower: ScenarioValue | None = None
    during: tuple[float | None, float | None] | None = None
    where: Callable[[Any, Any], Any] | None = None
    hard: bool = True
    weight: float = 1.0
    name: str | None = None
    label: str | None = None

    quantifier = "eventually"

    def __post_init__(self) -> None:
        self._check_time()

    @property
    def kind(self) -> str:
        return "eventually"


# ------------------------------------------------------------------ helpers (step-response terms)
def _relative(command: Callable[[Any, Any], Any], fraction: float, floor: float, offset: float = 0.0
              ) -> Callable[[Any, Any], Any]:
    """``(r, theta) -> max(fraction |c|, floor) + offset``, ``c = command(r, theta)``: a tolerance
    relative to the command with an absolute floor, or an absolute part added to it (a spec written
    ``0.05 |c| + 1 m/s^2``)."""
    import jax.numpy as jnp

    return lambda r, theta: jnp.maximum(fraction * jnp.abs(command(r, theta)), floor) + offset


def _check_helper(owner: str, **values: float) -> None:
    for key, v in values.items():
        require(_is_number(v) and math.isfinite(v) and v >= 0, RequirementError, owner, key, "must be a number >= 0", v)


def _min_command(command: Callable[[Any, Any], Any], minimum: float, where: Callable[[Any, Any], Any] | None
                 ) -> Callable[[Any, Any], Any] | None:
    """``where``, and also ``|command| >= minimum`` when ``minimum > 0``."""
    if minimum <= 0:
        return where
    import jax.numpy as jnp

    if where is None:
        return lambda r, theta: jnp.abs(command(r, theta)) >= minimum
    return lambda r, theta: (jnp.abs(command(r, theta)) >= minimum) & jnp.asarray(where(r, theta), bool)


def overshoot(signal: Signal, *, max_fraction: float, floor: float = 0.0, offset: float = 0.0,
              command: Callable[[Any, Any], Any] | None = None, min_command: float = 0.0,
              during: tuple[float | None, float | None] | None = None, **common: Any) -> Always:
    """The response never goes beyond the command ``c`` by more than ``max(max_fraction |c|, floor) + offset``
    (on the command's side: above a positive command, below a negative one); scenarios with
    ``|c| < min_command`` are not covered (an overshoot of a zero command is not defined).

    ``Always(g <= c + tol)`` for ``c >= 0``, ``Always(g >= c - tol)`` for ``c < 0``.

    With the defaults ``floor = 0`` and ``min_command = 0`` a zero command gets no tolerance,
    which only an exactly zero response meets (robustness 0 at best): where the envelope holds
    zero or small commands, give ``floor`` (an absolute tolerance) or ``min_command`` (to leave
    them uncovered)."""
    import jax.numpy as jnp

    _check_helper("overshoot", max_fraction=max_fraction, floor=floor, offset=offset, min_command=min_command)
    c = command or _first_reference
    tol = _relative(c, max_fraction, floor, offset)
    upper = lambda r, theta: jnp.where(c(r, theta) >= 0, c(r, theta) + tol(r, theta), jnp.inf)
    lower = lambda r, theta: jnp.where(c(r, theta) >= 0, -jnp.inf, c(r, theta) - tol(r, theta))
    return Always(signal, upper=upper, lower=lower, during=during, where=_min_command(c, min_command, common.pop("where", None)),
                  **{"name": "overshoot", **common})


def settling(signal: Signal, *, after: float, band: float = 0.05, floor: float = 0.0, offset: float = 0.0,
             command: Callable[[Any, Any], Any] | None = None, min_command: float = 0.0, **common: Any) -> Always:
    """From ``after`` to the horizon's end the response stays within ``max(band |c|, floor) + offset`` of
    the command ``c``: ``Always_[after, t_f] (|g - c| <= tol)``.

    With the defaults ``floor = 0`` and ``min_command = 0`` a zero command gets no tolerance,
    which only an exactly zero response meets (robustness 0 at best): where the envelope holds
    zero or small commands, give ``floor`` (an absolute tolerance) or ``min_command`` (to leave
    them uncovered)."""
    _check_helper("settling", after=after, band=band, floor=floor, offset=offset, min_command=min_command)
    c = command or _first_reference
    tol = _relative(c, band, floor, offset)
    return Always(signal, upper=lambda r, theta: c(r, theta) + tol(r, theta), lower=lambda r, theta: c(r, theta) - tol(r, theta),
                  during=(float(after), None), where=_min_command(c, min_command, common.pop("where", None)),
                  **{"name": "settling", **common})


def rise(signal: Signal, *, by: float, fraction: float = 0.9, command: Callable[[Any, Any], Any] | None = None,
         min_command: float = 0.0, **common: Any) -> Eventually:
    """The response reaches ``fraction`` of the command ``c`` by the time ``by``:
    ``Eventually_[t_0, by] (g >= fraction c)`` for ``c >= 0`` (``g <= fraction c`` for ``c < 0``)."""
    import jax.numpy as jnp

    _check_helper("rise", by=by, fraction=fraction, min_command=min_command)
    c = command or _first_reference
    upper = lambda r, theta: jnp.where(c(r, theta) >= 0, jnp.inf, fraction * c(r, theta))
    lower = lambda r, theta: jnp.where(c(r, theta) >= 0, fraction * c(r, theta), -jnp.inf)
    return Eventually(signal, upper=upper, lower=lower, during=(None, float(by)),
                      where=_min_command(c, min_command, common.pop("where", None)), **{"name": "rise", **common})


def steady_state_error(signal: Signal, *, tolerance: float, after: float, floor: float = 0.0, offset: float = 0.0,
                       command: Callable[[Any, Any], Any] | None = None, min_command: float = 0.0, **common: Any) -> Always:
    """From ``after`` to the horizon's end the error to the command ``c`` stays within
    ``max(tolerance |c|, floor) + offset``: :func:`settling` with its own name, for the end of the response
    (``after`` late in the horizon, ``tolerance`` the steady-state one).

    With the defaults ``floor = 0`` and ``min_command = 0`` a zero command gets no tolerance,
    which only an exactly zero response meets (robustness 0 at best): where the envelope holds
    zero or small commands, give ``floor`` (an absolute tolerance) or ``min_command`` (to leave
    them uncovered)."""
    _check_helper("steady_state_error", tolerance=tolerance, floor=floor, offset=offset, after=after,
                  min_command=min_command)
    c = command or _first_reference
    tol = _relative(c, tolerance, floor, offset)
    return Always(signal, upper=lambda r, theta: c(r, theta) + tol(r, theta), lower=lambda r, theta: c(r, theta) - tol(r, theta),
                  during=(float(after), None), where=_min_command(c, min_command, common.pop("where", None)),
                  **{"name": "steady_state_error", **common})


def magnitude(signal: Signal, *, max_abs: ScenarioValue, during: tuple[float | None, float | None] | None = None,
              **common: Any) -> Always:
    """``|g| <= max_abs`` throughout ``during`` (default: the whole horizon), e.g. a fin angle or rate."""
    if _is_number(max_abs):
        require(math.isfinite(max_abs) and max_abs > 0, RequirementError, "magnitude", "max_abs", "must be a number > 0", max_abs)
        lower: ScenarioValue = -float(max_abs)
    else:
        require(callable(max_abs), RequirementError, "magnitude", "max_abs", "must be a number or a function (r, theta) -> value",
                max_abs)
        lower = lambda r, theta: -max_abs(r, theta)  # type: ignore[operator]
    return Always(signal, upper=max_abs, lower=lower, during=during, **{"name": "magnitude", **common})


def time_requirements(requirements: tuple[AbstractRequirement, ...]) -> list[int]:
    """The indices of the time-domain requirements among ``requirements``."""
    return [i for i, r in enumerate(requirements) if isinstance(r, AbstractTimeRequirement)]


__all__ = ["AbstractTimeRequirement", "Always", "Eventually", "magnitude", "overshoot", "rise", "settling",
           "steady_state_error", "time_requirements"]
