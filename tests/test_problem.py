"""Problem definitions: each kind of bad input raises an error naming the piece."""

import jax.numpy as jnp
import numpy as np
import pytest

from ctpg.model.policies import MLP, Bounded, Linear, PolicyError
from ctpg.model.problem import Cost, FunctionPlant, Problem, ProblemError, SolverSettings, StateBounds
from ctpg.model.scenarios import ScenarioError, Scenarios
from ctpg.model.structures import PID, StaticFeedback
from ctpg.systems.pendulum import Pendulum


def running(t, x, xc, y, u, r):
    return jnp.sum(x**2)


def base(**changes):
    kw = dict(
        plant=Pendulum(),
        structure=PID(),
        policy=Bounded(MLP([3, 4, 3], ["tanh", "linear"]), (0.1, 0.0, 0.1), (10.0, 1.0, 2.0)),
        cost=Cost(running),
        scenarios=Scenarios(np.array([[0.1, 0.0], [0.2, 0.0]]), np.array([[0.0], [0.5]])),
        t_span=(0.0, 1.0),
    )
    kw.update(changes)
    return Problem(**kw)


def test_valid_problem_builds():
    prob = base()
    assert prob.n_s == 3 and prob.n_params == 3 * 4 + 4 + 4 * 3 + 3


def test_wrong_initial_state_size():
    with pytest.raises(ProblemError, match="scenarios.x0: initial states have size 3, plant.n_x is 2"):
        base(scenarios=Scenarios(np.zeros((2, 3)), np.zeros((2, 1))))


def test_policy_output_does_not_match_structure():
    with pytest.raises(ProblemError, match="policy: output shape \\(2,\\) does not match the structure's n_gains = 3"):
        base(policy=MLP([3, 4, 2], ["tanh", "linear"]))


def test_policy_input_size_mismatch_names_policy():
    with pytest.raises(ProblemError, match="policy \\(inputs of shape \\(3,\\)\\)"):
        base(policy=MLP([5, 4, 3], ["tanh", "linear"]))


def test_gain_bounds_lower_not_below_upper():
    with pytest.raises(PolicyError, match=r"Bounded.lower: must be < upper at output index \[1\]"):
        Bounded(MLP([3, 3], ["linear"]), (0.0, 2.0, 0.0), (1.0, 2.0, 1.0))


def test_state_bounds_lower_not_below_upper():
    with pytest.raises(ProblemError, match="StateBounds: lower >= upper at state index \\[0\\]"):
        StateBounds((1.0, 0.0), (0.0, 1.0))


def test_state_bounds_wrong_length():
    with pytest.raises(ProblemError, match="valid: StateBounds has 1 entries, plant.n_x is 2"):
        base(valid=StateBounds((-1.0,), (1.0,)))


def test_empty_scenario_set():
    with pytest.raises(ProblemError, match="scenario set is empty"):
        base(scenarios=Scenarios(np.zeros((0, 2)), np.zeros((0, 1))))
    with pytest.raises(ScenarioError, match=r"grid.theta0: the grid axis is empty, got \[\]"):
        Scenarios.grid({"theta0": []}, lambda pt: ([pt["theta0"], 0.0], [0.0]))


def test_plant_dynamics_wrong_shape():
    bad = FunctionPlant(lambda t, x, u: jnp.zeros(3), lambda t, x: x, n_x=2, n_u=1)
    with pytest.raises(ProblemError, match="plant.dynamics returns shape \\(3,\\), plant.n_x is 2"):
        base(plant=bad)


def test_control_wrong_shape():
    bad = FunctionPlant(lambda t, x, u: x, lambda t, x: x, n_x=2, n_u=2)
    with pytest.raises(ProblemError, match="structure.control returns shape \\(1,\\), plant.n_u is 2"):
        base(plant=bad)


def test_running_cost_not_scalar():
    with pytest.raises(ProblemError, match="cost.running must return a scalar"):
        base(cost=Cost(lambda t, x, xc, y, u, r: x))


def test_failing_piece_is_named():
    def broken(t, x):
        raise RuntimeError("boom")

    with pytest.raises(ProblemError, match="plant.output: evaluating it failed: RuntimeError: boom"):
        base(plant=FunctionPlant(lambda t, x, u: x, broken, n_x=2, n_u=1))


def test_bad_time_span_and_tolerances():
    with pytest.raises(ProblemError, match="t_span"):
        base(t_span=(1.0, 1.0))
    with pytest.raises(ProblemError, match=r"SolverSettings.rtol: must be > 0, got -0.001"):
        SolverSettings(rtol=-1e-3)
    with pytest.raises(ProblemError, match="SolverSettings.atol: must be > 0, got nan"):
        SolverSettings(atol=float("nan"))
    with pytest.raises(ProblemError, match="SolverSettings.solver: must be a diffrax adaptive solver object"):
        SolverSettings(solver="Tsit5")
    import diffrax

    with pytest.raises(ProblemError, match="SolverSettings.solver"):
        SolverSettings(solver=diffrax.Euler())  # not adaptive
    with pytest.raises(ProblemError, match="SolverSettings.max_steps: must be >= 1, got 0"):
        SolverSettings(max_steps=0)


def test_open_loop_and_state_feedback_are_expressible():
    from ctpg.model.structures import OpenLoop

    prob = base(structure=OpenLoop(n_gains=1), policy=MLP([1, 4, 1], ["tanh", "linear"]))
    assert prob.n_params == 4 + 4 + 4 + 1
    prob = base(structure=StaticFeedback(n_gains=1), policy=Linear(jnp.array([[-1.0, -1.0]])))
    assert prob.n_params == 2


@pytest.mark.slow
def test_time_varying_reference():
    """r(t) = a sin(t) from the scenario's reference parameter a; gradients still agree."""
    from ctpg.model.structures import FunctionStructure
    from ctpg.runs.config import method_class
    from ctpg.signoff.simulation import simulate
    from ctpg.solve.ensemble import Ensemble

    plant = FunctionPlant(lambda t, x, u: u, lambda t, x: x, n_x=1, n_u=1)
    structure = FunctionStructure(
        n_xc=0, n_gains=1,
        policy_inputs_fn=lambda t, xc, y, r: jnp.ones((1,), y.dtype),
        dynamics_fn=lambda t, xc, y, r, K: jnp.zeros((0,), y.dtype),
        control_fn=lambda t, xc, y, r, K: K[0] * (r - y),  # u = K (r(t) - x)
    )
    prob = Problem(
        plant=plant, structure=structure, policy=Linear(jnp.array([[2.0]])),
        cost=Cost(lambda t, x, xc, y, u, r: (x[0] - r[0]) ** 2 + 0.1 * u[0] ** 2),
        scenarios=Scenarios(np.array([[0.0], [0.5]]), np.array([[1.0], [2.0]])),
        t_span=(0.0, 2.0), solver=SolverSettings(rtol=1e-10, atol=1e-12, save_dt=0.1),
        reference=lambda t, r: r * jnp.sin(t),
    )
    tr = simulate(prob, prob.p0)
    np.testing.assert_allclose(tr.r[1, :, 0], 2.0 * np.sin(tr.t), rtol=1e-12, atol=1e-14)
    g = np.asarray(Ensemble(prob, method_class("interpolating")())(prob.p0).grad)
    g_ref = np.asarray(Ensemble(prob, method_class("direct")())(prob.p0).grad)
    np.testing.assert_allclose(g, g_ref, rtol=1e-8)


# ------------------------------------------------------------ plant parameters
def test_plant_parameters_are_checked_and_resolved():
    from ctpg.model.problem import PlantParameters

    pp = PlantParameters(("m", "c"), (1.0, 2.0), lower=(0.0, None))
    np.testing.assert_array_equal(pp.resolve({"c": np.array([3.0, 4.0])}, 2), [[1.0, 3.0], [1.0, 4.0]])
    assert pp.resolve({}, 3).shape == (3, 2)
    with pytest.raises(ProblemError, match=r"unknown plant parameter name\(s\) \['k'\]; the plant's parameters: m, c"):
        pp.resolve({"k": np.ones(2)}, 2)
    with pytest.raises(ProblemError, match="plant parameter m: must be > 0, got -1"):
        pp.check({"m": -1.0})
    with pytest.raises(ProblemError, match="plant parameter c: must be finite, got inf"):
        pp.check({"c": np.inf})
    with pytest.raises(ProblemError, match="PlantParameters.nominal: needs 2 entries"):
        PlantParameters(("m", "c"), (1.0,))
    with pytest.raises(ProblemError, match="nominal m: must be > 0, got 0"):
        PlantParameters(("m",), (0.0,), lower=(0.0,))


def test_problem_theta_and_unknown_scenario_parameters():
    from ctpg.systems.pendulum import pendulum_problem

    prob = pendulum_problem(theta0=(0.0,), theta_ref=(0.3,), plant_params={"mass_scale": [0.5, 2.0]})
    np.testing.assert_array_equal(prob.theta, [[0.5, 1.0], [2.0, 1.0]])  # damping_scale nominal
    assert prob.n_theta == 2 and prob.parameters.names == ("mass_scale", "damping_scale")
    with pytest.raises(ProblemError, match=r"unknown plant parameter name\(s\) \['length'\]"):
        pendulum_problem(plant_params={"length": [1.0]})
    with pytest.raises(ProblemError, match="plant parameter mass_scale: must be > 0"):
        pendulum_problem(plant_params={"mass_scale": [-1.0]})


def test_a_problem_takes_an_off_nominal_theta_through_its_varying_copy():
    """A problem whose scenarios share one theta folds it in as a constant; asked to evaluate another (an
    off-nominal operating point), ``taking`` hands the copy that passes theta through, made once."""
    from ctpg.systems.pendulum import pendulum_problem

    prob = pendulum_problem(theta0=(0.2,), theta_ref=(0.3,))
    nominal = np.asarray(prob.parameters.nominal, float)
    assert prob.taking(np.tile(nominal, (3, 1))) is prob and prob.taking(np.zeros((0, 2))) is prob
    heavy = np.array([[2.0, 1.0]])
    varying = prob.taking(heavy)
    assert varying is not prob and prob.taking(heavy) is varying  # kept: its compiled functions are reused
    x0, r, _ = prob.scenario_arrays()
    s, p, r = prob.s0(x0[0], r[0]), prob.p0, r[0]
    folded, _ = prob.closed_loop(0.0, s, p, r, jnp.asarray(heavy[0]))
    taken, _ = varying.closed_loop(0.0, s, p, r, jnp.asarray(heavy[0]))
    at_nominal, _ = prob.closed_loop(0.0, s, p, r, jnp.asarray(nominal))
    np.testing.assert_array_equal(folded, at_nominal)  # the folded problem ignores the theta it is given
    assert abs(float(taken[1] - at_nominal[1])) > 1e-3  # the copy does not
    mixed = pendulum_problem(theta0=(0.2,), theta_ref=(0.3,), plant_params={"mass_scale": [0.5, 2.0]})
    assert mixed.taking(heavy) is mixed  # nothing folded: theta already passes through


@pytest.mark.slow
def test_gradient_with_plant_parameters_away_from_nominal():
    """dJ/dp with per-scenario theta far from nominal: interpolating against direct and against
    a 4th-order central difference at rtol 1e-10 (the problem's own cost)."""
    from conftest import directional_fd
    from ctpg.solve.ensemble import Ensemble
    from ctpg.solve.gradients import Direct, Interpolating
    from ctpg.systems.pendulum import pendulum_problem

    prob = pendulum_problem(theta0=(0.2,), theta_ref=(0.3, 1.0), rtol=1e-10, atol=1e-12,
                            plant_params={"mass_scale": [0.6, 1.7], "damping_scale": [3.0]})
    assert prob.theta.shape == (4, 2) and set(prob.theta[:, 0]) == {0.6, 1.7}
    rng = np.random.default_rng(4)
    p = np.asarray(prob.p0) + 0.3 * rng.standard_normal(prob.n_params)
    ens = Ensemble(prob, Interpolating())
    res = ens(p)
    g_direct = np.asarray(Ensemble(prob, Direct())(p).grad)
    np.testing.assert_allclose(np.asarray(res.grad), g_direct, rtol=1e-7, atol=1e-10)
    d = rng.standard_normal(prob.n_params)
    d /= np.linalg.norm(d)
    fd = directional_fd(ens.cost, p, d, 1e-3)
    assert float(np.asarray(res.grad) @ d) == pytest.approx(fd, rel=1e-7)
    nominal = pendulum_problem(theta0=(0.2,), theta_ref=(0.3, 1.0), rtol=1e-10, atol=1e-12)
    assert abs(float(res.J) - float(Ensemble(nominal, Interpolating()).cost(p).J)) > 1e-3  # theta matters


_PRECISION_SCRIPT = r'''
import jax, jax.numpy as jnp, numpy as np
import ctpg
from ctpg.systems.linear import LinearPlant
kw = dict(plant=LinearPlant(np.array([[0.0, 1.0], [-1.0, -0.5]]), np.array([[0.0], [1.0]])),
          structure=ctpg.StaticFeedback(n_gains=1), cost=ctpg.Cost(running=lambda t, x, xc, y, u, r: x @ x),
          scenarios=ctpg.Scenarios(np.array([[1.0, 0.0]]), np.zeros((1, 1))))
def attempt(**more):
    try:
        return str(ctpg.Problem(policy=ctpg.Linear(jnp.array([[-0.5, -0.3]])), **kw, **more).p0.dtype)
    except ctpg.ProblemError as exc:
        return str(exc)
print(attempt())                        # x64 off, nothing asked: refused
print(attempt(dtype=jnp.float64))       # float64 asked with x64 off: refused
print(attempt(dtype=jnp.float32))       # float32 on purpose
made_before = ctpg.Linear(jnp.array([[-0.5, -0.3]]))
jax.config.update("jax_enable_x64", True)
try:
    ctpg.Problem(policy=made_before, **kw)
except ctpg.ProblemError as exc:
    print(exc)                          # a float32 policy made before x64 went on: refused
pr = ctpg.Problem(policy=made_before, **kw, dtype=jnp.float64)
print(pr.p0.dtype, ctpg.Ensemble(pr).cost(pr.p0).J.dtype)
ctpg.set_dtype("float32")
print(attempt())                        # the application selected float32
'''


@pytest.mark.slow
def test_a_problem_never_computes_in_float32_silently(tmp_path):
    """Item 9 of issue #22: the README's snippet without x64 ran in float32 while float64 is the default."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    out = subprocess.run([sys.executable, "-c", _PRECISION_SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 6, out.stdout
    assert lines[0].startswith("Problem.dtype: the problem would compute in float32 only because JAX's x64 mode is off")
    assert 'jax.config.update("jax_enable_x64", True)' in lines[0] and 'ctpg.set_dtype("float32")' in lines[0]
    assert lines[1].startswith("Problem.dtype: float64 asked for, but JAX computes in float32")
    assert lines[2] == "float32"
    assert lines[3].startswith("Problem.dtype: the policy's arrays are float32") and "dtype=jnp.float64" in lines[3]
    assert lines[4] == "float64 float64" and lines[5] == "float32"
