"""ctpg's errors: one family, each naming what a user gave wrongly.

Every error that ctpg raises for bad input derives from :class:`CtpgError`, as python-control's
errors live together in ``control/exception.py``. The command-line tool turns a
:class:`CtpgError` (and a file fault, :class:`OSError`) into one line naming the key, value or
file, with exit status 2; any other exception is a bug in ctpg and keeps its traceback.

The input errors also derive from :class:`ValueError` (and :class:`RunLockedError` from
:class:`RuntimeError`), so ``except ValueError`` around a library call keeps working.

This module imports nothing from ctpg: it sits below :mod:`ctpg.model`, and every layer may
raise from it. Each error is also importable from the module that raises it
(``ctpg.model.problem.ProblemError`` is ``ctpg.errors.ProblemError``).
"""

from __future__ import annotations


class CtpgError(Exception):
    """The base of every error ctpg raises for bad input or a refused request."""


class ConfigError(CtpgError, ValueError):
    """A configuration value is unknown, of the wrong type, or impossible; the message names the key."""


class UsageError(CtpgError, ValueError):
    """A request refused as a whole: flags or arguments that do not go together, a file of the wrong kind."""


# --------------------------------------------------------------- model
class ProblemError(CtpgError, ValueError):
    """A problem definition is inconsistent; the message names the piece."""


class ScenarioError(CtpgError, ValueError):
    """Bad scenario definition; the message names the offending variable."""


class PolicyError(CtpgError, ValueError):
    """Bad policy definition (bounds, widths, activations)."""


class StructureError(CtpgError, ValueError):
    """A structure's definition is inconsistent (sizes, masks, matrices); the message names the field."""


class SignalError(CtpgError, ValueError):
    """Signal names that do not fit the problem (wrong count, duplicates, unknown name)."""


class RequirementError(CtpgError, ValueError):
    """A requirement that cannot be met as stated (a bad bound, points of the wrong size, an unknown channel)."""


class AnalysisError(CtpgError, ValueError):
    """Bad input to the analysis (a point of the wrong size, an unknown channel, no operating points, a bad grid)."""


class SystemDefinitionError(CtpgError, ValueError):
    """A system's description is inconsistent (a default case it does not list, say)."""


# --------------------------------------------------------------- solve and optimise
class ParameterError(CtpgError, ValueError):
    """A parameter vector of the wrong shape, with non-finite entries, or a file that holds none."""


class DistributedError(CtpgError, ValueError):
    """A bad multi-process launch: incomplete or malformed options, or a runtime that cannot start."""


class OptimiserError(CtpgError, ValueError):
    """An optimisation that cannot start as asked: no start point, other phases than the run's, a bad target."""


# --------------------------------------------------------------- sign-off and reporting
class ValidationError(CtpgError, ValueError):
    """A bad uncertainty model or validation request; the message names the offending entry."""


class ExportError(CtpgError, ValueError):
    """A policy that cannot be written out, a bad grid, a problem without scheduling variables."""


class FigureError(CtpgError, ValueError):
    """A figure that cannot be drawn from what it was given (no curves, a policy with one input for a surface)."""


# --------------------------------------------------------------- runs
class RunError(CtpgError, ValueError):
    """A run directory is missing, holds another problem's run, or cannot be read."""


class ResumeMismatch(RunError):
    """A resume with a problem other than the one the run was started with (another description, or
    another cost at the checkpointed parameters)."""


class CheckpointError(CtpgError, ValueError):
    """No usable checkpoint: missing, truncated, corrupt, or not a ctpg optimiser state."""


class RunLockedError(CtpgError, RuntimeError):
    """Another live process is writing the run directory."""


__all__ = [
    "AnalysisError",
    "CheckpointError",
    "ConfigError",
    "CtpgError",
    "DistributedError",
    "ExportError",
    "FigureError",
    "OptimiserError",
    "ParameterError",
    "PolicyError",
    "ProblemError",
    "RequirementError",
    "ResumeMismatch",
    "RunError",
    "RunLockedError",
    "ScenarioError",
    "SignalError",
    "StructureError",
    "SystemDefinitionError",
    "UsageError",
    "ValidationError",
]
