"""What the optimiser reads and records: an evaluation, a history record, the resumable state,
the result and the stop reasons (:class:`StopReason`, like diffrax's ``RESULTS``)."""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np


class StopReason(enum.Enum):
    """Why a phase (or the run) stopped, with its message (the value, written to ``summary.json``),
    as diffrax's ``RESULTS`` carries its messages."""

    ITERATION_CAP = "iteration cap"
    GRADIENT_TOLERANCE = "gradient tolerance"
    COST_STAGNATION = "cost stagnation"
    LINE_SEARCH_FAILED = "line search failed"
    TARGET_REACHED = "target J reached"
    STOPPED_BY_CALLBACK = "stopped by callback"
    #: every scenario failed at the starting point: there is no gradient to follow
    ALL_FAILED = "all scenarios failed at the initial point"
    #: Ctrl-C (or SIGTERM) stopped the run at its last committed iterate (a run's result, never a phase's stop)
    INTERRUPTED = "interrupted"

    @property
    def message(self) -> str:
        """The reason in words, as ``summary.json`` and the progress line write it."""
        return self.value


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """Ensemble cost and gradient at one parameter vector, on the host."""

    J: float
    grad: np.ndarray
    n_failed: int = 0
    fwd_steps: int = 0
    bwd_steps: int = 0
    #: True when ``J`` and ``grad`` are the mean over a minibatch of scenarios, not the whole ensemble.
    batch: bool = False
    #: What the history records beside ``J`` (with requirements: ``cost``, the ensemble cost alone, and
    #: per requirement ``<name>_worst`` and ``<name>_violations``; :mod:`ctpg.optimise.constrained`).
    extra: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def grad_norm(self) -> float:
        return float(np.linalg.norm(self.grad))

    def __setstate__(self, state: dict[str, Any]) -> None:  # a checkpoint of an older ctpg has no extra
        object.__setattr__(self, "__dict__", {"extra": {}, **state})


@dataclasses.dataclass(frozen=True)
class Record:
    """One history entry: the iterate reached at ``iteration`` and how it was reached."""

    iteration: int
    phase: str
    J: float
    grad_norm: float
    n_failed: int
    wall_s: float
    iter_s: float
    evals: int
    fwd_steps: int
    bwd_steps: int
    #: Cost-and-gradient evaluations since the run started, this iteration's (``evals``,
    #: line-search trials and backtracks included) counted in.
    evaluations: int = 0
    #: The evaluation's :attr:`Evaluation.extra` (history columns after the fixed ones).
    extra: dict[str, float] = dataclasses.field(default_factory=dict)

    def __setstate__(self, state: dict[str, Any]) -> None:  # a checkpoint of an older ctpg has no extra
        object.__setattr__(self, "__dict__", {"extra": {}, **state})


@dataclasses.dataclass
class TrainState:
    """Everything needed to continue an optimisation exactly (picklable)."""

    p: np.ndarray
    ev: Evaluation | None = None
    phase_index: int = 0
    phase_iteration: int = 0
    phase_state: dict[str, Any] | None = None
    iteration: int = 0
    history: list[Record] = dataclasses.field(default_factory=list)
    best_p: np.ndarray | None = None
    best_J: float = float("inf")
    best_failed: int = 1 << 30
    elapsed_s: float = 0.0
    #: ``(phase name, reason)`` of every phase that ended (``"init"`` for a target met at the start).
    stops: list[tuple[str, StopReason]] = dataclasses.field(default_factory=list)
    done: bool = False
    #: ``(phase_index, phase_iteration, phase_state)`` of the last phase that ended at its
    #: iteration cap, so that a finished run can be extended exactly (more iterations of it).
    capped: tuple[int, int, Any] | None = None
    #: The names of the phases the run was started with (a resume must give the same).
    phase_names: tuple[str, ...] | None = None
    #: Cost-and-gradient evaluations so far (all phases, trials included).
    evaluations: int = 0
    #: The augmented-Lagrangian state with hard requirements (:class:`ctpg.optimise.constrained.Multipliers`).
    multipliers: Any = None
    #: ``(failed scenarios, requirements violated, cost)`` of the best iterate (the order it is chosen by).
    best_rank: tuple[int, bool, float] | None = None
    #: The iteration of the best iterate (``best_p``).
    best_iteration: int | None = None
    #: Scenario mining: the rows added to the ensemble so far (:mod:`ctpg.optimise.mining`) and the rounds done.
    mined: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    mining_round: int = 0
    #: What each mining search cost: ``{"round", "evaluations" (single-scenario simulations, as
    #: :attr:`ctpg.optimise.mining.AbstractMining.evaluations` states them), "wall_s"}`` per round done.
    mining_cost: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    #: What the feasibility phase before the rounds did (:meth:`ctpg.optimise.constrained.RequirementsEvaluator.restore`), if it ran.
    restoration: dict[str, Any] | None = None


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """The end of a run, after optimistix's ``Solution``: the parameters reached, why the run ended
    (:attr:`result`), its statistics (:attr:`stats`) and the state to continue it from.

    Attributes:
        params_best: the best iterate (fewest failed scenarios, then met requirements, then the
            lowest cost).
        params_final: the last committed iterate.
        J_best, J_final: their costs, without penalty terms.
        result: why the run ended: the last phase's :class:`StopReason`, or
            ``StopReason.INTERRUPTED`` after Ctrl-C (``StopReason.STOPPED_BY_CALLBACK`` when a
            callback stopped it).
        history: one :class:`Record` per committed iterate, the initial point first.
        stops: ``(phase name, reason)`` of every phase that ended.
        stats: ``iterations`` (committed, in all), ``new_iterations`` (by this call; 0: a resumed
            run with nothing left to do), ``evaluations`` (cost-and-gradient evaluations, line-search
            trials included), ``wall_s`` (optimiser time, compilation excluded).
        state: the :class:`TrainState` to continue from (``minimise(..., state=result.state)``).
    """

    params_final: np.ndarray
    params_best: np.ndarray
    J_final: float
    J_best: float
    history: list[Record]
    stops: list[tuple[str, StopReason]]
    result: StopReason
    state: TrainState
    stats: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def interrupted(self) -> bool:
        """Whether Ctrl-C stopped the run (``result is StopReason.INTERRUPTED``)."""
        return self.result is StopReason.INTERRUPTED

    @property
    def ran(self) -> bool:
        """Whether this call committed any iterate."""
        return self.stats.get("new_iterations", 0) > 0

    @property
    def stop_reasons(self) -> list[str]:
        """The stops as text, ``"phase: reason"`` (as ``summary.json`` writes them)."""
        return stop_texts(self.stops)


def stop_texts(stops: list[tuple[str, StopReason]]) -> list[str]:
    """``[(phase, reason), ...]`` as ``["phase: reason text", ...]``."""
    return [f"{name}: {reason.value}" for name, reason in stops]
