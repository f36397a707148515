"""The missile's fin limits (issue #34): the limited second-order actuator of ctpg.systems.missile.plant, its hard and
smooth forms (ctpg.model.limits), ``[problem.actuator]``, the sign-off form and the trim flag.

float64 is enabled by tests/conftest.py.
"""

import math

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctpg.errors import ConfigError, ProblemError
from ctpg.model.limits import Hard, LimitedPlant, Smooth
from ctpg.model.problem import Cost, SolverSettings
from ctpg.runs import registry
from ctpg.solve.ensemble import Ensemble
from ctpg.solve.gradients import Interpolating
from ctpg.systems import missile as ms

D_MAX, R_MAX = math.radians(30.0), math.radians(500.0)
NOMINAL = jnp.ones(5)
#: An airframe state at 8 km, 700 m/s, alpha -5 deg (fin and rate set per test).
X = jnp.array([8000.0, 700.0, math.radians(-5.0), 0.1, math.radians(-2.0), 0.0, 0.0])


def limits(form=None):
    return ms.ActuatorLimits.from_degrees(30.0, 500.0, Hard() if form is None else form)


def state(delta_deg, rate_deg_s):
    return X.at[ms.X_DELTA].set(math.radians(delta_deg)).at[ms.X_DELTA_DOT].set(math.radians(rate_deg_s))


# ----------------------------------------------------------------- equations
def test_inside_the_limits_the_actuator_is_the_papers():
    """Inside both limits the limited actuator is the linear one (both forms; the smooth one up to its e^-sharpness
    rounding); with limits None the plant is the paper's, unchanged."""
    x, u = state(5.0, 50.0), jnp.array([math.radians(6.0)])
    paper = ms.MissilePlant().dynamics(0.0, x, u, NOMINAL)
    np.testing.assert_allclose(ms.MissilePlant(limits=limits()).dynamics(0.0, x, u, NOMINAL), paper, rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(ms.MissilePlant(limits=limits(Smooth(50.0))).dynamics(0.0, x, u, NOMINAL), paper, rtol=1e-9, atol=1e-8)
    assert ms.MissilePlant().limits is None and ms.make_problem().plant.limits is None


def test_limits_act_where_the_block_puts_them():
    """Rate: d delta_dot/dt = 2 zeta omega (+-rate_max - delta_dot) once the rate demand saturates; deflection: the
    demand is clipped to the travel and the position integrator stops at it while the rate points outward."""
    c, p = ms.MissileConstants(), ms.MissilePlant(limits=limits())
    a = 2.0 * c.zeta_a * c.omega_a
    f = p.dynamics(0.0, state(0.0, 100.0), jnp.array([math.radians(60.0)]), NOMINAL)
    assert float(f[ms.X_DELTA_DOT]) == pytest.approx(a * (R_MAX - math.radians(100.0)), rel=1e-12)
    f = p.dynamics(0.0, state(30.0, 20.0), jnp.array([math.radians(60.0)]), NOMINAL)  # at the stop, moving out
    assert float(f[ms.X_DELTA]) == 0.0
    assert float(f[ms.X_DELTA_DOT]) == pytest.approx(-a * math.radians(20.0), rel=1e-12)  # demand clipped to 30 deg: no push
    f = p.dynamics(0.0, state(30.0, -20.0), jnp.array([0.0]), NOMINAL)  # at the stop, moving back in
    assert float(f[ms.X_DELTA]) == pytest.approx(math.radians(-20.0), rel=1e-12)


def test_smooth_clip_is_within_its_stated_width_of_the_hard_one():
    """|smooth - hard| <= w ln 2 at the corners (w = bound / sharpness), < w e^{-|x -+ b|/w} + 2 w e^{-s} elsewhere."""
    b, s = 1.0, 20.0
    w = b / s
    x = jnp.linspace(-3.0, 3.0, 6001)
    err = np.abs(np.asarray(Smooth(s).clip(x, b) - Hard().clip(x, b)))
    assert err.max() == pytest.approx(w * math.log(2.0), rel=1e-6)
    dist = np.abs(np.abs(np.asarray(x)) - b)
    assert np.all(err <= w * np.exp(-dist / w) + 2 * w * math.exp(-s) + 1e-15)
    assert float(Smooth(s).clip(jnp.asarray(0.0), b)) == 0.0 and float(jnp.max(Smooth(s).clip(x, b))) <= b


# ------------------------------------------------------------ saturating step
def _actuator_run(plant, x0, delta_c, t1, rtol=1e-9, atol=1e-12, params=NOMINAL, ts=None):
    """The plant (airframe and fin) under a constant fin command, by diffrax (Tsit5), saved at ``ts``."""
    ts = jnp.linspace(0.0, t1, 2001) if ts is None else ts
    term = dfx.ODETerm(lambda t, x, args: plant.dynamics(t, x, jnp.array([args[0]]), args[1]))
    sol = dfx.diffeqsolve(term, dfx.Tsit5(), 0.0, t1, 1e-4, x0, args=(delta_c, params), saveat=dfx.SaveAt(ts=ts),
                          stepsize_controller=dfx.PIDController(rtol=rtol, atol=atol), max_steps=100_000)
    return sol.ys


@pytest.mark.parametrize("form, tol_deg", [(Hard(), 1e-3), (Smooth(50.0), 0.15)])
@pytest.mark.slow
def test_a_saturating_step_stays_within_the_limits(form, tol_deg):
    """A fin slewing from -30 deg to a 60 deg demand and back to -60: |delta| <= 30 deg + tol (hard: 0.001 deg at
    rtol 1e-9; smooth: its rounding, 0.15 deg at sharpness 50) and |delta_dot| <= 500 deg/s (+1e-3 deg/s), with
    both limits active (the rate at its limit for the slew, the fin at its stop at the end)."""
    p = ms.MissilePlant(limits=limits(form))
    up = _actuator_run(p, state(-30.0, 0.0), math.radians(60.0), 0.25)
    down = _actuator_run(p, up[-1], math.radians(-60.0), 0.25)
    ys = np.concatenate([up, down])
    d, r = np.degrees(ys[:, ms.X_DELTA]), np.degrees(ys[:, ms.X_DELTA_DOT])
    assert np.max(np.abs(d)) <= 30.0 + tol_deg and np.max(np.abs(d)) >= 30.0 - tol_deg
    assert np.max(np.abs(r)) <= 500.0 + 1e-3
    assert np.max(r) >= 499.0 and np.min(r) <= -499.0  # the rate limit was reached both ways
    assert d[len(up) - 1] == pytest.approx(30.0, abs=tol_deg) and d[-1] == pytest.approx(-30.0, abs=tol_deg)


@pytest.mark.slow
def test_the_closed_loop_at_a_fin_it_cannot_reach_stays_inside_at_default_tolerances():
    """8 km, 700 m/s, a_z,cmd = 100 m/s^2 needs 41 deg of fin: with the limits the fin stops at 30 deg. At the missile's
    own tolerances (rtol 1e-3) the explicit solver steps across the corners: the fin stays within 0.1 deg of its stop
    and the rate within 2 % of its limit (measured 30.05 deg, 498 deg/s; docs/fin-limits.md)."""
    from ctpg.signoff.simulation import simulate

    pr = ms.make_problem(policy=ms.fixed_gain_policy(1.0, 0.05, 1.0), limits=limits())
    pr = pr.with_(scenarios=pr.scenarios.select({"h0": 8000.0, "V0": 700.0, "az_cmd": 100.0}))
    tr = simulate(pr, None, ts=np.linspace(0.0, 3.0, 1501))
    assert int(tr.status[0]) == 0
    d, r = np.degrees(np.abs(tr.x[0, :, ms.X_DELTA])), np.degrees(np.abs(tr.x[0, :, ms.X_DELTA_DOT]))
    assert 29.9 <= d.max() <= 30.1 and r.max() <= 510.0
    assert np.degrees(np.max(np.abs(tr.u))) > 60.0  # the command winds up far past the stop (no anti-windup yet)


# ------------------------------------------------------------------ gradients
def _jac_fd(f, x, h):
    cols = [(f(x.at[i].add(h)) - f(x.at[i].add(-h))) / (2 * h) for i in range(x.size)]
    return jnp.stack(cols, axis=-1)


@pytest.mark.parametrize("form", [Hard(), Smooth(50.0)], ids=["hard", "smooth"])
@pytest.mark.parametrize("delta_deg, rate_deg_s, cmd_deg", [(5.0, 50.0, 6.0), (0.0, 100.0, 60.0), (30.0, 20.0, 60.0),
                                                            (10.0, 400.0, 45.0)],
                         ids=["inside", "rate-limited", "at-the-stop", "both-demands-clipped"])
@pytest.mark.slow
def test_vector_field_jacobians_against_central_differences(form, delta_deg, rate_deg_s, cmd_deg):
    """d f / d (x, u, params) by jacfwd against central differences (h = 1e-6 in rad-sized units) at points inside,
    rate-limited, at the stop and with both demands clipped: for the hard form away from the switching surfaces,
    so the one-sided pieces agree."""
    p = ms.MissilePlant(limits=limits(form))
    x, u = state(delta_deg, rate_deg_s), jnp.array([math.radians(cmd_deg)])
    if delta_deg >= 30.0:  # at the stop exactly: a hair inside, where the stop acts for the hard form
        x = x.at[ms.X_DELTA].set(D_MAX + 1e-4)
    for wrt, arg, h in (("x", x, 1e-6), ("u", u, 1e-7), ("params", NOMINAL, 1e-7)):
        f = {"x": lambda v: p.dynamics(0.0, v, u, NOMINAL), "u": lambda v: p.dynamics(0.0, x, v, NOMINAL),
             "params": lambda v: p.dynamics(0.0, x, u, v)}[wrt]
        scale = jnp.where(jnp.abs(arg) > 1.0, jnp.abs(arg), 1.0)  # h relative to large states (h, V)
        J = jax.jacfwd(f)(arg)
        fd = jnp.stack([(f(arg.at[i].add(h * scale[i])) - f(arg.at[i].add(-h * scale[i]))) / (2 * h * scale[i])
                        for i in range(arg.size)], axis=-1)
        np.testing.assert_allclose(J, fd, rtol=2e-5, atol=1e-3, err_msg=f"d f / d {wrt}")


@pytest.mark.parametrize("form, t1", [(Hard(), 0.03), (Smooth(50.0), 0.12)], ids=["hard", "smooth"])
@pytest.mark.slow
def test_trajectory_gradient_through_the_limits_against_central_differences(form, t1):
    """d (delta, delta_dot, q)(t1) / d (actuator frequency, damping, C_M scale) by autodiff through the solve against
    central differences at rtol 1e-10. Hard: t1 = 0.03 s, the rate limit and the demand clip active throughout (no
    switching inside the window: the fin is 15 deg short of its stop); smooth: t1 = 0.12 s, through the slew, the
    rate limit's release and onto the stop."""
    p = ms.MissilePlant(limits=limits(form))
    x0 = state(0.0, 0.0)

    @jax.jit
    def out(theta):
        y = _actuator_run(p, x0, math.radians(40.0), t1, rtol=1e-10, atol=1e-13, params=theta, ts=jnp.array([t1]))[-1]
        return jnp.stack([y[ms.X_DELTA], y[ms.X_DELTA_DOT], y[ms.X_Q]])

    y = out(NOMINAL)
    if isinstance(form, Hard):  # the window is inside the rate-limited, demand-clipped piece
        assert np.degrees(float(y[0])) < 20.0 and np.degrees(float(y[1])) == pytest.approx(500.0, rel=3e-3)
    else:
        assert np.degrees(float(y[0])) == pytest.approx(30.0, abs=0.2)
    theta = NOMINAL
    J = jax.jacrev(out)(theta)[:, [ms.P_WA, ms.P_ZA, ms.P_CM]]
    fd = _jac_fd(out, theta, 1e-5)[:, [ms.P_WA, ms.P_ZA, ms.P_CM]]
    np.testing.assert_allclose(J, fd, rtol=1e-4, atol=1e-7)
    assert float(jnp.max(jnp.abs(J[:2, :2]))) > 1e-3  # the actuator's parameters matter through the limits


@pytest.mark.slow
def test_the_library_gradient_with_smooth_limits_against_central_differences():
    """ctpg's interpolating adjoint of the cost, on the scenario whose fin sits on its stop (8 km, 700 m/s,
    100 m/s^2) over 1 s with fixed gains, smooth limits, against a 4th-order central difference (rtol 1e-10) with
    steps of 1e-3 of each gain (the gains wind the command up far past the stop, so the cost curves fast in K_I:
    steps of 1e-3 in absolute terms, 2 % of K_I, were off by 2e-4). Measured agreement: 1e-9 relative."""
    pr = ms.make_problem(policy=ms.fixed_gain_policy(1.0, 0.05, 1.0), limits=limits(Smooth(50.0)))
    pr = pr.with_(scenarios=pr.scenarios.select({"h0": 8000.0, "V0": 700.0, "az_cmd": 100.0}), t_span=(0.0, 1.0),
                  solver=SolverSettings(rtol=1e-10, atol=1e-12, save_dt=0.01, max_steps=20000), cost=Cost(ms.running_cost))
    ens = Ensemble(pr, Interpolating())
    res = ens(pr.p0)
    assert res.n_failed == 0
    J = lambda p: float(ens.cost(p).J)
    g, p0 = np.asarray(res.grad), np.asarray(pr.p0)
    for i in range(pr.n_params):
        e = np.zeros(pr.n_params)
        e[i] = 1e-3 * abs(p0[i])
        fd = (8 * (J(p0 + e) - J(p0 - e)) - (J(p0 + 2 * e) - J(p0 - 2 * e))) / (12 * e[i])
        np.testing.assert_allclose(g[i], fd, rtol=1e-7)


# --------------------------------------------------------------------- config
def test_actuator_table_builds_the_limits():
    prob = ms.from_config(actuator={"max_deflection_deg": 30, "max_rate_deg_s": 500})
    lim = prob.plant.limits
    assert lim.max_deflection == pytest.approx(D_MAX, rel=1e-15) and lim.max_rate == pytest.approx(R_MAX, rel=1e-15)
    assert lim.form == Smooth(50.0) and isinstance(prob.plant, LimitedPlant)
    sign = prob.for_signoff()
    assert sign.plant.limits.form == Hard() and sign.plant.limits.max_rate == lim.max_rate
    assert prob.for_signoff() is sign and sign.for_signoff() is sign  # kept, and hard stays hard
    assert prob.without_limits().plant.limits is None
    base = ms.from_config()
    assert base.plant.limits is None and base.for_signoff() is base and base.without_limits() is base
    hard = ms.actuator_limits({"max_rate_deg_s": 500.0, "training_form": "hard"})
    assert hard == ms.ActuatorLimits(None, R_MAX, Hard())
    assert ms.actuator_limits({"max_deflection_deg": 30.0, "sharpness": 20.0}).form == Smooth(20.0)
    assert ms.actuator_limits({}) is None and ms.actuator_limits(None) is None


@pytest.mark.parametrize("table, needle", [
    ({"max_deflection": 30}, "unknown config key problem.actuator.max_deflection; known in [problem.actuator]: "),
    ({"max_deflection_deg": -30}, "problem.actuator.max_deflection_deg: must be > 0 and finite"),
    ({"max_rate_deg_s": "fast"}, "problem.actuator.max_rate_deg_s: expected a number, got 'fast'"),
    ({"max_rate_deg_s": 500, "training_form": "soft"}, "problem.actuator.training_form: expected one of ['smooth', 'hard'], got 'soft'"),
    ({"max_rate_deg_s": 500, "sharpness": 0}, "problem.actuator.sharpness: must be > 0 and finite, got 0.0"),
    ({"max_rate_deg_s": 500, "training_form": "hard", "sharpness": 20}, "problem.actuator.sharpness: only used with training_form"),
    ({"training_form": "hard"}, "problem.actuator: sets no limit"),
])
def test_actuator_table_errors_name_the_key(table, needle):
    with pytest.raises(ConfigError) as exc:
        ms.from_config(actuator=table)
    assert needle in str(exc.value)


def test_limits_objects_refuse_bad_values():
    with pytest.raises(ProblemError, match="ActuatorLimits.max_rate: must be > 0"):
        ms.ActuatorLimits(D_MAX, 0.0)
    with pytest.raises(ProblemError, match="ActuatorLimits.max_deflection: sets no limit"):
        ms.ActuatorLimits()
    with pytest.raises(ProblemError, match="ActuatorLimits.form: must be a ctpg.model.limits.LimitForm"):
        ms.ActuatorLimits(D_MAX, R_MAX, "hard")
    with pytest.raises(ProblemError, match="Smooth.sharpness: must be > 0"):
        Smooth(-1.0)


def test_the_papers_cases_have_no_limits():
    """base, unscaled, discrete (and every built-in case but issue #34's spec) leave [problem.actuator] out: the
    paper's plant. The spec case has the limits of docs/fin-limits.md, smooth in training, and anti-windup."""
    from ctpg.runs import config as cfgmod

    entry = registry.BUILTIN["missile"]
    assert "spec" in entry.cases
    for case in entry.cases:
        cfg = cfgmod.load("missile", case, None)
        assert bool(cfg.problem.get("actuator")) == (case == "spec"), case
    spec = cfgmod.load("missile", "spec", None)
    assert spec.problem["actuator"] == {"max_deflection_deg": 30.0, "max_rate_deg_s": 500.0, "training_form": "smooth",
                                        "sharpness": 50.0, "anti_windup_gain": 20.0}
    assert spec.problem["policy"]["inputs"] == ["M", "h"]


def test_the_signoff_commands_build_the_hard_form(tmp_path):
    """A config that trains with the smooth form: validate's and falsify's controller (jobs.problem_controller, as
    source_controller builds it), simulate's and analyse's problems are the hard form; training's is the smooth one."""
    from ctpg.cli import jobs
    from ctpg.runs import config as cfgmod

    path = tmp_path / "limits.toml"
    path.write_text("[problem.actuator]\nmax_deflection_deg = 30\nmax_rate_deg_s = 500\nsharpness = 20\n")
    cfg = cfgmod.load("missile", "base", str(path))
    assert cfgmod.build(cfg).problem.plant.limits.form == Smooth(20.0)
    ctrl = jobs.problem_controller(cfg, "missile", case="base", config=str(path), gains=None, params=None)
    assert ctrl.problem.plant.limits == ms.ActuatorLimits(D_MAX, R_MAX, Hard())
    assert jobs._signoff_problem(cfg).plant.limits.form == Hard()
    # a run directory's parameters on this config: the replay line names the file, which `ctpg simulate` takes
    # with a config (it refuses a run directory whose own config differs, jobs.run_config)
    run = tmp_path / "run"
    run.mkdir()
    np.save(run / "params_best.npy", np.asarray(ctrl.p))
    ctrl = jobs.problem_controller(cfg, "missile", case="base", config=str(path), gains=None, params=str(run))
    assert ctrl.replay.params == str(run / "params_best.npy") and ctrl.label == "run"


# ---------------------------------------------------------------- the fin's authority (trim evidence)
@pytest.mark.slow
def test_the_fin_authority_is_where_the_trim_fin_reaches_the_limit(monkeypatch):
    """At 7.9 km and 651 m/s (the least robust steady state's flight condition in docs/fin-limits.md), the
    trim fin is 30 deg at the reported angle of attack and a_z; the paper's airframe is symmetric; a weaker
    normal force (cn_scale 0.8) holds less; a grid that stops short of the limit says so."""
    from ctpg.systems.missile.trim import TrimError, fin_authority, trim

    prob = ms.make_problem("base", policy=ms.fixed_gain_policy(0.2, 1.0, 0.5))
    p = prob.p0
    weak = np.array([1.0, 0.8, 1.0, 1.0, 1.0])
    a = fin_authority(prob, p, [7920.2, 7920.2], [651.42, 651.42], 30.0, theta=np.stack([np.ones(5), weak]))
    assert a.reached_max.all() and a.reached_min.all()
    np.testing.assert_allclose(a.a_z_min, -a.a_z_max, rtol=1e-9)
    np.testing.assert_allclose(a.alpha_min_deg, -a.alpha_max_deg, rtol=1e-9)
    assert a.a_z_max[0] == pytest.approx(100.72, abs=0.01) and a.a_z_max[1] < 0.9 * a.a_z_max[0]
    mach = 651.42 / np.sqrt(1.4 * 286.0 * (288.15 - 0.0065 * 7920.2))  # MissileConstants: V_s = sqrt(gamma_a R_a (T0 - lam h))
    s, r, _, ok, _ = trim(prob, p, np.full(2, 7920.2), np.full(2, mach), np.radians(a.alpha_min_deg),
                          np.stack([np.ones(5), weak]))
    assert np.all(ok)
    np.testing.assert_allclose(np.degrees(np.abs(np.asarray(s)[:, ms.X_DELTA])), 30.0, atol=0.01)  # linear on a 0.1 deg grid
    np.testing.assert_allclose(np.asarray(r)[:, 0], a.a_z_min, rtol=2e-4)
    assert a.holds([100.0, 100.0]).tolist() == [True, False] and a.holds([-101.0, 0.0]).tolist() == [False, True]
    assert not (a.trim_failed_max.any() or a.trim_failed_min.any())
    short = fin_authority(prob, p, 7920.2, 651.42, 30.0, alpha_deg=[0.0, 2.0])
    assert not short.reached_max[0] and not short.trim_failed_max[0] and 0 < short.a_z_max[0] < 20.0
    with pytest.raises(TrimError, match=r"fin_authority.delta_max_deg: must be a number in \(0, 90\) deg, got 0"):
        fin_authority(prob, p, 7920.2, 651.42, 0)
    with pytest.raises(TrimError, match=r"fin_authority.alpha_deg: must be an increasing grid of >= 2 angles from 0 deg"):
        fin_authority(prob, p, 7920.2, 651.42, 30.0, alpha_deg=[5.0, 10.0])
    # Newton failing beyond 10 deg (before the fin reaches 30 deg, at 17.8): the authority is the last trimmed angle's
    import ctpg.systems.missile.trim as trim_module

    def failing(problem, p, h, mach, alpha, theta=None):
        s, r, res, ok, steps = trim(problem, p, h, mach, alpha, theta)
        return s, r, res, np.asarray(ok) & (np.abs(np.asarray(alpha)) <= np.radians(10.0) + 1e-12), steps

    monkeypatch.setattr(trim_module, "trim", failing)
    cut = fin_authority(prob, p, 7920.2, 651.42, 30.0, alpha_deg=np.arange(0.0, 40.01, 1.0))
    assert cut.trim_failed_max[0] and not cut.reached_max[0] and cut.alpha_max_deg[0] == pytest.approx(-10.0)
    assert 0 < cut.a_z_max[0] < 0.7 * a.a_z_max[0]
