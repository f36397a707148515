"""Wing rock's problem: the factory of ``ctpg train wing_rock`` (see :mod:`ctpg.systems.wing_rock`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from ctpg.model.problem import Cost, Problem, SolverSettings, StateBounds
from ctpg.model.regularisers import L2Regulariser
from ctpg.systems.wing_rock.controller import K_LB, K_UB, Design, make_policy
from ctpg.systems.wing_rock.plant import N_THETA, WingRock
from ctpg.systems.wing_rock.settings import NAMES, scenario_grid, sine_reference


def wing_rock_problem(
    policy: str = "nn",
    seed: int = 0,
    phi0: Sequence[float] = (0.0, 0.4),
    amplitude: Sequence[float] = (0.2, 0.5),
    plant_params: Mapping[str, Sequence[float]] | None = None,
    T: float = 10.0,
    omega_r: float = 1.0,
    omega_n: float = 2.0,
    zeta: float = 0.7,
    Gamma: float = 2.0,
    noise: float = 1.0,
    w_u: float = 0.01,
    reg: float = 1e-4,
    hidden: int = 8,
    k_lb: Sequence[float] = K_LB,
    k_ub: Sequence[float] = K_UB,
    lam0: float = 2.0,
    gamma0: float = 1.0,
    rtol: float = 1e-4,
    atol: float = 1e-7,
    max_steps: int = 8192,
    failure_cost: float = 100.0,
) -> Problem:
    """The wing-rock problem of :mod:`ctpg.systems.wing_rock` (factory of ``ctpg train wing_rock``).

    ``plant_params`` adds grid axes over the plant parameters (:data:`PARAM_NAMES`, e.g.
    ``{"w_p": [0.6918, 1.2]}``). ``policy = "baseline"`` sets ``Gamma = 0`` (no adaptation).
    """
    design = Design(omega_n=omega_n, zeta=zeta, Gamma=0.0 if policy == "baseline" else Gamma)

    def running(t, x, xc, y, u, r):
        z = xc[N_THETA : N_THETA + 2]
        e = x - z
        return e[0] ** 2 + 0.1 * e[1] ** 2 + w_u * u[0] ** 2

    return Problem(
        plant=WingRock(noise=noise),
        structure=design.structure(T),
        policy=make_policy(policy, seed, hidden, k_lb, k_ub, lam0, gamma0),
        cost=Cost(running, None, L2Regulariser(reg) if reg else None),
        scenarios=scenario_grid(phi0, amplitude, plant_params),
        t_span=(0.0, T),
        solver=SolverSettings(rtol=rtol, atol=atol, max_steps=max_steps, save_dt=0.02),
        reference=sine_reference(omega_r),
        valid=StateBounds((-3.0, -20.0), (3.0, 20.0)),
        failure_cost=failure_cost,
        names=NAMES,
    )
