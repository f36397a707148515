"""The pendulum's problem: the signal names and the factory of ``ctpg train pendulum`` (see :mod:`ctpg.systems.pendulum`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from ctpg.model.policies import MLP, Bounded
from ctpg.model.problem import Cost, Problem, SolverSettings, StateBounds
from ctpg.model.regularisers import L2Regulariser
from ctpg.model.scenarios import Scenarios
from ctpg.model.signals import SignalNames, Surface, Tracking
from ctpg.model.structures import PID
from ctpg.systems.pendulum.plant import Pendulum

NAMES = SignalNames(
    x=("theta", "omega"), xc=("int_e",), y=("theta", "omega"), r=("theta_ref",), u=("torque",),
    K=("K_P", "K_I", "K_D"), inputs=("e", "theta", "omega"),
    units={"theta": "rad", "omega": "rad/s", "theta_ref": "rad", "torque": "N m", "e": "rad"},
    tracking=(Tracking("theta", "theta_ref"),), colour_by="theta_ref",
    surface=Surface(("e", "omega"), held={"theta": 0.0}),
)


def pendulum_problem(
    theta0: Sequence[float] = (-0.5, 0.0, 0.5),
    theta_ref: Sequence[float] = (0.3, 1.0),
    *,
    plant_params: Mapping[str, Sequence[float]] | None = None,
    T: float = 2.0,
    seed: int = 0,
    hidden: int = 4,
    k_lb=(0.5, 0.0, 0.1),
    k_ub=(20.0, 5.0, 5.0),
    w_u: float = 1e-3,
    w_f: float = 1.0,
    reg: float = 1e-3,
    rtol: float = 1e-8,
    atol: float = 1e-10,
    failure_cost: float = 1e3,
) -> Problem:
    """Grid ensemble over ``theta0`` (outer), ``theta_ref`` and any ``plant_params`` axes
    (e.g. ``{"mass_scale": [0.8, 1.2]}``, innermost)."""

    def running(t, x, xc, y, u, r):
        return (x[0] - r[0]) ** 2 + w_u * u[0] ** 2

    def terminal(x, xc, r):
        return w_f * ((x[0] - r[0]) ** 2 + x[1] ** 2)

    policy = Bounded(MLP([3, hidden, 3], ["tanh", "linear"], seed=seed), k_lb, k_ub)
    extra = {k: list(v) for k, v in (plant_params or {}).items()}
    scen = Scenarios.grid(
        {"theta0": list(theta0), "theta_ref": list(theta_ref), **extra},
        lambda pt: ([pt["theta0"], 0.0], [pt["theta_ref"]]),
        params=tuple(extra),
    )
    return Problem(
        plant=Pendulum(),
        structure=PID(index=0, rate_index=1),
        policy=policy,
        cost=Cost(running, terminal, L2Regulariser(reg)),
        scenarios=scen,
        t_span=(0.0, T),
        solver=SolverSettings(rtol=rtol, atol=atol),
        valid=StateBounds((-10.0, -100.0), (10.0, 100.0)),
        failure_cost=failure_cost,
        names=NAMES,
    )
