"""The gradient methods by their config names (``[gradient] method``, ``--method``): ``"interpolating"`` ->
:class:`ctpg.solve.gradients.Interpolating`, with the ``[gradient]`` section's options.

The rules on the options live in the method objects; this module only re-words their errors with the
config key (``gradient.euler_dt: must be > 0, got -1.0``). The schema (:func:`ctpg.runs.schema.from_dict`)
builds the method once to check the section, so this sits below it.
"""

from __future__ import annotations

from typing import Any

from ctpg.errors import ConfigError
from ctpg.model.checks import reworded
from ctpg.solve import gradients

#: The gradient methods by their config names (``[gradient] method``, ``--method``).
METHODS: dict[str, type] = {cls.name: cls for cls in (gradients.Interpolating, gradients.Quadrature, gradients.Backsolve,
                                                      gradients.Direct, gradients.Euler)}
METHOD_NAMES = tuple(METHODS)


def method_class(name: str) -> type:
    if name not in METHODS:
        raise ConfigError(f"gradient.method: unknown method {name!r}; known: {', '.join(METHODS)}")
    return METHODS[name]


def gradient_method(cfg: Any, name: str | None = None) -> Any:
    """The gradient method object ``name`` (default: the config's) with the ``[gradient]`` options of
    ``cfg``, a :class:`ctpg.runs.schema.ExperimentConfig`."""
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
