"""Damped pendulum with an NN-scheduled PID law: a small nonlinear closed loop.

Plant ``theta'' = -(g/l) sin(theta) - b theta' + u / (m l^2)``, state
``x = [theta, omega]``, output ``y = x``. Controller :class:`ctpg.model.structures.PID`
tracking ``r = [theta_ref]`` with gains ``(K_P, K_I, K_D)`` from a bounded MLP
scheduled on ``(e, theta, omega)``. Cost ``L = (theta - theta_ref)^2 + w_u u^2``,
terminal ``phi = w_f (theta - theta_ref)^2 + w_f omega^2``, regulariser
``1e-3 ||p||^2``. Plant parameters (nominal 1): ``mass_scale`` and ``damping_scale``
multiply ``m`` and ``b``. Used by the tests as the nonlinear ensemble with known structure,
and the built-in problem ``ctpg train pendulum`` (:func:`pendulum_problem` is its factory).

Modules: :mod:`~ctpg.systems.pendulum.plant` (:class:`Pendulum`), :mod:`~ctpg.systems.pendulum.factory`
(:data:`NAMES`, :func:`pendulum_problem`), and ``configs/`` (the case ``default`` as a TOML file; the
command-line tool finds it through :mod:`ctpg.runs.registry`).
"""

from __future__ import annotations

from ctpg.model.system import System
from ctpg.systems.pendulum.factory import NAMES, pendulum_problem
from ctpg.systems.pendulum.plant import Pendulum

#: The pendulum PID as the tools know it (``ctpg train pendulum``).
SYSTEM = System(factory=pendulum_problem, name="pendulum")

__all__ = ["NAMES", "SYSTEM", "Pendulum", "pendulum_problem"]
