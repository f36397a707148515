"""Config files: TOML read (:func:`read_toml`) and written (:func:`to_toml`), a built-in problem's shipped
cases and optimiser schedules (:func:`case_dict`, :func:`schedule_dict`), the file a user gives merged
over them (:func:`load`), and ``--grid`` files (:func:`read_grid`).

A built-in problem ships named presets (*cases*, TOML files in its package's ``configs/``, listed by
:mod:`ctpg.runs.registry`; the missile has the paper's ``base``, ``unscaled`` and ``discrete``) and
optimiser schedules; ``--config FILE`` is merged over the case's file, so it only needs the keys it
changes. A resolved config, the one a run directory keeps (``config.toml``, written by :func:`to_toml`
and marked ``[experiment] resolved = true``), holds every setting and is read as it is
(:func:`is_resolved`), so a run's config means the same run after a shipped default changes.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ctpg.errors import ConfigError
from ctpg.model.checks import coerce
from ctpg.runs.registry import BUILTIN, DEFAULT
from ctpg.runs.schema import RESOLVED, ExperimentConfig, from_dict, merge

__all__ = ["RUN_RECORDS", "case_dict", "is_resolved", "load", "merge", "read_grid", "read_toml", "read_toml_text",
           "schedule_dict", "to_toml"]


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


#: The files beside a run directory's ``config.toml`` (any one of them) that make it a run's record.
RUN_RECORDS = ("meta.json", "problem.json", "checkpoint.pkl", "params_best.npy")


def is_resolved(path: str | Path, data: Mapping[str, Any]) -> bool:
    """Whether the config file ``path`` (read as ``data``) is a resolved config, to be read as it is.

    A file marked ``[experiment] resolved = true`` is (:func:`to_toml` writes the mark; ``false`` says it is
    not). A file without the mark is resolved when it is a run directory's ``config.toml``, beside the run's
    other records (:data:`RUN_RECORDS`): a run recorded before the mark existed, whose ``config.toml`` holds
    every key its case had then. Any other file is a user's partial config, merged over the case."""
    exp = data.get("experiment")
    if isinstance(exp, Mapping) and RESOLVED in exp:
        return coerce(f"{path}: experiment.{RESOLVED}", exp[RESOLVED], bool)
    path = Path(path)
    return path.name == "config.toml" and any((path.parent / name).is_file() for name in RUN_RECORDS)


def load(problem: str = DEFAULT, case: str | None = None, path: str | Path | None = None,
         schedule: str | None = None, ignore: tuple[str, ...] = ("validation",)) -> ExperimentConfig:
    """The problem's (case's) shipped config, its optimiser ``schedule`` (None: the default one)
    merged over it, and the file at ``path`` (if any) merged over both.

    A resolved file (:func:`is_resolved`: one :func:`to_toml` wrote, such as a run's ``config.toml``)
    is read as it is instead (:func:`ctpg.runs.schema.from_dict`): it holds every setting of its run,
    so a default of the shipped case or schedule that changed since is not merged in.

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
    if path is not None and is_resolved(path, user):
        return from_dict(user)
    case = exp.get("case") if case is None else case  # the file's, when none was given
    schedule = exp.get("schedule") or None if schedule is None else schedule
    data = merge(case_dict(problem, case or None), schedule_dict(problem, schedule))
    data = merge(data, {k: v for k, v in user.items() if k != "experiment"})
    data = merge(data, {"experiment": {k: v for k, v in exp.items() if k not in ("problem", "case", "schedule")}})  # explicit wins
    return from_dict(data)


def to_toml(cfg: ExperimentConfig) -> str:
    """TOML text of a resolved config (the run directory keeps it), marked ``[experiment] resolved = true``
    so that :func:`load` reads it back as it is; ``None`` values are left out."""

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
        if sname == "experiment":
            sec = {**sec, RESOLVED: True}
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
