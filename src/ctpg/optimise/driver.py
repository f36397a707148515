"""The driver a phase works with (:meth:`ctpg.optimise.phases.AbstractPhase.run`): it holds the
:class:`ctpg.optimise.records.TrainState`, counts the evaluations, and commits each iterate (its
timing, its :class:`ctpg.optimise.records.Record`, the best iterate so far, the callback and the
stopping target). :func:`ctpg.optimise.minimise.minimise` makes one per run.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ctpg.optimise.records import Evaluation, Record, TrainState

Callback = Callable[[Record, TrainState], bool | None]


class Driver:
    """What a phase works with (:meth:`ctpg.optimise.phases.AbstractPhase.run`): the state, evaluations
    (counted) and the commit of an iterate (timing, record, best iterate, callback, target)."""

    def __init__(self, evaluate: Callable[[np.ndarray], Evaluation], state: TrainState, callback: Callback | None,
                 target_J: float | None = None):
        self._evaluate = evaluate
        self.state = state
        self.callback = callback
        self.target_J = target_J
        self.reached = False
        self.evals = 0
        self._t_start = time.perf_counter() - state.elapsed_s
        self._t_iter = time.perf_counter()
        #: the ensemble size, when the evaluator can evaluate minibatches (``evaluate(p, subset)``)
        self.n_scenarios: int | None = getattr(evaluate, "n_scenarios", None)

    def evaluate(self, p: np.ndarray, subset: np.ndarray | None = None) -> Evaluation:
        """The evaluation at ``p``: of the whole ensemble, or of the scenarios ``subset``."""
        self.evals += 1
        self.state.evaluations += 1
        p = np.asarray(p, dtype=float)
        ev = self._evaluate(p) if subset is None else self._evaluate(p, subset)
        if not np.isfinite(ev.J) or not np.all(np.isfinite(ev.grad)):
            # The library never returns these; guard user-supplied evaluators.
            ev = dataclasses.replace(ev, J=float("inf"), grad=np.zeros_like(ev.grad))
        return ev

    def record(self, phase: str, p: np.ndarray, ev: Evaluation, phase_state: dict[str, Any] | None = None) -> bool:
        """Commit iterate ``p`` with its phase state; True when the callback asks to stop."""
        st = self.state
        if phase_state is not None:
            st.phase_state = phase_state
            st.phase_iteration += 1
        st.p, st.ev = np.array(p, dtype=float), ev
        now = time.perf_counter()
        st.elapsed_s = now - self._t_start
        rec = Record(
            iteration=st.iteration,
            phase=phase,
            J=ev.J,
            grad_norm=ev.grad_norm,
            n_failed=ev.n_failed,
            wall_s=st.elapsed_s,
            iter_s=now - self._t_iter,
            evals=self.evals,
            fwd_steps=ev.fwd_steps,
            bwd_steps=ev.bwd_steps,
            evaluations=st.evaluations,
            extra={**ev.extra, **_mining_columns(phase, st)},
        )
        self._t_iter, self.evals = now, 0
        st.history.append(rec)
        st.iteration += 1
        rank = (ev.n_failed, float(ev.extra.get("infeasible", 0.0)) > 0, float(ev.extra.get("cost", ev.J)))
        best = st.best_rank if st.best_rank is not None else (st.best_failed, False, st.best_J)
        if not ev.batch and rank < best:  # fewest failures, then met requirements, then the lowest cost
            st.best_p, st.best_J, st.best_failed, st.best_rank = st.p.copy(), rank[2], ev.n_failed, rank
            st.best_iteration = rec.iteration
        stop = bool(self.callback(rec, st)) if self.callback is not None else False
        if self.target_J is not None and not ev.batch and ev.n_failed == 0 and not rank[1] and rank[2] <= self.target_J:
            self.reached = True
        return stop or self.reached


def _mining_columns(phase: str, state: TrainState) -> dict[str, float]:
    """The history columns of a mining round's first iterate (its ``init``): the single-scenario
    evaluations and the seconds the mining searches spent so far (``TrainState.mining_cost``)."""
    spent = getattr(state, "mining_cost", None)
    if phase != "init" or not spent:
        return {}
    return {"mining_evaluations": float(sum(c["evaluations"] for c in spent)), "mining_s": float(sum(c["wall_s"] for c in spent))}

