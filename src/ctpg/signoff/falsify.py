"""Falsification by the adjoint: search the scenario space for the scenarios a controller fails on.

Monte-Carlo validation (:mod:`ctpg.signoff.montecarlo`) samples the uncertainty model blindly.
Here the search climbs the scenario's cost ``J(v)`` over the named scenario variables ``v`` (the
names and ranges of ``ctpg validate``'s model: scenario labels through the set's ``build``, plant
parameters, state and reference entries) with its gradient, which the adjoint gives nearly for free:
the costate at the initial time is ``dJ/dx_0`` and the derivatives in the reference and plant
parameters are eq. (7)'s integral with ``r`` and ``theta`` in place of ``p``
(:meth:`ctpg.solve.gradients.AbstractGradientMethod.scenario_value_and_grad`). A label enters
through the set's ``build`` (plain Python): its derivative is the chain rule with ``build``'s
Jacobian by central differences (an algebraic map, no simulation).

The search (:func:`falsify`), in the unit box ``u = (v - low) / (high - low)``:

1. a quarter of the budget (``AdjointSearch.explore``; at least ``starts``, at most all of it) on uniform
   samples with the generator ``seed``, the costs only, batched, or on a black-box searcher's global phase
   (``AdjointSearch.explorer``, e.g. NGOpt);
2. bounded ascent from the best sample, by SciPy's L-BFGS-B on ``-J(u)`` (Byrd, Lu, Nocedal &
   Zhu 1995), then from the next best a tenth of the box away from where the earlier ascents
   started and ended, and so on (more samples when none is left); the first ``starts`` ascents
   share the budget evenly (one that ends early leaves its share to the next), later ones take
   what is left.

**The searchers.** ``search=`` picks how the box is searched, each a small final object under
:class:`AbstractSearch` (the equinox abstract/final pattern): :class:`AdjointSearch` (the above, the
default), :class:`NGOpt` (nevergrad's algorithm-selection wizard), :class:`CMAES` (CMA-ES by the ``cma``
package, with IPOP restarts) and :class:`Uniform` (uniform samples, the Monte-Carlo baseline). Every one
runs on the same evaluator, so they see the same scenarios, statuses, replay lines and report; the two
borrowed ones come from their maintained libraries (``pip install 'ctpg[search]'``), not re-implemented.

**The budget and what it buys** (``budget_unit``). With ``"evaluations"`` (the default) every cost, with
or without its gradient, counts as one evaluation. With ``"forward_solves"`` a cost alone counts as one
forward solve and a cost with its gradient as ``solve_ratio`` of them: the wall time of one
single-scenario cost-with-gradient over one single-scenario cost, measured on the problem before the
search (:func:`measure_solve_ratio`, at the box's centre, the least of up to 15 repeats of each after
compilation) unless given. Either way a result reports both (:attr:`Falsification.forward_solves`), with its wall and
CPU time, so that searches can be compared at equal simulation cost. The budget is never exceeded (a
search is cut off when it is spent). Uniform samples are drawn and simulated ``chunk`` at a
time (the same numbers as drawn at once), so no budget is allocated up front; a search keeps every
evaluation (its point, cost and status, the trace), and a budget whose records would not fit in this
machine's memory is refused with the estimate (:func:`check_budget`). Ctrl-C (``KeyboardInterrupt``)
during a search raises :class:`SearchInterrupted`, a ``KeyboardInterrupt`` that carries the search so
far (``result``, marked ``interrupted``).

A failed scenario (the simulation left the valid region or did not finish) costs
``problem.failure_cost``, the largest value there is, and is what the search looks for: it ends
the local search that found it (there is no gradient to follow past it). The signal before the
failure is the cost itself: as a scenario approaches the boundary of what the loop can hold its
response grows and so does ``J`` (the tracking error and control effort integrate the growing
response up to the exit), so the ascent heads for the failure region; and a line-search trial
that steps into it is accepted at once (its cost is the largest). :func:`sample_search` is the
Monte-Carlo baseline at the same budget, with the same result type (``falsify(..., search=Uniform())``).
The black-box searchers take the objective values only: a failure's value is the largest finite value
(its failure cost; in a robustness search ten times the largest magnitude seen so far, and minus that for
a scenario no searched requirement covers), so that the libraries' models see a finite number.

**Time-domain requirements.** When the problem has time-domain requirements
(:class:`ctpg.Always`, :class:`ctpg.Eventually`; ``objective="robustness"``, the default then), the
search looks for the scenario of *least robustness* instead of largest cost: the objective is

.. math::

    \rho(v) = \\min_{j \\in S,\\ j \text{ covers } v} \rho_j(v)

over the searched requirements ``S`` (``requirement=NAME``: that one; default: all of them), each
``rho_j`` the robustness on the dense forward solve (:mod:`ctpg.solve.robustness`), and the search
descends it (the same samples and bounded L-BFGS-B as above, on ``-rho``). Its gradient is that of
the *active* requirement, the ``j`` that attains the minimum (the min of finitely many functions is
differentiable where one attains it alone, and its gradient is that one's; where two tie it is a
subgradient), and ``d rho_j / d v`` is the envelope-theorem costate from the extremum's time back to
``t_0`` (``lambda(t_0)`` for ``x_0``, eq. (7)'s integral for ``r`` and ``theta``). A failed
simulation (robustness not measured) counts as violated, ranks first as a failure does, and ends its
local search; a scenario no searched requirement covers (their ``where``) has ``rho = +inf`` and ends
its local search too (there is nothing to descend). Each worst entry then carries its
``robustness``, the active ``requirement`` (``None`` where not measured) and every searched one's
robustness. Each robustness is in its own signal's units (m/s^2 for an acceleration, rad for a fin
angle): the minimum over requirements of different units is dominated by the larger-unit ones, so
name one (``requirement=NAME``) to search it alone.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import importlib
import math
import os
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, ClassVar, final

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ctpg.model.checks import require
from ctpg.model.problem import Problem
from ctpg.signoff.montecarlo import ValidationError, ValidationSettings
from ctpg.signoff.space import SearchSpace
from ctpg.signoff.strict_json import finite_or_none
from ctpg.solve.compiled import compiled
from ctpg.solve.forward import OK, final_cost, finalise, solve_forward, status_of
from ctpg.solve.gradients import AbstractGradientMethod, Interpolating
from ctpg.solve.results import Status
from ctpg.solve.robustness import from_forward, time_requirements_of

Array = jax.Array

#: Central-difference step of a label's ``build`` Jacobian, relative to its range.
BUILD_STEP = 1e-6
#: How many uniform samples are drawn and simulated at a time (the initial samples, the baseline's).
CHUNK = 250
#: The units a budget can be stated in (module docstring).
BUDGET_UNITS = ("evaluations", "forward_solves")
#: The optional extra that holds the black-box searchers' packages.
SEARCH_EXTRA = "ctpg[search]"


@dataclasses.dataclass(frozen=True)
class Falsification:
    """The outcome of a search (:func:`falsify`, :func:`sample_search`).

    ``worst``: distinct evaluated scenarios, failures first, then by cost, each
    ``{"values": {name: value}, "cost": J, "status": name, "verdict": words, "replay": the ctpg simulate
    line or None}``; ``evaluations``: how many were made (never more than ``budget``); ``trace``: the
    best cost found after each evaluation; ``costs``, ``failed`` and ``points`` (name -> values):
    every evaluation in order; ``search``: the searcher's name (``"adjoint"``, ``"ngopt"``, ``"cma"``,
    ``"uniform"``); ``interrupted``: the search was stopped by Ctrl-C after ``evaluations`` of its ``budget``.

    The accounting: ``budget_unit`` (``"evaluations"`` or ``"forward_solves"``, the unit of ``budget``);
    ``gradients``: which evaluations computed the gradient too; ``solve_ratio``: what one of those costs in
    forward solves (measured, or given; ``None`` for a search without gradients); ``forward_solves``: the
    forward-solve equivalents spent; ``wall_s`` and ``cpu_s``: the search's wall and process CPU time
    (compilation and the ratio's measurement included).

    ``objective``: ``"cost"``, or ``"robustness"`` (the search for least robustness over the time-domain
    ``requirements`` it names, module docstring): then ``robustness`` holds every evaluation's least
    robustness (``nan``: not measured, ``inf``: no searched requirement covers the scenario), ``trace`` the
    least robustness found after each evaluation, the worst are ranked failures first, then by
    robustness, and each carries ``"robustness"``, ``"requirement"`` (the active one) and
    ``"robustness_by_requirement"``."""

    search: str
    ranges: dict[str, tuple[float, float]]
    budget: int
    seed: int
    evaluations: int
    worst: list[dict[str, Any]]
    trace: np.ndarray
    costs: np.ndarray
    failed: np.ndarray
    points: dict[str, np.ndarray]
    starts: int = 0
    interrupted: bool = False
    objective: str = "cost"
    requirements: tuple[str, ...] = ()
    robustness: np.ndarray | None = None
    budget_unit: str = "evaluations"
    gradients: np.ndarray | None = None
    solve_ratio: float | None = None
    ratio_measured: bool = False
    wall_s: float = math.nan
    cpu_s: float = math.nan

    @property
    def gradient_evaluations(self) -> int:
        """How many evaluations computed the cost's gradient too."""
        return 0 if self.gradients is None else int(np.sum(self.gradients))

    @property
    def spent(self) -> np.ndarray:
        """The forward-solve equivalents spent after each evaluation: one per cost alone, ``solve_ratio`` per
        cost with its gradient (the x-axis on which searches compare at equal simulation cost)."""
        if self.gradients is None or self.solve_ratio is None:
            return np.arange(1, self.evaluations + 1, dtype=float)
        return np.cumsum(np.where(self.gradients, self.solve_ratio, 1.0))

    @property
    def forward_solves(self) -> float:
        """The forward-solve equivalents spent: cost-only evaluations plus ``solve_ratio`` times those with a gradient."""
        return float(self.spent[-1]) if self.evaluations else 0.0

    @property
    def failures(self) -> int:
        """How many evaluations failed."""
        return int(np.sum(self.failed))

    @property
    def first_failure(self) -> int | None:
        """The evaluation (1-based) that found the first failure, or ``None``."""
        idx = np.nonzero(self.failed)[0]
        return int(idx[0]) + 1 if idx.size else None

    @property
    def violated(self) -> np.ndarray:
        """Which evaluations violate a searched requirement (robustness < 0, or not measured); none in a cost search."""
        if self.robustness is None:
            return np.zeros(len(self.costs), bool)
        return ~(self.robustness >= 0)

    @property
    def violations(self) -> int:
        """How many evaluations violated a searched requirement (failures included: not measured)."""
        return int(np.sum(self.violated))

    @property
    def first_violation(self) -> int | None:
        """The evaluation (1-based) that found the first violation, or ``None``."""
        idx = np.nonzero(self.violated)[0]
        return int(idx[0]) + 1 if idx.size else None

    @property
    def least_robustness(self) -> float | None:
        """The least measured robustness found (``None``: a cost search, or none measured)."""
        if self.robustness is None:
            return None
        v = self.robustness[np.isfinite(self.robustness)]
        return float(np.min(v)) if v.size else None

    def to_json(self) -> dict[str, Any]:
        best = self.worst[0] if self.worst else None
        rob = ({"objective": self.objective, "requirements": list(self.requirements), "violations": self.violations,
                "first_violation": self.first_violation, "least_robustness": finite_or_none(self.least_robustness)}
               if self.objective == "robustness" else {"objective": self.objective})
        return {"search": self.search, "ranges": {k: list(v) for k, v in self.ranges.items()}, "budget": self.budget,
                "seed": self.seed, "evaluations": self.evaluations, "starts": self.starts, "failures": self.failures,
                "first_failure": self.first_failure, "best_cost": None if best is None else best["cost"], **rob,
                "budget_unit": self.budget_unit, "gradient_evaluations": self.gradient_evaluations,
                "cost_evaluations": self.evaluations - self.gradient_evaluations,
                "solve_ratio": None if self.solve_ratio is None else finite_or_none(self.solve_ratio),
                "solve_ratio_source": None if self.solve_ratio is None else ("measured" if self.ratio_measured else "given"),
                "forward_solves": finite_or_none(self.forward_solves), "wall_s": finite_or_none(self.wall_s),
                "cpu_s": finite_or_none(self.cpu_s),
                "worst": self.worst, "trace": [finite_or_none(float(v)) for v in self.trace],
                **({"interrupted": True} if self.interrupted else {})}


class SearchInterrupted(KeyboardInterrupt):
    """Ctrl-C during a search: a ``KeyboardInterrupt`` (code that stops on one stops on this) that carries
    the search up to the interrupt, ``result`` (a :class:`Falsification` with ``interrupted`` set: the
    evaluations made, the worst so far with their replay lines)."""

    def __init__(self, result: Falsification):
        super().__init__(f"{result.search} search interrupted after {result.evaluations} of {result.budget} evaluations")
        self.result = result


#: Bytes of memory an evaluation's records take, about (the point in the evaluator's list and the result's
#: arrays, its cost, objective value and status, the trace as a list and as falsification.json's text): a constant
#: and per variable.
BYTES_PER_EVALUATION = (328, 24)
#: What a robustness search keeps more per evaluation: a constant (an array of the robustness and its times, the
#: least robustness) and per searched requirement.
BYTES_PER_REQUIREMENT = (128, 16)


def memory_bytes() -> int | None:
    """This machine's physical memory in bytes, or ``None`` where the system does not say."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def check_budget(budget: int, n_variables: int, searches: int = 1, requirements: int = 0) -> None:
    """Refuse a budget whose records (every evaluation is kept, in each of ``searches`` searches over
    ``n_variables`` variables, with the robustness of ``requirements`` time-domain requirements) would not
    fit in this machine's memory, with the estimate.

    Raises:
        ValidationError: ``falsify.budget: ...`` with the estimate and the memory there is.
    """
    have = memory_bytes()
    need = searches * budget * (BYTES_PER_EVALUATION[0] + BYTES_PER_EVALUATION[1] * n_variables
                                + (BYTES_PER_REQUIREMENT[0] + BYTES_PER_REQUIREMENT[1] * requirements if requirements else 0))
    if have is not None and need > have:
        raise ValidationError(f"falsify.budget: {budget} evaluations{f' in each of {searches} searches' if searches > 1 else ''} "
                              f"would keep about {_size(need)} of records in memory (every evaluation's point, cost and "
                              f"status, and the trace), more than this machine's {_size(have)}: give a smaller budget")


def _size(n: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n:.3g} bytes"


class _Spent(Exception):
    """The budget (or a local search's share of it) is used up, or a failure ended the search."""


class _Evaluator:
    """Objective values (batched) and values with their gradient in the unit box ``u`` of scenarios, counted.

    The *value* is what the search climbs (larger: worse): the cost ``J`` in a cost search, ``-rho`` (minus
    the least robustness over the searched requirements ``reqs``, indices into
    :func:`ctpg.solve.robustness.time_requirements_of`) in a robustness search (module docstring)."""

    def __init__(self, problem: Problem, p: Any, space: SearchSpace, method: AbstractGradientMethod, budget: int,
                 progress: Callable[[], None] | None = None, reqs: Sequence[int] | None = None):
        self.problem = problem.with_varying_theta()
        self.grad_cost: float = 1  # what a cost with its gradient spends of the budget (set_unit)
        self.unit = "evaluations"
        self.grads: list[bool] = []  # which evaluations computed the gradient
        self.n_grad = 0
        self._with_grad = False
        self.local_searches = 0  # how many local searches (the adjoint's ascents)
        self.progress = progress  # after each batch and each single evaluation
        self.p = jnp.asarray(p, problem.p0.dtype)
        self.space = space
        self.names = list(space.names)
        self.lo = np.array([space.bounds[k][0] for k in self.names], float)
        self.width = np.array([space.bounds[k][1] - space.bounds[k][0] for k in self.names], float)
        self.roles = space.roles
        self.build = space.build
        self.nominal = np.asarray(problem.parameters.nominal, float)
        self.budget = budget
        self.costs: list[float] = []
        self.statuses: list[int] = []
        self.us: list[np.ndarray] = []
        self.values_: list[float] = []  # the objective, larger = worse
        self.rhos: list[np.ndarray] = []  # robustness search: each searched requirement's (inf: not covered), then t*
        self.best = -math.inf
        self.least_found = math.inf  # robustness search: the least measured robustness so far (for progress)
        dtype = problem.p0.dtype
        pr = self.problem
        self.dtype = dtype
        self.reqs = None if reqs is None else list(reqs)
        if self.reqs is None:
            self._cost = compiled(problem, ("falsify-cost", method), lambda: jax.jit(jax.vmap(
                lambda p, x0, r, th: method.cost(pr, p, x0, r, th), in_axes=(None, 0, 0, 0))))
            self._grad = compiled(problem, ("falsify-grad", method), lambda: jax.jit(
                lambda p, x0, r, th: method.scenario_value_and_grad(pr, p, x0, r, th)))
            return
        idx, all_reqs = time_requirements_of(problem)
        self.req_names = [problem.requirement_names[idx[i]] for i in self.reqs]
        chosen = [all_reqs[i] for i in self.reqs]
        key = tuple(self.reqs)
        self._cost = compiled(problem, ("falsify-robustness", key), lambda: jax.jit(jax.vmap(
            lambda p, x0, r, th: _robustness(pr, chosen, p, x0, r, th, None), in_axes=(None, 0, 0, 0))))
        self._grad = compiled(problem, ("falsify-robustness-grad", key), lambda: jax.jit(
            lambda p, x0, r, th: _robustness(pr, chosen, p, x0, r, th, "scenario")))

    @property
    def by_robustness(self) -> bool:
        return self.reqs is not None

    def values(self, u: np.ndarray) -> dict[str, float]:
        v = self.lo + np.clip(u, 0.0, 1.0) * self.width
        return {k: float(x) for k, x in zip(self.names, v)}

    def scenario(self, values: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x0, r = self.build(values)
        theta = self.nominal.copy()
        for k, (role, i) in self.roles.items():
            if role == "param":
                theta[i] = values[k]
        return np.asarray(x0, float), np.asarray(r, float), theta

    def _record(self, u: np.ndarray, cost: float, status: int, rho: np.ndarray | None = None,
                t_star: np.ndarray | None = None) -> float:
        """Keep one evaluation; its objective value (larger: worse)."""
        self.grads.append(self._with_grad)
        self.n_grad += self._with_grad
        self.us.append(np.array(u, float))
        self.costs.append(cost)
        self.statuses.append(status)
        if rho is None:
            value = cost
        else:
            self.rhos.append(np.concatenate([rho, t_star]))  # each searched requirement's robustness, then its t*
            least = float(np.min(rho)) if rho.size else math.inf
            value = -least if status == OK and not math.isnan(least) else math.inf  # a failure: the worst there is
            if status == OK and math.isfinite(least) and least < self.least_found:
                self.least_found = least
        self.values_.append(value)
        if not value <= self.best:  # the running worst value (for progress)
            self.best = value
        return value

    def rho(self, i: int) -> np.ndarray:
        """Evaluation ``i``'s robustness per searched requirement (``inf``: it does not cover the scenario)."""
        return self.rhos[i][: len(self.reqs or ())]

    def t_star(self, i: int) -> np.ndarray:
        """Evaluation ``i``'s extremum time per searched requirement."""
        return self.rhos[i][len(self.reqs or ()):]

    def least(self, i: int) -> float:
        """Evaluation ``i``'s least robustness over the searched requirements (``nan``: not measured, ``inf``: none covers)."""
        rho = self.rho(i)
        if self.statuses[i] != OK or np.any(np.isnan(rho)):
            return math.nan
        return float(np.min(rho)) if rho.size else math.inf

    @property
    def failed(self) -> np.ndarray:
        """Which evaluations failed (from their statuses)."""
        return np.asarray(self.statuses, int) != OK

    def set_unit(self, unit: str, ratio: float | None) -> None:
        """State the budget in ``unit``: ``"evaluations"`` (every evaluation spends one) or ``"forward_solves"``
        (a cost alone spends one, a cost with its gradient ``ratio``)."""
        self.unit = unit
        self.grad_cost = 1 if unit == "evaluations" or ratio is None else float(ratio)

    @property
    def spent(self) -> float:
        """What the evaluations so far have spent of the budget, in its unit."""
        return len(self.costs) + (self.grad_cost - 1) * self.n_grad

    @property
    def left(self) -> float:
        """What is left of the budget, in its unit (an int when the unit is evaluations)."""
        return self.budget - self.spent

    @contextlib.contextmanager
    def capped(self, n: float) -> Iterator[None]:
        """The budget cut to what has been spent plus ``n`` while the block runs (a global phase of a search that
        spends the budget it is given), and restored after it."""
        full = self.budget
        self.budget = min(full, self.spent + n)
        try:
            yield
        finally:
            self.budget = full

    @property
    def evaluations_left(self) -> int:
        """How many costs alone the budget has left."""
        return max(math.floor(self.left + 1e-9), 0)

    def costs_of(self, us: np.ndarray) -> None:
        """The objective values of the points ``us`` (n, d), at most what the budget has left."""
        us = us[: self.evaluations_left]
        if not len(us):
            return
        scen = [self.scenario(self.values(u)) for u in us]
        x0, r, th = (jnp.asarray(np.stack(a), self.dtype) for a in zip(*scen))
        res = self._cost(self.p, x0, r, th)
        if self.by_robustness:
            cost, status, rho, t_star, _ = res
            for u, c, st, rh, ts in zip(us, np.asarray(cost, float), np.asarray(status), np.asarray(rho, float),
                                        np.asarray(t_star, float)):
                self._record(u, float(c), int(st), rh, ts)
        else:
            for u, c, st in zip(us, np.asarray(res.cost, float), np.asarray(res.status)):
                self._record(u, float(c), int(st))
        if self.progress is not None:
            self.progress()

    def sample(self, rng: np.random.Generator, n: int, chunk: int) -> None:
        """The values of ``n`` uniform samples of the box from ``rng`` (at most what the budget has left),
        drawn and simulated ``chunk`` at a time: the numbers drawn at once, without allocating them all."""
        n = min(n, self.evaluations_left)
        for start in range(0, n, chunk):
            self.costs_of(rng.random((min(chunk, n - start), len(self.names))))

    def cost_and_grad(self, u: np.ndarray, cap: int) -> tuple[float, np.ndarray]:
        """``(value, d value/du)`` at ``u`` (the cost, or minus the least robustness and the active requirement's
        gradient); :class:`_Spent` when ``cap`` evaluations have been made (or the budget is gone), when the
        scenario fails, or (robustness) when no searched requirement covers it."""
        if self.spent + self.grad_cost > min(cap, self.budget) + 1e-9:
            raise _Spent
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        values = self.values(u)
        x0, r, th = self.scenario(values)
        g = self._grad(self.p, *(jnp.asarray(a, self.dtype) for a in (x0, r, th)))
        self._with_grad = True
        try:
            return self._followed(u, values, g)
        finally:
            self._with_grad = False

    def _followed(self, u: np.ndarray, values: Mapping[str, float], g: Any) -> tuple[float, np.ndarray]:
        """Record a cost-with-gradient evaluation ``g`` at ``u``; its value and gradient in the unit box."""
        if self.by_robustness:
            cost, status, rho, t_star, d = g
            rho = np.asarray(rho, float)
            value = self._record(u, float(cost), int(status), rho, np.asarray(t_star, float))
            if self.progress is not None:
                self.progress()
            if not math.isfinite(value):  # failed, not measured, or covered by none: nothing to descend
                raise _Spent
            j = int(np.argmin(rho))  # the active requirement: its gradient is the minimum's
            if not bool(np.asarray(d[3])[j]):  # measured, but its gradient could not be computed: nothing to follow
                raise _Spent
            gx, gr, gt = (-np.asarray(a, float)[j] for a in d[:3])
        else:
            value, failed = float(g.cost), int(g.status) != OK
            self._record(u, value, int(g.status))
            if self.progress is not None:
                self.progress()
            if failed or not math.isfinite(value):
                raise _Spent
            gx, gr, gt = (np.asarray(a, float) for a in (g.x0, g.r, g.theta))
        return value, self._in_unit_box(values, gx, gr, gt)

    def evaluate(self, us: np.ndarray) -> np.ndarray:
        """The objective values (larger: worse) of the points ``us`` (n, d) in the unit box, clipped to it, costs
        only (at most what the budget has left: the values of those made)."""
        n0 = len(self.values_)
        self.costs_of(np.clip(np.asarray(us, float).reshape(-1, len(self.names)), 0.0, 1.0))
        return np.asarray(self.values_[n0:], float)

    def timings(self, u: np.ndarray, repeats: int, within: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
        """The wall times of up to ``repeats`` single-scenario costs and, each right after, costs with gradient at
        ``u`` (after one of each untimed, which compiles them), at least 3 pairs, fewer than ``repeats`` once
        ``within`` seconds are spent on them; nothing is recorded or counted."""
        x0, r, th = (jnp.asarray(a, self.dtype) for a in self.scenario(self.values(u)))
        batch = (x0[None], r[None], th[None])
        jax.block_until_ready(self._cost(self.p, *batch))
        jax.block_until_ready(self._grad(self.p, x0, r, th))
        t_cost, t_grad = [], []
        start = time.perf_counter()
        for i in range(repeats):  # in pairs, so that a slow spell of the machine hits both of a pair
            if i >= 3 and time.perf_counter() - start > within:
                break
            t = time.perf_counter()
            jax.block_until_ready(self._cost(self.p, *batch))
            t_cost.append(time.perf_counter() - t)
            t = time.perf_counter()
            jax.block_until_ready(self._grad(self.p, x0, r, th))
            t_grad.append(time.perf_counter() - t)
        return np.array(t_cost), np.array(t_grad)

    def _in_unit_box(self, values: Mapping[str, float], gx: np.ndarray, gr: np.ndarray, gt: np.ndarray) -> np.ndarray:
        """The derivatives in ``x_0``, ``r`` and ``theta`` as the derivative in the unit box of the space's names."""
        dv = np.zeros(len(self.names))
        for j, k in enumerate(self.names):
            role, i = self.roles[k]
            if role == "x":
                dv[j] = gx[i]
            elif role == "r":
                dv[j] = gr[i]
            elif role == "param":
                dv[j] = gt[i]
            else:  # a label: through the set's build, by central differences of the (algebraic) build
                h = BUILD_STEP * self.width[j]
                up, down = dict(values), dict(values)
                up[k], down[k] = values[k] + h, values[k] - h
                (xu, ru, _), (xd, rd, _) = self.scenario(up), self.scenario(down)
                dv[j] = gx @ ((xu - xd) / (2 * h)) + gr @ ((ru - rd) / (2 * h))
        return dv * self.width


def _robustness(problem: Problem, reqs: Sequence[Any], p: Array, x0: Array, r: Array, theta: Array, grad: str | None
                ) -> tuple[Array, Array, Array, Array, tuple[Array, Array, Array] | None]:
    """One scenario's ``(cost, status, rho, t_star, derivatives)`` for a robustness search: the dense forward
    solve, its cost as training counts it, each requirement's robustness on it (``+inf`` where it does not
    cover the scenario) and the time of its extremum, and, with ``grad="scenario"``, each one's
    ``(d_x0, d_r, d_theta, grad_ok)``."""
    fwd = solve_forward(problem, p, x0, r, theta, dense=True)
    res = finalise(problem, final_cost(problem, fwd, r), jnp.zeros((0,), p.dtype), status_of(fwd), fwd)
    rob = from_forward(problem, reqs, fwd, p, x0, r, theta, grad)
    rho = jnp.where(rob.covered, rob.rho, jnp.inf)
    return res.cost, res.status, rho, rob.t_star, (None if grad is None else (rob.d_x0, rob.d_r, rob.d_theta, rob.grad_ok))


def search_requirements(problem: Problem, requirement: str | Sequence[str] | None = None, objective: str | None = None,
                        key: str = "falsify.requirement") -> list[int] | None:
    """Which time-domain requirements a search covers: indices into
    :func:`ctpg.solve.robustness.time_requirements_of`, or ``None`` for a cost search.

    ``objective``: ``"cost"`` (the largest cost, failures first), ``"robustness"`` (the least robustness),
    or ``None``: robustness when the problem has time-domain requirements, else cost. ``requirement``: a
    name (or names) of the problem's time-domain requirements (default: all of them). ``key``: what the
    errors name (``falsify.requirement``, ``--requirement``, ``mining.violations``).

    Raises:
        ValidationError: an unknown name (listing the time-domain requirements), a frozen-point one's name,
            a robustness search of a problem without time-domain requirements, a bad ``objective``.
    """
    if objective not in (None, "cost", "robustness"):
        raise ValidationError(f"objective: must be 'cost' or 'robustness', got {objective!r}")
    idx, _ = time_requirements_of(problem)
    names = [problem.requirement_names[i] for i in idx]
    if objective == "cost":
        if requirement is not None:
            raise ValidationError(f"{key}: a cost search takes no requirement (got {requirement!r}); "
                                  "objective='robustness' searches it")
        return None
    if not names:
        if requirement is None and objective is None:
            return None
        raise ValidationError(f"{key}: the problem has no time-domain requirements to search"
                              + (f" for {requirement!r}" if requirement is not None else "")
                              + " (state them as ctpg.Always / ctpg.Eventually on the problem, as [[requirements]] tables of "
                              "a time-domain kind in the config, or with --requirements FILE)")
    if requirement is None:
        return list(range(len(names)))
    if not isinstance(requirement, str | Sequence) or not all(isinstance(n, str) for n in (
            [requirement] if isinstance(requirement, str) else requirement)):
        raise ValidationError(f"{key}: must be a requirement's name or a list of names, got {requirement!r}; "
                              f"the problem's time-domain requirements: {', '.join(names)}")
    wanted = [requirement] if isinstance(requirement, str) else list(requirement)
    out = []
    for name in wanted:
        if name in names:
            out.append(names.index(name))
            continue
        if name in problem.requirement_names:
            kind = problem.requirements[problem.requirement_names.index(name)].kind
            raise ValidationError(f"{key}: {name!r} is a frozen-point requirement ({kind}), judged by ctpg analyse; "
                                  f"the search takes the time-domain ones: {', '.join(names)}")
        raise ValidationError(f"{key}: unknown requirement {name!r}; the problem's time-domain requirements: "
                              f"{', '.join(names)}")
    if not out:
        raise ValidationError(f"{key}: no requirement named; the problem's time-domain requirements: {', '.join(names)}")
    return list(dict.fromkeys(out))


def _space(problem: Problem, ranges: Mapping[str, Sequence[float]] | ValidationSettings | SearchSpace) -> SearchSpace:
    """The search space of ``ranges``: a space as given, a validation model's (``validation.ranges``), or a table's."""
    if isinstance(ranges, SearchSpace):
        return ranges
    # a plant-parameter bound outside the plant's is a ValidationError of the space itself, named by its key path
    return ranges.space(problem) if isinstance(ranges, ValidationSettings) else SearchSpace.of(problem, ranges, "falsify.ranges")


def _check(budget: Any, seed: Any, chunk: Any = CHUNK, budget_unit: Any = "evaluations", solve_ratio: Any = None) -> None:
    require(isinstance(budget, int) and not isinstance(budget, bool) and budget >= 1, ValidationError, "falsify",
            "budget", "must be a positive integer", budget)
    require(isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0, ValidationError, "falsify", "seed",
            "must be an integer >= 0", seed)
    require(isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1, ValidationError, "falsify",
            "chunk", "must be a positive integer", chunk)
    require(budget_unit in BUDGET_UNITS, ValidationError, "falsify", "budget_unit", f"must be one of {', '.join(BUDGET_UNITS)}",
            budget_unit)
    require(solve_ratio is None or (isinstance(solve_ratio, int | float) and not isinstance(solve_ratio, bool)
                                    and math.isfinite(solve_ratio) and solve_ratio > 0), ValidationError, "falsify",
            "solve_ratio", "must be a positive number (or None: measured)", solve_ratio)


class MissingSearchPackage(ValidationError, ImportError):
    """A black-box searcher's package is not installed: the message names it and the extra to install."""


def _optional(module: str, search: str) -> Any:
    """The module ``module`` that searcher ``search`` runs on, or :class:`MissingSearchPackage` naming the extra."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingSearchPackage(f"falsify.search: the {search} search needs the {module!r} package, which is not "
                                   f"installed: pip install '{SEARCH_EXTRA}' (or pip install {module})") from exc


class AbstractSearch(eqx.Module):
    """How :func:`falsify` searches the unit box of scenarios: a frozen ``equinox.Module`` of plain settings.

    :func:`falsify` builds the evaluator (the objective values, counted against the budget, and for a search
    with ``gradients`` their gradient) and calls :meth:`run`, which spends the budget through it; every
    searcher thus gets the same scenarios, status handling, replay lines and report. Concrete searchers are
    final (the equinox abstract/final pattern): their settings are dataclass fields, and ``name`` (the
    result's and the command line's label) and ``gradients`` (whether it asks for the cost's gradient, so
    whether :func:`falsify` measures what one costs) are class variables."""

    name: eqx.AbstractClassVar[str]
    gradients: eqx.AbstractClassVar[bool]

    def check_available(self) -> None:
        """Raise :class:`MissingSearchPackage` when the package this search runs on is missing (nothing by default)."""

    @abc.abstractmethod
    def run(self, ev: _Evaluator, rng: np.random.Generator, chunk: int) -> None:
        """Spend ``ev``'s budget (``ev.left``, in its unit) on evaluations; ``rng`` is the generator of ``seed``,
        ``chunk`` how many uniform samples are simulated at a time. ``ev.local_searches`` may count local searches."""


@final
class AdjointSearch(AbstractSearch):
    """The adjoint search (module docstring): a global phase on costs alone, then bounded ascent by SciPy's
    L-BFGS-B (Byrd, Lu, Nocedal & Zhu 1995) with the adjoint's scenario gradient from the best distinct
    scenarios found, the ascents sharing the rest of the budget evenly.

    - The global phase spends ``explore`` of the budget (at least ``starts`` evaluations). ``explorer`` runs it:
      None for uniform samples (the default), or a black-box searcher such as :class:`NGOpt`, which learns
      where the worst region lies from the costs and leaves the ascents better starts (issue #37, section 3).
    - Each ascent gets at least ``min_steps`` cost-and-gradient evaluations: with a budget too small for
      ``starts`` of them, fewer ascents run (one at least), each with its share; with an ``explorer`` and a
      rest too small for one such ascent, the explorer spends the whole budget. With ``min_steps = 0`` the
      first ``starts`` ascents share the rest, whatever its size.

    In the unit ``forward_solves`` the fractions and shares are of the forward-solve budget, and an ascent
    step spends ``solve_ratio`` of it."""

    starts: int = 4
    explore: float = 0.25
    explorer: AbstractSearch | None = None
    min_steps: int = 0
    name: ClassVar[str] = "adjoint"
    gradients: ClassVar[bool] = True

    def __check_init__(self) -> None:
        require(isinstance(self.starts, int) and not isinstance(self.starts, bool) and self.starts >= 1, ValidationError,
                "falsify", "starts", "must be a positive integer", self.starts)
        require(isinstance(self.explore, int | float) and not isinstance(self.explore, bool) and 0 < self.explore < 1,
                ValidationError, "falsify", "explore", "must be a fraction of the budget in (0, 1)", self.explore)
        require(self.explorer is None or (isinstance(self.explorer, AbstractSearch) and not self.explorer.gradients),
                ValidationError, "falsify", "explorer", "must be a searcher on costs alone (e.g. NGOpt()) or None",
                self.explorer)
        require(isinstance(self.min_steps, int) and not isinstance(self.min_steps, bool) and self.min_steps >= 0,
                ValidationError, "falsify", "min_steps", "must be an integer >= 0", self.min_steps)

    def check_available(self) -> None:
        if self.explorer is not None:
            self.explorer.check_available()

    def run(self, ev: _Evaluator, rng: np.random.Generator, chunk: int) -> None:
        import scipy.optimize

        starts, budget = self.starts, ev.budget
        n_init = min(budget, max(starts, int(budget * self.explore)))
        if self.explorer is not None and self.min_steps and budget - n_init < self.min_steps * ev.grad_cost:
            n_init = budget  # no ascent of min_steps fits in the rest: the explorer's search is the better use of it
        if self.explorer is None:
            ev.sample(rng, n_init, chunk)
        else:
            with ev.capped(n_init):
                self.explorer.run(ev, rng, chunk)
        if self.min_steps:  # as many ascents as the rest affords, each with min_steps steps, at least one
            starts = max(1, min(starts, math.floor(ev.left / (self.min_steps * ev.grad_cost) + 1e-9)))
        visited: list[np.ndarray] = []  # where local searches started and ended
        while ev.left >= 1 - 1e-9:
            if ev.left < ev.grad_cost - 1e-9:  # too little left for a gradient: samples
                ev.sample(rng, ev.evaluations_left, chunk)
                break
            u0 = _next_start(ev, visited)
            if u0 is None:  # every good sample is used: more samples, from the same generator
                ev.sample(rng, min(ev.evaluations_left, n_init), chunk)
                continue
            k = ev.local_searches
            share = ev.left // max(starts - k, 1) if ev.unit == "evaluations" else ev.left / max(starts - k, 1)
            cap = ev.spent + max(share, ev.grad_cost)
            best: list[np.ndarray] = [u0]

            def fun(u: np.ndarray, cap: float = cap, best: list[np.ndarray] = best) -> tuple[float, np.ndarray]:
                c, g = ev.cost_and_grad(u, cap)
                best[0] = np.clip(np.asarray(u, float), 0.0, 1.0)
                return -c, -g

            try:
                scipy.optimize.minimize(fun, u0, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(ev.names),
                                        options={"maxfun": 10 * budget, "maxiter": 10 * budget, "ftol": 1e-12, "gtol": 1e-10})
            except _Spent:
                pass
            visited += [u0, best[0]]
            ev.local_searches += 1


@final
class Uniform(AbstractSearch):
    """Uniform samples of the box with the generator ``seed``, costs only: the Monte-Carlo baseline (the same
    first samples as :class:`AdjointSearch`'s, drawn from the same generator)."""

    name: ClassVar[str] = "uniform"
    gradients: ClassVar[bool] = False

    def run(self, ev: _Evaluator, rng: np.random.Generator, chunk: int) -> None:
        ev.sample(rng, ev.evaluations_left, chunk)


def _losses(ev: _Evaluator, values: np.ndarray) -> list[float]:
    """The losses a black-box minimiser is told for objective ``values`` (larger: worse): ``-value``, a non-finite
    one (a failure in a robustness search: +inf; covered by no requirement: -inf) as ten times the largest
    finite magnitude seen so far (at least 1), with its sign."""
    seen = np.asarray(ev.values_, float)
    seen = np.abs(seen[np.isfinite(seen)])
    big = 10.0 * max(float(np.max(seen)) if seen.size else 1.0, 1.0)
    return [float(-v) if math.isfinite(v) else (-big if v > 0 else big) for v in values]


def _stop_threads(opt: Any, seen: set[int] | None = None) -> None:
    """Stop the background threads of nevergrad's recast optimizers (SciPy's, which NGOpt may pick) inside
    ``opt``: a thread left waiting for its next value would keep the process from exiting."""
    seen = set() if seen is None else seen
    if opt is None or id(opt) in seen:
        return
    seen.add(id(opt))
    thread = getattr(opt, "_messaging_thread", None)
    if thread is not None:
        thread.stop()
    _stop_threads(getattr(opt, "optim", None), seen)
    for sub in getattr(opt, "optims", None) or ():
        _stop_threads(sub, seen)


def _scalar(x: Any = 0.0) -> float:
    """``float(x)``, and the element of a one-element array (which NumPy 2.4's ``float`` refuses)."""
    a = np.asarray(x) if isinstance(x, np.ndarray | list) else None
    return float(a.reshape(-1)[0]) if a is not None and a.ndim and a.size == 1 else float(x)


def _numpy_compatible() -> None:
    """nevergrad 1.0.12's metamodel (which NGOpt picks in 2-D from about 100 evaluations) takes ``float`` of a
    one-element prediction array, an error from NumPy 2.4 (``TypeError: only 0-dimensional arrays can be
    converted to Python scalars``): its module's ``float`` becomes :func:`_scalar`, the same number."""
    meta = importlib.import_module("nevergrad.optimization.metamodel")
    if getattr(meta, "float", None) is not _scalar:
        meta.float = _scalar


@final
class NGOpt(AbstractSearch):
    """nevergrad's ``NGOpt``, the algorithm-selection wizard that picks an optimizer for the budget and
    dimension it is given (Meunier, Rakotoarison, Wong, Rozière, Rapin, Teytaud, Moreau & Doerr, "Black-box
    optimization revisited: improving algorithm selection wizards through massive benchmarking", IEEE Trans.
    Evol. Comput. 26 (2022) 490-500; nevergrad: Rapin & Teytaud 2018), asked and told one scenario at a time on
    the box ``[0, 1]^d`` (costs only, its parametrization's generator seeded by ``seed``) with the budget's
    evaluations. Needs ``nevergrad`` (``pip install 'ctpg[search]'``)."""

    name: ClassVar[str] = "ngopt"
    gradients: ClassVar[bool] = False

    def check_available(self) -> None:
        _optional("nevergrad", self.name)

    def run(self, ev: _Evaluator, rng: np.random.Generator, chunk: int) -> None:
        ng = _optional("nevergrad", self.name)
        _numpy_compatible()
        n = ev.evaluations_left
        if n < 1:
            return
        param = ng.p.Array(shape=(len(ev.names),), lower=0.0, upper=1.0)
        param.random_state = np.random.RandomState(int(rng.integers(2**31 - 1)))
        opt = ng.optimizers.NGOpt(parametrization=param, budget=n, num_workers=1)
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*RHOEND")  # SciPy's COBYLA, when NGOpt picks it
                while ev.evaluations_left >= 1:
                    cand = opt.ask()
                    (value,) = ev.evaluate(np.asarray(cand.value, float)[None])
                    opt.tell(cand, _losses(ev, np.array([value]))[0])
        finally:
            _stop_threads(opt)


@final
class CMAES(AbstractSearch):
    """CMA-ES (Hansen & Ostermeier, "Completely derandomized self-adaptation in evolution strategies", Evol.
    Comput. 9 (2001) 159-195; Hansen, "The CMA evolution strategy: a tutorial", arXiv:1604.00772) by the
    ``cma`` package (pycma, Hansen, Akimoto & Baudis), on the box ``[0, 1]^d`` (its ``bounds`` option), from a
    uniform start with step ``sigma0``; each population is simulated as one batch. When it stops before the
    budget is spent it restarts from a new uniform start with twice the population (IPOP-CMA-ES, Auger &
    Hansen, "A restart CMA evolution strategy with increasing population size", CEC 2005). ``popsize``:
    the first population (default: the package's, ``4 + 3 ln d``). Needs ``cma`` (``pip install 'ctpg[search]'``)."""

    sigma0: float = 0.25
    popsize: int | None = None
    name: ClassVar[str] = "cma"
    gradients: ClassVar[bool] = False

    def __check_init__(self) -> None:
        require(isinstance(self.sigma0, int | float) and not isinstance(self.sigma0, bool) and 0 < self.sigma0 <= 1,
                ValidationError, "falsify", "search.sigma0", "must be in (0, 1] (a fraction of the box)", self.sigma0)
        require(self.popsize is None or (isinstance(self.popsize, int) and not isinstance(self.popsize, bool)
                                         and self.popsize >= 2), ValidationError, "falsify", "search.popsize",
                "must be an integer >= 2 (or None)", self.popsize)

    def check_available(self) -> None:
        _optional("cma", self.name)

    def run(self, ev: _Evaluator, rng: np.random.Generator, chunk: int) -> None:
        cma = _optional("cma", self.name)
        d = len(ev.names)
        popsize = self.popsize or 4 + int(3 * math.log(d))
        while ev.evaluations_left >= 1:
            opts = {"bounds": [0.0, 1.0], "popsize": popsize, "seed": int(rng.integers(1, 2**31 - 1)), "verbose": -9,
                    "maxfevals": ev.evaluations_left}
            if d == 1:  # pycma 4.6 fails in 1-D when it caps the step at a third of the box (its maxstd): no cap there
                opts["maxstd_boundrange"] = math.inf
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # its notes on a 1-D search and on restarts
                es = cma.CMAEvolutionStrategy(rng.random(d), float(self.sigma0), opts)
                while not es.stop() and ev.evaluations_left >= 1:
                    xs = es.ask()
                    values = ev.evaluate(np.asarray(xs, float))
                    if len(values) < len(xs):  # the budget ran out inside the population
                        return
                    es.tell(xs, _losses(ev, values))
            popsize *= 2


#: The searchers by their command-line and config names, each with its settings. ``adjoint+ngopt`` is the
#: adjoint search whose global phase is NGOpt's (30 % of the budget, or all of it where the rest would not
#: give an ascent six steps): on the 2-D resonance it finds the known answer in every seed from 100 forward
#: solves on (docs/falsification.md, "Closing the low-budget gap"); on the 8-D box (ctpg.systems.linear.box_problem)
#: its ascents all end at one local vertex, where the plain adjoint search finds the worst: an option for low
#: dimensions, not the default.
SEARCHES: dict[str, Callable[[], AbstractSearch]] = {
    "adjoint": AdjointSearch, "ngopt": NGOpt, "cma": CMAES, "uniform": Uniform,
    "adjoint+ngopt": lambda: AdjointSearch(explore=0.3, explorer=NGOpt(), min_steps=6),
}


def search_named(name: str, key: str = "falsify.search") -> AbstractSearch:
    """The searcher of a command-line or config name (:data:`SEARCHES`), with its settings there.

    Raises:
        ValidationError: an unknown name, listing the known ones.
    """
    if name not in SEARCHES:
        raise ValidationError(f"{key}: unknown search {name!r}; known: {', '.join(SEARCHES)}")
    return SEARCHES[name]()


def search_label(search: AbstractSearch) -> str:
    """A searcher's label in a result and a report: its ``name``, and ``+`` its explorer's for an adjoint search
    with a global phase of its own (``"adjoint+ngopt"``)."""
    if isinstance(search, AdjointSearch) and search.explorer is not None:
        return f"{search.name}+{search.explorer.name}"
    return search.name


def measure_solve_ratio(ev: _Evaluator, repeats: int = 15, within: float = 1.0) -> float:
    """What a cost with its gradient costs in forward solves on ``ev``'s problem, by timing: the least wall time
    of a single-scenario cost with gradient over the least of a single-scenario cost, at the box's centre, over
    up to ``repeats`` pairs (at least 3; no more once ``within`` seconds are spent), after one of each
    (compilation) untimed; nothing counts against the budget. The least of repeats is the time least disturbed
    by the rest of the machine (the ``timeit`` module's advice); under load the ratio still moves by tens of
    percent from run to run, so give ``falsify(solve_ratio=...)`` where a comparison must repeat exactly."""
    t_cost, t_grad = ev.timings(np.full(len(ev.names), 0.5), repeats, within)
    return float(np.min(t_grad) / max(float(np.min(t_cost)), 1e-12))


def falsify(problem: Problem, p: Any, *, ranges: Mapping[str, Sequence[float]] | ValidationSettings | SearchSpace, budget: int,
            seed: int = 0, method: AbstractGradientMethod | None = None, starts: int = 4,
            replay: Callable[[Mapping[str, float], Problem], str] | None = None,
            n_worst: int = 10, on_evaluation: Callable[[int, float], None] | None = None, chunk: int = CHUNK,
            requirement: str | Sequence[str] | None = None, objective: str | None = None,
            search: AbstractSearch | None = None, budget_unit: str = "evaluations",
            solve_ratio: float | None = None) -> Falsification:
    """Search ``ranges`` for the scenarios of largest cost (failures first), or, with time-domain
    requirements, of least robustness (failures first), by default with the adjoint's scenario gradient
    (module docstring).

    Arguments:
        problem, p: the closed loop and its policy parameters.
        ranges: the :class:`ctpg.signoff.space.SearchSpace`, or name -> ``(low, high)`` (or a
            :class:`ctpg.signoff.montecarlo.ValidationSettings`): scenario labels, plant parameters,
            state and reference entries, as ``ctpg validate``.
        budget: the most that is spent, in ``budget_unit``.
        seed: the generator of the initial samples (and of the black-box searchers' starts and seeds).
        method: the gradient method (default :class:`ctpg.solve.gradients.Interpolating`).
        starts: how many local searches, from the best distinct samples (the default search's,
            ``AdjointSearch(starts=starts)``; a ``search`` given carries its own).
        replay: ``replay(point, problem) -> str``, how a worst scenario is named for replay (the
            command-line tool's ``ctpg simulate`` line, :class:`ctpg.cli.replay.Replay`); ``point``
            holds every scenario label at the value the search used.
        n_worst: the length of the worst list.
        on_evaluation: ``(evaluations so far, best cost)`` after each batch of samples and each single
            evaluation (progress; a ``KeyboardInterrupt`` it raises stops the search as Ctrl-C does); in a
            robustness search ``(evaluations so far, least robustness)``.
        chunk: uniform samples drawn and simulated at a time.
        requirement: the name (or names) of the time-domain requirement(s) to falsify; default: all of
            the problem's, the least robustness over them (its gradient: the active one's, module docstring).
        objective: ``"cost"`` or ``"robustness"``; default: robustness when the problem has time-domain
            requirements (:func:`search_requirements`).
        search: the searcher, an :class:`AbstractSearch` (:class:`AdjointSearch`, :class:`NGOpt`,
            :class:`CMAES`, :class:`Uniform`); default ``AdjointSearch(starts=starts)``.
        budget_unit: ``"evaluations"`` (a cost with or without its gradient spends one) or
            ``"forward_solves"`` (a cost alone spends one, a cost with its gradient ``solve_ratio``).
        solve_ratio: the forward-solve equivalents of one cost with its gradient; default (``None``):
            measured on the problem (:func:`measure_solve_ratio`) when the search takes gradients.

    Returns:
        :class:`Falsification`, with the accounting (``forward_solves``, ``solve_ratio``, wall and CPU time).

    Raises:
        ValidationError: a bad budget, seed, chunk, budget unit, ratio or range, an unknown name, a budget
            whose records would not fit in memory (:func:`check_budget`), an unknown requirement (listing
            the problem's time-domain requirements), a ``search`` that is not a searcher.
        MissingSearchPackage: a black-box searcher's package is not installed (a ``ValidationError``).
        SearchInterrupted: Ctrl-C; its ``result`` is the search so far.
    """
    wall, cpu = time.perf_counter(), time.process_time()
    _check(budget, seed, chunk, budget_unit, solve_ratio)
    if search is None:
        search = AdjointSearch(starts=starts)
    if not isinstance(search, AbstractSearch):
        raise ValidationError(f"falsify.search: must be a searcher (ctpg.AdjointSearch(), ctpg.NGOpt(), ctpg.CMAES(), "
                              f"ctpg.Uniform()), got {search!r}")
    search.check_available()
    reqs = search_requirements(problem, requirement, objective)
    space = _space(problem, ranges)
    check_budget(budget, len(space.names), requirements=len(reqs or ()))
    ev = _Evaluator(problem, p, space, method or Interpolating(), budget, reqs=reqs)
    ratio, measured = (None, False) if not search.gradients else (solve_ratio, False)
    done = lambda interrupted=False: _result(ev, search_label(search), budget, seed, replay, n_worst, ev.local_searches, interrupted,
                                             unit=budget_unit, ratio=ratio, measured=measured, wall=wall, cpu=cpu)
    try:
        if search.gradients and solve_ratio is None:
            ratio, measured = measure_solve_ratio(ev), True
        ev.set_unit(budget_unit, ratio)
        ev.progress = lambda: _progress(ev, on_evaluation)
        search.run(ev, np.random.default_rng(seed), chunk)
    except KeyboardInterrupt:
        raise SearchInterrupted(done(True)) from None
    return done()


def _next_start(ev: _Evaluator, visited: Sequence[np.ndarray]) -> np.ndarray | None:
    """The best evaluated scenario that did not fail and lies a tenth of the box from every start
    and end point of the local searches so far."""
    failed = ev.failed
    values = np.asarray(ev.values_, float)
    for i in np.argsort(-values, kind="stable"):
        if not failed[i] and math.isfinite(values[i]) and all(np.max(np.abs(ev.us[i] - v)) > 0.1 for v in visited):
            return ev.us[i]
    return None


def sample_search(problem: Problem, p: Any, *, ranges: Mapping[str, Sequence[float]] | ValidationSettings | SearchSpace,
                  budget: int, seed: int = 0, method: AbstractGradientMethod | None = None,
                  replay: Callable[[Mapping[str, float], Problem], str] | None = None,
                  n_worst: int = 10, chunk: int = CHUNK, on_evaluation: Callable[[int, float], None] | None = None,
                  requirement: str | Sequence[str] | None = None, objective: str | None = None) -> Falsification:
    """Monte-Carlo search at the same budget: ``falsify(..., search=Uniform())``, ``budget`` uniform samples of
    ``ranges`` with the generator ``seed``, costs only, or robustness (``requirement``, ``objective`` as
    :func:`falsify`'s), no gradients (the baseline :func:`falsify` is compared with), drawn and simulated
    ``chunk`` at a time. Ctrl-C raises :class:`SearchInterrupted` with the samples done."""
    return falsify(problem, p, ranges=ranges, budget=budget, seed=seed, method=method, replay=replay, n_worst=n_worst,
                   chunk=chunk, on_evaluation=on_evaluation, requirement=requirement, objective=objective, search=Uniform())


def _progress(ev: _Evaluator, cb: Callable[[int, float], None] | None) -> None:
    """``cb(evaluations, the largest cost so far)``; in a robustness search ``cb(evaluations, the least robustness so far)``."""
    if cb is not None and ev.costs:
        cb(len(ev.costs), ev.least_found if ev.by_robustness else ev.best)


def _result(ev: _Evaluator, search: str, budget: int, seed: int, replay: Callable[[Mapping[str, float], Problem], str] | None, n_worst: int,
            starts: int, interrupted: bool = False, *, unit: str = "evaluations", ratio: float | None = None,
            measured: bool = False, wall: float | None = None, cpu: float | None = None) -> Falsification:
    lists = [ev.us, ev.costs, ev.statuses, ev.values_, ev.grads, *([ev.rhos] if ev.by_robustness else [])]
    n = min(len(v) for v in lists)  # an interrupt may land between a record's lists
    for v in lists:
        del v[n:]
    costs, failed = np.asarray(ev.costs, float), ev.failed
    bounds = dict(ev.space.bounds)
    us = np.asarray(ev.us, float).reshape(len(costs), len(bounds))
    values = np.asarray(ev.values_, float)
    least = np.array([ev.least(i) for i in range(n)], float) if ev.by_robustness else None
    bad = failed if least is None else failed | np.isnan(least)  # a robustness not measured counts as a failure does
    rank = np.lexsort((-np.where(np.isnan(values), np.inf, values), ~bad))  # failures first, then by cost (or robustness)
    worst: list[dict[str, Any]] = []
    kept: list[np.ndarray] = []
    for i in rank:
        if len(worst) >= n_worst:
            break
        if any(np.max(np.abs(us[i] - u)) < 1e-3 for u in kept):
            continue  # the same scenario again (a local search converging)
        kept.append(us[i])
        point = ev.values(us[i])
        status = Status(ev.statuses[i]).message
        entry: dict[str, Any] = {"values": point, "cost": float(costs[i]), "status": status, "solve_status": status, "verdict": status}
        if least is not None:
            rho, t_star = ev.rho(i), ev.t_star(i)
            by = {name: (None if math.isinf(v) and v > 0 else finite_or_none(float(v))) for name, v in zip(ev.req_names, rho)}
            j = int(np.argmin(rho)) if math.isfinite(least[i]) else 0
            active = ev.req_names[j] if math.isfinite(least[i]) else None  # not measured, or covered by none: no active one
            bad_names = [name for name, v in zip(ev.req_names, rho) if not v >= 0]
            verdict = status if failed[i] else (f"violated {', '.join(bad_names)}" if bad_names else "ok")
            entry.update(robustness=finite_or_none(float(least[i])), requirement=active,
                         t_star=finite_or_none(float(t_star[j])) if active else None, robustness_by_requirement=by, verdict=verdict,
                         status=verdict)  # a violating scenario's status names what it violated, as validate's does
        entry["replay"] = replay(ev.space.full_point(point), ev.space.problem) if replay is not None else None
        worst.append(entry)
    if least is None:
        trace = np.maximum.accumulate(np.where(np.isfinite(costs), costs, np.inf)) if len(costs) else np.zeros(0)
    else:  # the least measured robustness found after each evaluation (inf until one is measured)
        trace = np.minimum.accumulate(np.where(np.isfinite(least), least, np.inf)) if len(costs) else np.zeros(0)
    points = {k: us[:, j] * ev.width[j] + ev.lo[j] for j, k in enumerate(ev.names)}
    rob = dict(objective="robustness", requirements=tuple(ev.req_names), robustness=least) if least is not None else {}
    return Falsification(search, bounds, budget, seed, len(costs), worst, trace, costs, failed, points, starts, interrupted, **rob,
                         budget_unit=unit, gradients=np.asarray(ev.grads, bool), solve_ratio=ratio, ratio_measured=measured,
                         wall_s=math.nan if wall is None else time.perf_counter() - wall,
                         cpu_s=math.nan if cpu is None else time.process_time() - cpu)
