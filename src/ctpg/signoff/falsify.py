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

1. a quarter of the budget (at least ``starts``, at most all of it) on uniform samples with the
   generator ``seed``, the costs only, batched;
2. bounded ascent from the best sample, by SciPy's L-BFGS-B on ``-J(u)`` (Byrd, Lu, Nocedal &
   Zhu 1995), then from the next best a tenth of the box away from where the earlier ascents
   started and ended, and so on (more samples when none is left); the first ``starts`` ascents
   share the budget evenly (one that ends early leaves its share to the next), later ones take
   what is left.

Every cost, with or without its gradient, counts as one evaluation, and the budget is never
exceeded (a search is cut off when it is spent). Uniform samples are drawn and simulated ``chunk`` at a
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
Monte-Carlo baseline at the same budget, with the same result type.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ctpg.model.checks import require
from ctpg.model.problem import Problem
from ctpg.signoff.montecarlo import ValidationError, ValidationSettings
from ctpg.signoff.space import SearchSpace
from ctpg.solve.compiled import compiled
from ctpg.solve.forward import OK
from ctpg.solve.gradients import AbstractGradientMethod, Interpolating
from ctpg.solve.results import Status

#: Central-difference step of a label's ``build`` Jacobian, relative to its range.
BUILD_STEP = 1e-6
#: How many uniform samples are drawn and simulated at a time (the initial samples, the baseline's).
CHUNK = 250


@dataclasses.dataclass(frozen=True)
class Falsification:
    """The outcome of a search (:func:`falsify`, :func:`sample_search`).

    ``worst``: distinct evaluated scenarios, failures first, then by cost, each
    ``{"values": {name: value}, "cost": J, "status": name, "replay": the ctpg simulate line or
    None}``; ``evaluations``: how many were made (never more than ``budget``); ``trace``: the
    best cost found after each evaluation; ``costs``, ``failed`` and ``points`` (name -> values):
    every evaluation in order; ``search``: ``"adjoint"`` or ``"sampling"``; ``interrupted``: the search
    was stopped by Ctrl-C after ``evaluations`` of its ``budget``."""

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

    @property
    def failures(self) -> int:
        """How many evaluations failed."""
        return int(np.sum(self.failed))

    @property
    def first_failure(self) -> int | None:
        """The evaluation (1-based) that found the first failure, or ``None``."""
        idx = np.nonzero(self.failed)[0]
        return int(idx[0]) + 1 if idx.size else None

    def to_json(self) -> dict[str, Any]:
        best = self.worst[0] if self.worst else None
        return {"search": self.search, "ranges": {k: list(v) for k, v in self.ranges.items()}, "budget": self.budget,
                "seed": self.seed, "evaluations": self.evaluations, "starts": self.starts, "failures": self.failures,
                "first_failure": self.first_failure, "best_cost": None if best is None else best["cost"],
                "worst": self.worst, "trace": [float(v) for v in self.trace],
                **({"interrupted": True} if self.interrupted else {})}


class SearchInterrupted(KeyboardInterrupt):
    """Ctrl-C during a search: a ``KeyboardInterrupt`` (code that stops on one stops on this) that carries
    the search up to the interrupt, ``result`` (a :class:`Falsification` with ``interrupted`` set: the
    evaluations made, the worst so far with their replay lines)."""

    def __init__(self, result: Falsification):
        super().__init__(f"{result.search} search interrupted after {result.evaluations} of {result.budget} evaluations")
        self.result = result


#: Bytes of memory an evaluation's records take, about (the point in the evaluator's list and the result's
#: arrays, its cost and status, the trace as a list and as falsification.json's text): a constant and per variable.
BYTES_PER_EVALUATION = (320, 24)


def memory_bytes() -> int | None:
    """This machine's physical memory in bytes, or ``None`` where the system does not say."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def check_budget(budget: int, n_variables: int, searches: int = 1) -> None:
    """Refuse a budget whose records (every evaluation is kept, in each of ``searches`` searches over
    ``n_variables`` variables) would not fit in this machine's memory, with the estimate.

    Raises:
        ValidationError: ``falsify.budget: ...`` with the estimate and the memory there is.
    """
    have = memory_bytes()
    need = searches * budget * (BYTES_PER_EVALUATION[0] + BYTES_PER_EVALUATION[1] * n_variables)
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
    """Costs (batched) and costs with ``dJ/du`` of scenarios in the unit box, counted."""

    def __init__(self, problem: Problem, p: Any, space: SearchSpace, method: AbstractGradientMethod, budget: int,
                 progress: Callable[[], None] | None = None):
        self.problem = problem.with_varying_theta()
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
        self.best = -math.inf
        dtype = problem.p0.dtype
        pr = self.problem
        self._cost = compiled(problem, ("falsify-cost", method), lambda: jax.jit(jax.vmap(
            lambda p, x0, r, th: method.cost(pr, p, x0, r, th), in_axes=(None, 0, 0, 0))))
        self._grad = compiled(problem, ("falsify-grad", method), lambda: jax.jit(
            lambda p, x0, r, th: method.scenario_value_and_grad(pr, p, x0, r, th)))
        self.dtype = dtype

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

    def _record(self, u: np.ndarray, cost: float, status: int) -> None:
        self.us.append(np.array(u, float))
        self.costs.append(cost)
        self.statuses.append(status)
        if not cost <= self.best:  # the running largest cost (for progress)
            self.best = cost

    @property
    def failed(self) -> np.ndarray:
        """Which evaluations failed (from their statuses)."""
        return np.asarray(self.statuses, int) != OK

    @property
    def left(self) -> int:
        return self.budget - len(self.costs)

    def costs_of(self, us: np.ndarray) -> None:
        """The costs of the points ``us`` (n, d), at most what the budget has left."""
        us = us[: max(self.left, 0)]
        if not len(us):
            return
        scen = [self.scenario(self.values(u)) for u in us]
        x0, r, th = (jnp.asarray(np.stack(a), self.dtype) for a in zip(*scen))
        res = self._cost(self.p, x0, r, th)
        for u, c, s in zip(us, np.asarray(res.cost, float), np.asarray(res.status)):
            self._record(u, float(c), int(s))
        if self.progress is not None:
            self.progress()

    def sample(self, rng: np.random.Generator, n: int, chunk: int) -> None:
        """The costs of ``n`` uniform samples of the box from ``rng`` (at most what the budget has left),
        drawn and simulated ``chunk`` at a time: the numbers drawn at once, without allocating them all."""
        n = min(n, max(self.left, 0))
        for start in range(0, n, chunk):
            self.costs_of(rng.random((min(chunk, n - start), len(self.names))))

    def cost_and_grad(self, u: np.ndarray, cap: int) -> tuple[float, np.ndarray]:
        """``(J, dJ/du)`` at ``u``; :class:`_Spent` when ``cap`` evaluations have been made (or the
        budget is gone) or when the scenario fails."""
        if len(self.costs) >= min(cap, self.budget):
            raise _Spent
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        values = self.values(u)
        x0, r, th = self.scenario(values)
        g = self._grad(self.p, *(jnp.asarray(a, self.dtype) for a in (x0, r, th)))
        cost, failed = float(g.cost), int(g.status) != OK
        self._record(u, cost, int(g.status))
        if self.progress is not None:
            self.progress()
        if failed or not math.isfinite(cost):
            raise _Spent
        gx, gr, gt = (np.asarray(a, float) for a in (g.x0, g.r, g.theta))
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
        return cost, dv * self.width


def _space(problem: Problem, ranges: Mapping[str, Sequence[float]] | ValidationSettings | SearchSpace) -> SearchSpace:
    """The search space of ``ranges``: a space as given, a validation model's (``validation.ranges``), or a table's."""
    if isinstance(ranges, SearchSpace):
        return ranges
    # a plant-parameter bound outside the plant's is a ValidationError of the space itself, named by its key path
    return ranges.space(problem) if isinstance(ranges, ValidationSettings) else SearchSpace.of(problem, ranges, "falsify.ranges")


def _check(budget: Any, seed: Any, starts: Any, chunk: Any = CHUNK) -> None:
    require(isinstance(budget, int) and not isinstance(budget, bool) and budget >= 1, ValidationError, "falsify",
            "budget", "must be a positive integer", budget)
    require(isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0, ValidationError, "falsify", "seed",
            "must be an integer >= 0", seed)
    require(isinstance(starts, int) and not isinstance(starts, bool) and starts >= 1, ValidationError, "falsify",
            "starts", "must be a positive integer", starts)
    require(isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1, ValidationError, "falsify",
            "chunk", "must be a positive integer", chunk)


def falsify(problem: Problem, p: Any, *, ranges: Mapping[str, Sequence[float]] | ValidationSettings | SearchSpace, budget: int,
            seed: int = 0, method: AbstractGradientMethod | None = None, starts: int = 4,
            replay: Callable[[Mapping[str, float], Problem], str] | None = None,
            n_worst: int = 10, on_evaluation: Callable[[int, float], None] | None = None, chunk: int = CHUNK) -> Falsification:
    """Search ``ranges`` for the scenarios of largest cost (failures first) with the adjoint's
    scenario gradient (module docstring).

    Arguments:
        problem, p: the closed loop and its policy parameters.
        ranges: the :class:`ctpg.signoff.space.SearchSpace`, or name -> ``(low, high)`` (or a
            :class:`ctpg.signoff.montecarlo.ValidationSettings`): scenario labels, plant parameters,
            state and reference entries, as ``ctpg validate``.
        budget: the most single-scenario evaluations (a cost with its gradient is one, a cost alone too).
        seed: the generator of the initial samples.
        method: the gradient method (default :class:`ctpg.solve.gradients.Interpolating`).
        starts: how many local searches, from the best distinct samples.
        replay: ``replay(point, problem) -> str``, how a worst scenario is named for replay (the
            command-line tool's ``ctpg simulate`` line, :class:`ctpg.cli.replay.Replay`); ``point``
            holds every scenario label at the value the search used.
        n_worst: the length of the worst list.
        on_evaluation: ``(evaluations so far, best cost)`` after each batch of samples and each single
            evaluation (progress; a ``KeyboardInterrupt`` it raises stops the search as Ctrl-C does).
        chunk: uniform samples drawn and simulated at a time.

    Returns:
        :class:`Falsification`.

    Raises:
        ValidationError: a bad budget, seed, chunk or range, an unknown name, a budget whose records
            would not fit in memory (:func:`check_budget`).
        SearchInterrupted: Ctrl-C; its ``result`` is the search so far.
    """
    import scipy.optimize

    _check(budget, seed, starts, chunk)
    space = _space(problem, ranges)
    names = list(space.names)
    check_budget(budget, len(names))
    ev = _Evaluator(problem, p, space, method or Interpolating(), budget)
    k = 0
    try:
        ev.progress = lambda: _progress(ev, on_evaluation)
        n_init = min(budget, max(starts, budget // 4))
        rng = np.random.default_rng(seed)
        ev.sample(rng, n_init, chunk)
        visited: list[np.ndarray] = []  # where local searches started and ended
        while ev.left > 0:
            u0 = _next_start(ev, visited)
            if u0 is None:  # every good sample is used: more samples, from the same generator
                ev.sample(rng, min(ev.left, n_init), chunk)
                continue
            cap = len(ev.costs) + max(ev.left // max(starts - k, 1), 1)
            best: list[np.ndarray] = [u0]

            def fun(u: np.ndarray, cap: int = cap, best: list[np.ndarray] = best) -> tuple[float, np.ndarray]:
                c, g = ev.cost_and_grad(u, cap)
                best[0] = np.clip(np.asarray(u, float), 0.0, 1.0)
                return -c, -g

            try:
                scipy.optimize.minimize(fun, u0, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(names),
                                        options={"maxfun": 10 * budget, "maxiter": 10 * budget, "ftol": 1e-12, "gtol": 1e-10})
            except _Spent:
                pass
            visited += [u0, best[0]]
            k += 1
    except KeyboardInterrupt:
        raise SearchInterrupted(_result(ev, "adjoint", budget, seed, replay, n_worst, k, interrupted=True)) from None
    return _result(ev, "adjoint", budget, seed, replay, n_worst, k)


def _next_start(ev: _Evaluator, visited: Sequence[np.ndarray]) -> np.ndarray | None:
    """The best evaluated scenario that did not fail and lies a tenth of the box from every start
    and end point of the local searches so far."""
    failed = ev.failed
    for i in np.argsort(-np.asarray(ev.costs), kind="stable"):
        if not failed[i] and all(np.max(np.abs(ev.us[i] - v)) > 0.1 for v in visited):
            return ev.us[i]
    return None


def sample_search(problem: Problem, p: Any, *, ranges: Mapping[str, Sequence[float]] | ValidationSettings | SearchSpace,
                  budget: int, seed: int = 0, method: AbstractGradientMethod | None = None,
                  replay: Callable[[Mapping[str, float], Problem], str] | None = None,
                  n_worst: int = 10, chunk: int = CHUNK, on_evaluation: Callable[[int, float], None] | None = None) -> Falsification:
    """Monte-Carlo search at the same budget: ``budget`` uniform samples of ``ranges`` with the
    generator ``seed``, costs only (the baseline :func:`falsify` is compared with), drawn and simulated
    ``chunk`` at a time. Ctrl-C raises :class:`SearchInterrupted` with the samples done."""
    _check(budget, seed, 1, chunk)
    space = _space(problem, ranges)
    check_budget(budget, len(space.names))
    ev = _Evaluator(problem, p, space, method or Interpolating(), budget)
    try:
        ev.progress = lambda: _progress(ev, on_evaluation)
        ev.sample(np.random.default_rng(seed), budget, chunk)
    except KeyboardInterrupt:
        raise SearchInterrupted(_result(ev, "sampling", budget, seed, replay, n_worst, 0, interrupted=True)) from None
    return _result(ev, "sampling", budget, seed, replay, n_worst, 0)


def _progress(ev: _Evaluator, cb: Callable[[int, float], None] | None) -> None:
    if cb is not None and ev.costs:
        cb(len(ev.costs), ev.best)


def _result(ev: _Evaluator, search: str, budget: int, seed: int, replay: Callable[[Mapping[str, float], Problem], str] | None, n_worst: int,
            starts: int, interrupted: bool = False) -> Falsification:
    n = min(len(ev.us), len(ev.costs), len(ev.statuses))  # an interrupt may land between a record's three lists
    del ev.us[n:], ev.costs[n:], ev.statuses[n:]
    costs, failed = np.asarray(ev.costs, float), ev.failed
    bounds = dict(ev.space.bounds)
    us = np.asarray(ev.us, float).reshape(len(costs), len(bounds))
    rank = np.lexsort((-np.where(np.isfinite(costs), costs, np.inf), ~failed))  # failures first, then by cost
    worst: list[dict[str, Any]] = []
    kept: list[np.ndarray] = []
    for i in rank:
        if len(worst) >= n_worst:
            break
        if any(np.max(np.abs(us[i] - u)) < 1e-3 for u in kept):
            continue  # the same scenario again (a local search converging)
        kept.append(us[i])
        values = ev.values(us[i])
        worst.append({"values": values, "cost": float(costs[i]), "status": Status(ev.statuses[i]).message,
                      "replay": replay(ev.space.full_point(values), ev.space.problem) if replay is not None else None})
    trace = np.maximum.accumulate(np.where(np.isfinite(costs), costs, np.inf)) if len(costs) else np.zeros(0)
    points = {k: us[:, j] * ev.width[j] + ev.lo[j] for j, k in enumerate(ev.names)}
    return Falsification(search, bounds, budget, seed, len(costs), worst, trace, costs, failed, points, starts, interrupted)
