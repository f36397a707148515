"""Implicit solvers (issue #36 item 2): forward and backward passes on a stiff plant with a known answer,
and the solvers a problem cannot use refused by name when the config is read.

The stiff plant is a fast actuator on a slow plant, ``x_1' = -x_1 + x_2``, ``x_2' = -1000 x_2 + 1000 u``,
under ``u = W x``: closed-loop eigenvalues -1.42 and -1199.6 (stiffness ratio 850). Its cost
``J(W) = x_0^T [P + e^{A_cl^T T}(S - P) e^{A_cl T}] x_0`` (:func:`ctpg.systems.linear.closed_form_cost`) and
gradient (:func:`exact_grad`) are closed forms.
"""

import dataclasses
import json
import os
import subprocess
import sys

import diffrax as dfx
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.linalg as sla

from conftest import directional_fd, xla_flags
from ctpg.cli import main as cli
from ctpg.errors import ConfigError, CtpgError
from ctpg.model.problem import ProblemError, SolverSettings, supported_solvers
from ctpg.runs import config as cfgmod
from ctpg.solve.ensemble import Ensemble
from ctpg.solve.forward import prepared_solver
from ctpg.solve.gradients import Direct, Interpolating
from ctpg.systems.linear import closed_form_cost, lqr_problem

A = np.array([[-1.0, 1.0], [0.0, -1000.0]])
B = np.array([[0.0], [1000.0]])
Q = np.diag([1.0, 0.1])
R = np.array([[0.1]])
S = np.diag([0.5, 0.0])
W0 = np.array([[-0.5, -0.2]])
X0 = np.array([1.0, 0.5])
T = 2.0

IMEX = ("KenCarp3", "KenCarp4", "KenCarp5", "Sil3")
SDE = ("SPaRK", "ALIGN")


def exact_cost(W):
    return closed_form_cost(A, B, np.reshape(W, (1, 2)), Q, R, S, T, X0)


def exact_grad(W):
    """``dJ/dW = int_0^T (L_W + lambda^T F_W) dt = int_0^T (2 R W x x^T + B^T lambda x^T) dt`` (eq. (7)) in closed form.

    With ``lambda(t) = 2 P(t) x(t)``, ``P(t) = P + e^{A_cl^T (T-t)} (S - P) e^{A_cl (T-t)}`` (the costate of
    eq. (6) for a quadratic cost) and ``x(t) x(t)^T = e^{A_cl t} X_0 e^{A_cl^T t}``:
    ``dJ/dW = 2 R W G + 2 B^T (P G + Y)`` with ``G = int_0^T x x^T dt`` (the Lyapunov equation
    ``A_cl G + G A_cl^T = x(T) x(T)^T - x_0 x_0^T``) and, since ``e^{A_cl (T-t)} x(t) = x(T)``,
    ``Y = int_0^T e^{K (T-t)} (S - P) x(T) x_0^T e^{K t} dt`` with ``K = A_cl^T`` (Van Loan's block exponential).
    """
    W = np.reshape(W, (1, 2))
    Acl, Qbar = A + B @ W, Q + W.T @ R @ W
    P = sla.solve_continuous_lyapunov(Acl.T, -Qbar)
    xT = sla.expm(Acl * T) @ X0
    G = sla.solve_continuous_lyapunov(Acl, np.outer(xT, xT) - np.outer(X0, X0))
    K, n = Acl.T, 2
    Y = sla.expm(np.block([[K, np.outer((S - P) @ xT, X0)], [np.zeros((n, n)), K]]) * T)[:n, n:]
    return (2 * R @ W @ G + 2 * B.T @ (P @ G + Y)).ravel()


def stiff_problem(solver, rtol=1e-8, atol=1e-10, max_steps=4096):
    prob = lqr_problem(A, B, Q, R, S, W0, X0[None], T=T, rtol=rtol, atol=atol)
    return prob.with_(solver=dataclasses.replace(prob.solver, solver=solver, max_steps=max_steps))


def test_the_closed_form_gradient_is_the_derivative_of_the_closed_form_cost():
    h = 1e-6
    fd = [(exact_cost(W0.ravel() + h * e) - exact_cost(W0.ravel() - h * e)) / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(exact_grad(W0), fd, rtol=1e-6)
    assert np.sort(np.linalg.eigvals(A + B @ W0).real) == pytest.approx([-1199.5828, -1.4172], rel=1e-4)  # stiff


@pytest.fixture(scope="module")
def tsit5_stiff():
    """The reference: Tsit5 on the stiff plant at the same tolerances (it must take stability-limited steps)."""
    return Ensemble(stiff_problem(dfx.Tsit5(), max_steps=20000), Interpolating())(W0.ravel())


@pytest.fixture(scope="module")
def kvaerno5_stiff():
    """Kvaerno5 with the default gradient method, the costate on the forward grid (before #36 item 2 it
    crashed in the root finder: ``Type of `other` not understood``)."""
    return Ensemble(stiff_problem(dfx.Kvaerno5()), Interpolating())


def check_stiff(res, tsit5_stiff):
    assert res.n_failed == 0
    assert float(res.J) == pytest.approx(exact_cost(W0), rel=1e-7)  # measured 1.7e-8
    np.testing.assert_allclose(np.asarray(res.grad), exact_grad(W0), rtol=2e-6)  # measured <= 6.1e-7
    np.testing.assert_allclose(np.asarray(res.grad), np.asarray(tsit5_stiff.grad), rtol=2e-6)


@pytest.mark.slow
def test_kvaerno5_matches_the_analytic_gradient_and_tsit5_on_a_stiff_plant(kvaerno5_stiff, tsit5_stiff):
    res = kvaerno5_stiff(W0.ravel())
    check_stiff(res, tsit5_stiff)
    # the implicit solver takes the steps the accuracy needs, Tsit5 those its stability allows: 84 against 927
    ps, ref = res.per_scenario, tsit5_stiff.per_scenario
    assert 5 * int(ps.fwd_accepted[0] + ps.fwd_rejected[0]) < int(ref.fwd_accepted[0] + ref.fwd_rejected[0])


@pytest.mark.parametrize("method", [Interpolating(grid="adaptive"), Direct()], ids=["interpolating-adaptive", "direct"])
@pytest.mark.slow
def test_kvaerno5_through_the_other_backward_passes(method, tsit5_stiff):
    """The free adaptive backward solve (diffrax's own loop; the quadrature and backsolve adjoints use the
    same) and reverse mode through the implicit forward solve (the reference, discretise-then-optimise)."""
    check_stiff(Ensemble(stiff_problem(dfx.Kvaerno5()), method)(W0.ravel()), tsit5_stiff)


@pytest.mark.slow
def test_kvaerno5_gradient_matches_central_differences_of_its_own_cost(kvaerno5_stiff):
    p = W0.ravel()
    g = np.asarray(kvaerno5_stiff(p).grad)
    for d in np.eye(2):
        assert g @ d == pytest.approx(directional_fd(kvaerno5_stiff.cost, p, d, 1e-3), rel=2e-6)


@pytest.mark.slow
def test_implicit_euler_matches_the_analytic_gradient():
    """The first-order implicit solver the issue names, with the default gradient method (loosely: first order)."""
    res = Ensemble(stiff_problem(dfx.ImplicitEuler(), rtol=1e-4, atol=1e-6, max_steps=20000), Interpolating())(W0.ravel())
    assert res.n_failed == 0
    assert float(res.J) == pytest.approx(exact_cost(W0), rel=3e-2)
    np.testing.assert_allclose(np.asarray(res.grad), exact_grad(W0), rtol=3e-2)


@pytest.mark.slow
def test_the_stage_solves_iterate_until_they_converge():
    """Van der Pol at mu = 1000 with Kvaerno5 as ctpg runs it (:func:`ctpg.solve.forward.prepared_solver`):
    diffrax's ``VeryChord`` under optimistix 0.1 stops at its second iterate with a failure code, so every
    stage that needs a third is a rejected step (on the missile one scenario ran out of ``max_steps``)."""
    mu = 1000.0
    term = dfx.ODETerm(lambda t, y, args: jnp.stack([y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]]))

    def solve(rtol, prepared=True):
        step = dfx.PIDController(rtol=rtol, atol=rtol * 1e-3, norm=optx.rms_norm)
        solver = prepared_solver(dfx.Kvaerno5(), step) if prepared else dfx.Kvaerno5()
        sol = dfx.diffeqsolve(term, solver, 0.0, 1000.0, None, jnp.array([2.0, 0.0]), stepsize_controller=step,
                              max_steps=100_000, throw=False)
        assert sol.result == dfx.RESULTS.successful
        return np.asarray(sol.ys[-1]), int(sol.stats["num_accepted_steps"] + sol.stats["num_rejected_steps"])

    (ref, _), (y, steps), (_, raw_steps) = solve(1e-10), solve(1e-6), solve(1e-6, prepared=False)
    np.testing.assert_allclose(y, ref, rtol=1e-5)  # measured 1.3e-6
    assert 4 * steps < raw_steps  # measured 278 step attempts against diffrax's own VeryChord's 2483


@pytest.mark.parametrize("name", IMEX + SDE)
def test_solvers_that_need_a_split_vector_field_are_refused_by_name_when_the_config_is_read(name, tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(f'[solver]\nname = "{name}"\n')
    with pytest.raises(ConfigError, match=rf"^solver\.name: {name} takes a vector field split into several terms") as info:
        cfgmod.load("pendulum", path=f)  # read, not yet built
    assert isinstance(info.value, CtpgError) and isinstance(info.value, ValueError)
    supported = str(info.value).split("supported: ")[1].split(", ")
    assert supported == list(supported_solvers())
    assert {"Tsit5", "Dopri5", "Kvaerno5", "ImplicitEuler"} <= set(supported) and not set(supported) & {*IMEX, *SDE}
    with pytest.raises(ProblemError, match=rf"SolverSettings\.solver: {name} takes a vector field split"):
        SolverSettings(solver=getattr(dfx, name)())


def test_an_unknown_solver_name_lists_the_supported_ones():
    with pytest.raises(ConfigError, match=r"^solver\.name: unknown diffrax adaptive solver 'HalfSolver'; supported: Bosh3, .*Kvaerno5"):
        cfgmod.from_dict({"solver": {"name": "HalfSolver"}})


PENDULUM_K5 = '[problem]\ntheta0 = [0.5]\ntheta_ref = [1.0]\n[solver]\nname = "Kvaerno5"\nrtol = 1e-8\natol = 1e-10\n'


@pytest.fixture(scope="module")
def pendulum_tsit5(tmp_path_factory):
    """The pendulum of :data:`PENDULUM_K5` with Tsit5 (the reference), from the same config."""
    f = tmp_path_factory.mktemp("tsit5") / "tsit5.toml"
    f.write_text(PENDULUM_K5.replace("Kvaerno5", "Tsit5"))
    problem = cfgmod.build_problem(cfgmod.load("pendulum", path=f))
    assert type(problem.solver.solver) is dfx.Tsit5
    return Ensemble(problem, Interpolating())(problem.p0)


@pytest.mark.slow
def test_ctpg_evaluate_with_kvaerno5_matches_tsit5(capsys, tmp_path, pendulum_tsit5):
    """``[solver] name = "Kvaerno5"`` through the config and ``ctpg evaluate`` (before: it crashed)."""
    f = tmp_path / "k5.toml"
    f.write_text(PENDULUM_K5)
    assert cli.main(["evaluate", "pendulum", "--config", str(f), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_failed"] == 0
    assert out["J"] == pytest.approx(float(pendulum_tsit5.J), rel=1e-7)
    assert out["grad_norm"] == pytest.approx(float(np.linalg.norm(np.asarray(pendulum_tsit5.grad))), rel=1e-6)


@pytest.mark.slow
def test_ctpg_evaluate_with_kvaerno5_over_two_host_devices(tmp_path, pendulum_tsit5):
    """In a fresh process with two XLA host devices (the tool's default is one per core): the implicit
    solver's linear solves inside ``shard_map`` (before: ``pytree does not match out_structure``)."""
    f = tmp_path / "k5.toml"
    f.write_text(PENDULUM_K5)
    env = {**os.environ, "XLA_FLAGS": xla_flags(2)}
    res = subprocess.run([sys.executable, "-m", "ctpg.cli.main", "evaluate", "pendulum", "--config", str(f), "--json"],
                         capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout)
    assert out["n_devices"] == 2 and out["n_failed"] == 0
    assert out["J"] == pytest.approx(float(pendulum_tsit5.J), rel=1e-7)
