"""Experiment configuration: typed sections read from TOML (``tomllib``) and validated.

A config is a set of sections (:class:`ExperimentConfig`). The package ships one
TOML file per paper case (``configs/base.toml``, ``unscaled.toml``,
``discrete.toml``); a user file given with ``--config`` is merged over the case's
file, so it only needs the keys it changes. Unknown sections or keys, wrong types
and impossible values are refused with a :class:`ConfigError` naming the key, e.g.
``solver.rtol: must be > 0, got -0.001``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from ctpg.training import BFGS, Adam

CASES = ("base", "unscaled", "discrete")


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type, or impossible."""


def _one_of(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name}: must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")


def _positive(name: str, v: float) -> None:
    if not (math.isfinite(v) and v > 0):
        raise ConfigError(f"{name}: must be > 0, got {v!r}")


@dataclasses.dataclass(frozen=True)
class ExperimentSection:
    problem: str = "missile"
    case: str = "base"
    seed: int = 0
    dtype: str = "float64"

    def check(self) -> None:
        _one_of("experiment.problem", self.problem, ("missile",))
        _one_of("experiment.case", self.case, CASES)
        _one_of("experiment.dtype", self.dtype, ("float64", "float32"))


@dataclasses.dataclass(frozen=True)
class PolicySection:
    widths: list[int] = dataclasses.field(default_factory=lambda: [3, 10, 10, 3])
    activations: list[str] = dataclasses.field(default_factory=lambda: ["tanh", "tanh", "linear"])
    scaling: bool = True
    k_lb: list[float] = dataclasses.field(default_factory=lambda: [1e-3, 1e-3, 1e-3])
    k_ub: list[float] = dataclasses.field(default_factory=lambda: [4.0, 0.2, 2.0])
    input_scale: list[float] = dataclasses.field(default_factory=lambda: [math.pi / 6, 4.0, 11000.0])
    init: str = "glorot"

    def check(self) -> None:
        if len(self.widths) < 2 or min(self.widths) < 1:
            raise ConfigError(f"policy.widths: need at least two positive sizes, got {self.widths}")
        if self.widths[0] != 3 or self.widths[-1] != 3:
            raise ConfigError(f"policy.widths: the missile policy maps 3 inputs to 3 gains, got {self.widths}")
        if len(self.activations) != len(self.widths) - 1:
            raise ConfigError(
                f"policy.activations: need {len(self.widths) - 1} entries for widths {self.widths}, got {len(self.activations)}"
            )
        if len(self.k_lb) != 3 or len(self.k_ub) != 3:
            raise ConfigError("policy.k_lb / policy.k_ub: need 3 entries (K_A, K_I, K_R)")
        for i, (lo, hi) in enumerate(zip(self.k_lb, self.k_ub)):
            if not lo < hi:
                raise ConfigError(f"policy.k_lb[{i}] >= policy.k_ub[{i}] ({lo} >= {hi}): bounds must satisfy K_lb < K_ub")
        if len(self.input_scale) != 3 or any(not s > 0 for s in self.input_scale):
            raise ConfigError(f"policy.input_scale: need 3 positive maxima (alpha, M, h), got {self.input_scale}")
        _one_of("policy.init", self.init, ("glorot", "zeros"))


@dataclasses.dataclass(frozen=True)
class ScenariosSection:
    h0: list[float] = dataclasses.field(default_factory=lambda: [5000.0, 6000.0, 7000.0, 8000.0])
    V0: list[float] = dataclasses.field(default_factory=lambda: [700.0, 800.0, 900.0])
    az_cmd: list[float] = dataclasses.field(default_factory=lambda: [float(a) for a in range(-100, 101, 25)])

    def check(self) -> None:
        for name in ("h0", "V0", "az_cmd"):
            if len(getattr(self, name)) == 0:
                raise ConfigError(f"scenarios.{name}: the grid axis is empty")
        if any(v <= 0 for v in self.V0):
            raise ConfigError(f"scenarios.V0: speeds must be positive, got {self.V0}")


@dataclasses.dataclass(frozen=True)
class CostSection:
    regulariser: float = 1e-4
    failure_cost: float = 0.0  # 0: the problem module's documented default
    failure_gradient: str = "zero"  # or "partial" (see ctpg.problem.Problem)

    def check(self) -> None:
        _one_of("cost.failure_gradient", self.failure_gradient, ("zero", "partial"))
        if not (math.isfinite(self.regulariser) and self.regulariser >= 0):
            raise ConfigError(f"cost.regulariser: must be >= 0, got {self.regulariser!r}")
        if not (math.isfinite(self.failure_cost) and self.failure_cost >= 0):
            raise ConfigError(f"cost.failure_cost: must be >= 0 (0 = default), got {self.failure_cost!r}")


@dataclasses.dataclass(frozen=True)
class SolverSection:
    name: str = "Tsit5"
    t_final: float = 3.0
    rtol: float = 1e-3
    atol: float = 1e-6
    save_dt: float = 0.01
    max_steps: int = 4096

    def check(self) -> None:
        for key in ("t_final", "rtol", "atol", "save_dt"):
            _positive(f"solver.{key}", getattr(self, key))
        if self.max_steps < 1:
            raise ConfigError(f"solver.max_steps: must be >= 1, got {self.max_steps}")
        import diffrax

        if not isinstance(getattr(diffrax, self.name, None), type):
            raise ConfigError(f"solver.name: unknown diffrax solver {self.name!r}")


@dataclasses.dataclass(frozen=True)
class GradientSection:
    method: str = "interpolating"
    euler_dt: float = 1e-3
    grid: str = "forward"  # interpolating's backward steps: "forward" (on the forward grid) or "adaptive"

    def check(self) -> None:
        from ctpg.gradients import METHODS

        if self.method not in METHODS:
            raise ConfigError(f"gradient.method: unknown method {self.method!r}; known: {', '.join(METHODS)}")
        _positive("gradient.euler_dt", self.euler_dt)
        _one_of("gradient.grid", self.grid, ("forward", "adaptive"))


@dataclasses.dataclass(frozen=True)
class OutputSection:
    checkpoint_every: int = 50

    def check(self) -> None:
        if not 1 <= self.checkpoint_every <= 50:
            raise ConfigError(f"output.checkpoint_every: must be in 1..50, got {self.checkpoint_every}")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    experiment: ExperimentSection = ExperimentSection()
    policy: PolicySection = PolicySection()
    scenarios: ScenariosSection = ScenariosSection()
    cost: CostSection = CostSection()
    solver: SolverSection = SolverSection()
    gradient: GradientSection = GradientSection()
    adam: Adam = Adam()  # the optimiser phases are their own config sections
    bfgs: BFGS = BFGS()
    output: OutputSection = OutputSection()

    def check(self) -> "ExperimentConfig":
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            if hasattr(section, "check"):
                section.check()  # (Adam and BFGS check themselves when built)
        return self

    def to_dict(self) -> dict[str, dict[str, Any]]:
        d = dataclasses.asdict(self)
        for phase in ("adam", "bfgs"):
            d[phase].pop("name")  # a phase's name is not configurable
        return d

    def replace(self, **sections: Mapping[str, Any]) -> "ExperimentConfig":
        """A copy with some keys changed, e.g. ``replace(adam={"iterations": 5})``; validated."""
        return from_dict(merge(self.to_dict(), {k: dict(v) for k, v in sections.items()}))


def _coerce(path: str, value: Any, hint: Any) -> Any:
    """Check ``value`` against a field type (int, float, bool, str, list[...])."""
    origin = typing.get_origin(hint)
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__} {value!r}")
        return [_coerce(f"{path}[{i}]", v, item) for i, v in enumerate(value)]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {hint!r} at {path}")  # pragma: no cover


def from_dict(data: Mapping[str, Any]) -> ExperimentConfig:
    """Build and validate a config; unknown sections/keys and wrong types are errors."""
    sections = {f.name: f for f in dataclasses.fields(ExperimentConfig)}
    built = {}
    for sname, sdata in data.items():
        if sname not in sections:
            raise ConfigError(f"unknown config section [{sname}]; known: {', '.join(sections)}")
        if not isinstance(sdata, Mapping):
            raise ConfigError(f"[{sname}] must be a table")
        cls = typing.get_type_hints(ExperimentConfig)[sname]
        hints = typing.get_type_hints(cls)
        keys = {f.name for f in dataclasses.fields(cls)} - ({"name"} if cls in (Adam, BFGS) else set())
        values = {}
        for key, value in sdata.items():
            if key not in keys:
                raise ConfigError(f"unknown config key {sname}.{key}; known in [{sname}]: {', '.join(sorted(keys))}")
            values[key] = _coerce(f"{sname}.{key}", value, hints[key])
        try:
            built[sname] = cls(**values)
        except ValueError as exc:  # the optimiser phases validate in __post_init__
            raise ConfigError(str(exc)) from None
    return ExperimentConfig(**built).check()


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``base`` one level deep (sections, then keys)."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = {**out[k], **v}
        else:
            out[k] = v
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def case_dict(case: str) -> dict[str, Any]:
    """The shipped TOML of a paper case, as a dict (the non-base cases are differences to base)."""
    if case not in CASES:
        raise ConfigError(f"unknown case {case!r}; known: {', '.join(CASES)}")

    def read(name: str) -> dict[str, Any]:
        return tomllib.loads(resources.files("ctpg").joinpath("configs", f"{name}.toml").read_text())

    return read("base") if case == "base" else merge(read("base"), read(case))


def load(case: str = "base", path: str | Path | None = None) -> ExperimentConfig:
    """The case's shipped config with the file at ``path`` (if any) merged over it."""
    data = case_dict(case)
    if path is not None:
        user = read_toml(path)
        data = merge(data, user)
        user_case = user.get("experiment", {}).get("case") if isinstance(user.get("experiment"), Mapping) else None
        if user_case is not None and user_case != case:
            data = merge(case_dict(user_case), user)
    return from_dict(data)


def to_toml(cfg: ExperimentConfig) -> str:
    """TOML text of a resolved config (the run directory keeps it)."""

    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, float):
            return repr(v)
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return str(v)

    lines = []
    for sname, sec in cfg.to_dict().items():
        lines.append(f"[{sname}]")
        lines += [f"{k} = {fmt(v)}" for k, v in sec.items()]
        lines.append("")
    return "\n".join(lines)

