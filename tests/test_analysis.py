"""ctpg.solve.linearise, ctpg.signoff.margins, ctpg.signoff.operating_points and ctpg.reporting.analysis: linearisation by
jacfwd, loops, margins against known answers, operating points, the report."""

import json
import math

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctpg.model.policies import Constant
from ctpg.model.system import System
from ctpg.reporting.analysis import write_analysis
from ctpg.signoff.margins import Case, FrozenPoint, analyse, analyse_cases, margins, meets_reference, worst
from ctpg.signoff.operating_points import OperatingPoints, operating_points
from ctpg.solve.linearise import AnalysisError, Gains, View, linearise, to_control
from ctpg.systems import missile as missile_system
from ctpg.systems import pendulum as pendulum_system
from ctpg.systems.linear import lqr_problem
from ctpg.systems.pendulum import pendulum_problem


def _loop(k):
    return control.ss(control.tf([2.0 * k], [1.0, 3.0, 2.0, 0.0]))


@pytest.mark.parametrize("k", [0.5, 1.5])
def test_margins_known_answer(k):
    """L = 2k/(s(s+1)(s+2)): phase crossover at sqrt(2) rad/s, gain margin 3/k; PM, w_c, delay margin from L(jw) by numpy."""
    m = margins(_loop(k))
    assert m.w180_rad_s == pytest.approx(math.sqrt(2.0), rel=1e-9)
    assert m.gm_db == pytest.approx(20 * math.log10(3.0 / k), abs=1e-9)
    Ljw = lambda w: 2 * k / (1j * w * (1j * w + 1) * (1j * w + 2))
    wc = m.wc_rad_s
    assert abs(Ljw(wc)) == pytest.approx(1.0, abs=1e-9)
    pm = 180.0 + math.degrees(np.angle(Ljw(wc)))
    assert m.pm_deg == pytest.approx(pm, abs=1e-7)
    if k < 3:  # stable closed loop: the delay that rotates L(j w_c) onto -1
        assert m.dm_s == pytest.approx(math.radians(pm) / wc, rel=1e-9)


def _point(L, stable=True):
    return FrozenPoint({"k": 0.0}, [1.0], margins(L), -1.0 if stable else 1.0, None, None, [], 0.0, True)


@pytest.mark.parametrize("k, both, upper_only", [(4.0, True, False), (1.5, False, False)])
def test_a_lower_gain_margin_meets_the_reference_when_6_db_away(k, both, upper_only):
    """L = k/(s - 1): open-loop unstable, stable closed loop for k > 1 with a lower gain margin 1/k
    (-12.0 dB at k = 4, -3.5 dB at k = 1.5) and PM = atan(sqrt(k^2 - 1)) (75.5, 48.2 deg)."""
    m = margins(control.ss(control.tf([k], [1.0, -1.0])))
    assert m.gm_db == pytest.approx(-20 * math.log10(k), abs=1e-9)
    assert m.pm_deg == pytest.approx(math.degrees(math.atan(math.sqrt(k * k - 1))), abs=1e-7)
    pt = _point(control.ss(control.tf([k], [1.0, -1.0])))
    assert meets_reference(pt) is both and meets_reference(pt, upper_only=True) is upper_only
    w = worst([pt, _point(_loop(0.5))], ("k",))  # the other: GM +15.6 dB
    assert w["gm_db"]["value"] == pytest.approx(-20 * math.log10(k), abs=1e-9)  # smaller in magnitude
    assert w["share_meeting_reference"] == (1.0 if both else 0.5) and w["share_meeting_reference_upper_only"] == 0.5
    assert not meets_reference(_point(_loop(0.5), stable=False))


def test_infinite_margins_are_none_in_json():
    m = margins(control.ss(control.tf([0.5], [1.0, 1.0])))  # |L| < 1 everywhere, phase > -90 deg
    assert m.gm_db is None and m.w180_rad_s is None and m.pm_deg is None and m.wc_rad_s is None
    assert json.loads(json.dumps(m.to_json(), allow_nan=False))["gm_db"] is None


@pytest.fixture(scope="module")
def pendulum():
    return pendulum_problem()


POINT = dict(s=np.array([0.2, 0.1, 0.05]), r=np.array([0.3]))


def _jacobian_poles(problem, p, s, r):
    th = jnp.asarray(problem.parameters.nominal)
    J = jax.jacfwd(lambda s: problem.closed_loop(0.0, s, p, jnp.asarray(r), th)[0])(jnp.asarray(s))
    return np.sort_complex(np.linalg.eigvals(np.asarray(J)))


def test_scheduled_closed_loop_poles_are_the_jacobian_eigenvalues(pendulum, pendulum_p):
    lin = linearise(pendulum, pendulum_p, 0.0, POINT["s"], POINT["r"], gains=Gains.SCHEDULED)
    want = _jacobian_poles(pendulum, jnp.asarray(pendulum_p), POINT["s"], POINT["r"])
    np.testing.assert_allclose(np.sort_complex(lin.closed_loop.poles()), want, rtol=1e-9, atol=1e-10)


def test_frozen_gains_equal_the_jacobian_for_a_constant_policy_and_differ_for_a_network(pendulum, pendulum_p):
    const = pendulum.with_(policy=Constant([2.0, 0.5, 1.0]))
    lin = linearise(const, const.p0, 0.0, POINT["s"], POINT["r"])
    np.testing.assert_allclose(np.sort_complex(lin.closed_loop.poles()), _jacobian_poles(const, const.p0, POINT["s"], POINT["r"]),
                               rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(lin.K, [2.0, 0.5, 1.0], rtol=0, atol=0)
    frozen = linearise(pendulum, pendulum_p, 0.0, POINT["s"], POINT["r"]).closed_loop.poles()
    sched = _jacobian_poles(pendulum, jnp.asarray(pendulum_p), POINT["s"], POINT["r"])
    assert np.max(np.abs(np.sort_complex(frozen) - sched)) > 1e-3  # the schedule's own slope is left out


def test_loop_sign_and_frequency_response_of_state_feedback():
    """u = W x on x' = A x + B u: L(s) = -W (sI - A)^-1 B (closed loop 1/(1+L)), closed-loop poles eig(A + B W)."""
    A, B, W = np.array([[0.0, 1.0], [-1.0, -0.5]]), np.array([[0.0], [1.0]]), np.array([[-0.5, -0.3]])
    prob = lqr_problem(A, B, np.eye(2), np.eye(1), np.eye(2), W, np.array([[1.0, 0.0]]))
    lin = linearise(prob, prob.p0, 0.0, [0.3, -0.2], [0.0], gains=Gains.SCHEDULED)
    np.testing.assert_allclose(np.sort_complex(lin.closed_loop.poles()), np.sort_complex(np.linalg.eigvals(A + B @ W)), atol=1e-12)
    L = lin.loop_at_input(0)
    for w in (0.1, 1.0, 7.0):
        want = -(W @ np.linalg.solve(1j * w * np.eye(2) - A, B))[0, 0]
        assert complex(L(1j * w)) == pytest.approx(want, abs=1e-12)
    # the same loop seen from python-control's own feedback: 1/(1 + L) has the closed-loop poles
    np.testing.assert_allclose(np.sort_complex(control.feedback(L, 1).poles()), np.sort_complex(np.linalg.eigvals(A + B @ W)),
                               atol=1e-9)


def test_multi_input_loop_closes_the_other_channels():
    """Two inputs, u = W x: the loop at input i with the other closed is -[W (sI - A - B S_i W)^-1 B]_ii, S_i = I - e_i e_i^T."""
    A, B, W = np.array([[0.0, 1.0], [-2.0, -0.3]]), np.eye(2), np.array([[-1.0, -0.4], [0.3, -0.8]])
    prob = lqr_problem(A, B, np.eye(2), np.eye(2), np.eye(2), W, np.array([[1.0, 0.0]]))
    lin = linearise(prob, prob.p0, 0.0, [0.1, 0.2], [0.0], gains=Gains.SCHEDULED)
    for ch in (0, 1):
        S = np.eye(2)
        S[ch, ch] = 0.0
        for w in (0.3, 2.0):
            want = -(W @ np.linalg.solve(1j * w * np.eye(2) - A - B @ S @ W, B))[ch, ch]
            assert complex(lin.loop_at_input(ch)(1j * w)) == pytest.approx(want, abs=1e-12)


def test_hold_removes_states_and_output_loop(pendulum, pendulum_p):
    lin = linearise(pendulum, pendulum_p, 0.0, POINT["s"], POINT["r"], hold=("int_e",))
    assert lin.xc_names == () and lin.x_names == ("theta", "omega") and lin.closed_loop.nstates == 2
    Lo = lin.loop_at_output(1)  # the rate loop, broken at omega
    assert Lo.ninputs == Lo.noutputs == 1
    np.testing.assert_allclose(np.sort_complex(control.feedback(Lo, 1).poles()), np.sort_complex(lin.closed_loop.poles()), atol=1e-9)


def test_to_control_kinds(pendulum, pendulum_p):
    P = to_control(pendulum, pendulum_p, 0.0, POINT["s"], POINT["r"], what=View.PLANT)
    T = to_control(pendulum, pendulum_p, 0.0, POINT["s"], POINT["r"], what=View.CLOSED_LOOP)
    assert (P.ninputs, P.noutputs, P.nstates) == (1, 2, 2) and T.nstates == 3
    resp = control.step_response(T[0, 0], T=np.linspace(0, 1, 11))
    assert np.all(np.isfinite(resp.outputs))


@pytest.mark.parametrize("kwargs, needle", [
    (dict(s=np.zeros(2)), "linearise.s"),
    (dict(r=np.zeros(2)), "linearise.r"),
    (dict(theta=np.ones(3)), "linearise.theta"),
    (dict(gains="slow"), "linearise.gains"),
    (dict(gains="scheduled"), "linearise.gains: must be a ctpg.solve.linearise.Gains"),  # a name is not the object
    (dict(hold=("nope",)), "linearise.hold"),
])
def test_bad_linearise_inputs_are_named(pendulum, kwargs, needle):
    args = dict(s=POINT["s"], r=POINT["r"], theta=None) | kwargs
    opts = {k: args.pop(k) for k in ("gains", "hold") if k in args}
    with pytest.raises(AnalysisError, match=needle):
        linearise(pendulum, pendulum.p0, 0.0, args["s"], args["r"], args["theta"], **opts)


def test_to_control_takes_a_view_not_a_name(pendulum, pendulum_p):
    with pytest.raises(AnalysisError, match="to_control.what: must be a ctpg.solve.linearise.View"):
        to_control(pendulum, pendulum_p, 0.0, POINT["s"], POINT["r"], what="plant")
    lin = linearise(pendulum, pendulum_p, 0.0, POINT["s"], POINT["r"])
    L = to_control(pendulum, pendulum_p, 0.0, POINT["s"], POINT["r"], what=View.LOOP_AT_INPUT)
    np.testing.assert_allclose(L.poles(), lin.loop_at_input(0).poles(), rtol=1e-12)


def test_bad_loop_and_margin_inputs(pendulum):
    lin = linearise(pendulum, pendulum.p0, 0.0, POINT["s"], POINT["r"])
    with pytest.raises(AnalysisError, match="loop_at_input: channel must be an integer in \\[0, 1\\)"):
        lin.loop_at_input(1)
    with pytest.raises(AnalysisError, match="margins.L: must be SISO"):
        margins(lin.plant)
    with pytest.raises(AnalysisError, match="provides no operating points.*operating_points\\(problem, p, grid=None\\)"):
        operating_points(pendulum_system.SYSTEM, pendulum, pendulum.p0)


# ------------------------------------------------------------ a plant with its own operating points
def pendulum_equilibria(problem, p, grid=None):
    """Operating points of the pendulum: equilibria theta_e with the PID integrator holding the torque (u = m g l sin theta_e)."""
    plant = problem.plant
    th = np.asarray((grid or {}).get("theta", [0.0, 0.3, 0.6, 0.9]), float)
    pol = problem.policy_at(jnp.asarray(p))
    # at e = 0: u = K_I x_c = m g l sin(theta_e)
    K = np.array([np.asarray(pol(jnp.array([0.0, t, 0.0]))) for t in th])
    torque = plant.mass * plant.g * plant.length * np.sin(th)
    s = np.stack([th, 0 * th, torque / K[:, 1]], 1)
    n = len(th)
    return OperatingPoints(
        t=np.zeros(n), s=s, r=th[:, None], theta=np.ones((n, 2)), coords={"theta": th, "omega": 0 * th, "e": 0 * th},
        axes={"theta": th, "omega": np.array([0.0]), "e": np.array([0.0])}, residual=np.zeros(n), converged=np.ones(n, bool),
        units={"theta": "rad"}, note="Pendulum equilibria.")  # no maps, so no training simulation


def test_analyse_cases_of_a_system_writes_report_csv_json(pendulum, pendulum_p, tmp_path):
    prob = pendulum
    system = System(factory=pendulum_system.pendulum_problem, name="trimmed pendulum", operating_points=pendulum_equilibria)
    cases = [Case("learned", prob, np.asarray(pendulum_p), "test"), Case("untrained", prob, np.asarray(prob.p0), "p0")]
    result = analyse_cases(cases, lambda c: operating_points(system, c.problem, c.p))
    write_analysis(result, tmp_path, figures=False, title="pendulum")
    res = result.to_json()
    rows = res["cases"]["learned"]["points"]
    assert len(rows) == 4 and res["points"] is rows
    # each row's poles are those of linearise at the same point
    pts = pendulum_equilibria(prob, pendulum_p)
    lin = linearise(prob, pendulum_p, 0.0, pts.s[2], pts.r[2], pts.theta[2])
    np.testing.assert_allclose(sorted(z[0] for z in rows[2]["poles"]), sorted(lin.closed_loop.poles().real), atol=1e-9)
    # the integrator really holds the equilibrium: F(s) = 0 there
    ds, _ = prob.closed_loop(0.0, jnp.asarray(pts.s[2]), jnp.asarray(pendulum_p), jnp.asarray(pts.r[2]), jnp.ones(2))
    np.testing.assert_allclose(np.asarray(ds), 0.0, atol=1e-12)
    stable = [r["cl_max_real"] < 0 for r in rows]
    assert res["worst"]["n_unstable"] == stable.count(False)
    text = (tmp_path / "report.md").read_text()
    assert "| learned |" in text and "| untrained |" in text
    header = (tmp_path / "margins.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["policy", "theta", "omega", "e"] and "gm_db" in header
    data = json.loads((tmp_path / "analysis.json").read_text())
    assert len(data["cases"]["untrained"]["points"]) == 4 and data["gains"] == "frozen" and "Gains scheduled" not in text
    # gains=SCHEDULED: each point linearised with K differentiated through the scheduling variables, as analyse does
    sched = analyse_cases(cases[:1], lambda c: operating_points(system, c.problem, c.p), gains=Gains.SCHEDULED)
    direct = analyse(prob, np.asarray(pendulum_p), pts, gains=Gains.SCHEDULED)
    assert sched.to_json()["gains"] == "scheduled"
    np.testing.assert_allclose([r.cl_max_real for r in sched.first.rows], [r.cl_max_real for r in direct], rtol=1e-12)
    assert max(abs(a.cl_max_real - b["cl_max_real"]) for a, b in zip(direct, rows, strict=True)) > 1e-4  # observed 6.6e-4: the coupling
    write_analysis(sched, tmp_path / "scheduled", figures=False, title="pendulum")
    assert "Gains scheduled: K is differentiated" in (tmp_path / "scheduled" / "report.md").read_text()


# ----------------------------------------------------------------------- the missile, one small point set
@pytest.fixture(scope="module")
def missile_base():
    from pathlib import Path

    from ctpg.runs import config as cfgmod

    root = Path(__file__).resolve().parents[1] / "docs" / "results"
    cfg = cfgmod.from_dict(cfgmod.read_toml(root / "config_base.toml"))
    return cfgmod.build_problem(cfg), np.load(root / "params_best_base.npy")


GRID = {"h": [6000.0], "mach": [2.5], "alpha_deg": [0.0, 10.0]}


@pytest.mark.slow
def test_missile_trim_points_are_equilibria_and_margins(missile_base):
    from ctpg.systems import missile as m

    prob, p = missile_base
    pts = operating_points(missile_system.SYSTEM, prob, p, GRID)
    assert len(pts) == 2 and pts.converged.all() and np.all(pts.residual < 1e-9)
    for i in range(2):
        ds, _ = prob.closed_loop(0.0, jnp.asarray(pts.s[i]), jnp.asarray(p), jnp.asarray(pts.r[i]), jnp.ones(5))
        ds = np.asarray(ds)
        for k in (m.X_ALPHA, m.X_Q, m.X_DELTA, m.X_DELTA_DOT, len(m.X_NAMES) + m.XC_INT, len(m.X_NAMES) + m.XC_AZ_REF):
            assert abs(ds[k]) < 1e-8, (i, k, ds[k])
    V_s = np.sqrt(1.4 * 286.0 * (288.15 - 0.0065 * 6000.0))
    np.testing.assert_allclose(pts.s[:, m.X_V], 2.5 * V_s, rtol=1e-12)
    rows = analyse(prob, p, pts)
    lin = linearise(prob, p, 0.0, pts.s[1], pts.r[1], hold=pts.hold)
    assert lin.x_names == ("alpha", "q", "delta", "delta_dot") and lin.xc_names == ("x_int",)
    assert rows[1].margins.gm_db == pytest.approx(margins(lin.loop_at_input(0)).gm_db, rel=1e-9)
    np.testing.assert_allclose(rows[1].K, np.asarray(prob.policy_at(jnp.asarray(p))(jnp.array([math.radians(10.0), 2.5, 6000.0]))),
                               rtol=1e-12)
    assert rows[1].cl_max_real < 0 and rows[1].margins.gm_db > 6.0  # the learned schedule at 10 deg: stable, healthy


def test_missile_trim_failure_is_reported_not_raised(missile_base):
    """Above 44 km the atmosphere model has no speed of sound: that point's trim fails, the other is analysed."""
    prob, p = missile_base
    pts = operating_points(missile_system.SYSTEM, prob, p, {"h": [6000.0, 50000.0], "mach": [2.5], "alpha_deg": [10.0]})
    assert pts.converged.tolist() == [True, False]
    rows = analyse(prob, p, pts)
    assert [r.trim_converged for r in rows] == [True, False]
    assert rows[0].trim_residual < 1e-9 and rows[0].margins.gm_db is not None
    assert rows[1].trim_residual is None and rows[1].K is None and rows[1].margins.gm_db is None and rows[1].poles == []
    assert rows[1].to_json()["gm_db"] is None and rows[1].to_json()["K"] is None
    assert worst(rows, ("h",))["n_trim_failed"] == 1


@pytest.mark.parametrize("grid, needle", [
    ({"mach": []}, "trim grid.mach: must be a non-empty list"),
    ({"h": [5000.0, 5000.0]}, "trim grid.h: must be strictly increasing"),
    ({"alpha_deg": [-5.0, 5.0]}, "trim grid.alpha_deg: must be >= 0"),
    ({"speed": [1.0]}, "unknown axis \\['speed'\\]; the axes: h, mach, alpha_deg, ca_scale, cn_scale, cm_scale"),
    ({"cm_scale": [1.2, 0.8]}, "trim grid.cm_scale: must be strictly increasing"),
])
def test_missile_bad_grid_is_named(missile_base, grid, needle):
    prob, p = missile_base
    with pytest.raises(AnalysisError, match=needle):
        operating_points(missile_system.SYSTEM, prob, p, grid)


@pytest.mark.slow
def test_missile_points_at_an_off_nominal_airframe_are_that_airframes_equilibria(missile_base):
    """Plant-parameter axes in the grid: the points are trimmed and analysed at that airframe, also on a problem whose
    scenarios all fly the nominal one (folded in as a constant); the same numbers as where nothing is folded."""
    from ctpg.systems import missile as m

    prob, p = missile_base
    at = {"h": [6500.0], "mach": [2.0], "alpha_deg": [2.0]}
    pts = operating_points(missile_system.SYSTEM, prob, p, {**at, "cn_scale": [1.2], "cm_scale": [0.8]})
    theta = np.array([1.0, 1.2, 0.8, 1.0, 1.0])  # (ca, cn, cm, wa, za)_scale
    np.testing.assert_array_equal(pts.theta, [theta])
    assert pts.converged.all() and pts.coords["cm_scale"].tolist() == [0.8] and pts.map_axes == ("alpha_deg", "mach", "h")
    assert "of the airframe cn_scale = 1.2, cm_scale = 0.8" in pts.note
    varying = prob.with_varying_theta()
    s, r = jnp.asarray(pts.s[0]), jnp.asarray(pts.r[0])
    ds, _ = varying.closed_loop(0.0, s, jnp.asarray(p), r, jnp.asarray(theta))
    ds_nominal, _ = varying.closed_loop(0.0, s, jnp.asarray(p), r, jnp.ones(5))
    assert np.max(np.abs(np.asarray(ds)[[m.X_ALPHA, m.X_Q]])) < 1e-8  # in equilibrium for this airframe ...
    assert abs(float(ds_nominal[m.X_ALPHA])) > 1e-3  # ... and not for the nominal one (C_N differs; C_M = 0 at trim)
    unfolded = prob.with_(scenarios=prob.scenarios.with_sampled_params({"cn_scale": (0.9, 1.1)}, 1, 0))
    (row,) = analyse(prob, p, pts)
    (same,) = analyse(unfolded, p, pts)
    (nominal,) = analyse(prob, p, operating_points(missile_system.SYSTEM, prob, p, at))
    assert row.cl_max_real == pytest.approx(same.cl_max_real, rel=1e-9, abs=1e-12)
    assert row.margins.gm_db == pytest.approx(same.margins.gm_db, rel=1e-9)
    assert abs(row.cl_max_real - nominal.cl_max_real) > 1e-2  # the airframe matters
    two = operating_points(missile_system.SYSTEM, prob, p, {**at, "cm_scale": [0.8, 1.2]})
    np.testing.assert_array_equal(two.theta[:, 2], [0.8, 1.2])
    assert two.map_axes is None  # two airframes: no one map


def test_missile_trim_asks_the_structure(missile_base):
    """The trim is the structure's to say: a structure that is not AbstractTrimmable is refused by name."""
    from ctpg.model.structures import FunctionStructure
    from ctpg.systems.missile.trim import TrimError

    prob, p = missile_base
    st = prob.structure  # the same law, written as plain functions: it does not know its trim
    same = FunctionStructure(n_xc=2, n_gains=3, policy_inputs_fn=st.policy_inputs, dynamics_fn=st.dynamics, control_fn=st.control,
                             xc0_fn=st.xc0)
    with pytest.raises(TrimError, match="FunctionStructure does not say how it is stationary.*AbstractTrimmable"):
        operating_points(missile_system.SYSTEM, prob.with_(structure=same), p, GRID)


def test_cli_analyse_refuses_a_problem_without_operating_points(tmp_path, capsys, pendulum):
    from ctpg.cli import main as cli
    from ctpg.runs import config as cfgmod
    from ctpg.runs.rundir import save_params

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.toml").write_text(cfgmod.to_toml(cfgmod.load("pendulum")))
    save_params(run, np.asarray(pendulum.p0), np.asarray(pendulum.p0), [])
    (run / "history.csv").write_text("")
    assert cli.main(["analyse", str(run)]) == 2
    assert "provides no operating points" in capsys.readouterr().err
    assert cli.main(["analyse", str(tmp_path / "nothing")]) == 2
    assert "params_best.npy is missing" in capsys.readouterr().err


@pytest.mark.slow
def test_lpv_missile_trim_makes_the_controller_stationary_at_the_trim_fin():
    """The LPV autopilot (docs/examples/lpv_missile params) at h 6000 m, M 2.5, alpha 10 deg: unknowns (delta, q, x_c, a_z_cmd);
    by the LPV's own matrices A_c x_c + B_c w = 0 and C_c x_c + D_c w = delta (w = [a_z/100, q, a_z_cmd/100]) to 1e-9,
    the airframe at rest (1e-8), h, V, theta held, and the fin loop has margins."""
    from pathlib import Path

    from ctpg.runs import config as cfgmod
    from ctpg.systems import missile as m

    prob = cfgmod.build_problem(cfgmod.load("missile", "lpv"))
    p = np.load(Path(__file__).resolve().parents[1] / "docs" / "examples" / "lpv_missile" / "params_lpv.npy")
    pts = operating_points(missile_system.SYSTEM, prob, p, {"h": [6000.0], "mach": [2.5], "alpha_deg": [10.0]})
    assert pts.converged.all() and pts.residual[0] < 1e-9 and pts.hold == ("h", "V", "theta")
    s, r = pts.s[0], pts.r[0]
    sig = prob.signals(0.0, jnp.asarray(s), jnp.asarray(p), jnp.asarray(r), jnp.ones(prob.n_theta))
    ds = np.asarray(sig["ds"])
    assert np.max(np.abs(ds[[m.X_ALPHA, m.X_Q, m.X_DELTA, m.X_DELTA_DOT]])) < 1e-8
    A, B, C, D = (np.asarray(v) for v in prob.structure.matrices(sig["K"]))
    w = np.array([float(sig["y"][m.Y_AZ]) / 100.0, s[m.X_Q], r[0] / 100.0])
    xc = s[prob.n_x :]
    np.testing.assert_allclose(A @ xc + B @ w, 0.0, atol=1e-9)
    assert float((C @ xc + D @ w)[0]) == pytest.approx(s[m.X_DELTA], abs=1e-9)
    lin = linearise(prob, p, 0.0, s, r, hold=pts.hold)
    assert lin.x_names == ("alpha", "q", "delta", "delta_dot") and lin.xc_names == ("x_c0", "x_c1")
    mg = margins(lin.loop_at_input(0))
    assert np.max(np.real(lin.closed_loop.poles())) < 0 and mg.gm_db > 0 and mg.pm_deg > 10.0


@pytest.mark.slow
def test_each_case_is_written_with_its_own_operating_points(missile_base, tmp_path):
    """An LPV run beside a three-loop run: each case keeps its own trim (held states, note, residuals), in the result,
    the CSV and the report (the report once took the last case's points for every case)."""
    from pathlib import Path

    from ctpg.runs import config as cfgmod

    prob, p = missile_base
    lpv = cfgmod.build_problem(cfgmod.load("missile", "lpv"))
    p_lpv = np.load(Path(__file__).resolve().parents[1] / "docs" / "examples" / "lpv_missile" / "params_lpv.npy")
    grid = {"h": [6000.0], "mach": [2.5], "alpha_deg": [10.0]}
    cases = [Case("learned", prob, p, "three-loop"), Case("lpv", lpv, p_lpv, "lpv")]
    result = analyse_cases(cases, lambda c: operating_points(missile_system.SYSTEM, c.problem, c.p, grid))
    three, other = result.cases
    assert three.points.hold == ("h", "V", "theta", "a_z_ref") and other.points.hold == ("h", "V", "theta")
    assert three.points.s.shape[1] == 9 and other.points.s.shape[1] == 7 + lpv.n_xc
    write_analysis(result, tmp_path, figures=False, title="two structures")
    text = (tmp_path / "report.md").read_text()
    assert f"learned: {three.points.note}" in text and f"lpv: {other.points.note}" in text and three.points.note != other.points.note
    one = analyse_cases(cases[:1] * 2, lambda c: operating_points(missile_system.SYSTEM, c.problem, c.p, grid))
    write_analysis(one, tmp_path / "one", figures=False)
    assert f"\n{three.points.note}\n" in (tmp_path / "one" / "report.md").read_text()  # one trim: its note once, unlabelled
    head, *rows = (r.split(",") for r in (tmp_path / "margins.csv").read_text().splitlines())
    assert [r[0] for r in rows] == ["learned", "lpv"] and all(len(r) == len(head) for r in rows)
    n_k = len(other.rows[0].K)  # the LPV has more gains than the three-loop autopilot: its K columns set the width
    assert n_k > 3 and head[4 + n_k - 1] == f"K{n_k - 1}" and rows[0][4 + 3] == ""
    for row, case in zip(rows, result.cases):
        assert float(row[head.index("gm_db")]) == pytest.approx(case.rows[0].margins.gm_db, rel=1e-12)


# ----------------------------------------------------------------------- time-domain requirements in the analysis (#33)
def _x1(t, x, xc, y, u, r):
    return x[0]


@pytest.mark.slow
def test_the_analysis_reports_a_time_requirement_over_the_training_scenarios(tmp_path):
    """u = k (r - x_1) on 1/(s (s + a)), k = 2, a unit step, a = 0.5, 1, 2 (labelled): the overshoot 10 % bound holds only
    at a = 2 (rho = 0.1 - exp(-pi zeta / sqrt(1 - zeta^2)), least at a = 0.5, at the peak time pi / w_d); a bound covering
    a >= 1 only has its rows at scenarios 1 and 2; a pole bound at a frozen point sits beside them in the table and JSON."""
    import ctpg
    from ctpg.model.scenarios import Scenarios
    from ctpg.systems.linear import second_order_overshoot, second_order_problem

    jax.config.update("jax_enable_x64", True)
    a = np.array([0.5, 1.0, 2.0])
    reqs = (ctpg.overshoot(_x1, max_fraction=0.1, label="x1"),
            ctpg.Always(_x1, upper=1.2, where=lambda r, theta: theta[0] >= 1.0, name="scheduled", hard=False),
            ctpg.Poles(max_real=-0.25, at=ctpg.OperatingPoints(t=[0.0], s=[[1.0, 0.0]], r=[[1.0]], coords={"x1": [1.0]})))
    pr = second_order_problem(2.0, a=a, T=10.0, requirements=reqs)
    pr = pr.with_(scenarios=Scenarios(np.zeros((3, 2)), np.ones((3, 1)), {"a": a}, {"a": a}))
    pts = OperatingPoints(t=[0.0], s=[[1.0, 0.0]], r=[[1.0]], coords={"x1": [1.0]})
    result = analyse_cases([Case("learned", pr, np.asarray(pr.p0), "test")], lambda c: pts)
    over, sched, poles = result.first.requirements
    closed = np.array([0.1 - second_order_overshoot(2.0, v) for v in a])
    np.testing.assert_allclose(over.measures["robustness"], closed, atol=1e-5)
    assert over.timed and not poles.timed and over.passed.tolist() == [False, False, True]
    zeta = 0.5 / (2 * math.sqrt(2.0))
    worst = over.worst()
    assert worst["scenario"] == 0 and worst["labels"] == {"a": 0.5}
    assert worst["t_star"] == pytest.approx(math.pi / (math.sqrt(2.0) * math.sqrt(1 - zeta**2)), abs=1e-3)
    assert sched.scenarios.tolist() == [1, 2] and sched.coords["a"].tolist() == [1.0, 2.0]
    np.testing.assert_allclose(sched.measures["robustness"], 0.1 + closed[1:], atol=1e-5)  # 1.2 - (1 + overshoot)
    write_analysis(result, tmp_path, figures=False, title="second order")
    text = (tmp_path / "report.md").read_text()
    assert ("### learned: overshoot (always on x1, hard): 1 of 3 covered scenarios pass, 2 violate it; least robustness "
            "-0.469 at scenario 0 (a 0.5), t* = 2.257 s") in text  # 0.1 - 0.569 at pi / w_d
    assert "| scenario | a | pass | robustness | t* [s] |" in text
    assert "### learned: scheduled (always on _x1, soft): 1 of 2 covered scenarios pass, 1 violates it" in text
    rows = text.split("| scenario | a | pass | robustness | t* [s] |")[1].splitlines()[2:5]
    assert [r.split(" | ")[0] for r in rows] == ["| 0", "| 1", "| 2"]  # least robust first
    assert "### learned: poles (poles, hard): 1 of 1 points pass" in text
    data = json.loads((tmp_path / "analysis.json").read_text())["cases"]["learned"]["requirements"]
    assert (data["overshoot"]["covered"], data["overshoot"]["passed"], data["overshoot"]["violations"]) == (3, 1, 2)
    assert data["overshoot"]["least_robustness"] == pytest.approx(closed[0], abs=1e-5) and data["overshoot"]["signal"] == "x1"
    assert [r["scenario"] for r in data["scheduled"]["scenarios"]] == [1, 2] and data["scheduled"]["scenarios"][0]["a"] == 1.0
    assert data["poles"]["passed"] == 1 and len(data["poles"]["points"]) == 1

# ----------------------------------------------------- dominant damping (issue #34)
def test_zeta_dom_of_a_second_order_closed_loop_is_its_damping():
    """x'' = u, u = -4 x - 1.2 x': closed loop s^2 + 1.2 s + 4, so wn = 2 rad/s, zeta = 0.3, pole -0.6 + 1.908j; in
    analyse's rows and analysis.json, and as control.damp gives it."""
    prob = lqr_problem(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1), np.zeros((2, 2)),
                       np.array([[-4.0, -1.2]]), np.array([[1.0, 0.0]]))
    (row,) = analyse(prob, prob.p0, OperatingPoints(t=[0.0], s=[[0.0, 0.0]], r=[[0.0]]), gains=Gains.SCHEDULED)
    assert row.zeta_dom == pytest.approx(0.3, rel=1e-12) and row.wn_dom == pytest.approx(2.0, rel=1e-12)
    np.testing.assert_allclose(row.pole_dom, [-0.6, math.sqrt(4.0 - 0.36)], rtol=1e-12)
    wn, zeta, _ = control.damp(control.ss(np.array([[0.0, 1.0], [-4.0, -1.2]]), np.zeros((2, 1)), np.eye(2), 0), doprint=False)
    assert row.zeta_dom == pytest.approx(float(zeta[0]), rel=1e-12) and row.wn_dom == pytest.approx(float(wn[0]), rel=1e-12)
    js = json.loads(json.dumps(row.to_json(), allow_nan=False))
    assert js["zeta_dom"] == pytest.approx(0.3, rel=1e-12) and js["pole_dom"] == pytest.approx([-0.6, math.sqrt(3.64)], rel=1e-12)
    assert js["trim_beyond_limit"] is None  # the plant has no limits


def test_pole_summary_takes_the_pair_with_the_largest_real_part_as_control_damp_does():
    """Poles -0.5 (real, not a pair), -1 +- 3j and -4 +- 1j: the dominant pair is -1 +- 3j (zeta 1/sqrt(10)), the value
    control.damp gives for it; all real: None."""
    from ctpg.signoff.margins import pole_summary

    poles = np.array([-0.5, -1 + 3j, -1 - 3j, -4 + 1j, -4 - 1j])
    out = pole_summary(poles)
    assert out["cl_max_real"] == -0.5 and out["pole_dom"] == [-1.0, 3.0]
    assert out["zeta_dom"] == pytest.approx(1 / math.sqrt(10.0), rel=1e-12) and out["wn_dom"] == pytest.approx(math.sqrt(10.0), rel=1e-12)
    sys = control.tf([1.0], np.real(np.poly(poles)))
    wn, zeta, p = control.damp(sys, doprint=False)
    k = int(np.argmin(np.abs(p - (-1 + 3j))))
    assert out["zeta_dom"] == pytest.approx(float(zeta[k]), rel=1e-9) and out["wn_dom"] == pytest.approx(float(wn[k]), rel=1e-9)
    assert pole_summary(np.array([-1.0, -2.0])) == {"cl_max_real": -1.0, "zeta_dom": None, "wn_dom": None, "pole_dom": None}


@pytest.mark.slow
def test_missile_trim_beyond_the_fin_limit_is_flagged_and_linearised_inside(missile_base, tmp_path):
    """With a 30 deg fin limit the trim and the linearisation are those without limits; the points whose trim fin is
    beyond 30 deg are flagged in the rows, margins.csv, analysis.json and the report (some of the grid's points are: high
    alpha at low Mach and high altitude)."""
    from ctpg.signoff.margins import Analysis, CaseAnalysis
    from ctpg.systems import missile as m

    prob, p = missile_base
    lim = prob.with_(plant=prob.plant.with_limits(m.ActuatorLimits.from_degrees(30.0, 500.0)))
    grid = {"h": [6000.0, 9000.0], "mach": [1.7, 2.5], "alpha_deg": [10.0, 22.0]}
    free = operating_points(missile_system.SYSTEM, lim.without_limits(), p, grid)  # (the trim compiled once)
    pts = operating_points(missile_system.SYSTEM, lim, p, grid)
    np.testing.assert_array_equal(pts.s, free.s)  # trimmed without the limits
    fin = np.degrees(np.abs(pts.s[:, m.X_DELTA]))
    assert free.beyond_limit is None and pts.beyond_limit.tolist() == (fin > 30.0).tolist()
    assert 0 < pts.beyond_limit.sum() < len(pts), fin
    rows, rows_free = analyse(lim, p, pts), analyse(lim.without_limits(), p, free)
    assert [r.trim_beyond_limit for r in rows] == pts.beyond_limit.tolist()
    for a, b in zip(rows, rows_free):  # linearised inside the limits: the same loop
        assert a.poles == b.poles and a.margins == b.margins and a.zeta_dom == b.zeta_dom
    i = int(np.argmin(fin))  # inside the limits the hard-limited plant's own linearisation is the same loop
    hard = linearise(lim, p, 0.0, pts.s[i], pts.r[i], hold=pts.hold).closed_loop.poles()
    np.testing.assert_allclose(sorted(hard, key=lambda z: (-z.real, z.imag)), [complex(*z) for z in rows[i].poles], rtol=1e-12)
    w = worst(rows, tuple(pts.coords))
    assert w["n_trim_beyond_limit"] == int(pts.beyond_limit.sum())
    assert worst(rows_free, tuple(pts.coords))["n_trim_beyond_limit"] is None
    res = Analysis([CaseAnalysis("limited", "test", pts, rows, w, worst(rows[:1], tuple(pts.coords)),
                                 {"operating_points": 0.0, "linearise_and_margins": 0.0, "n_points": len(rows)})], None)
    write_analysis(res, tmp_path, figures=False)
    js = json.loads((tmp_path / "analysis.json").read_text())
    assert [q["trim_beyond_limit"] for q in js["points"]] == pts.beyond_limit.tolist()
    assert all(q["zeta_dom"] is None or q["pole_dom"][1] > 0 for q in js["points"])
    header = (tmp_path / "margins.csv").read_text().splitlines()[0].split(",")
    assert "trim_beyond_limit" in header
    report = (tmp_path / "report.md").read_text()
    assert f"limited: {int(pts.beyond_limit.sum())} of {len(pts)} points need a trim beyond the limits" in report
    assert "need a trim fin beyond +-30 deg" in pts.note
