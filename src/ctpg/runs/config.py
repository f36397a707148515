"""Configuration: what a config names, made into the library's objects (:func:`build`).

A config is typed sections read from TOML; its job is split over four modules, and this one
re-exports their names, so ``from ctpg.runs.config import X`` finds each of them:

- :mod:`ctpg.runs.schema`: the sections (:class:`ExperimentConfig`), :func:`from_dict` and the
  ``[[requirements]]`` tables, what a config may hold;
- :mod:`ctpg.runs.files`: TOML read and written, the shipped cases and schedules, a user's file
  merged over them (:func:`load`; a resolved config, a run's ``config.toml``, is read as it is),
  ``--grid`` files;
- :mod:`ctpg.runs.factories`: the system ``[experiment] problem`` names and its factory, called with
  the ``[problem]`` table;
- :mod:`ctpg.runs.methods`: the gradient methods by their config names.

This is where names become objects (``"Tsit5"`` -> ``diffrax.Tsit5()``, by
:func:`ctpg.runs.schema.solver_object`, which :func:`from_dict` also calls so that an unknown, IMEX
or SDE solver is refused when the config is read; ``"interpolating"`` ->
:class:`ctpg.solve.gradients.Interpolating`, ``[[requirements]]`` tables -> requirement objects).
The rules on values live in those objects; this layer only re-words their errors with the config key
(``solver.rtol: must be > 0, got -0.001``) and refuses unknown sections, keys and wrong types as
:class:`ConfigError`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ctpg.errors import ConfigError
from ctpg.model.checks import reworded, section_from_dict
from ctpg.runs.factories import call_factory, factory_files, resolve_factory, resolve_system
from ctpg.runs.files import RUN_RECORDS, case_dict, is_resolved, load, merge, read_grid, read_toml, read_toml_text, schedule_dict, to_toml
from ctpg.runs.methods import METHOD_NAMES, METHODS, gradient_method, method_class
from ctpg.runs.registry import BUILTIN, DEFAULT
from ctpg.runs.schema import (
    REQUIREMENT_KEYS,
    RESOLVED,
    ExperimentConfig,
    ExperimentSection,
    GradientSection,
    OutputSection,
    SolverSection,
    TrainingSection,
    from_dict,
    requirement_tables,
    solver_object,
)

__all__ = [
    "BUILTIN", "DEFAULT", "METHODS", "METHOD_NAMES", "REQUIREMENT_KEYS", "RESOLVED", "RUN_RECORDS", "Built", "ConfigError",
    "ExperimentConfig", "ExperimentSection", "GradientSection", "OutputSection", "SolverSection", "TrainingSection",
    "build", "build_problem", "build_requirements", "call_factory", "case_dict", "check_dtype", "factory_files", "from_dict",
    "gradient_method", "is_resolved", "load", "merge", "method_class", "read_grid", "read_toml", "read_toml_text",
    "requirement_tables", "resolve_factory", "resolve_system", "schedule_dict", "section_from_dict", "set_dtype",
    "solver_object", "to_toml",
]


@dataclasses.dataclass
class Built:
    """What a config stands for: the problem, the gradient method and the optimiser phases."""

    problem: Any
    method: Any
    phases: list[Any]
    constraints: Any = None
    mining: Any = None


def set_dtype(dtype: str) -> None:
    """Select float64 or float32 for everything built afterwards (JAX's ``jax_enable_x64``): the
    application's choice, made once at its start (the command-line tool does it from the config);
    building a problem never changes it (:func:`ctpg.model.precision.set_dtype`)."""
    from ctpg.model.precision import set_dtype as select

    select(dtype)


def check_dtype(dtype: str) -> None:
    """Raise :class:`ConfigError` when JAX does not compute in ``dtype`` (saying how to make it)."""
    import jax

    have = "float64" if jax.config.jax_enable_x64 else "float32"
    if dtype != have:
        raise ConfigError(f"experiment.dtype: the config asks for {dtype}, but JAX computes in {have}; call "
                          f"jax.config.update(\"jax_enable_x64\", {dtype == 'float64'}) (or ctpg.runs.config.set_dtype("
                          f"{dtype!r})) before building the problem")


def build_requirements(cfg: ExperimentConfig, problem: Any) -> tuple[Any, ...]:
    """The config's requirement objects, each at the system's operating points on its ``at`` grid,
    trimmed at the problem's initial parameters (a trim that depends on ``p`` only through
    controller states the frozen loop does not depend on, as the missile's integrator, needs no
    re-trim; see ``docs/requirements.md``). Errors name the table and key."""
    if not cfg.requirements:
        return ()
    from ctpg.model.requirements import Margins, Poles, RequirementError
    from ctpg.signoff.operating_points import operating_points

    system = resolve_system(cfg.experiment.problem)
    out = []
    for i, table in enumerate(cfg.requirements):
        where = f"requirements[{i}]"
        try:
            pts = operating_points(system, problem, problem.p0, table["at"])
        except ValueError as exc:
            raise ConfigError(f"{where}.at: {exc}") from None
        bad = np.nonzero(~np.asarray(pts.converged, bool))[0]
        if bad.size:
            raise ConfigError(f"{where}.at: the trim did not converge at {bad.size} of {len(pts)} points (e.g. "
                              + ", ".join(f"{k}={v[bad[0]]:g}" for k, v in pts.coords.items()) + "); choose other points")
        kw = {k: v for k, v in table.items() if k not in ("kind", "at")}
        if "channel" not in kw and table["kind"] == "margins":
            kw["channel"] = int(pts.channel)
        try:
            out.append(Margins(at=pts, **kw) if table["kind"] == "margins" else Poles(at=pts, **kw))
        except (RequirementError, TypeError) as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return tuple(out)


def build_problem(cfg: ExperimentConfig) -> Any:
    """The config's problem: the factory's, with the ``[solver]`` overrides applied. JAX must already
    compute in the config's dtype (:func:`check_dtype`; :func:`set_dtype` selects it)."""
    from ctpg.model.problem import ProblemError

    check_dtype(cfg.experiment.dtype)
    problem = call_factory(resolve_factory(cfg.experiment.problem), cfg.problem, cfg.experiment.seed)
    so = cfg.solver
    changes = {k: getattr(so, k) for k in ("rtol", "atol", "dt0", "save_dt", "max_steps") if getattr(so, k) is not None}
    if so.name is not None:
        changes["solver"] = solver_object(so.name)
    try:
        solver = dataclasses.replace(problem.solver, **changes) if changes else problem.solver
        t_span = problem.t_span if so.t_final is None else (problem.t_span[0], so.t_final)
        problem = problem.with_(solver=solver, t_span=t_span) if (changes or so.t_final is not None) else problem
    except ProblemError as exc:
        msg = reworded(exc, "solver", {"solver": "name"})
        if msg is None and "t_span" in str(exc):
            msg = f"solver.t_final: must be > the start time {problem.t_span[0]}, got {so.t_final!r}"
        raise ConfigError(msg or f"solver: {exc}") from None
    if cfg.requirements:
        try:
            problem = problem.with_(requirements=(*problem.requirements, *build_requirements(cfg, problem)))
        except ProblemError as exc:
            raise ConfigError(str(exc)) from None
    return problem


def build(cfg: ExperimentConfig, *, method: str | None = None) -> Built:
    """Problem, gradient method and optimiser phases for a config."""
    problem = build_problem(cfg)
    phases = [cfg.adam, cfg.bfgs]  # always both: a checkpoint knows its phase by position (0 iterations: skipped)
    mining = cfg.mining if cfg.mining.rounds > 0 else None
    if mining is not None and not mining.ranges:  # the system's uncertainty model, else the varying training labels
        from ctpg.signoff.montecarlo import ValidationSettings, default_settings

        base = resolve_system(cfg.experiment.problem).validation
        settings = default_settings(problem) if base is None else section_from_dict(ValidationSettings, base, "validation")
        mining = dataclasses.replace(mining, ranges={k: list(v) for k, v in settings.ranges.items()})
    return Built(problem, gradient_method(cfg, method), phases, cfg.constraints, mining)
