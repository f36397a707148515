"""Problem settings shared by the missile's three-loop and LPV autopilots: time span, solver bounds,
failure cost, the training scenarios and the signal names."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ctpg.model.scenarios import Scenarios
from ctpg.model.signals import SignalNames, Surface, Tracking
from ctpg.systems.missile.plant import GAIN_NAMES, X_NAMES, XC_NAMES, Y_NAMES

T_SPAN = (0.0, 3.0)
REG_WEIGHT = 1e-4

#: Bound on the adaptive steps (accepted plus rejected) of every solve, forward and backward:
#: a few times what a stable loop needs (the explicit solver's step is set by the fast
#: actuator and short-period modes), so a stiff runaway scenario is stopped and reported failed.
#: Tight-tolerance checks (rtol 1e-10) need ~4000 steps and must raise it.
MAX_STEPS = 2000

#: Penalty a failed (diverged or aborted) scenario contributes to the ensemble mean, with
#: zero gradient: finite, and above the cost of any healthy scenario at the start of
#: training, so a diverging scenario never looks cheaper than a healthy one, while one
#: failure moves the mean of 108 scenarios by an amount a line search notices.
FAILURE_COST = 1.0e4


# ------------------------------------------------------------------- scenarios
H0 = (5000.0, 6000.0, 7000.0, 8000.0)
V0 = (700.0, 800.0, 900.0)
AZ_CMD = tuple(float(a) for a in range(-100, 101, 25))


def initial_state(h0: float, V0: float, alpha: float = 0.0) -> list[float]:
    """``x0 = [h0, V0, alpha, 0, 0, 0, 0]`` (not a trim condition; ``a_z(0) = 0`` at ``alpha = 0``)."""
    return [float(h0), float(V0), float(alpha), 0.0, 0.0, 0.0, 0.0]


def scenario_grid(
    h0: Sequence[float] = H0,
    V0: Sequence[float] = V0,
    az_cmd: Sequence[float] = AZ_CMD,
    plant_params: Mapping[str, Sequence[float]] | None = None,
) -> Scenarios:
    """Full grid over ``h0`` (outermost), ``V0``, ``az_cmd``: 4 x 3 x 9 = 108 by default.

    Scenario ``j`` has ``x0 = [h0, V0, 0, 0, 0, 0, 0]`` and ``r = [az_cmd]``; the
    labels ``h0``, ``V0``, ``az_cmd`` record the grid point. ``plant_params`` adds grid
    axes over plant parameters (innermost), e.g. ``{"cm_scale": [0.8, 1.0, 1.2]}``.
    """
    extra = {k: tuple(v) for k, v in (plant_params or {}).items()}
    return Scenarios.grid(
        {"h0": tuple(h0), "V0": tuple(V0), "az_cmd": tuple(az_cmd), **extra},
        lambda pt: (initial_state(pt["h0"], pt["V0"], pt.get("alpha", 0.0)), [pt["az_cmd"]]),
        params=tuple(extra),
    )


def robust_scenarios(grid: Scenarios, section: Any) -> Scenarios:
    """``grid`` with ``section.copies`` uncertainty draws per point (:meth:`Scenarios.with_sampled_params`);
    ``grid`` itself when ``section.uncertainty`` is empty or ``section.copies`` is 0. With
    ``section.alpha0_deg = [low, high]``, every scenario then starts at its own angle of attack,
    drawn uniformly in that range (deg) by generator ``section.uncertainty_seed + 1`` and labelled
    ``alpha`` (rad, as ``ctpg validate`` names it): the grid starts at alpha = 0 while the sign-off
    samples +-2 deg."""
    out = grid
    if section.uncertainty and section.copies != 0:
        ranges = {k: (float(v[0]), float(v[1])) for k, v in section.uncertainty.items()}
        out = grid.with_sampled_params(ranges, section.copies, section.uncertainty_seed)
    if section.alpha0_deg:
        lo, hi = (math.radians(float(a)) for a in section.alpha0_deg)
        alpha = np.random.default_rng(section.uncertainty_seed + 1).uniform(lo, hi, size=len(out))
        x0 = out.x0.copy()
        x0[:, X_NAMES.index("alpha")] = alpha
        out = Scenarios(x0, out.r, {**out.labels, "alpha": alpha}, out.params, out.build)
    return out


# --------------------------------------------------------- names and figures
_DEG = 180.0 / math.pi
#: Names, units and figure choices: ``a_z`` tracks ``a_z_cmd`` through the reference model
#: ``a_z_ref``; scenarios coloured by their command; gain surfaces over ``|alpha|`` and
#: ``M`` at 5000 m (the paper's Fig. 6). Angles are computed in rad and shown in deg.
NAMES = SignalNames(
    x=X_NAMES,
    xc=XC_NAMES,
    y=Y_NAMES,
    r=("a_z_cmd",),
    u=("delta_c",),
    K=GAIN_NAMES,
    inputs=("abs_alpha", "M", "h"),
    units={"h": "m", "V": "m/s", "alpha": "deg", "q": "deg/s", "theta": "deg", "delta": "deg", "delta_dot": "deg/s",
           "x_int": "-", "a_z_ref": "m/s^2", "a_z": "m/s^2", "gamma": "deg", "abs_alpha": "deg", "M": "-",
           "a_z_cmd": "m/s^2", "delta_c": "deg", "K_A": "-", "K_I": "-", "K_R": "-",
           "K_F": "rad s^2/m"},
    scales={n: _DEG for n in ("alpha", "q", "theta", "delta", "delta_dot", "gamma", "abs_alpha", "delta_c")},
    tracking=(Tracking("a_z", "a_z_cmd", "a_z_ref"),),
    colour_by="az_cmd",
    surface=Surface(("abs_alpha", "M"), ranges={"abs_alpha": (0.0, math.radians(45.0)), "M": (0.5, 3.0)}, held={"h": 5000.0}),
)


#: ``[problem.policy] kind``: the scheduling network of the paper, or constant gains.
POLICY_KINDS = ("network", "constant")
