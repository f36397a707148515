"""Tests of the paper's missile example (ctpg.systems.missile).

The expensive objects (the full 108-scenario problem, its compiled ensembles and
their results) are module-scoped fixtures shared by the tests. float64 is enabled
by tests/conftest.py.
"""

import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import directional_fd
from ctpg.model.policies import Constant, flat_layout, from_flat, to_flat
from ctpg.model.problem import Cost, Plant, SolverSettings, Structure
from ctpg.runs import registry
from ctpg.signoff.simulation import save_times
from ctpg.solve.ensemble import Ensemble
from ctpg.solve.forward import LEFT_VALID_REGION, OK, solve_forward
from ctpg.solve.gradients import Direct, Interpolating
from ctpg.systems import missile as ms

C = ms.MissileConstants()
NOMINAL = jnp.ones(5)  # the five plant-parameter scale factors at their nominal values


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def problem():
    return ms.make_problem()


@pytest.fixture(scope="module")
def interp(problem):
    return Ensemble(problem, Interpolating())


@pytest.fixture(scope="module")
def interp_cost(problem, interp):
    return interp.cost(problem.p0)


@pytest.fixture(scope="module")
def interp_grad(problem, interp):
    return interp(problem.p0)


@pytest.fixture(scope="module")
def fixed_gain_ensemble():
    return Ensemble(ms.make_problem(policy=ms.fixed_gain_policy(1.0, 0.05, 1.0)), Interpolating())


# ------------------------------------------------------------------- plant
def test_constants_are_table_1():
    expected = dict(
        a_a=-0.3, a_n=19.373, b_n=-31.023, c_n=-9.717, d_n=-1.948,
        a_m=40.44, b_m=-64.015, c_m=2.922, d_m=-11.803,
        m=204.02, I_yy=247.439, S=0.0409, d=0.2286, omega_a=150.0, zeta_a=0.7,
        rho0=1.225, H=8435.0, gamma_a=1.4, R_a=286.0, T0=288.15, lam=0.0065, g=9.8,
    )  # fmt: skip
    assert dataclasses.asdict(C) == expected
    with pytest.raises(dataclasses.FrozenInstanceError):
        C.m = 1.0


def test_protocols_and_sizes():
    plant, ap = ms.MissilePlant(), ms.ThreeLoopAutopilot()
    assert isinstance(plant, Plant) and isinstance(ap, Structure)
    assert (plant.n_x, plant.n_u, ap.n_xc, ap.n_gains) == (7, 1, 2, 3)
    assert ms.X_NAMES == ("h", "V", "alpha", "q", "theta", "delta", "delta_dot")
    assert ms.Y_NAMES[ms.Y_AZ] == "a_z" and ms.Y_NAMES[ms.Y_H] == "h" and len(ms.Y_NAMES) == 7


def test_derivatives_at_initial_state():
    """x0 = (5000 m, 700 m/s, 0, ...), delta_c = 0: only V and alpha move.

    By hand: rho = 1.225 e^{-5000/8435}, V_s = sqrt(1.4 * 286 * (288.15 - 32.5)),
    M = 700 / V_s = 2.1879032, dV = QS/m * a_a = -9.9778742, dalpha = g / V = 0.014.
    """
    plant = ms.MissilePlant()
    x = jnp.array([5000.0, 700.0, 0, 0, 0, 0, 0])
    dx = np.asarray(plant.dynamics(0.0, x, jnp.zeros(1), NOMINAL))
    y = np.asarray(plant.output(0.0, x, NOMINAL))
    assert y[ms.Y_AZ] == 0.0
    np.testing.assert_allclose(y[ms.Y_MACH], 2.187903, rtol=1e-6)
    np.testing.assert_allclose(dx[ms.X_V], -9.977874, rtol=1e-6)
    np.testing.assert_allclose(dx[ms.X_ALPHA], 9.8 / 700.0, rtol=1e-12)
    others = [ms.X_H, ms.X_Q, ms.X_THETA, ms.X_DELTA, ms.X_DELTA_DOT]
    np.testing.assert_array_equal(dx[others], 0.0)
    np.testing.assert_array_equal(y[[ms.Y_Q, ms.Y_GAMMA, ms.Y_ABS_ALPHA]], 0.0)
    np.testing.assert_array_equal(y[[ms.Y_V, ms.Y_H]], [700.0, 5000.0])


def _random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.array([3000, 500, -0.4, -2, -0.5, -0.3, -10])
    hi = np.array([9000, 1000, 0.4, 2, 0.5, 0.3, 10])
    return rng.uniform(lo, hi, size=(n, 7)), rng.uniform(-0.3, 0.3, size=(n, 1))


def test_dynamics_against_numpy_reference():
    """The equations of the spec, written out again in numpy, at random states."""
    plant = ms.MissilePlant()
    xs, us = _random_states(20)
    for x, u in zip(xs, us):
        h, V, al, q, th, de, ded = x
        rho = C.rho0 * np.exp(-h / C.H)
        M = V / np.sqrt(C.gamma_a * C.R_a * (C.T0 - C.lam * h))
        Q, ga = rho * V**2 / 2, th - al
        CN = C.a_n * al**3 + C.b_n * al * abs(al) + C.c_n * (2 - M / 3) * al + C.d_n * de
        CM = C.a_m * al**3 + C.b_m * al * abs(al) + C.c_m * (-7 + 8 * M / 3) * al + C.d_m * de
        CA = C.a_a
        expected = [
            V * np.sin(ga),
            Q * C.S / C.m * (CN * np.sin(al) + CA * np.cos(al)) - C.g * np.sin(ga),
            Q * C.S / (C.m * V) * (CN * np.cos(al) - CA * np.sin(al)) + C.g / V * np.cos(ga) + q,
            Q * C.S * C.d / C.I_yy * CM,
            q,
            ded,
            -(C.omega_a**2) * (de - u[0]) - 2 * C.zeta_a * C.omega_a * ded,
        ]
        a_z = Q * C.S / C.m * (CN * np.cos(al) - CA * np.sin(al))
        np.testing.assert_allclose(plant.dynamics(0.0, jnp.asarray(x), jnp.asarray(u), NOMINAL), expected, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(
            plant.output(0.0, jnp.asarray(x), NOMINAL), [a_z, q, V, ga, abs(al), M, h], rtol=1e-12, atol=1e-12
        )


def test_az_is_the_papers_definition():
    """a_z (closed form) = -V dgamma/dt - g cos(gamma) with dgamma/dt = q - dalpha/dt."""
    plant = ms.MissilePlant()
    xs, us = _random_states(10, seed=1)
    for x, u in zip(jnp.asarray(xs), jnp.asarray(us)):
        dx, y = plant.dynamics(0.0, x, u, NOMINAL), plant.output(0.0, x, NOMINAL)
        dgamma = dx[ms.X_THETA] - dx[ms.X_ALPHA]
        paper = -x[ms.X_V] * dgamma - C.g * jnp.cos(y[ms.Y_GAMMA])
        np.testing.assert_allclose(y[ms.Y_AZ], paper, rtol=1e-10, atol=1e-9)
        aero = plant.aero(x, NOMINAL)
        assert float(aero.a_z) == float(y[ms.Y_AZ]) and float(aero.M) == float(y[ms.Y_MACH])


def test_float32_preserved():
    plant, ap = ms.MissilePlant(), ms.ThreeLoopAutopilot()
    xs, us = _random_states(1, seed=2)
    x64, u64 = jnp.asarray(xs[0]), jnp.asarray(us[0])
    x, u = x64.astype(jnp.float32), u64.astype(jnp.float32)
    t = jnp.float32(0.5)
    dx, y = plant.dynamics(t, x, u, NOMINAL.astype(jnp.float32)), plant.output(t, x, NOMINAL.astype(jnp.float32))
    f32 = lambda v: jnp.array(v, jnp.float32)
    xc, r, K = f32([0.1, 20.0]), f32([50.0]), f32([1, 0.1, 0.5])
    outs = [dx, y, ap.xc0(r), ap.policy_inputs(t, xc, y, r), ap.dynamics(t, xc, y, r, K), ap.control(t, xc, y, r, K),
            ms.running_cost(t, x, xc, y, u, r)]  # fmt: skip
    assert all(o.dtype == jnp.float32 for o in outs)
    np.testing.assert_allclose(dx, plant.dynamics(0.5, x64, u64, NOMINAL), rtol=1e-4, atol=1e-3)
    pol = ms.make_policy(dtype=jnp.float32)
    assert pol(y[jnp.array([ms.Y_ABS_ALPHA, ms.Y_MACH, ms.Y_H])]).dtype == jnp.float32


# --------------------------------------------------------------- controller
def test_autopilot_and_cost_equations():
    ap = ms.ThreeLoopAutopilot()
    y = jnp.array([30.0, 0.2, 800.0, 0.1, 0.05, 2.5, 6000.0])  # a_z, q, V, gamma, |alpha|, M, h
    xc, r, K = jnp.array([0.3, 40.0]), jnp.array([50.0]), jnp.array([1.5, 0.1, 0.7])
    np.testing.assert_array_equal(ap.xc0(r), [0.0, 0.0])
    np.testing.assert_array_equal(ap.policy_inputs(0.0, xc, y, r), [0.05, 2.5, 6000.0])
    dxc = ap.dynamics(0.0, xc, y, r, K)
    np.testing.assert_allclose(dxc[0], 1.5 * (50 - 30) + 0.2 + (50 + 9.8 * np.cos(0.1)) / 800, rtol=1e-14)
    np.testing.assert_allclose(dxc[1], (50 - 40) / 0.2, rtol=1e-14)
    u = ap.control(0.0, xc, y, r, K)
    assert u.shape == (1,)
    np.testing.assert_allclose(u[0], 0.1 * 0.3 + 0.7 * 0.2, rtol=1e-14)
    x = jnp.array([6000.0, 800, -0.05, 0.2, 0.05, 0.01, 0.9])
    L = ms.running_cost(0.0, x, xc, y, u, r)
    expected = 100 * ((30 - 40) / 51) ** 2 + 0.01 * (0.17 / (5 * np.pi / 36)) ** 2 + 0.1 * (0.9 / 1.5) ** 2
    np.testing.assert_allclose(L, expected, rtol=1e-14)
    np.testing.assert_allclose(ms.reference_model_az(0.2, 10.0), 10 * (1 - np.exp(-1)), rtol=1e-14)


@pytest.mark.slow
def test_reference_model_closed_form(problem):
    """a_z_ref(t) = a_z_cmd (1 - exp(-5 t)) along closed-loop simulations."""
    pr = problem.with_(solver=dataclasses.replace(problem.solver, max_steps=20000))
    ts = jnp.asarray(save_times(pr))
    assert ts.shape == (301,)
    x0s, rs, thetas = pr.scenario_arrays()
    for j in (0, 7):  # a_z_cmd = -100 and 75
        sol = solve_forward(pr, pr.p0, x0s[j], rs[j], thetas[j], ts=ts, rtol=1e-9, atol=1e-12)
        cmd = float(rs[j, 0])
        az_ref = np.asarray(sol.ys[:301, pr.n_x + ms.XC_AZ_REF])
        # observed: max error 1e-13
        np.testing.assert_allclose(az_ref, cmd * (1 - np.exp(-5 * np.asarray(ts))), rtol=0, atol=1e-10 * abs(cmd))


# ------------------------------------------------------------------ policy
def test_parameter_counts(problem):
    for case in ("base", "unscaled", "discrete"):
        pol = ms.make_policy(case)
        shapes = [s for _, s, _, _ in flat_layout(pol)]
        assert shapes == [(10, 3), (10, 10), (3, 10), (10,), (10,), (3,)]
        assert flat_layout(pol)[-1][3] == 183
    assert problem.n_params == 183
    assert ms.make_problem("unscaled").n_params == 183
    p0 = np.asarray(problem.p0)
    assert np.count_nonzero(p0) == 30 + 100 + 30  # Glorot weights, zero biases
    lo, hi = np.array(ms.K_LB), np.array(ms.K_UB)
    np.testing.assert_array_equal(ms.make_policy(init="zeros")(jnp.ones(3)), lo + 0.5 * (hi - lo))


def _numpy_mlp(unscaled, x):
    """The unscaled policy Normalised(MLP) evaluated in numpy."""
    mlp = unscaled.inner
    z = np.asarray(x) / np.array(ms.INPUT_SCALE)
    for k, (W, b) in enumerate(zip(mlp.weights, mlp.biases)):
        z = np.asarray(W) @ z + np.asarray(b)
        if k < 2:
            z = np.tanh(z)
    return z


def test_gains_strictly_inside_bounds_and_unscaled_raw_outputs():
    rng = np.random.default_rng(3)
    base, unscaled = ms.make_policy("base", seed=5), ms.make_policy("unscaled", seed=5)
    lo, hi = np.array(ms.K_LB), np.array(ms.K_UB)
    inputs = rng.uniform([0, 0, 0], [np.pi / 2, 5, 20000], size=(200, 3))
    for x in inputs:
        z = _numpy_mlp(unscaled, x)
        raw = np.asarray(unscaled(jnp.asarray(x)))
        np.testing.assert_allclose(raw, z, rtol=1e-12, atol=1e-14)
        K = np.asarray(base(jnp.asarray(x)))
        assert np.all(K > lo) and np.all(K < hi)
        np.testing.assert_allclose(K, lo + (hi - lo) / (1 + np.exp(-z)), rtol=1e-12)
    # random parameter vectors too (base case): always strictly inside
    n = to_flat(base).size
    for _ in range(20):
        pol = from_flat(base, rng.normal(0.0, 1.0, n))
        K = np.asarray(jax.vmap(pol)(jnp.asarray(inputs)))
        assert np.all(K > lo) and np.all(K < hi)
    # the unscaled network is unbounded: its raw outputs leave the box somewhere
    big = from_flat(unscaled, rng.normal(0.0, 3.0, n))
    raw = np.asarray(jax.vmap(big)(jnp.asarray(inputs)))
    assert np.any(raw < lo) or np.any(raw > hi)


def test_fixed_gain_policy():
    pol = ms.fixed_gain_policy(1.5, 0.05, 0.8)
    for x in (jnp.zeros(3), jnp.array([0.3, 3.0, 9000.0])):
        np.testing.assert_array_equal(pol(x), [1.5, 0.05, 0.8])
    pr = ms.make_problem(policy=pol)
    assert pr.n_params == 3
    np.testing.assert_array_equal(pr.p0, [1.5, 0.05, 0.8])


# --------------------------------------------------------------- scenarios
def test_scenario_grid_order():
    sc = ms.scenario_grid()
    assert len(sc) == 108 and sc.x0.shape == (108, 7) and sc.r.shape == (108, 1)
    assert list(sc.labels) == ["h0", "V0", "az_cmd"]
    for j, (h0, V0, az) in {0: (5000, 700, -100), 49: (6000, 900, 0), 107: (8000, 900, 100),
                             1: (5000, 700, -75), 9: (5000, 800, -100), 27: (6000, 700, -100)}.items():  # fmt: skip
        np.testing.assert_array_equal(sc.x0[j], [h0, V0, 0, 0, 0, 0, 0])
        np.testing.assert_array_equal(sc.r[j], [az])
        assert sc.point(j) == {"h0": h0, "V0": V0, "az_cmd": az}
    assert sorted(set(sc.r[:, 0])) == list(np.arange(-100.0, 101.0, 25.0))


# ----------------------------------------------------------------- problem
def test_make_problem_settings(problem):
    assert problem.t_span == (0.0, 3.0)
    s = problem.solver
    assert (type(s.solver).__name__, s.rtol, s.atol, s.save_dt, s.max_steps) == ("Tsit5", 1e-3, 1e-6, 0.01, ms.MAX_STEPS)
    assert problem.cost.terminal is None and problem.cost.regulariser.weight == 1e-4
    assert problem.failure_cost == ms.FAILURE_COST and np.isfinite(problem.failure_cost)
    assert problem.valid == ms.valid_region()
    np.testing.assert_array_equal(ms.make_problem("discrete").p0, problem.p0)
    assert not np.array_equal(ms.make_problem(seed=1).p0, problem.p0)
    with pytest.raises(ValueError, match="unknown missile case"):
        ms.make_problem("nope")
    # the regulariser over all 183 parameters, biases included
    p = jnp.arange(183.0)
    np.testing.assert_allclose(problem.cost.R(p), 1e-4 * float(jnp.sum(p**2)), rtol=1e-14)


def test_valid_region():
    v = ms.valid_region()
    assert len(v.lower) == 7
    healthy = jnp.array([5000.0, 700, 0.3, 2.0, 0.5, 0.5, 20.0])
    assert bool(v.contains(healthy))
    outside = [(0, 6e4), (0, -2e4), (1, 5.0), (1, 6e3), (2, 1.6), (2, -1.6), (3, 60.0), (3, -60.0),
               (4, 11.0), (4, -11.0), (5, 2.1), (5, -2.1), (6, 2e3), (6, -2e3)]  # fmt: skip
    for i, value in outside:
        assert not bool(v.contains(healthy.at[i].set(value))), (ms.X_NAMES[i], value)


def test_full_ensemble_cost_at_glorot_init(problem, interp_cost):
    res = interp_cost
    ps = res.per_scenario
    assert np.isfinite(float(res.J)) and res.n_failed == 0
    assert np.all(np.asarray(ps.status) == OK)
    np.testing.assert_allclose(np.asarray(ps.t_end), 3.0)
    cost = np.asarray(ps.cost)
    # observed: J = 275.52, per-scenario costs 47.4 ... 1189.4
    assert 100 < float(res.J) < 500
    assert cost.min() > 0 and cost.max() < problem.failure_cost / 5
    steps = np.asarray(ps.fwd_accepted) + np.asarray(ps.fwd_rejected)
    assert steps.max() < problem.solver.max_steps / 4  # observed <= 317


@pytest.mark.slow
def test_interpolating_vs_direct_full_ensemble(problem, interp_cost, interp_grad):
    direct = Ensemble(problem, Direct())(problem.p0)
    assert direct.n_failed == 0 and interp_grad.n_failed == 0
    np.testing.assert_allclose(float(interp_grad.J), float(direct.J), rtol=1e-12)
    np.testing.assert_allclose(float(interp_grad.J), float(interp_cost.J), rtol=1e-12)
    gi, gd = np.asarray(interp_grad.grad), np.asarray(direct.grad)
    rel = np.linalg.norm(gi - gd) / np.linalg.norm(gd)
    assert rel < 1e-2  # observed 1.3e-4 (2.4e-3 with grid='adaptive'; both carry O(rtol = 1e-3) discretisation error)
    bwd = np.asarray(interp_grad.per_scenario.bwd_accepted) + np.asarray(interp_grad.per_scenario.bwd_rejected)
    assert bwd.max() < problem.solver.max_steps / 4  # observed <= 240 (forward grid, subdivided where needed)


@pytest.mark.slow
def test_interpolating_vs_finite_differences(problem):
    """Directional derivatives on 3 scenarios at rtol 1e-10 against a 4th-order central difference."""
    pr = problem.with_(
        scenarios=problem.scenarios.subset([0, 49, 89]),
        solver=SolverSettings(rtol=1e-10, atol=1e-12, save_dt=0.01, max_steps=20000),
        cost=Cost(ms.running_cost),  # no regulariser: compare the simulated part only
    )
    ens = Ensemble(pr, Interpolating())
    res = ens(pr.p0)
    assert res.n_failed == 0
    g = np.asarray(res.grad)
    J = lambda p: float(ens.cost(p).J)
    rng = np.random.default_rng(1)
    eps = 3e-3
    for _ in range(3):
        v = rng.standard_normal(pr.n_params)
        v /= np.linalg.norm(v)
        fd = (8 * (J(pr.p0 + eps * v) - J(pr.p0 - eps * v)) - (J(pr.p0 + 2 * eps * v) - J(pr.p0 - 2 * eps * v))) / (
            12 * eps
        )
        # observed relative errors 1e-8 ... 3e-8
        np.testing.assert_allclose(g @ v, fd, rtol=1e-6)


def test_fixed_gains_healthy_and_divergence_penalised(fixed_gain_ensemble):
    ens = fixed_gain_ensemble
    for gains in ([1.0, 0.05, 1.0], [0.3, 0.2, 1.0], [0.1, 0.2, 0.3]):
        res = ens.cost(jnp.array(gains))
        assert res.n_failed == 0, gains  # sensible fixed gains never trip the valid region
        assert float(jnp.max(res.per_scenario.cost)) < ens.problem.failure_cost / 10  # observed <= 260
    bad = ens.cost(jnp.array([1.0, -0.05, 1.0]))  # wrong-signed integral gain: every scenario diverges
    ps = bad.per_scenario
    assert bad.n_failed == 108 and np.all(np.asarray(ps.status) == LEFT_VALID_REGION)
    np.testing.assert_array_equal(np.asarray(ps.cost), ms.FAILURE_COST)
    assert np.all(np.asarray(ps.t_end) < 3.0)
    np.testing.assert_allclose(float(bad.J), ms.FAILURE_COST + 1e-4 * (1 + 0.05**2 + 1), rtol=1e-12)


@pytest.mark.slow
def test_float32_ensemble_in_a_float32_process():
    """With x64 off (a fresh process), the float32 problem runs in float32 and matches float64."""
    code = textwrap.dedent(
        """
        import jax, jax.numpy as jnp, numpy as np
        from ctpg.solve.ensemble import Ensemble
        from ctpg.solve.gradients import Interpolating
        from ctpg.systems import missile as ms
        sc = ms.scenario_grid(h0=(5000, 8000), V0=(700, 900), az_cmd=(-100, 0, 50))
        pr = ms.make_problem(dtype=jnp.float32, scenarios=sc)
        r = Ensemble(pr, Interpolating()).cost(pr.p0)
        print(pr.p0.dtype, r.J.dtype, r.n_failed, float(r.J))
        """
    )
    env = dict(os.environ, JAX_ENABLE_X64="0", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    p_dtype, j_dtype, n_failed, J32 = out.stdout.split()[-4:]
    assert (p_dtype, j_dtype, n_failed) == ("float32", "float32", "0")
    pr64 = ms.make_problem(scenarios=ms.scenario_grid(h0=(5000, 8000), V0=(700, 900), az_cmd=(-100, 0, 50)))
    p32 = ms.make_problem(dtype=jnp.float32).p0  # float32 Glorot draws differ from float64 ones
    J64 = float(Ensemble(pr64, Interpolating()).cost(jnp.asarray(p32, jnp.float64)).J)
    np.testing.assert_allclose(float(J32), J64, rtol=1e-4)


# -------------------------------------------------------- plant parameters
def test_plant_parameters_scale_the_coefficients_and_the_actuator():
    """ca/cn/cm_scale multiply C_A, C_N, C_M (so the moment, the forces and a_z); wa/za_scale the
    actuator's omega_a and zeta_a: checked against the nominal model's own terms."""
    plant = ms.MissilePlant()
    assert plant.parameters.names == ("ca_scale", "cn_scale", "cm_scale", "wa_scale", "za_scale")
    xs, us = _random_states(5, seed=7)
    theta = jnp.array([1.2, 0.9, 1.1, 1.3, 0.8])
    for x, u in zip(jnp.asarray(xs), jnp.asarray(us)):
        a0, a1 = plant.aero(x, NOMINAL), plant.aero(x, theta)
        np.testing.assert_allclose([a1.C_A, a1.C_N, a1.C_M], [1.2 * a0.C_A, 0.9 * a0.C_N, 1.1 * a0.C_M], rtol=1e-14)
        al = x[ms.X_ALPHA]
        np.testing.assert_allclose(a1.a_z, a0.Q * C.S / C.m * (a1.C_N * jnp.cos(al) - a1.C_A * jnp.sin(al)), rtol=1e-12)
        d0, d1 = plant.dynamics(0.0, x, u, NOMINAL), plant.dynamics(0.0, x, u, theta)
        np.testing.assert_allclose(d1[ms.X_Q], 1.1 * d0[ms.X_Q], rtol=1e-13)
        w, z = 1.3 * C.omega_a, 0.8 * C.zeta_a
        de, ded = x[ms.X_DELTA], x[ms.X_DELTA_DOT]
        np.testing.assert_allclose(d1[ms.X_DELTA_DOT], -(w**2) * (de - u[0]) - 2 * z * w * ded, rtol=1e-12)
        y1 = plant.output(0.0, x, theta)
        assert float(y1[ms.Y_AZ]) == float(a1.a_z)


@pytest.mark.slow
def test_nominal_cost_and_gradient_unchanged(interp_grad):
    """At the Glorot point of seed 0 the 108-scenario J is the value computed before plant
    parameters existed (commit 1e3c751: 275.523790554887): nominal parameters enter as
    constants that XLA folds away. The same bits on the CPU where it was recorded (an Intel
    Xeon); XLA's code for another CPU (an AMD EPYC with AVX2 and no AVX-512) differs in the last
    bits, which the adaptive step sequences amplify: J = 275.52378425350526 there (2.3e-8
    relative) and the gradient norm 3517.1555371314544 (5.1e-6; the costate solve's own error
    is about 1e-4). Hence the tolerances, far below what a change of the model or cost moves."""
    assert float(interp_grad.J) == pytest.approx(275.523790554887, rel=1e-6)
    assert float(interp_grad.grad_norm) == pytest.approx(3517.137501090008, rel=1e-4)


@pytest.mark.slow
def test_uncertain_ensemble_cost_matches_single_parameter_runs(problem):
    """A grid over cm_scale is the union of the single-value problems (the vmapped theta path
    against the constant path), and the moment factor changes the cost."""
    pol = ms.fixed_gain_policy(1.0, 0.05, 1.0)
    grid = ms.scenario_grid([5000.0, 6000.0], [700.0], [0.0], plant_params={"cm_scale": [0.8, 1.2]})
    both = Ensemble(problem.with_(scenarios=grid, policy=pol), Interpolating()).cost(jnp.asarray([1.0, 0.05, 1.0]))
    costs = np.asarray(both.per_scenario.cost)
    for k, cm in enumerate((0.8, 1.2)):
        one = Ensemble(problem.with_(scenarios=grid.subset([k, k + 2]).with_params({"cm_scale": cm}), policy=pol),
                       Interpolating()).cost(jnp.asarray([1.0, 0.05, 1.0]))
        # the same model; the constant and the vmapped parameter differ in the last bits, which the
        # adaptive step sequence amplifies (observed 1.2e-9 relative)
        np.testing.assert_allclose(costs[[k, k + 2]], np.asarray(one.per_scenario.cost), rtol=1e-7)
    assert abs(costs[0] - costs[1]) > 1e-3 * costs[0]


def test_constant_case_is_three_bounded_gains_everywhere():
    """``--case constant``: 3 parameters, gains at mid-bounds at the start, the same at every
    scheduling input, and the trained baseline committed in docs/results lies inside the bounds."""
    from ctpg.runs import config

    problem = config.build_problem(config.load("missile", "constant"))
    p = to_flat(problem.policy)
    assert p.shape == (3,) and np.all(np.asarray(p) == 0.0)
    mid = (np.asarray(ms.K_LB) + np.asarray(ms.K_UB)) / 2
    for inputs in ([0.0, 2.0, 5000.0], [0.4, 3.5, 9000.0]):
        np.testing.assert_allclose(problem.policy(jnp.asarray(inputs)), mid, rtol=1e-15)
    z = np.load(os.path.join(os.path.dirname(__file__), "..", "docs", "results", "params_best_constant.npy"))
    K = np.asarray(from_flat(problem.policy, jnp.asarray(z))(jnp.zeros(3)))
    assert np.all(K > np.asarray(ms.K_LB)) and np.all(K < np.asarray(ms.K_UB))


def test_policy_kind_errors_name_the_key():
    from ctpg.runs import config

    with pytest.raises(config.ConfigError, match=r"problem\.policy\.kind: expected one of \['network', 'constant'\], got 'table'"):
        ms.from_config(policy={"kind": "table"})
    with pytest.raises(config.ConfigError, match=r"problem\.policy\.scaling: a constant policy"):
        ms.from_config(policy={"kind": "constant", "scaling": False})


def test_robust_case_and_validation_model():
    """Case robust: 4 uncertainty draws per grid point; the validation model samples alpha0 != 0
    and the five scale factors around the training envelope."""
    from ctpg.cli import jobs
    from ctpg.runs import config as cfgmod
    from ctpg.signoff import montecarlo as val

    prob = cfgmod.build_problem(cfgmod.load("missile", "robust"))
    assert len(prob.scenarios) == 4 * 108 and prob.theta.shape == (432, 5)
    for i, name in enumerate(prob.parameters.names):
        lo, hi = (0.9, 1.1) if name in ("wa_scale", "za_scale") else (0.8, 1.2)
        assert np.all((prob.theta[:, i] >= lo) & (prob.theta[:, i] <= hi)) and np.ptp(prob.theta[:, i]) > 0.1 * (hi - lo)
    np.testing.assert_array_equal(prob.scenarios.x0[::4], ms.scenario_grid().x0)
    settings = jobs.settings_for(prob, "missile")
    scen = val.sample(prob, settings, 50, 0)
    np.testing.assert_array_equal(scen.x0[:, 2], scen.labels["alpha"])
    np.testing.assert_array_equal(scen.x0[:, 0], scen.labels["h0"])
    assert np.all(np.abs(scen.labels["alpha"]) <= np.radians(2)) and np.ptp(scen.labels["az_cmd"]) > 150
    assert settings.peaks == ["delta", "delta_dot", "alpha"]
    with pytest.raises(cfgmod.ConfigError, match=r"unknown problem.scenarios.uncertainty name\(s\) \['cx_scale'\]"):
        cfgmod.build_problem(cfgmod.load("missile", "robust").replace(problem={"scenarios": {"uncertainty": {"cx_scale": [0.9, 1.1]}}}))


@pytest.mark.slow
def test_signoff_case():
    """Case signoff (issue #21): 216 scenarios (the paper's heights and speeds, commands +-50, 75, 100,
    3 airframes each, each from its own initial alpha in +-2 deg), hard frozen-loop margin requirements
    at low alpha (a disk skewed toward gain increase guaranteeing an upper 6 dB and 30 deg; where the
    airframe is unstable, at Mach 2.7 to 2.9 and alpha 2 deg and at Mach 2.7 and 2.8 and alpha 0, one
    skewed toward gain decrease guaranteeing a lower 6 dB; 3 dB / 20 deg with a stability margin at the
    weak-airframe corner), the three-loop autopilot with the command feedforward K_F, network seed 1,
    7 augmented-Lagrangian rounds, no mining."""
    from ctpg.model.requirements import Margins, disk_gain_phase
    from ctpg.runs import config as cfgmod

    cfg = cfgmod.load("missile", "signoff")
    prob = cfgmod.build_problem(cfg)
    assert cfg.experiment.seed == 1
    assert prob.structure.feedforward and prob.names.K == ("K_A", "K_I", "K_R", "K_F") and prob.n_params == 194
    assert prob.policy.inner.upper[3] == -prob.policy.inner.lower[3] == ms.K_F_MAX
    assert len(prob.scenarios) == 3 * 72 and prob.theta.shape == (216, 5) and np.ptp(prob.theta[:, 2]) > 0.3
    commands = [-100.0, -75.0, -50.0, 50.0, 75.0, 100.0]
    grid = ms.scenario_grid(az_cmd=commands)
    np.testing.assert_array_equal(np.delete(prob.scenarios.x0[::3], 2, axis=1), np.delete(grid.x0, 2, axis=1))
    np.testing.assert_array_equal(prob.scenarios.r[::3], grid.r)
    assert np.ptp(prob.scenarios.x0[:, 2]) > np.radians(3.5) and np.all(np.abs(prob.scenarios.x0[:, 2]) <= np.radians(2.0))
    frozen, unstable, weak, unstable0 = prob.requirements
    assert [r.name for r in prob.requirements] == ["low_alpha", "unstable_airframe", "weak_airframe", "unstable_alpha0"]
    assert isinstance(frozen, Margins) and (frozen.gm_db, frozen.pm_deg, frozen.skew, frozen.hard) == (3.93, 30.0, 0.75, True)
    assert len(frozen.at.t) == 2 * 3 * 3 and len(unstable.at.t) == 3 * 3 and len(unstable0.at.t) == 2 * 3
    for u in (unstable, unstable0):
        assert (u.gm_db, u.pm_deg, u.skew) == (4.44, 30.0, -0.5)
    assert max(frozen.at.coords["mach"]) == 2.6 and set(unstable.at.coords["mach"]) == {2.7, 2.8, 2.9}
    assert set(unstable.at.coords["alpha_deg"]) == {2.0} and set(unstable0.at.coords["alpha_deg"]) == {0.0}
    assert set(unstable0.at.coords["mach"]) == {2.7, 2.8}
    # the low-alpha disk guarantees an upper gain margin of 6 dB and 30 deg of phase
    a, s = float(frozen.alpha_required[0]), 0.75
    _, _, pm = disk_gain_phase(a, s)
    assert 20 * np.log10((2 + a * (1 - s)) / (2 - a * (1 + s))) >= 6.0 and pm >= 30.0 and a < 0.54
    # the weak airframe: 10 alphas x 4 Mach x 3 heights at C_N 1.2, C_M 0.8, its theta passed through
    assert (weak.gm_db, weak.pm_deg, weak.stability_margin) == (3.0, 20.0, 0.05) and len(weak.at.t) == 120
    np.testing.assert_array_equal(weak.at.theta[:, 1:3], np.tile([1.2, 0.8], (120, 1)))
    # the skewed disk guarantees a lower gain margin of 6 dB (the sign-off's) and 30 deg of phase
    g_min, _, pm = disk_gain_phase(float(unstable.alpha_required[0]), -0.5)
    assert -20 * np.log10(g_min) >= 6.0 and pm >= 30.0
    assert cfg.mining.rounds == 0 and cfg.constraints.rounds == 7 and (cfg.adam.batch, cfg.bfgs.iterations) == (0, 60)
    assert "signoff" in registry.builtin("missile").cases
    # the ablations' switches: no requirements (an empty array replaces the tables), the nominal airframe (copies = 0)
    off = cfg.replace(problem={"scenarios": {"copies": 0}})
    nominal = cfgmod.build_problem(off)
    assert len(nominal.scenarios) == 72 and np.all(nominal.theta == 1.0)
    assert cfgmod.from_dict({**cfgmod.read_toml_text(cfgmod.to_toml(cfg)), "requirements": []}).requirements == ()
    with pytest.raises(cfgmod.ConfigError, match=r"problem.scenarios.copies: expected an integer >= 0"):
        cfgmod.build_problem(cfg.replace(problem={"scenarios": {"copies": -1}}))


def test_initial_alpha_draws():
    """``[problem.scenarios] alpha0_deg = [low, high]``: each scenario starts at its own angle of
    attack drawn in that range (labelled ``alpha`` in rad, as ``ctpg validate`` names it); the
    grid, commands and plant parameters are those without it; a bad range is named."""
    from ctpg.runs import config as cfgmod

    cfg = cfgmod.load("missile", "robust")
    plain = cfgmod.build_problem(cfg)
    drawn = cfgmod.build_problem(cfg.replace(problem={"scenarios": {"alpha0_deg": [-2.0, 2.0]}}))
    alpha = drawn.scenarios.x0[:, 2]
    assert np.all(plain.scenarios.x0[:, 2] == 0.0) and np.ptp(alpha) > np.radians(3.5)
    assert np.all(np.abs(alpha) <= np.radians(2.0))
    np.testing.assert_array_equal(drawn.scenarios.labels["alpha"], alpha)
    np.testing.assert_array_equal(np.delete(drawn.scenarios.x0, 2, axis=1), np.delete(plain.scenarios.x0, 2, axis=1))
    np.testing.assert_array_equal(drawn.theta, plain.theta)
    np.testing.assert_array_equal(drawn.scenarios.r, plain.scenarios.r)
    # a point off the grid is built at its own alpha
    pt = {**drawn.scenarios.point(5), "alpha": 0.01}
    np.testing.assert_allclose(drawn.scenarios.select(pt).x0[0, 2], 0.01)
    with pytest.raises(cfgmod.ConfigError, match=r"problem.scenarios.alpha0_deg: expected \[low, high\]"):
        cfgmod.build_problem(cfg.replace(problem={"scenarios": {"alpha0_deg": [2.0]}}))


# ---------------------------------------------------------- command feedforward
def test_feedforward_autopilot_equations_and_config():
    """``delta_c = K_I x_int + K_R q + K_F a_z_ref``; the config's structure name builds it, and bad sizes name the key."""
    from ctpg.runs import config

    ap = ms.ThreeLoopAutopilot(feedforward=True)
    assert (ap.n_gains, ap.gain_names(), ms.ThreeLoopAutopilot().n_gains) == (4, ("K_A", "K_I", "K_R", "K_F"), 3)
    y = jnp.array([30.0, 0.2, 800.0, 0.1, 0.05, 2.5, 6000.0])
    xc, r = jnp.array([0.3, 40.0]), jnp.array([50.0])
    u = ap.control(0.0, xc, y, r, jnp.array([1.5, 0.1, 0.7, 2e-3]))
    np.testing.assert_allclose(u[0], 0.1 * 0.3 + 0.7 * 0.2 + 2e-3 * 40.0, rtol=1e-14)
    three = ms.ThreeLoopAutopilot()
    assert ap.trim_note().endswith("K_I x_int + K_R q + K_F a_z_ref = delta)") and three.trim_note().endswith("K_R q = delta)")
    np.testing.assert_array_equal(ap.dynamics(0.0, xc, y, r, jnp.array([1.5, 0.1, 0.7, 2e-3])),
                                  three.dynamics(0.0, xc, y, r, jnp.array([1.5, 0.1, 0.7])))
    pr = ms.from_config(structure="three_loop_feedforward")
    assert pr.structure.feedforward and pr.names.K == ("K_A", "K_I", "K_R", "K_F") and pr.n_params == 10 * 3 + 10 * 10 + 10 * 4 + 24
    K = np.asarray(pr.policy_at(pr.p0)(jnp.array([0.1, 2.5, 6000.0])))
    assert K.shape == (4,) and abs(K[3]) < ms.K_F_MAX
    with pytest.raises(config.ConfigError, match=r"problem\.policy\.widths: .*'three_loop_feedforward' maps 3 inputs "
                                                 r"\(abs_alpha, M, h\) to 4 gains \(K_A, K_I, K_R, K_F\), got \[3, 10, 10, 3\]"):
        ms.from_config(structure="three_loop_feedforward", policy={"widths": [3, 10, 10, 3]})
    with pytest.raises(config.ConfigError, match=r"problem\.policy\.k_ub: structure 'three_loop' has 3 gains .*got 4 bounds"):
        ms.from_config(policy={"k_ub": [4.0, 0.2, 2.0, 0.01]})
    with pytest.raises(config.ConfigError, match=r"problem\.structure: unknown structure 'three_loops'; known: three_loop, "):
        ms.from_config(structure="three_loops")


@pytest.mark.slow
def test_feedforward_leaves_frozen_margins_and_buys_tracking():
    """The feedforward is outside the loop broken at the fin: the frozen-point margins and poles do not move
    with ``K_F``; it can lower the tracking cost; its gradient matches finite differences."""
    from ctpg.signoff.margins import analyse
    from ctpg.systems.missile.trim import operating_points

    pr = ms.make_problem(policy=Constant([1.0, 0.05, 1.0, 0.0]), feedforward=True)
    pts = operating_points(pr, jnp.array([1.0, 0.05, 1.0, 0.0]), {"h": [6500.0], "mach": [2.0, 2.8], "alpha_deg": [2.0, 8.0]})
    rows = [analyse(pr, jnp.array([1.0, 0.05, 1.0, kf]), pts) for kf in (0.0, 3e-3)]
    for a, b in zip(*rows, strict=True):
        assert a.stable and a.trim_converged and b.trim_converged
        for key in ("gm_db", "pm_deg", "wc_rad_s"):
            assert getattr(b.margins, key) == pytest.approx(getattr(a.margins, key), rel=1e-9), key
        np.testing.assert_allclose(b.poles, a.poles, rtol=1e-9, atol=1e-12)
    tight = pr.with_(scenarios=pr.scenarios.subset([2, 6, 8]),  # a_z_cmd -50, 50, 100 at 5 km and 700 m/s
                     solver=SolverSettings(rtol=1e-10, atol=1e-12, save_dt=0.01, max_steps=20000), cost=Cost(ms.running_cost))
    ens = Ensemble(tight, Interpolating())
    # these fixed gains overshoot the reference here (to about 84 for 50 m/s^2 near 0.6 s), and the feedforward that
    # lowers the cost opposes the fin the trim needs, damping the overshoot: J 20.17 -> 18.43
    p0, p1 = jnp.array([1.0, 0.05, 1.0, 0.0]), jnp.array([1.0, 0.05, 1.0, -1e-3])
    J0, J1 = float(ens.cost(p0).J), float(ens.cost(p1).J)
    assert J1 < 0.95 * J0, (J0, J1)  # observed 20.17 -> 18.43 at rtol 1e-10
    res = ens(p1)
    assert res.n_failed == 0
    for d in (np.array([0.0, 0.0, 0.0, 1e-3]), np.array([0.1, 0.01, -0.1, 1e-3])):
        # observed relative errors 1e-12 (K_F alone) and 8e-9
        np.testing.assert_allclose(float(np.asarray(res.grad) @ d), directional_fd(ens.cost, p1, jnp.asarray(d), 1e-2), rtol=1e-6)


def test_the_schedule_takes_the_scheduling_variables_by_name():
    """``[problem.policy] inputs`` picks the policy's inputs among ``|alpha|``, Mach, height and speed, in the
    given order; the names, the gain surface and the network's width follow, and bad values name the key."""
    from ctpg.runs import config

    y = jnp.array([30.0, 0.2, 800.0, 0.1, 0.05, 2.5, 6000.0])  # a_z, q, V, gamma, |alpha|, M, h
    xc, r = jnp.array([0.3, 40.0]), jnp.array([50.0])
    np.testing.assert_array_equal(ms.ThreeLoopAutopilot().policy_inputs(0.0, xc, y, r), [0.05, 2.5, 6000.0])
    np.testing.assert_array_equal(ms.ThreeLoopAutopilot(inputs=("h", "M")).policy_inputs(0.0, xc, y, r), [6000.0, 2.5])
    pr = ms.from_config(structure="three_loop_feedforward",
                        policy={"inputs": ["M", "h"], "widths": [2, 10, 10, 4], "input_scale": [4.0, 11000.0]})
    assert pr.structure.inputs == ("M", "h") and pr.names.inputs == ("M", "h") and pr.names.surface.axes == ("M", "h")
    assert pr.n_params == 10 * 2 + 10 * 10 + 10 * 4 + 24
    K = np.asarray(pr.policy_at(pr.p0)(jnp.array([2.5, 6000.0])))
    assert K.shape == (4,) and np.all(np.isfinite(K))
    with pytest.raises(config.ConfigError, match=r"problem\.policy\.inputs: must be distinct names among abs_alpha, M, "
                                                 r"h, V, got \['M', 'alpha'\]"):
        ms.from_config(policy={"inputs": ["M", "alpha"], "widths": [2, 10, 10, 3], "input_scale": [4.0, 1.0]})
    with pytest.raises(config.ConfigError, match=r"problem\.policy\.widths: .* maps 2 inputs \(M, h\) to 3 gains"):
        ms.from_config(policy={"inputs": ["M", "h"]})
    with pytest.raises(config.ConfigError, match=r"problem\.policy\.input_scale: one scale per input \(M, h\), e\.g\. "
                                                 r"\[4\.0, 11000\.0\]"):
        ms.from_config(policy={"inputs": ["M", "h"], "widths": [2, 10, 10, 3]})
    with pytest.raises(config.ConfigError, match=r"problem\.policy\.inputs: the LPV autopilot has its own"):
        ms.from_config(structure="lpv", policy={"inputs": ["M", "h"]})
    with pytest.raises(config.ConfigError, match=r"problem\.policy\.input_scale: the paper's scales belong to the paper's "
                                                 r"inputs .*e\.g\. \[4\.0, 11000\.0, 1000\.0\]"):
        ms.from_config(policy={"inputs": ["M", "h", "V"]})  # three inputs, the paper's three scales: refused
    from ctpg.errors import StructureError

    with pytest.raises(StructureError, match=r"make_problem\.policy: must be given for the inputs \['M', 'h'\]"):
        ms.make_problem(inputs=("M", "h"))
    other = ms.from_config(policy={"inputs": ["abs_alpha", "h"], "widths": [2, 10, 10, 3], "input_scale": [0.5, 11000.0]})
    assert other.names.surface.axes == ("abs_alpha", "h")  # the surface over the inputs the policy sees
