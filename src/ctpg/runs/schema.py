"""What a config may hold: its typed sections (:class:`ExperimentConfig`), how a plain table becomes
one (:func:`from_dict`: unknown sections and keys, wrong types and unknown names are refused as
:class:`ctpg.errors.ConfigError`, naming the key), and the shape of its ``[[requirements]]`` tables.

A config names its problem (``[experiment] problem``): a built-in name or a factory (see
:mod:`ctpg.runs.factories`); the free-form ``[problem]`` table is the factory's keyword arguments and
is checked when the problem is built. The other sections are the same for every problem:
``[solver]`` (overrides of the problem's solver settings; keys left out keep the problem's),
``[gradient]``, ``[adam]``, ``[bfgs]``, ``[training]``, ``[output]``, ``[constraints]``, ``[mining]``.

Reading and writing TOML files is :mod:`ctpg.runs.files`; turning a config into the library's objects
is :mod:`ctpg.runs.config`.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import typing
from collections.abc import Mapping, Sequence
from typing import Any

from ctpg.errors import ConfigError
from ctpg.model.checks import coerce, field_names, reworded, section_from_dict
from ctpg.model.points import OperatingPoints
from ctpg.model.requirements import Margins, Poles, RequirementError, requirement_names
from ctpg.optimise.constrained import AugmentedLagrangian
from ctpg.optimise.phases import BFGS, Adam
from ctpg.runs.methods import gradient_method
from ctpg.runs.registry import BUILTIN, DEFAULT
from ctpg.signoff.mining import Mining

#: The ``[experiment]`` key that marks a resolved config, one that holds every setting of its run
#: (:func:`ctpg.runs.files.to_toml` writes ``resolved = true``): it is read as it is, not merged over a case.
RESOLVED = "resolved"


@dataclasses.dataclass(frozen=True)
class ExperimentSection:
    problem: str = DEFAULT
    case: str = ""  # a built-in problem's preset ("" for a factory problem)
    schedule: str = ""  # a built-in problem's optimiser schedule ("": its first, or none)
    seed: int = 0
    dtype: str = "float64"


@dataclasses.dataclass(frozen=True)
class SolverSection:
    """Overrides of the problem's :class:`ctpg.model.problem.SolverSettings` and end time (None: keep)."""

    name: str | None = None  # a diffrax adaptive solver class, e.g. "Tsit5" or "Kvaerno5" (solver_object)
    t_final: float | None = None
    rtol: float | None = None
    atol: float | None = None
    dt0: float | None = None
    save_dt: float | None = None
    max_steps: int | None = None


def solver_object(name: str) -> Any:
    """``diffrax.NAME()`` for the name of an adaptive solver a problem can use
    (:func:`ctpg.model.problem.supported_solvers`); any other name is refused as ``solver.name``,
    listing the supported ones (an IMEX or SDE solver by the rule of
    :class:`ctpg.model.problem.SolverSettings`: a problem gives no split vector field)."""
    import diffrax as dfx

    from ctpg.model.problem import ProblemError, SolverSettings, supported_solvers

    cls = getattr(dfx, name, None)
    solver = None
    if isinstance(cls, type) and issubclass(cls, dfx.AbstractAdaptiveSolver) and not inspect.isabstract(cls):
        try:
            solver = cls()
        except TypeError:  # a wrapper of another solver (HalfSolver)
            pass
    if solver is None:
        raise ConfigError(f"solver.name: unknown diffrax adaptive solver {name!r}; supported: {', '.join(supported_solvers())}")
    try:
        SolverSettings(solver=solver)
    except ProblemError as exc:
        raise ConfigError(reworded(exc, "solver", {"solver": "name"}) or f"solver.name: {exc}") from None
    return solver


@dataclasses.dataclass(frozen=True)
class GradientSection:
    method: str = "interpolating"
    euler_dt: float = 1e-3  # method "euler": the fixed step
    grid: str = "forward"  # method "interpolating": "forward" or "adaptive"


@dataclasses.dataclass(frozen=True)
class TrainingSection:
    """Stopping rules over all phases: ``target_J`` stops the run at the first iterate with
    ``J <= target_J`` and no failed scenario (None: run the phases to their ends).
    ``init_params``: a parameter file or run directory to start from (e.g. a trained design to
    tune further under requirements) instead of the policy's initialisation."""

    target_J: float | None = None
    init_params: str | None = None


@dataclasses.dataclass(frozen=True)
class OutputSection:
    checkpoint_every: int = 50


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    experiment: ExperimentSection = ExperimentSection()
    problem: dict[str, Any] = dataclasses.field(default_factory=dict)  # the factory's keyword arguments
    solver: SolverSection = SolverSection()
    gradient: GradientSection = GradientSection()
    adam: Adam = dataclasses.field(default_factory=Adam)  # the optimiser phases are their own config sections
    bfgs: BFGS = dataclasses.field(default_factory=BFGS)
    training: TrainingSection = TrainingSection()
    output: OutputSection = OutputSection()
    #: ``[constraints]``: how hard requirements are enforced (the augmented Lagrangian's settings)
    constraints: AugmentedLagrangian = dataclasses.field(default_factory=AugmentedLagrangian)
    #: ``[mining]``: scenario mining between rounds of the phases (none without the table)
    mining: Mining = dataclasses.field(default_factory=lambda: Mining(rounds=0))
    #: ``[[requirements]]`` tables (:func:`requirement_tables`), built into requirement objects with the problem
    requirements: tuple[dict[str, Any], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "requirements":
                if v:
                    out[f.name] = [dict(t) for t in v]
                continue
            out[f.name] = dict(v) if isinstance(v, Mapping) else {k: getattr(v, k) for k in field_names(type(v))}
        return out

    def replace(self, **sections: Mapping[str, Any]) -> ExperimentConfig:
        """A copy with some keys changed, e.g. ``replace(adam={"iterations": 5})``; validated."""
        return from_dict(merge(self.to_dict(), {k: dict(v) for k, v in sections.items()}))


def from_dict(data: Mapping[str, Any]) -> ExperimentConfig:
    """Build a config; unknown sections/keys and wrong types are errors. The problem's own
    table is checked when the problem is built (:func:`ctpg.runs.config.build`). ``[experiment] resolved``,
    the mark of a resolved config (:data:`RESOLVED`), is accepted and is not part of the config."""
    names = [f.name for f in dataclasses.fields(ExperimentConfig)]
    hints = typing.get_type_hints(ExperimentConfig)
    built: dict[str, Any] = {}
    for sname, sdata in data.items():
        if sname not in names:
            raise ConfigError(f"unknown config section [{sname}]; known: {', '.join(names)} "
                              f"(a problem's own settings go under [problem], e.g. [problem.{sname}])")
        if sname == "problem":
            built[sname] = coerce("problem", sdata, dict)
        elif sname == "requirements":
            built[sname] = requirement_tables(sdata)
        else:
            if sname == "experiment" and isinstance(sdata, Mapping) and RESOLVED in sdata:  # the mark, not a setting
                coerce(f"experiment.{RESOLVED}", sdata[RESOLVED], bool)
                sdata = {k: v for k, v in sdata.items() if k != RESOLVED}
            built[sname] = section_from_dict(hints[sname], sdata, sname)
    cfg = ExperimentConfig(**built)
    _choice("experiment.dtype", cfg.experiment.dtype, ("float64", "float32"))
    if cfg.solver.name is not None:  # an unknown, IMEX or SDE solver is refused here, not at the first solve
        solver_object(cfg.solver.name)
    entry = BUILTIN.get(cfg.experiment.problem)
    if entry is not None and cfg.experiment.case not in entry.cases:
        raise ConfigError(f"experiment.case: unknown case {cfg.experiment.case!r} of {cfg.experiment.problem}; "
                          f"known: {', '.join(entry.cases)}")
    if entry is None and cfg.experiment.case:
        raise ConfigError(f"experiment.case: {cfg.experiment.problem} is not a built-in problem and has no cases")
    schedules = entry.schedules if entry is not None else ()
    if cfg.experiment.schedule and cfg.experiment.schedule not in schedules:
        raise ConfigError(f"experiment.schedule: unknown schedule {cfg.experiment.schedule!r} of {cfg.experiment.problem}; "
                          f"known: {', '.join(schedules) or 'none (it ships no schedules)'}")
    target = cfg.training.target_J
    if target is not None and not math.isfinite(target):
        raise ConfigError(f"training.target_J: must be a finite number, got {target!r}")
    gradient_method(cfg)  # the gradient section's rules live in the method objects
    return cfg


#: The keys of a frozen-point ``[[requirements]]`` table, by kind (besides ``at`` and the common ones).
FROZEN_REQUIREMENT_KEYS = {
    "margins": ("gm_db", "pm_deg", "skew", "channel", "stability_margin"),
    "poles": ("max_real", "min_damping", "max_frequency"),
}
#: The keys of a time-domain ``[[requirements]]`` table, by kind (besides ``signal`` and the common ones):
#: ``always``/``eventually`` are :class:`ctpg.Always`/:class:`ctpg.Eventually`, the others the step-response
#: helpers of :mod:`ctpg.model.timedomain` of the same name, with the same keywords.
TIME_REQUIREMENT_KEYS = {
    "always": ("upper", "lower", "during"),
    "eventually": ("upper", "lower", "during"),
    "overshoot": ("max_fraction", "floor", "offset", "min_command", "command", "during"),
    "settling": ("after", "band", "floor", "offset", "min_command", "command"),
    "rise": ("by", "fraction", "min_command", "command"),
    "steady_state_error": ("tolerance", "after", "floor", "offset", "min_command", "command"),
    "magnitude": ("max_abs", "during"),
}
#: What each time-domain kind cannot do without (``always``/``eventually``: a bound, checked by the object).
_TIME_REQUIRED = {"overshoot": ("max_fraction",), "settling": ("after",), "rise": ("by",),
                  "steady_state_error": ("tolerance", "after"), "magnitude": ("max_abs",)}
#: The keys of a ``[[requirements]]`` table, by kind: frozen-point and time-domain ones.
REQUIREMENT_KEYS = {**FROZEN_REQUIREMENT_KEYS, **TIME_REQUIREMENT_KEYS}
_COMMON_REQUIREMENT_KEYS = ("kind", "at", "hard", "weight", "name")
_COMMON_TIME_KEYS = ("kind", "signal", "hard", "weight", "name")


def _a(kind: str) -> str:
    """``"a poles"``, ``"an overshoot"``: the kind with its article, for messages."""
    return f"{'an' if kind[0] in 'aeiou' else 'a'} {kind}"


def is_time_kind(kind: str) -> bool:
    """Whether a ``[[requirements]]`` kind is a time-domain one (judged on the simulated scenarios, no ``at``)."""
    return kind in TIME_REQUIREMENT_KEYS


def requirement_tables(data: Any) -> tuple[dict[str, Any], ...]:
    """``[[requirements]]`` tables checked for their shape, each with its ``kind``:

    - frozen-point (``"margins"``, ``"poles"``): the kind's keys (numbers; ``channel`` an integer) and ``at``,
      a table of grid axes for the system's operating points;
    - time-domain (``"always"``, ``"eventually"``, ``"overshoot"``, ``"settling"``, ``"rise"``,
      ``"steady_state_error"``, ``"magnitude"``; :data:`TIME_REQUIREMENT_KEYS`): ``signal``, the name of one
      of the problem's signals (``problem.names``: a state, controller state, output, reference or input,
      e.g. ``"a_z"``), the kind's numbers in the problem's units (not the display units: an angle in rad),
      ``during = [t_a, t_b]`` (two times), ``command`` the index (an integer) or the reference signal's name
      of the reference parameter the response should reach (default: the first). No ``at``: they are
      judged on the simulated scenarios.

    ``hard`` is a boolean, ``weight`` a number, ``name`` a string. The values are checked by the
    requirement objects here, with stand-ins for what only the problem gives (:func:`_check_requirement_values`);
    a signal's and a command's name, and a window against the horizon, when the problem is built
    (:func:`ctpg.runs.config.requirements_from_tables`)."""
    if not isinstance(data, list) or not all(isinstance(t, Mapping) for t in data):
        raise ConfigError("requirements: must be [[requirements]] tables (an array of tables), "
                          f"got {type(data).__name__}")
    out = []
    for i, table in enumerate(data):
        where = f"requirements[{i}]"
        kind = table.get("kind")
        if kind not in REQUIREMENT_KEYS:
            raise ConfigError(f"{where}.kind: must be one of {', '.join(map(repr, REQUIREMENT_KEYS))}, got {kind!r}")
        timed = is_time_kind(kind)
        if timed and "at" in table:
            raise ConfigError(f"{where}.at: {_a(kind)} requirement is judged on the simulated scenarios, not at operating "
                              "points; remove at (select scenarios with min_command, or state a frozen-point requirement "
                              "as kind = \"margins\" or \"poles\")")
        known = (*(_COMMON_TIME_KEYS if timed else _COMMON_REQUIREMENT_KEYS), *REQUIREMENT_KEYS[kind])
        unknown = sorted(set(table) - set(known))
        if unknown:
            raise ConfigError(f"unknown config key(s) {', '.join(f'{where}.{k}' for k in unknown)}; {_a(kind)} requirement "
                              f"takes: {', '.join(known)}")
        for key, value in table.items():
            if key in ("hard",):
                coerce(f"{where}.{key}", value, bool)
            elif key in ("name", "signal"):
                coerce(f"{where}.{key}", value, str)
            elif key == "channel":
                coerce(f"{where}.{key}", value, int)
            elif key == "command":
                if isinstance(value, bool) or not isinstance(value, int | str) or (isinstance(value, int) and value < 0):
                    raise ConfigError(f"{where}.command: must be the index (an integer >= 0) or the name of a reference "
                                      f"parameter, got {value!r}")
            elif key == "during":
                if not (isinstance(value, list) and len(value) == 2):
                    raise ConfigError(f"{where}.during: must be [t_a, t_b], two times, got {value!r}")
                coerce(f"{where}.during", value, list[float])
            elif key != "kind" and key != "at":
                coerce(f"{where}.{key}", value, float)
        if timed:
            if "signal" not in table:
                raise ConfigError(f"{where}.signal: {_a(kind)} requirement needs signal, the name of one of the problem's "
                                  "signals (e.g. signal = \"a_z\"); missing")
        else:
            at = table.get("at")
            if not isinstance(at, Mapping):
                raise ConfigError(f"{where}.at: must be a table of operating-point grid axes, e.g. "
                                  f"at = {{ alpha_deg = [0.0, 2.0] }}, got {at!r}")
        out.append({k: (dict(v) if isinstance(v, Mapping) else list(v) if isinstance(v, list) else v) for k, v in table.items()})
    _check_requirement_values(out)
    return tuple(out)


#: One stand-in operating point: a table's numbers are checked by its requirement object before the
#: system's points are made (a trim can take a compilation), so that a bound no loop can meet, or two
#: that contradict, are refused when the config is read, before anything is computed or written.
_ANY_POINT = OperatingPoints(t=[0.0], s=[[0.0]], r=[[0.0]])


def _any_signal(t: Any, x: Any, x_c: Any, y: Any, u: Any, r: Any) -> Any:
    """The stand-in signal of a time-domain table checked before the problem is built (its name is
    resolved with the problem's signal names, :func:`ctpg.runs.config.requirements_from_tables`)."""
    return x[0]


def requirement_name(tables: Sequence[Mapping[str, Any]], i: int) -> str | None:
    """The ``name`` a table's requirement gets: its own, else, for a time-domain table, its kind, numbered
    when several tables share the kind without a name (``overshoot1``, ``overshoot2``), as
    :func:`ctpg.model.requirements.requirement_names` numbers the frozen kinds (``None``: that rule's)."""
    table = tables[i]
    if "name" in table or not is_time_kind(table["kind"]):
        return table.get("name")
    same = [j for j, t in enumerate(tables) if t["kind"] == table["kind"] and "name" not in t]
    return table["kind"] if len(same) == 1 else f"{table['kind']}{same.index(i) + 1}"


def time_requirement(table: Mapping[str, Any], signal: Any, command: Any = None, name: str | None = None) -> Any:
    """The time-domain requirement object of a checked table (:func:`requirement_tables`): ``signal`` the
    function ``(t, x, x_c, y, u, r) -> value``, ``command`` the function ``(r, theta) -> value`` (``None``: the
    first reference parameter), ``name`` its name (:func:`requirement_name`); ``label`` is the table's
    ``signal``. Raises what the object raises (:class:`ctpg.errors.RequirementError`)."""
    from ctpg.model import timedomain as td

    kind = table["kind"]
    kw = {k: v for k, v in table.items() if k not in ("kind", "signal", "name", "command")}
    if "during" in kw:
        kw["during"] = tuple(kw["during"])
    common = {"name": name, "label": table["signal"]}
    if kind in ("always", "eventually"):
        return (td.Always if kind == "always" else td.Eventually)(signal, **kw, **common)
    if kind == "magnitude":
        return td.magnitude(signal, **kw, **common)
    return getattr(td, kind)(signal, **kw, command=command, **common)


def _check_requirement_values(tables: list[dict[str, Any]]) -> None:
    """The values of ``[[requirements]]`` tables as their objects check them (:mod:`ctpg.model.requirements`,
    :mod:`ctpg.model.timedomain`), re-worded with the table's key (``requirements[0].pm_deg: must lie in (0, 90)
    deg, got 95.0``); a margins table needs ``gm_db`` and ``pm_deg``, a poles table one of its bounds, a time-domain
    table its kind's numbers (``max_fraction`` of an overshoot, ...); no two may share a name."""
    objects = []
    for i, table in enumerate(tables):
        where, kind = f"requirements[{i}]", table["kind"]
        if is_time_kind(kind):
            if kind in ("always", "eventually") and "upper" not in table and "lower" not in table:
                raise ConfigError(f"{where}: {_a(kind)} requirement needs upper or lower (or both); none given")
            need = _TIME_REQUIRED.get(kind, ())
            missing = [k for k in need if k not in table]
            if missing:
                raise ConfigError(f"{where}.{missing[0]}: {_a(kind)} requirement needs {' and '.join(need)}; "
                                  f"{' and '.join(missing)} missing")
            try:
                objects.append(time_requirement(table, _any_signal, None, requirement_name(tables, i)))
            except RequirementError as exc:
                raise ConfigError(reworded(exc, where) or f"{where}: {exc}") from None
            continue
        bounds = [k for k in REQUIREMENT_KEYS[kind] if k in ("gm_db", "pm_deg", "max_real", "min_damping", "max_frequency")]
        missing = [k for k in bounds if k not in table]
        if kind == "margins" and missing:
            raise ConfigError(f"{where}.{missing[0]}: a margins requirement needs gm_db and pm_deg; {' and '.join(missing)} "
                              "missing")
        if kind == "poles" and len(missing) == len(bounds):
            raise ConfigError(f"{where}: a poles requirement needs at least one of {', '.join(bounds)}; none given")
        kw = {k: v for k, v in table.items() if k not in ("kind", "at")}  # (a channel past the plant's inputs: with the plant)
        try:
            objects.append(Margins(at=_ANY_POINT, **kw) if kind == "margins" else Poles(at=_ANY_POINT, **kw))
        except RequirementError as exc:
            raise ConfigError(reworded(exc, where) or f"{where}: {exc}") from None
    try:
        requirement_names(tuple(objects))
    except RequirementError as exc:
        raise ConfigError(str(exc)) from None


def _choice(key: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{key}: must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``base``: tables recursively, other values replaced (:meth:`ExperimentConfig.replace`;
    a user's file over a case, :func:`ctpg.runs.files.load`)."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out
