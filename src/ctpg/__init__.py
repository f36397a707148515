"""ctpg: tune structured feedback controllers with continuous-time policy gradients.

Implements Cho & Shin, "Optimisation of Structured Neural Controller Based on
Continuous-Time Policy Gradient" (L4DC 2022): the interpolating adjoint
(Algorithm 1) and structured policy optimisation (Algorithm 2).

The flat public API, re-exported from the layers (as diffrax re-exports its private modules);
imports point down the layers only: :mod:`ctpg.model` (what a user writes) <
:mod:`ctpg.solve` (one scenario and the ensemble) < :mod:`ctpg.optimise` (Algorithm 2, pure) <
:mod:`ctpg.signoff` (computation for sign-off) < :mod:`ctpg.reporting` (figures, reports) <
:mod:`ctpg.runs` (run directories, config, built-in systems) < :mod:`ctpg.cli`; the plants in
:mod:`ctpg.systems` use model, solve and signoff only. ``import ctpg`` loads the first three
alone: no plotting, progress bar, file or command-line module. The run-directory names
(:func:`load_run`, :class:`Run`, :class:`RunError`) load :mod:`ctpg.runs` when first used, and
:func:`falsify`, :func:`sample_search`, :class:`Falsification` load :mod:`ctpg.signoff.falsify`.
"""

import os as _os

from ctpg.model import _signals as _signals  # first, before JAX: notes SIGINT from here on (see that module)

# XLA's C++ logging is noisy on CPU (e.g. "algebraic simplifier" notices); keep it quiet
# unless the user asked otherwise.
_os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import sys as _sys
from collections.abc import Callable as _Callable
from collections.abc import Sequence as _Sequence
from pathlib import Path as _Path
from typing import Any as _Any

from ctpg.model.points import OperatingPoints
from ctpg.model.policies import MLP, Bounded, Constant, Linear, Normalised
from ctpg.model.precision import set_dtype
from ctpg.model.problem import (
    Cost,
    FunctionPlant,
    L2Regulariser,
    PlantParameters,
    Problem,
    ProblemError,
    SolverSettings,
    StateBounds,
)
from ctpg.model.requirements import Margins, Poles
from ctpg.model.scenarios import Scenarios
from ctpg.model.signals import SignalNames, Surface, Tracking
from ctpg.model.structures import LPV, PID, CompositeAdaptive, FunctionStructure, OpenLoop, StaticFeedback
from ctpg.model.system import System
from ctpg.optimise.constrained import AugmentedLagrangian
from ctpg.optimise.driver import ensemble_evaluator, minimise
from ctpg.optimise.phases import BFGS, AbstractPhase, Adam
from ctpg.optimise.records import Evaluation, Record, StopReason, TrainResult, TrainState
from ctpg.optimise.tune import AbstractObserver
from ctpg.optimise.tune import tune as _tune
from ctpg.solve.ensemble import Ensemble, EnsembleResult, ParameterError
from ctpg.solve.forward import ScenarioResult
from ctpg.solve.gradients import (
    AbstractGradientMethod,
    Backsolve,
    Direct,
    Euler,
    GradientMethod,
    Interpolating,
    Quadrature,
    scenario_cost,
)
from ctpg.solve.results import STATUS_NAMES, Status

__version__ = "0.1.0"

#: Names served by :mod:`ctpg.runs.recorder`, loaded on first use (``import ctpg`` stays light).
_LAZY = {"Run": "ctpg.runs.recorder", "RunError": "ctpg.runs.recorder", "load_run": "ctpg.runs.recorder",
         "falsify": "ctpg.signoff.falsify", "sample_search": "ctpg.signoff.falsify", "Falsification": "ctpg.signoff.falsify"}


def __getattr__(name: str) -> _Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ctpg' has no attribute {name!r}")


def tune(
    problem: Problem,
    *,
    method: AbstractGradientMethod | None = None,
    phases: _Sequence[AbstractPhase] = (Adam(), BFGS()),
    run_dir: "str | _Path | None" = None,
    callback: "_Callable[[Record, TrainState], bool | None] | None" = None,
    resume: bool = False,
    progress: bool | None = None,
    checkpoint_every: int = 50,
    figures: bool = True,
    p0: _Any = None,
    summary_extra: "dict[str, _Any] | None" = None,
    log: "_Callable[[str], None]" = lambda s: print(s, file=_sys.stderr),
    target_J: float | None = None,
    accept_changes: bool = False,
    constraints: "AugmentedLagrangian | None" = None,
    mining: _Any = None,
) -> TrainResult:
    """Tune the policy of ``problem`` (paper, Algorithm 2) and, with ``run_dir``, record the run.

    The optimisation is :func:`ctpg.optimise.tune.tune`, which does no I/O; with ``run_dir`` a
    :class:`ctpg.runs.recorder.RunRecorder` writes the run directory as the run goes
    (:func:`ctpg.runs.recorder.tune_in`). Without ``run_dir`` nothing is written and, unless
    ``progress=True``, no progress or plotting module is imported.

    Arguments:
        problem: the structured controller optimisation problem.
        method: the gradient method object (default ``Interpolating()``, Algorithm 1).
        phases: the optimiser phases in order (default ``(Adam(), BFGS())``, the paper's
            Table 2 settings); a phase with ``iterations = 0`` takes no step. A resumed run
            must be given the same phases (their iteration caps may change).
        run_dir: folder for the run's files (created); ``None`` writes nothing. In a
            multi-process run (:mod:`ctpg.solve.distributed`) every process calls :func:`tune` alike;
            only process 0 writes ``run_dir``, shows progress and logs.
        callback: ``callback(record, state)`` after every iterate; returning True stops
            the run cleanly (a later ``resume=True`` continues it).
        resume: continue the run in ``run_dir`` from its checkpoint. The problem must be the one
            the run was started with (its description, the plant's and structure's fields, the
            user's source files, the cost at the checkpointed parameters), else :class:`RunError`
            (``ResumeMismatch``) names what changed.
        progress: show the compile messages and a progress bar (iteration, phase, J, gradient
            norm, s/it, failures); default: with a ``run_dir`` only.
        checkpoint_every: iterations between checkpoints (1 to 50); one is also written at the end.
        figures: draw the run's figures into ``run_dir/figures`` at the end.
        p0: starting parameters (default ``problem.p0``, the policy's own).
        summary_extra: entries added to ``summary.json`` (e.g. the config's case).
        log: where one-line messages go (default: standard error).
        target_J: stop at the first iterate with ``J <= target_J`` and no failed scenario;
            ``summary.json`` then records ``evaluations_to_target`` and ``time_to_target_s``.
        accept_changes: resume even though the problem changed; the change is recorded in
            ``problem.json`` and ``summary.json`` (``accepted_changes``).
        constraints: how the problem's hard requirements (``Problem(requirements=...)``) are
            enforced: :class:`AugmentedLagrangian` (its default when left out).
        mining: scenario mining between rounds of the phases (:class:`ctpg.signoff.mining.Mining`;
            the added scenarios go to ``mined.csv`` in ``run_dir``).

    Returns:
        :class:`ctpg.optimise.records.TrainResult` (``interrupted`` is True after Ctrl-C).

    Raises:
        RunError: ``resume`` without ``run_dir`` or without a usable checkpoint in it, a
            checkpoint of another problem, or a new run into a folder that already holds one.
        ctpg.runs.rundir.RunLockedError: another live process is writing ``run_dir``.
        ValueError: ``checkpoint_every`` outside 1..50, or a resume with other phases than the run's.
        TypeError: a phase that is not a :class:`ctpg.optimise.phases.AbstractPhase`.
    """
    if not 1 <= int(checkpoint_every) <= 50:
        raise ValueError(f"checkpoint_every: must be in 1..50, got {checkpoint_every}")
    if run_dir is not None:
        from ctpg.runs.recorder import tune_in

        return tune_in(problem, run_dir, method=method, phases=phases, callback=callback, resume=resume,
                       progress=True if progress is None else progress, checkpoint_every=checkpoint_every, figures=figures,
                       p0=p0, summary_extra=summary_extra, log=log, target_J=target_J, accept_changes=accept_changes,
                       constraints=constraints, mining=mining)
    if resume:
        from ctpg.runs.recorder import RunError

        raise RunError("resume=True needs the run_dir of the run to continue")
    observers: list[AbstractObserver] = []
    if progress:
        from ctpg.reporting.progress import ConsoleProgress

        observers.append(ConsoleProgress(log))
    return _tune(problem, method=method, phases=phases, callback=callback, p0=p0, target_J=target_J, observers=observers,
                 constraints=constraints, mining=mining)


__all__ = [
    "BFGS",
    "LPV",
    "MLP",
    "PID",
    "STATUS_NAMES",
    "AbstractGradientMethod",
    "AbstractObserver",
    "AbstractPhase",
    "Adam",
    "AugmentedLagrangian",
    "Backsolve",
    "Bounded",
    "CompositeAdaptive",
    "Constant",
    "Cost",
    "Direct",
    "Ensemble",
    "EnsembleResult",
    "Euler",
    "Evaluation",
    "FunctionPlant",
    "FunctionStructure",
    "GradientMethod",
    "Interpolating",
    "L2Regulariser",
    "Linear",
    "Margins",
    "Normalised",
    "OpenLoop",
    "OperatingPoints",
    "ParameterError",
    "PlantParameters",
    "Poles",
    "Problem",
    "ProblemError",
    "Quadrature",
    "Record",
    "Run",
    "RunError",
    "ScenarioResult",
    "Scenarios",
    "SignalNames",
    "SolverSettings",
    "StateBounds",
    "StaticFeedback",
    "Status",
    "StopReason",
    "Surface",
    "System",
    "Tracking",
    "TrainResult",
    "TrainState",
    "ensemble_evaluator",
    "load_run",
    "minimise",
    "scenario_cost",
    "set_dtype",
    "tune",
]
