"""A problem's factory: the :class:`ctpg.System` that ``[experiment] problem`` names, imported, and its
factory called with the config's ``[problem]`` table.

``problem`` is a built-in name (:data:`ctpg.runs.registry.NAMES`, its module imported on first use), or
``package.module:NAME`` / ``path/to/file.py:NAME`` where ``NAME`` is a :class:`ctpg.System` or a plain
factory function. The factory is called with the ``[problem]`` table as keyword arguments (and
``seed``, when it takes one) and returns a :class:`ctpg.model.problem.Problem`; its argument errors
become :class:`ctpg.errors.ConfigError` naming the ``problem.`` key (and the user's line).
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import sys
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from ctpg.errors import ConfigError
from ctpg.model.checks import coerce, reworded
from ctpg.model.system import System
from ctpg.runs import registry
from ctpg.runs.registry import BUILTIN
from ctpg.runs.sources import user_line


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
