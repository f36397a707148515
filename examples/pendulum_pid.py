"""Minimal library example: tune an NN-scheduled PID for a pendulum over an ensemble.

Run:  python examples/pendulum_pid.py
"""

import jax

import ctpg

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from ctpg.model.policies import MLP, Bounded  # noqa: E402
from ctpg.model.structures import PID  # noqa: E402


class Pendulum:
    """theta'' = -(g/l) sin(theta) - b theta' + u ; state [theta, omega]; output y = x."""

    n_x, n_u = 2, 1

    def dynamics(self, t, x, u):
        return jnp.stack([x[1], -9.81 * jnp.sin(x[0]) - 0.1 * x[1] + u[0]])

    def output(self, t, x):
        return x


problem = ctpg.Problem(
    plant=Pendulum(),
    structure=PID(index=0, rate_index=1),  # u = K_P e + K_I int e - K_D omega
    # gains (K_P, K_I, K_D) = bounded MLP of (e, theta, omega)
    policy=Bounded(MLP([3, 8, 3], ["tanh", "linear"], seed=0), (0.5, 0.0, 0.1), (20.0, 5.0, 5.0)),
    cost=ctpg.Cost(
        running=lambda t, x, xc, y, u, r: (x[0] - r[0]) ** 2 + 1e-3 * u[0] ** 2,
        regulariser=ctpg.L2Regulariser(1e-4),
    ),
    scenarios=ctpg.Scenarios.grid(
        {"theta0": [-0.5, 0.0, 0.5], "theta_ref": [0.3, 1.0]},
        lambda pt: ([pt["theta0"], 0.0], [pt["theta_ref"]]),  # (x0, r)
    ),
    t_span=(0.0, 3.0),
    solver=ctpg.SolverSettings(rtol=1e-3, atol=1e-6),
    valid=ctpg.StateBounds((-10.0, -100.0), (10.0, 100.0)),
)

result = ctpg.train(
    problem,
    "runs/pendulum-pid-example",  # checkpoints, history, figures; resume=True continues
    method=ctpg.Interpolating(),  # the paper's Algorithm 1
    phases=(ctpg.Adam(learning_rate=0.01, iterations=100), ctpg.BFGS(iterations=100)),
)
print("initial J", result.history[0].J, "-> best J", result.J_best, "|", "; ".join(result.stop_reasons))
