"""Template: your own plant through ctpg. Copy this file, replace each piece, then run

    ctpg train path/to/template_problem.py:make_problem --config my.toml

``make_problem`` receives the config's ``[problem]`` table as keyword arguments (and the
seed), and returns a ``ctpg.Problem``. Everything else (training, checkpoints and
``--resume``, evaluate, simulate, figures, ``ctpg.load_run``) works from there.

The example filled in: a mass-spring-damper ``m x'' = -k x - c x' + F`` whose position
follows a commanded set point under a PI law with scheduled gains; the mass and the
damping are uncertain plant parameters.
"""

from typing import ClassVar

import jax
import jax.numpy as jnp

import ctpg
from ctpg.model.policies import MLP, Bounded
from ctpg.model.structures import AbstractStructure


class MassSpringDamper:
    """The plant: x' = f(t, x, u; theta), y = h(t, x; theta)."""

    n_x, n_u = 2, 1  # state [position, velocity], input [force]
    # the plant parameters a scenario may vary (model uncertainty), with nominal values
    parameters = ctpg.PlantParameters(("mass_scale", "damping_scale"), (1.0, 1.0), lower=(0.0, 0.0))

    def __init__(self, mass: float = 1.0, stiffness: float = 4.0, damping: float = 0.4):
        self.mass, self.stiffness, self.damping = mass, stiffness, damping

    def dynamics(self, t, x, u, theta):  # f: state derivative
        m, c = self.mass * theta[0], self.damping * theta[1]
        return jnp.stack([x[1], (-self.stiffness * x[0] - c * x[1] + u[0]) / m])

    def output(self, t, x, theta):  # h: what the controller measures
        return x


class ScheduledPI(AbstractStructure):
    """The controller structure: x_c' = e, u = K_P e + K_I x_c - K_D v, e = r - x (gains from the policy)."""

    n_xc: ClassVar[int] = 1  # one controller state: the integral of the error
    n_gains: ClassVar[int] = 3  # K = (K_P, K_I, K_D)

    def xc0(self, r):  # initial controller state
        return jnp.zeros((1,), r.dtype)

    def policy_inputs(self, t, xc, y, r):  # the scheduling variables the policy sees
        return jnp.stack([r[0] - y[0], y[1]])

    def dynamics(self, t, xc, y, r, K):  # f_c
        return jnp.stack([r[0] - y[0]])

    def control(self, t, xc, y, r, K):  # g
        return jnp.stack([K[0] * (r[0] - y[0]) + K[1] * xc[0] - K[2] * y[1]])


def make_problem(setpoints=(0.5, 1.0), x0=(0.0, -0.5), mass_scale=(1.0,), hidden=6, seed=0):
    """The factory: config's [problem] keys are its keyword arguments."""
    policy = Bounded(MLP([2, hidden, 3], ["tanh", "linear"], seed=seed), (0.1, 0.0, 0.0), (20.0, 10.0, 5.0))  # bounded gains

    def running_cost(t, x, xc, y, u, r):  # L: tracking error and control effort
        return (x[0] - r[0]) ** 2 + 1e-3 * u[0] ** 2

    scenarios = ctpg.Scenarios.grid(  # the ensemble: every combination of these values
        {"x0": list(x0), "setpoint": list(setpoints), "mass_scale": list(mass_scale)},
        lambda pt: ([pt["x0"], 0.0], [pt["setpoint"]]),  # (initial state, reference) of a grid point
        params=("mass_scale",),  # this axis is a plant parameter
    )
    return ctpg.Problem(
        plant=MassSpringDamper(),
        structure=ScheduledPI(),
        policy=policy,
        cost=ctpg.Cost(running=running_cost, regulariser=ctpg.L2Regulariser(1e-4)),  # Bolza cost + R(p)
        scenarios=scenarios,
        t_span=(0.0, 4.0),
        solver=ctpg.SolverSettings(rtol=1e-3, atol=1e-6),  # Tsit5 by default
        valid=ctpg.StateBounds((-50.0, -500.0), (50.0, 500.0)),  # leaving this box counts as a failure
        names=ctpg.SignalNames(  # names for figures and CSV files
            x=("position", "velocity"), xc=("int_error",), y=("position", "velocity"), r=("setpoint",),
            u=("force",), K=("K_P", "K_I", "K_D"), inputs=("error", "velocity"),
            units={"position": "m", "velocity": "m/s", "setpoint": "m", "force": "N", "error": "m"},
            tracking=(ctpg.Tracking("position", "setpoint"),),
        ),
    )


if __name__ == "__main__":  # a quick check from Python
    jax.config.update("jax_enable_x64", True)
    problem = make_problem()
    print(ctpg.Ensemble(problem).cost(problem.p0).J)
