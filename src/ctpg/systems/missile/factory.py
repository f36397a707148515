"""The missile problem put together (paper, Table 2), and ``from_config``, the factory that the
command-line tool calls with the config's ``[problem]`` tables (plain keyword arguments)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax.numpy as jnp

from ctpg.model.antiwindup import AbstractAntiWindup, BackCalculation
from ctpg.model.checks import require
from ctpg.model.limits import Hard, Smooth
from ctpg.model.policies import MLP, Bounded, Constant, Normalised
from ctpg.model.problem import Cost, Problem, SolverSettings
from ctpg.model.regularisers import L2Regulariser
from ctpg.model.scenarios import Scenarios
from ctpg.model.signals import Surface
from ctpg.model.structures import StructureError
from ctpg.systems.missile import lpv as missile_lpv
from ctpg.systems.missile.autopilot import (
    FEEDFORWARD_POLICY,
    INPUT_SCALE,
    INPUT_SCALES,
    K_LB,
    K_UB,
    PAPER_INPUTS,
    SCHEDULING_VARIABLES,
    WIDTHS,
    ThreeLoopAutopilot,
    check_case,
    make_policy,
    running_cost,
)
from ctpg.systems.missile.plant import ActuatorLimits, MissileConstants, MissilePlant, valid_region
from ctpg.systems.missile.settings import (
    AZ_CMD,
    FAILURE_COST,
    H0,
    MAX_STEPS,
    NAMES,
    POLICY_KINDS,
    REG_WEIGHT,
    T_SPAN,
    V0,
    robust_scenarios,
    scenario_grid,
)


# --------------------------------------------------------------------- problem
def make_problem(
    case: str = "base",
    seed: int = 0,
    init: str = "glorot",
    dtype: jnp.dtype | None = None,
    scenarios: Scenarios | None = None,
    rtol: float = 1e-3,
    atol: float = 1e-6,
    max_steps: int = MAX_STEPS,
    failure_cost: float = FAILURE_COST,
    policy: eqx.Module | None = None,
    constants: MissileConstants = MissileConstants(),  # noqa: B008 (frozen dataclass)
    regulariser: float = REG_WEIGHT,
    failure_gradient: str = "zero",
    feedforward: bool = False,
    limits: ActuatorLimits | None = None,
    anti_windup: AbstractAntiWindup | None = None,
    inputs: tuple[str, ...] = PAPER_INPUTS,
) -> Problem:
    """The paper's missile autopilot problem (Table 2).

    ``case``: ``"base"`` (bounded network), ``"unscaled"`` (no scaling layer) or
    ``"discrete"`` (same problem as ``base``; the fixed-step Euler gradient,
    :class:`ctpg.solve.gradients.Euler`, is chosen separately). ``scenarios`` defaults to
    :func:`scenario_grid`; ``policy`` overrides the network (e.g.
    :func:`fixed_gain_policy`). ``feedforward``: the three-loop autopilot with the command feedforward
    ``K_F`` (:class:`ThreeLoopAutopilot`; the policy then gives four gains). ``limits``: the fin's
    deflection and rate limits (:class:`ctpg.systems.missile.plant.ActuatorLimits`; None: none, the paper's
    plant). ``anti_windup``: the autopilot's integrator anti-windup (:mod:`ctpg.model.antiwindup`; None:
    none, the paper's). ``inputs``: the scheduling variables the policy sees (``ThreeLoopAutopilot.inputs``; a
    ``policy`` must be given for others than the paper's). Solver: Tsit5 on ``[0, 3]`` s, saved every 0.01 s.
    """
    check_case(case)
    structure = ThreeLoopAutopilot(g=constants.g, feedforward=feedforward, anti_windup=anti_windup, inputs=tuple(inputs))
    require(policy is not None or structure.inputs == PAPER_INPUTS, StructureError, "make_problem", "policy",
            f"must be given for the inputs {list(structure.inputs)} (the default network normalises the paper's |alpha|, M, h)")
    if policy is None:
        policy = make_policy(case, seed=seed, init=init, dtype=dtype, **(FEEDFORWARD_POLICY if feedforward else {}))
    return Problem(
        plant=MissilePlant(constants, limits),
        structure=structure,
        policy=policy,
        cost=Cost(running_cost, None, L2Regulariser(regulariser) if regulariser else None),
        scenarios=scenario_grid() if scenarios is None else scenarios,
        t_span=T_SPAN,
        solver=SolverSettings(rtol=rtol, atol=atol, save_dt=0.01, max_steps=max_steps),
        valid=valid_region(),
        failure_cost=failure_cost,
        failure_gradient=failure_gradient,
        names=scheduled_names(structure),
        dtype=dtype,
    )


#: The gain surfaces' range of each scheduling variable (the paper's figure's for ``|alpha|`` and Mach).
SURFACE_RANGES = {**NAMES.surface.ranges, "h": (4000.0, 9000.0), "V": (600.0, 1000.0)}


def scheduled_names(structure: ThreeLoopAutopilot) -> Any:
    """:data:`NAMES` for ``structure``: its gains, its scheduling variables as the policy inputs, and the gain
    surfaces over its first two scheduling variables (the paper's figure for the paper's inputs), the others
    held at their median; none for a schedule on one variable."""
    names = dataclasses.replace(NAMES, K=structure.gain_names(), inputs=structure.inputs)
    if structure.inputs == PAPER_INPUTS:
        return names
    if len(structure.inputs) < 2:
        return dataclasses.replace(names, surface=None)
    axes = structure.inputs[:2]
    return dataclasses.replace(names, surface=Surface(axes, ranges={a: SURFACE_RANGES[a] for a in axes}))


# ----------------------------------------------------------- config factory
#: ``[problem] structure``: the paper's three-loop autopilot, the same with a command feedforward, or LPV.
STRUCTURES = ("three_loop", "three_loop_feedforward", "lpv")


@dataclasses.dataclass(frozen=True)
class PolicySection:
    """``[problem.policy]``: the gain-scheduling network (paper, eq. (14) and Section 4.2).

    ``kind = "constant"`` replaces the network by three constant gains behind the same bounding
    layer, ``K = K_lb + (K_ub - K_lb) sigmoid(z)`` with ``z`` the 3 parameters (zero at the start:
    the middle of the bounds) -- the best fixed-gain autopilot, trained by the same tool on the same
    scenarios, to show what scheduling buys. ``widths``, ``activations``, ``init`` and
    ``input_scale`` are then unused, and ``scaling`` must stay true.
    """

    kind: str = "network"
    widths: list[int] = dataclasses.field(default_factory=lambda: list(WIDTHS))
    activations: list[str] = dataclasses.field(default_factory=lambda: ["tanh", "tanh", "linear"])
    scaling: bool = True
    k_lb: list[float] = dataclasses.field(default_factory=lambda: list(K_LB))
    k_ub: list[float] = dataclasses.field(default_factory=lambda: list(K_UB))
    input_scale: list[float] = dataclasses.field(default_factory=lambda: list(INPUT_SCALE))
    init: str = "glorot"
    #: the scheduling variables, the network's inputs (:data:`ctpg.systems.missile.autopilot.SCHEDULING_VARIABLES`);
    #: ``widths[0]`` and ``input_scale`` follow them
    inputs: list[str] = dataclasses.field(default_factory=lambda: list(PAPER_INPUTS))


@dataclasses.dataclass(frozen=True)
class ScenariosSection:
    """``[problem.scenarios]``: the training grid (and optional plant-parameter axes)."""

    h0: list[float] = dataclasses.field(default_factory=lambda: list(H0))
    V0: list[float] = dataclasses.field(default_factory=lambda: list(V0))
    az_cmd: list[float] = dataclasses.field(default_factory=lambda: list(AZ_CMD))
    plant_params: dict[str, Any] = dataclasses.field(default_factory=dict)  # name -> list of values (grid axes)
    #: robust design: plant parameters drawn uniformly, name -> [low, high], ``copies`` draws per grid point
    uncertainty: dict[str, Any] = dataclasses.field(default_factory=dict)
    #: ``0``: the nominal airframe only, the ``uncertainty`` table ignored (a file merged over a robust
    #: case switches its uncertainty off so; tables merge and cannot be emptied)
    copies: int = 1
    uncertainty_seed: int = 0
    #: ``[low, high]`` (deg): each scenario starts at an angle of attack drawn in it; empty: alpha = 0
    alpha0_deg: list[float] = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True)
class CostSection:
    """``[problem.cost]``: regulariser weight and failure handling."""

    regulariser: float = REG_WEIGHT
    failure_cost: float = FAILURE_COST
    failure_gradient: str = "zero"  # or "partial" (see ctpg.model.problem.Problem)


#: ``[problem.actuator] training_form``: the form of the fin limits in training (sign-off always uses the hard form).
TRAINING_FORMS = ("smooth", "hard")


@dataclasses.dataclass(frozen=True)
class ActuatorSection:
    """``[problem.actuator]``: the fin's deflection and rate limits (:class:`ActuatorLimits`); none by default.

    ``max_deflection_deg`` (deg) and ``max_rate_deg_s`` (deg/s): ``delta_max`` and ``rate_max``, each
    optional (a table with neither is refused). ``training_form``: ``"smooth"`` (default; the corners rounded
    over ``limit / sharpness``, :class:`ctpg.model.limits.Smooth`) or ``"hard"`` (:class:`ctpg.model.limits.Hard`)
    in the training simulations; ``validate``, ``falsify``, ``simulate`` and ``analyse`` always use the hard
    form (:meth:`ctpg.model.problem.Problem.for_signoff`). ``sharpness``: the smooth form's, > 0.
    ``anti_windup_gain`` (1/s; default none): the three-loop autopilot's integrator gets back-calculation
    anti-windup (:class:`ctpg.model.antiwindup.BackCalculation`) at the deflection limit with this tracking
    gain; it needs ``max_deflection_deg``.
    """

    max_deflection_deg: float | None = None
    max_rate_deg_s: float | None = None
    training_form: str = "smooth"
    sharpness: float = 50.0
    anti_windup_gain: float | None = None


def anti_windup(table: Mapping[str, Any] | None) -> BackCalculation | None:
    """The autopilot's anti-windup of an ``[problem.actuator]`` table: back-calculation at the deflection
    limit with ``anti_windup_gain`` (None when the key is left out). Raises
    :class:`ctpg.runs.config.ConfigError` naming the key of a bad value."""
    from ctpg.model.checks import ConfigError, reworded, section_from_dict

    ac = section_from_dict(ActuatorSection, table or {}, "problem.actuator")
    if ac.anti_windup_gain is None:
        return None
    if ac.max_deflection_deg is None:
        raise ConfigError("problem.actuator.anti_windup_gain: anti-windup acts at the deflection limit; "
                          "give max_deflection_deg too")
    try:
        return BackCalculation(math.radians(ac.max_deflection_deg), ac.anti_windup_gain)
    except StructureError as exc:
        rename = {"gain": "anti_windup_gain", "limit": "max_deflection_deg"}
        raise ConfigError(reworded(exc, "problem.actuator", rename) or f"problem.actuator: {exc}") from None


def actuator_limits(table: Mapping[str, Any] | None) -> ActuatorLimits | None:
    """The :class:`ActuatorLimits` of an ``[problem.actuator]`` table (None when it is empty or left out).
    Raises :class:`ctpg.runs.config.ConfigError` naming the key of a bad value."""
    from ctpg.model.checks import ConfigError, reworded, section_from_dict
    from ctpg.model.problem import ProblemError

    if not table:
        return None
    ac = section_from_dict(ActuatorSection, table, "problem.actuator")
    if ac.max_deflection_deg is None and ac.max_rate_deg_s is None:
        raise ConfigError("problem.actuator: sets no limit; give max_deflection_deg, max_rate_deg_s or both "
                          "(leave the table out for none)")
    if ac.training_form not in TRAINING_FORMS:
        raise ConfigError(f"problem.actuator.training_form: expected one of {list(TRAINING_FORMS)}, got {ac.training_form!r}")
    if ac.training_form == "hard" and "sharpness" in table:
        raise ConfigError("problem.actuator.sharpness: only used with training_form = \"smooth\"")
    try:
        form = Smooth(ac.sharpness) if ac.training_form == "smooth" else Hard()
        return ActuatorLimits.from_degrees(ac.max_deflection_deg, ac.max_rate_deg_s, form)
    except ProblemError as exc:
        rename = {"max_deflection": "max_deflection_deg", "max_rate": "max_rate_deg_s"}
        raise ConfigError(reworded(exc, "problem.actuator", rename) or f"problem.actuator: {exc}") from None


def _is_pair(value: Any) -> bool:
    """``[low, high]`` as a config gives a range: a list of two numbers."""
    return isinstance(value, list) and len(value) == 2 and all(isinstance(v, int | float) for v in value)


def from_config(
    seed: int = 0,
    policy: Mapping[str, Any] | None = None,
    scenarios: Mapping[str, Any] | None = None,
    cost: Mapping[str, Any] | None = None,
    structure: str = "three_loop",
    lpv: Mapping[str, Any] | None = None,
    actuator: Mapping[str, Any] | None = None,
) -> Problem:
    """The factory behind ``ctpg train missile``: the problem from the config's ``[problem.policy]``,
    ``[problem.scenarios]``, ``[problem.cost]`` and ``[problem.actuator]`` tables (keys as in :class:`PolicySection`,
    :class:`ScenariosSection`, :class:`CostSection`, :class:`ActuatorSection`), with the network seeded by ``seed``.
    ``structure = "lpv"`` puts the LPV autopilot of :mod:`ctpg.systems.missile.lpv` in place of
    the three-loop one (its ``[problem.lpv]`` table: :class:`ctpg.systems.missile.lpv.LPVSection`);
    ``"three_loop_feedforward"`` is the three-loop autopilot with the command feedforward ``K_F``
    (:class:`ctpg.systems.missile.ThreeLoopAutopilot`), whose network has four outputs (the policy
    keys ``widths``, ``k_lb``, ``k_ub`` it does not set default to :data:`FEEDFORWARD_POLICY`).

    Raises :class:`ctpg.runs.config.ConfigError` naming the key of a bad value.
    """
    import jax.numpy as jnp

    from ctpg.model.checks import ConfigError, reworded, section_from_dict
    from ctpg.model.policies import PolicyError
    from ctpg.model.problem import ProblemError
    from ctpg.model.scenarios import ScenarioError

    if structure not in STRUCTURES:
        raise ConfigError(f"problem.structure: unknown structure {structure!r}; known: {', '.join(STRUCTURES)}")
    feedforward = structure == "three_loop_feedforward"
    if feedforward:
        policy = {**{k: list(v) for k, v in FEEDFORWARD_POLICY.items()}, **(policy or {})}
    pc = section_from_dict(PolicySection, policy, "problem.policy")
    sc = section_from_dict(ScenariosSection, scenarios, "problem.scenarios")
    cc = section_from_dict(CostSection, cost, "problem.cost")
    limits = actuator_limits(actuator)
    windup = anti_windup(actuator)
    for key, value in sc.plant_params.items():
        if not (isinstance(value, list) and value and all(isinstance(v, int | float) for v in value)):
            raise ConfigError(f"problem.scenarios.plant_params.{key}: expected a non-empty list of numbers, got {value!r}")
    for key, value in sc.uncertainty.items():
        if not _is_pair(value):
            raise ConfigError(f"problem.scenarios.uncertainty.{key}: expected [low, high], got {value!r}")
    MissilePlant.parameters.check({k: v for k, v in sc.uncertainty.items()}, "problem.scenarios.uncertainty")
    if not (isinstance(sc.copies, int) and sc.copies >= 0):
        raise ConfigError(f"problem.scenarios.copies: expected an integer >= 0 (0: the nominal airframe only), got {sc.copies!r}")
    if sc.alpha0_deg and not (_is_pair(sc.alpha0_deg) and sc.alpha0_deg[0] < sc.alpha0_deg[1]):
        raise ConfigError(f"problem.scenarios.alpha0_deg: expected [low, high] in deg with low < high, got {sc.alpha0_deg!r}")
    if any(v <= 0 for v in sc.V0):
        raise ConfigError(f"problem.scenarios.V0: speeds must be positive, got {sc.V0}")
    if structure == "lpv":
        if pc.inputs != list(PAPER_INPUTS):
            raise ConfigError("problem.policy.inputs: the LPV autopilot has its own scheduling inputs; only for the "
                              "three-loop autopilot (problem.structure = \"three_loop\" or \"three_loop_feedforward\")")
        if windup is not None:
            raise ConfigError("problem.actuator.anti_windup_gain: only for the three-loop autopilot "
                              "(problem.structure = \"three_loop\" or \"three_loop_feedforward\"), not \"lpv\"")
        problem = missile_lpv.make_problem(seed, pc, sc, cc, missile_lpv.lpv_kwargs(lpv))
        return problem if limits is None else problem.with_(plant=problem.plant.with_limits(limits))
    if lpv:
        raise ConfigError("problem.lpv: only used with problem.structure = \"lpv\"")
    if not isinstance(pc.inputs, list) or not all(isinstance(v, str) for v in pc.inputs):
        raise ConfigError(f"problem.policy.inputs: expected a list of names among {', '.join(SCHEDULING_VARIABLES)}, "
                          f"got {pc.inputs!r}")
    try:
        names = ThreeLoopAutopilot(feedforward=feedforward, inputs=tuple(pc.inputs)).gain_names()
    except StructureError as exc:
        raise ConfigError(reworded(exc, "problem.policy") or f"problem.policy.inputs: {exc}") from None
    n, m = len(names), len(pc.inputs)
    if len(pc.widths) < 2 or pc.widths[0] != m or pc.widths[-1] != n:
        raise ConfigError(f"problem.policy.widths: the missile policy of structure {structure!r} maps {m} inputs "
                          f"({', '.join(pc.inputs)}) to {n} gains ({', '.join(names)}), got {pc.widths}")
    paper_scales = list(pc.inputs) != list(PAPER_INPUTS) and list(pc.input_scale) == list(INPUT_SCALE)
    if pc.kind != "constant" and (len(pc.input_scale) != m or paper_scales):
        why = "one scale per input" if len(pc.input_scale) != m else "the paper's scales belong to the paper's inputs (|alpha|, M, h); give"
        raise ConfigError(f"problem.policy.input_scale: {why} ({', '.join(pc.inputs)}), e.g. "
                          f"{[INPUT_SCALES[v] for v in pc.inputs]}, got {pc.input_scale}")
    for key in ("k_lb", "k_ub"):
        if len(getattr(pc, key)) != n:
            raise ConfigError(f"problem.policy.{key}: structure {structure!r} has {n} gains ({', '.join(names)}), "
                              f"got {len(getattr(pc, key))} bounds {getattr(pc, key)}")
    if pc.kind not in POLICY_KINDS:
        raise ConfigError(f"problem.policy.kind: expected one of {list(POLICY_KINDS)}, got {pc.kind!r}")
    if pc.kind == "constant" and not pc.scaling:
        raise ConfigError("problem.policy.scaling: a constant policy keeps its gains inside [k_lb, k_ub], so it needs scaling = true")
    dtype = jnp.zeros(()).dtype  # the config layer has chosen float32 or float64
    try:
        if pc.kind == "constant":
            pol = Bounded(Constant(jnp.zeros(len(pc.k_lb), dtype)), pc.k_lb, pc.k_ub)
        else:
            net = MLP(pc.widths, pc.activations, seed=seed, init=pc.init, dtype=dtype)
            inner = Bounded(net, pc.k_lb, pc.k_ub) if pc.scaling else net
            pol = Normalised(inner, pc.input_scale)
        return make_problem(
            "base" if pc.scaling else "unscaled",
            policy=pol,
            scenarios=robust_scenarios(scenario_grid(sc.h0, sc.V0, sc.az_cmd, sc.plant_params), sc),
            regulariser=cc.regulariser,
            failure_cost=cc.failure_cost,
            failure_gradient=cc.failure_gradient,
            feedforward=feedforward,
            limits=limits,
            anti_windup=windup,
            inputs=tuple(pc.inputs),
        )
    except PolicyError as exc:
        raise ConfigError(reworded(exc, "problem.policy", {"lower": "k_lb", "upper": "k_ub"}) or f"problem.policy: {exc}") from None
    except ScenarioError as exc:
        raise ConfigError(reworded(exc, "problem.scenarios") or f"problem.scenarios: {exc}") from None
    except ProblemError as exc:
        raise ConfigError(reworded(exc, "problem.cost") or f"problem: {exc}") from None


