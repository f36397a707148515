"""Configuration: typed sections read from TOML (``tomllib``), the problem factory, and
the translation from names to the library's objects.

A config names its problem (``[experiment] problem``): a built-in name (``missile``,
``pendulum``) or a factory, ``package.module:function`` or ``path/to/file.py:function``.
The factory is called with the free-form ``[problem]`` table as keyword arguments (and
``seed``, when it takes one) and returns a :class:`ctpg.model.problem.Problem`. The other
sections are the same for every problem: ``[solver]`` (overrides of the problem's solver
settings; keys left out keep the problem's), ``[gradient]``, ``[adam]``, ``[bfgs]``,
``[output]``.

A built-in problem ships named presets (*cases*, TOML files in its package's ``configs/``,
listed by :mod:`ctpg.runs.registry`; the missile has the paper's ``base``, ``unscaled`` and
``discrete``); ``--config FILE`` is merged over the case's file, so it only needs the keys it changes.

This is the only place where names become objects (``"Tsit5"`` -> ``diffrax.Tsit5()``,
``"interpolating"`` -> :class:`ctpg.solve.gradients.Interpolating`). The rules on values live
in those objects; this layer only re-words their errors with the config key
(``solver.rtol: must be > 0, got -0.001``) and refuses unknown sections, keys and wrong
types as :class:`ConfigError`.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import inspect
import json
import math
import os
import sys
import tomllib
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ctpg.model.checks import ConfigError, coerce, field_names, reworded, section_from_dict
from ctpg.model.system import System
from ctpg.optimise.constrained import AugmentedLagrangian
from ctpg.optimise.phases import BFGS, Adam
from ctpg.runs import registry
from ctpg.runs.registry import BUILTIN, DEFAULT
from ctpg.runs.sources import user_line
from ctpg.signoff.mining import Mining
from ctpg.solve import gradients


# --------------------------------------------------------------- systems by name
def resolve_system(spec: str) -> System:
    """The system ``spec`` names: a built-in name (:data:`ctpg.runs.registry.NAMES`, its module imported
    on first use), or ``package.module:NAME`` / ``path/to/file.py:NAME`` where ``NAME`` is a
    :class:`ctpg.System` or a plain factory function (a system with nothing but its factory)."""
    if spec in BUILTIN:
        return registry.system(spec)
    if ":" not in spec:
        raise ConfigError(
            f"experiment.problem: {spec!r} is neither a built-in problem ({', '.join(BUILTIN)}) "
            "nor a factory 'package.module:function' or 'path/to/file.py:function'"
        )
    where, _, name = spec.rpartition(":")
    if where.endswith(".py"):
        path = Path(where)
        if not path.is_file():
            raise ConfigError(f"experiment.problem: file not found: {where}")
        mod_name = f"ctpg_user_problem_{abs(hash(str(path.resolve())))}"
        module = sys.modules.get(mod_name)
        if module is None:
            loader_spec = importlib.util.spec_from_file_location(mod_name, path)
            module = importlib.util.module_from_spec(loader_spec)  # type: ignore[arg-type]
            sys.modules[mod_name] = module
            folder = str(path.resolve().parent)  # so the file can import modules beside it, as a script can
            if folder not in sys.path:
                sys.path.insert(0, folder)
            try:
                loader_spec.loader.exec_module(module)  # type: ignore[union-attr]
            except Exception as exc:
                del sys.modules[mod_name]
                if isinstance(exc, ImportError):
                    raise ConfigError(f"experiment.problem: {path} could not import: {exc}") from None
                raise
    else:
        if os.getcwd() not in sys.path and "" not in sys.path:
            sys.path.append(os.getcwd())  # a module in the current folder, as `python -m` would find it
        try:
            module = importlib.import_module(where)
        except ImportError as exc:
            raise ConfigError(f"experiment.problem: cannot import {where!r}: {exc}") from None
    obj = getattr(module, name, None)
    if isinstance(obj, System):
        return obj
    if not callable(obj):
        raise ConfigError(f"experiment.problem: {where} has no function {name!r}")
    return System(factory=obj, name=spec)


def factory_files(spec: str) -> list[Path]:
    """The file of the system ``spec``'s factory (part of a run's fingerprint), if it has one."""
    try:
        f = inspect.getsourcefile(resolve_system(spec).factory)
    except TypeError:
        return []
    return [Path(f)] if f else []


def resolve_factory(spec: str) -> Callable[..., Any]:
    """The problem factory of the system ``spec`` (:func:`resolve_system`)."""
    return resolve_system(spec).factory


def call_factory(factory: Callable[..., Any], table: Mapping[str, Any], seed: int) -> Any:
    """``factory(**table)`` (plus ``seed=``, when it takes one), its argument errors as config errors."""
    from ctpg.model.problem import Problem

    kwargs = dict(table)
    params = inspect.signature(factory).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    if not takes_any:
        unknown = sorted(set(kwargs) - set(params))
        if unknown:
            known = ", ".join(k for k in params if k != "seed") or "nothing"
            raise ConfigError(f"unknown config key(s) {', '.join('problem.' + k for k in unknown)}; "
                              f"the problem's factory {factory.__name__} takes: {known}")
    if "seed" not in kwargs and ("seed" in params or takes_any):
        kwargs["seed"] = seed
    try:
        hints = typing.get_type_hints(factory)
    except Exception:  # an annotation that does not resolve: nothing to check against
        hints = {}
    for key, value in kwargs.items():  # a plainly typed argument gets the value it says (hidden = 2.5 for an int is refused)
        if hints.get(key) in (int, float, bool, str):
            kwargs[key] = coerce(f"problem.{key}", value, hints[key])
    try:
        problem = factory(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        where = user_line(exc)  # the user's file and line, which the one-line error would otherwise lose
        text = reworded(exc, "problem") or f"problem: {type(exc).__name__}: {exc}"
        raise ConfigError(text + (f" (at {where})" if where else "")) from None
    if not isinstance(problem, Problem):
        raise ConfigError(f"the problem's factory {factory.__name__} returned {type(problem).__name__}, not a ctpg.Problem")
    return problem


# ------------------------------------------------------------------- sections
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

    name: str | None = None  # a diffrax adaptive solver class, e.g. "Tsit5"
    t_final: float | None = None
    rtol: float | None = None
    atol: float | None = None
    dt0: float | None = None
    save_dt: float | None = None
    max_steps: int | None = None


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
    table is checked when the problem is built (:func:`build`)."""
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
            built[sname] = section_from_dict(hints[sname], sdata, sname)
    cfg = ExperimentConfig(**built)
    _choice("experiment.dtype", cfg.experiment.dtype, ("float64", "float32"))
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


#: The keys of a ``[[requirements]]`` table, by kind (``at`` and the common ones for both).
REQUIREMENT_KEYS = {
    "margins": ("gm_db", "pm_deg", "skew", "channel", "stability_margin"),
    "poles": ("max_real", "min_damping", "max_frequency"),
}
_COMMON_REQUIREMENT_KEYS = ("kind", "at", "hard", "weight", "name")


def requirement_tables(data: Any) -> tuple[dict[str, Any], ...]:
    """``[[requirements]]`` tables checked for their shape: each a table with ``kind = "margins"`` or
    ``"poles"``, the kind's keys (numbers; ``hard`` a boolean, ``name`` a string) and ``at``, a table
    of grid axes for the system's operating points. The values themselves are checked by the
    requirement objects when the problem is built (:func:`build_problem`)."""
    if not isinstance(data, list) or not all(isinstance(t, Mapping) for t in data):
        raise ConfigError("requirements: must be [[requirements]] tables (an array of tables), "
                          f"got {type(data).__name__}")
    out = []
    for i, table in enumerate(data):
        where = f"requirements[{i}]"
        kind = table.get("kind")
        if kind not in REQUIREMENT_KEYS:
            raise ConfigError(f"{where}.kind: must be one of {', '.join(map(repr, REQUIREMENT_KEYS))}, got {kind!r}")
        known = (*_COMMON_REQUIREMENT_KEYS, *REQUIREMENT_KEYS[kind])
        unknown = sorted(set(table) - set(known))
        if unknown:
            raise ConfigError(f"unknown config key(s) {', '.join(f'{where}.{k}' for k in unknown)}; a {kind} requirement "
                              f"takes: {', '.join(known)}")
        for key, value in table.items():
            if key in ("hard",):
                coerce(f"{where}.{key}", value, bool)
            elif key in ("name",):
                coerce(f"{where}.{key}", value, str)
            elif key == "channel":
                coerce(f"{where}.{key}", value, int)
            elif key != "kind" and key != "at":
                coerce(f"{where}.{key}", value, float)
        at = table.get("at")
        if not isinstance(at, Mapping):
            raise ConfigError(f"{where}.at: must be a table of operating-point grid axes, e.g. "
                              f"at = {{ alpha_deg = [0.0, 2.0] }}, got {at!r}")
        out.append({k: (dict(v) if isinstance(v, Mapping) else v) for k, v in table.items()})
    return tuple(out)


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


def _choice(key: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{key}: must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``base``: tables recursively, other values replaced."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def read_toml_text(text: str, source: str = "config") -> dict[str, Any]:
    """TOML text as a dict; :class:`ConfigError` naming ``source`` when it does not parse."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config file {path} is a directory, not a TOML file")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (TOML is UTF-8 text)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def case_dict(problem: str, case: str | None = None) -> dict[str, Any]:
    """The shipped TOML of a built-in problem's case, as a dict (non-default cases are
    differences to the default case's file); ``{}`` for a factory problem."""
    entry = BUILTIN.get(problem)
    if entry is None:
        if case:
            raise ConfigError(f"--case {case}: {problem} is not a built-in problem and has no cases")
        where, sep, name = problem.rpartition(":")
        if where.endswith(".py"):  # a file: recorded absolute, so a resumed run finds it from anywhere
            problem = f"{Path(where).resolve()}{sep}{name}"
        return {"experiment": {"problem": problem, "case": ""}}
    case = case or entry.default_case
    if case not in entry.cases:
        raise ConfigError(f"unknown case {case!r} of {problem}; known: {', '.join(entry.cases)}")

    def read(name: str) -> dict[str, Any]:
        return read_toml_text(entry.config_text(f"{name}.toml"), f"case {name}")

    data = read(entry.default_case) if case == entry.default_case else merge(read(entry.default_case), read(case))
    return merge(data, {"experiment": {"problem": problem, "case": case}})


def schedule_dict(problem: str, schedule: str | None) -> dict[str, Any]:
    """A built-in problem's shipped optimiser schedule (``None``: its default) as a dict to merge
    over a case; ``{}`` for a problem that ships none when ``schedule`` is None."""
    entry = BUILTIN.get(problem)
    schedules = entry.schedules if entry is not None else ()
    if schedule is None:
        if not schedules:
            return {}
        schedule = schedules[0]
    if schedule not in schedules:
        raise ConfigError(f"--schedule {schedule}: unknown schedule of {problem}; "
                          f"known: {', '.join(schedules) or 'none (it ships no schedules)'}")
    text = entry.config_text("schedules", f"{schedule}.toml")  # type: ignore[union-attr]
    return merge(read_toml_text(text, f"schedule {schedule}"), {"experiment": {"schedule": schedule}})


def load(problem: str = DEFAULT, case: str | None = None, path: str | Path | None = None,
         schedule: str | None = None, ignore: tuple[str, ...] = ("validation",)) -> ExperimentConfig:
    """The problem's (case's) shipped config, its optimiser ``schedule`` (None: the default one)
    merged over it, and the file at ``path`` (if any) merged over both.

    The file's ``experiment.case`` is used when ``case`` is None; a file naming another case
    than an explicit ``case``, or another problem, is refused. Sections named in ``ignore``
    belong to another reader and are skipped: by default ``[validation]`` (the uncertainty model
    of ``ctpg validate``, :mod:`ctpg.signoff.montecarlo`), so one file can serve training and validation."""
    user = {k: v for k, v in read_toml(path).items() if k not in ignore} if path is not None else {}
    exp = user.get("experiment", {}) if isinstance(user.get("experiment"), Mapping) else {}
    if "problem" in exp and exp["problem"] != problem and exp["problem"] != case_dict(problem)["experiment"]["problem"]:
        raise ConfigError(f"{path}: experiment.problem = {exp['problem']!r}, but the problem given is {problem!r}")
    for key, given in (("case", case), ("schedule", schedule)):
        if key in exp and given is not None and exp[key] != given:
            raise ConfigError(f"{path}: experiment.{key} = {exp[key]!r}, but the {key} given is {given!r}")
    case = exp.get("case") if case is None else case  # the file's, when none was given
    schedule = exp.get("schedule") or None if schedule is None else schedule
    data = merge(case_dict(problem, case or None), schedule_dict(problem, schedule))
    data = merge(data, {k: v for k, v in user.items() if k != "experiment"})
    data = merge(data, {"experiment": {k: v for k, v in exp.items() if k not in ("problem", "case", "schedule")}})  # explicit wins
    return from_dict(data)


def to_toml(cfg: ExperimentConfig) -> str:
    """TOML text of a resolved config (the run directory keeps it); ``None`` values are left out."""

    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, float):
            return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf") if not math.isnan(v) else "nan"
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        if isinstance(v, Mapping):
            return "{" + ", ".join(f"{k} = {fmt(x)}" for k, x in v.items()) + "}"
        return str(v)

    def table(name: str, sec: Mapping[str, Any], lines: list[str]) -> None:
        plain = {k: v for k, v in sec.items() if v is not None and not isinstance(v, Mapping)}
        lines.append(f"[{name}]")
        lines += [f"{k} = {fmt(v)}" for k, v in plain.items()]
        lines.append("")
        for k, v in sec.items():
            if isinstance(v, Mapping):
                table(f"{name}.{k}", v, lines)

    lines: list[str] = []
    for sname, sec in cfg.to_dict().items():
        if sname == "requirements":
            for t in sec:
                lines.append("[[requirements]]")
                lines += [f"{k} = {fmt(v)}" for k, v in t.items()]
                lines.append("")
            continue
        table(sname, sec, lines)
    return "\n".join(lines)


def read_grid(path: str | Path, cls: type[ValueError] = ConfigError) -> dict[str, Any]:
    """A ``--grid`` file: JSON or TOML mapping axis name -> list of values (checked by :func:`check_axes` later).
    Raises ``cls`` for an unreadable file or one that is not a mapping, FileNotFoundError for a missing one."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"grid file not found: {path}")
    try:
        if path.suffix == ".toml":
            data = tomllib.loads(path.read_text())
        else:
            data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise cls(f"{path}: not a readable {'TOML' if path.suffix == '.toml' else 'JSON'} file ({exc})") from None
    if not isinstance(data, dict):
        raise cls(f"{path}: expected a mapping of input name -> list of values, got {type(data).__name__}")
    return data


# ------------------------------------------------------------- names -> objects
#: The gradient methods by their config names (``[gradient] method``, ``--method``).
METHODS: dict[str, type] = {cls.name: cls for cls in (gradients.Interpolating, gradients.Quadrature, gradients.Backsolve,
                                                      gradients.Direct, gradients.Euler)}
METHOD_NAMES = tuple(METHODS)


def method_class(name: str) -> type:
    if name not in METHODS:
        raise ConfigError(f"gradient.method: unknown method {name!r}; known: {', '.join(METHODS)}")
    return METHODS[name]


def gradient_method(cfg: ExperimentConfig, name: str | None = None) -> Any:
    """The gradient method object ``name`` (default: the config's) with its ``[gradient]`` options."""
    name = name or cfg.gradient.method
    cls = method_class(name)
    options, rename = {}, {}
    if name == "euler":
        options, rename = {"dt": cfg.gradient.euler_dt}, {"dt": "euler_dt"}
    elif name == "interpolating":
        options = {"grid": cfg.gradient.grid}
    try:
        return cls(**options)
    except ValueError as exc:
        raise ConfigError(reworded(exc, "gradient", rename) or f"gradient: {exc}") from None


def solver_object(name: str) -> Any:
    """``diffrax.NAME()`` for an adaptive solver's class name."""
    import diffrax as dfx

    cls = getattr(dfx, name, None)
    if not (isinstance(cls, type) and issubclass(cls, dfx.AbstractAdaptiveSolver)):
        raise ConfigError(f"solver.name: unknown diffrax adaptive solver {name!r} (e.g. Tsit5, Dopri5, Dopri8)")
    return cls()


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
