"""ctpg.model.structures: the controller structures' laws by hand, and the abstract/final pattern
(with ctpg.model.regularisers' L1 output penalty, the LPV structure's sparsity term)."""

import dataclasses
import functools
import inspect
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest

import ctpg.model.policies
import ctpg.model.problem
import ctpg.model.structures
import ctpg.optimise.phases
import ctpg.solve.gradients
from ctpg.model.policies import AbstractPolicy
from ctpg.model.regularisers import L1OutputRegulariser, L2Regulariser
from ctpg.model.structures import (
    LPV,
    PID,
    AbstractDirectPolicy,
    AbstractObservation,
    AbstractStructure,
    AbstractTrimmable,
    CompositeAdaptive,
    FilteredDerivative,
    FunctionStructure,
    OpenLoop,
    StaticFeedback,
    StructureError,
)
from ctpg.optimise.phases import AbstractPhase
from ctpg.solve.gradients import AbstractGradientMethod, Direct, Euler
from ctpg.systems.missile import ThreeLoopAutopilot

# One operating point for the hand calculations.
T = 0.25
Y = np.array([0.3, -0.4])
R = np.array([1.0])
XC = np.array([0.2])
K = np.array([2.0, 0.5, 0.25])


def close(a, b):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b, float), rtol=1e-14, atol=0)


# ------------------------------------------------------------------------ PID


def test_pid_control_law():
    """u = K_P e + K_I x_c - K_D y[1], e = r - y[0] = 0.7: 2*0.7 + 0.5*0.2 - 0.25*(-0.4) = 1.6."""
    close(PID().control(T, XC, Y, R, K), [1.6])


def test_pid_control_law_other_indices():
    """index=1, rate_index=0: e = 1 - (-0.4) = 1.4, u = 2*1.4 + 0.5*0.2 - 0.25*0.3 = 2.825."""
    close(PID(index=1, rate_index=0).control(T, XC, Y, R, K), [2.825])


def test_pid_dynamics_is_the_error():
    """x_c' = e = r_0 - y[index]: 0.7 (index 0), 1.4 (index 1), independent of K."""
    close(PID().dynamics(T, XC, Y, R, K), [0.7])
    close(PID(index=1).dynamics(T, XC, Y, R, 3 * K), [1.4])


def test_pid_initial_state_is_zero():
    """x_c(0) = 0, one state; n_xc = 1, n_gains = 3."""
    close(PID().xc0(np.array([0.9])), [0.0])
    assert PID.n_xc == 1 and PID.n_gains == 3


def test_pid_default_policy_inputs_are_error_and_output():
    """Default schedule: [e, y...] = [0.7, 0.3, -0.4]."""
    close(PID().policy_inputs(T, XC, Y, R), [0.7, 0.3, -0.4])


def test_pid_custom_schedule():
    """schedule(t, y, r) replaces the inputs: [t, |r - y0|, 2 y1] = [0.25, 0.7, -0.8]."""
    pid = PID(schedule=lambda t, y, r: jnp.array([t, jnp.abs(r[0] - y[0]), 2 * y[1]]))
    close(pid.policy_inputs(T, XC, Y, R), [0.25, 0.7, -0.8])


def test_pid_float32_in_float32_out():
    """float32 arguments give float32 results throughout (with x64 enabled), same values to float32 eps."""
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    t, xc, y, r, k = f32(T), f32(XC), f32(Y), f32(R), f32(K)
    pid = PID()
    outs = dict(
        xc0=pid.xc0(r), inputs=pid.policy_inputs(t, xc, y, r), dyn=pid.dynamics(t, xc, y, r, k), u=pid.control(t, xc, y, r, k)
    )
    for name, v in outs.items():
        assert v.dtype == jnp.float32, name
    np.testing.assert_allclose(np.asarray(outs["u"]), [1.6], rtol=1e-6)


# ------------------------------------------------------------ other structures


def test_open_loop():
    """Policy input [t] in y's dtype, u = K, no controller state."""
    s = OpenLoop(n_gains=3)
    inp = s.policy_inputs(jnp.asarray(T), jnp.zeros(0), jnp.asarray(Y), jnp.asarray(R))
    close(inp, [0.25])
    assert inp.shape == (1,) and inp.dtype == jnp.float64
    close(s.control(T, jnp.zeros(0), Y, R, K), K)
    assert s.xc0(jnp.asarray(R)).shape == (0,) and s.dynamics(T, jnp.zeros(0), jnp.asarray(Y), R, K).shape == (0,)
    assert s.n_xc == 0 and s.n_gains == 3


def test_static_feedback():
    """Policy input y, u = K, no controller state."""
    s = StaticFeedback(n_gains=2)
    close(s.policy_inputs(T, jnp.zeros(0), jnp.asarray(Y), R), Y)
    close(s.control(T, jnp.zeros(0), Y, R, K[:2]), K[:2])
    assert s.xc0(jnp.asarray(R)).shape == (0,) and s.dynamics(T, jnp.zeros(0), jnp.asarray(Y), R, K).shape == (0,)
    assert s.n_xc == 0 and s.n_gains == 2


def test_direct_policies_differ_only_in_what_the_policy_sees():
    """OpenLoop and StaticFeedback share AbstractDirectPolicy's empty state (in the argument's dtype)
    and u = K; the base alone, without policy_inputs, cannot be built (TypeError)."""
    y32, r32 = jnp.asarray(Y, jnp.float32), jnp.asarray(R, jnp.float32)
    for s in (OpenLoop(n_gains=3), StaticFeedback(n_gains=3)):
        assert s.xc0(r32).shape == (0,) and s.xc0(r32).dtype == jnp.float32
        assert s.dynamics(T, jnp.zeros(0), y32, R, K).shape == (0,) and s.dynamics(T, jnp.zeros(0), y32, R, K).dtype == jnp.float32
        close(s.control(T, jnp.zeros(0), Y, R, K), K)
    close(OpenLoop(n_gains=3).policy_inputs(T, jnp.zeros(0), jnp.asarray(Y), R), [T])
    close(StaticFeedback(n_gains=3).policy_inputs(T, jnp.zeros(0), jnp.asarray(Y), R), Y)
    with pytest.raises(TypeError):
        AbstractDirectPolicy()


def test_function_structure_calls_the_given_functions():
    """Each method returns its function's value at the same arguments (values by hand)."""
    s = FunctionStructure(
        n_xc=1,
        n_gains=3,
        policy_inputs_fn=lambda t, xc, y, r: jnp.concatenate([t * y, xc, r]),
        dynamics_fn=lambda t, xc, y, r, K: (K[0] * xc - y[1:]) * t,
        control_fn=lambda t, xc, y, r, K: jnp.array([K @ jnp.array([y[0], xc[0], r[0]])]),
    )
    close(s.policy_inputs(T, XC, Y, R), [0.075, -0.1, 0.2, 1.0])
    close(s.dynamics(T, XC, Y, R, K), [(2.0 * 0.2 + 0.4) * 0.25])
    close(s.control(T, XC, Y, R, K), [2.0 * 0.3 + 0.5 * 0.2 + 0.25 * 1.0])


def test_function_structure_initial_state():
    """xc0 defaults to zeros(n_xc) in r's dtype; an xc0_fn is used when given."""
    kw = dict(n_xc=2, n_gains=1, policy_inputs_fn=None, dynamics_fn=None, control_fn=None)
    z = FunctionStructure(**kw).xc0(jnp.asarray(R, jnp.float32))
    close(z, [0.0, 0.0])
    assert z.dtype == jnp.float32
    close(FunctionStructure(**kw, xc0_fn=lambda r: jnp.array([r[0], -r[0]])).xc0(jnp.asarray([0.5])), [0.5, -0.5])


# ------------------------------------------------------- abstract/final pattern


def test_abstract_structure_cannot_be_instantiated():
    with pytest.raises(TypeError):
        AbstractStructure()


_METHODS = ("xc0", "policy_inputs", "dynamics", "control")


def _structure_class(skip):
    """A subclass with n_xc = 2, n_gains = 5 and every abstract method but ``skip`` implemented,
    the i-th of ``_METHODS`` returning ``[i]``."""
    body = {"__annotations__": {"n_xc": ClassVar[int], "n_gains": ClassVar[int]}, "n_xc": 2, "n_gains": 5}
    for i, m in enumerate(_METHODS):
        if m != skip:
            body[m] = lambda self, *args, _i=i: jnp.array([float(_i)])
    return type(f"Without_{skip}", (AbstractStructure,), body)


@pytest.mark.parametrize("missing", _METHODS)
def test_incomplete_structure_cannot_be_instantiated(missing):
    """Leaving out any one of the four abstract methods makes the subclass abstract (TypeError)."""
    with pytest.raises(TypeError):
        _structure_class(missing)()


def test_complete_structure_can_be_instantiated():
    """The control case of the test above: with all four methods the same subclass builds, keeps its
    sizes, and each method is its own (xc0 -> [0], policy_inputs -> [1], dynamics -> [2], control -> [3])."""
    s = _structure_class(None)()
    assert (s.n_xc, s.n_gains) == (2, 5)
    close(s.xc0(R), [0.0])
    close(s.policy_inputs(T, XC, Y, R), [1.0])
    close(s.dynamics(T, XC, Y, R, K), [2.0])
    close(s.control(T, XC, Y, R, K), [3.0])


def _is_abstract_attr(attr):
    return bool(getattr(attr, "__isabstractmethod__", False))


def overridden_concrete(cls):
    """``(name, base)`` for each attribute ``cls`` defines itself that a base in its MRO already
    defines non-abstractly (dunders other than ``__call__`` skipped: dataclass machinery)."""
    bad = []
    for name in vars(cls):
        if (name.startswith("__") and name.endswith("__") and name != "__call__") or name == "_abc_impl":
            continue
        for base in cls.__mro__[1:]:
            if name in vars(base) and not _is_abstract_attr(vars(base)[name]):
                bad.append((name, base.__name__))
    return bad


def test_override_check_detects_an_override():
    """The checker is not vacuous: overriding AbstractGradientMethod.cost (concrete) is found,
    implementing its abstract forward is not."""

    class Bad(AbstractGradientMethod):
        name: ClassVar[str] = "bad"
        shardable: ClassVar[bool] = False

        def forward(self, *a, **k):
            return None

        def value_and_grad(self, *a):
            return None

        def cost(self, *a):
            return None

    assert overridden_concrete(Bad) == [("cost", "AbstractGradientMethod")]


def _concrete_subclasses(module, base):
    return {
        c
        for _, c in inspect.getmembers(module, inspect.isclass)
        if issubclass(c, base) and c is not base and c.__module__ == module.__name__ and not inspect.isabstract(c)
    }


FAMILIES = [
    (ctpg.model.structures, AbstractStructure, {"OpenLoop", "StaticFeedback", "PID", "FunctionStructure", "LPV", "CompositeAdaptive"}),
    (ctpg.model.structures, AbstractDirectPolicy, {"OpenLoop", "StaticFeedback"}),
    (ctpg.model.structures, AbstractObservation, {"FilteredDerivative"}),
    (ctpg.model.structures, AbstractTrimmable, {"LPV"}),
    (ctpg.solve.gradients, AbstractGradientMethod, {"Interpolating", "Quadrature", "Backsolve", "Direct", "Euler"}),
    (ctpg.model.policies, AbstractPolicy, {"MLP", "Linear", "Bounded", "Normalised", "Constant"}),
    (ctpg.optimise.phases, AbstractPhase, {"Adam", "BFGS"}),
]


@pytest.mark.parametrize("module, base, expected", FAMILIES, ids=lambda v: getattr(v, "__name__", None))
def test_concrete_classes_are_final_implementations(module, base, expected):
    """Each family's concrete classes (found in the module, expected names all present) subclass
    the abstract base and override no concrete method of any class in their MRO."""
    found = _concrete_subclasses(module, base)
    assert expected <= {c.__name__ for c in found}
    for cls in found:
        assert overridden_concrete(cls) == [], cls.__name__


def test_three_loop_autopilot_is_a_final_structure():
    assert issubclass(ThreeLoopAutopilot, AbstractStructure) and issubclass(ThreeLoopAutopilot, AbstractTrimmable)
    assert not inspect.isabstract(ThreeLoopAutopilot)
    assert overridden_concrete(ThreeLoopAutopilot) == []


def test_euler_is_not_a_direct():
    """Euler shares Direct's backpropagation through a helper, not by inheritance."""
    assert not issubclass(Euler, Direct)
    assert issubclass(Euler, AbstractGradientMethod) and issubclass(Direct, AbstractGradientMethod)


# ------------------------------------------------------------------------ LPV


def test_lpv_layout_and_law():
    """Pi is (n_xc + n_u) x (n_xc + n_y + n_r) row-major: with K = 1..15 (n_xc 2, n_y 2, n_r 1, n_u 1)
    A = [[1,2],[6,7]], B = [[3,4,5],[8,9,10]], C = [[11,12]], D = [[13,14,15]];
    v = [xc; y; r] = [1, -1, 0.5, 2, -2]: f_c = A xc + B [y; r] = [-1 + 1.5+8-10, -1 + 4+18-20] = [-1.5, 1]."""
    s = LPV(2, 2, 1, 1)
    K = jnp.arange(1.0, 16.0)
    A, B, C, D = s.matrices(K)
    close(A, [[1, 2], [6, 7]])
    close(B, [[3, 4, 5], [8, 9, 10]])
    close(C, [[11, 12]])
    close(D, [[13, 14, 15]])
    xc, y, r = jnp.array([1.0, -1.0]), jnp.array([0.5, 2.0]), jnp.array([-2.0])
    close(s.dynamics(T, xc, y, r, K), [-1.5, 1.0])
    close(s.control(T, xc, y, r, K), [11 - 12 + 6.5 + 28 - 30])
    assert s.n_gains == 15 and s.gain_names()[:3] == ("A[0,0]", "A[0,1]", "B[0,0]") and s.gain_names()[-1] == "D[0,2]"
    close(s.policy_inputs(T, xc, y, r), y)


def test_lpv_mask_fixes_zeros_and_selects_free_entries():
    """A mask keeps only its True entries tunable, in row-major order; the rest are 0."""
    mask = np.zeros((3, 5), bool)
    mask[0, 2] = mask[2, 1] = mask[2, 4] = True
    s = LPV(2, 2, 1, 1, mask=mask, measure=lambda t, y: y[:2], command=lambda t, r: 2 * r)
    assert s.n_gains == 3 and s.gain_names() == ("B[0,0]", "C[0,1]", "D[0,2]")
    P = s.pi_matrix(jnp.array([1.0, 2.0, 3.0]))
    expect = np.zeros((3, 5))
    expect[0, 2], expect[2, 1], expect[2, 4] = 1, 2, 3
    close(P, expect)
    xc, y, r = jnp.array([1.0, -1.0]), jnp.array([0.5, 2.0, 9.0]), jnp.array([-2.0])
    close(s.control(T, xc, y, r, jnp.array([1.0, 2.0, 3.0])), [2 * -1 + 3 * -4])


def test_lpv_refuses_a_measurement_of_the_wrong_size():
    with pytest.raises(StructureError, match="LPV.n_r: the reference"):
        LPV(0, 2, 0, 1).control(T, jnp.zeros(0), jnp.ones(2), jnp.ones(1), jnp.ones(2))
    with pytest.raises(StructureError, match="LPV.n_y: the measurement"):
        LPV(0, 3, 0, 1).control(T, jnp.zeros(0), jnp.ones(2), jnp.ones(0), jnp.ones(3))


@pytest.mark.parametrize("kwargs, field", [
    (dict(n_xc=-1, n_y=1, n_r=0, n_u=1), "n_xc"),
    (dict(n_xc=1, n_y=1, n_r=0, n_u=0), "n_u"),
    (dict(n_xc=1, n_y=1, n_r=0, n_u=1, mask=np.ones((2, 3))), "mask"),
    (dict(n_xc=1, n_y=1, n_r=0, n_u=1, mask=np.zeros((2, 2))), "mask"),
])
def test_lpv_refuses_bad_sizes_and_masks(kwargs, field):
    with pytest.raises(StructureError, match=f"LPV.{field}"):
        LPV(**kwargs)


def test_l1_output_regulariser_value_and_gradient():
    """Constant policy K = (0.5, -2, 0): R = w (sum (sqrt(K^2+eps^2) - eps) / s), same at every point;
    dR/dK = w K / sqrt(K^2+eps^2) / s (0 at K = 0), plus the L2 term's 2 c p."""
    pol = ctpg.model.policies.Constant([0.5, -2.0, 0.0])
    eps, w, sc = 1e-3, 0.3, np.array([1.0, 2.0, 1.0])
    R = L1OutputRegulariser(pol, np.zeros((4, 2)), w, scale=sc, epsilon=eps, plus=L2Regulariser(0.1))
    K = np.array([0.5, -2.0, 0.0])
    a = (np.sqrt(K**2 + eps**2) - eps) / sc
    p = ctpg.model.policies.to_flat(pol)
    np.testing.assert_allclose(float(R(p)), w * a.sum() + 0.1 * np.sum(K**2), rtol=1e-13)
    import jax

    np.testing.assert_allclose(np.asarray(jax.grad(R)(p)), w * K / np.sqrt(K**2 + eps**2) / sc + 0.2 * K, rtol=1e-12)
    with pytest.raises(StructureError, match="L1OutputRegulariser.weight"):
        L1OutputRegulariser(pol, np.zeros((1, 2)), -1.0)


def test_regularisers_are_importable_from_their_old_places():
    """ctpg.model.regularisers holds both; ctpg.model.structures and ctpg.model.problem re-export the same
    classes (not copies), and L2 is w ||p||^2: 0.1 (1 + 4 + 9) = 1.4."""
    assert ctpg.model.structures.L1OutputRegulariser is L1OutputRegulariser
    assert ctpg.model.problem.L2Regulariser is L2Regulariser
    assert L1OutputRegulariser.__module__ == L2Regulariser.__module__ == "ctpg.model.regularisers"
    np.testing.assert_allclose(float(L2Regulariser(0.1)(jnp.array([1.0, -2.0, 3.0]))), 1.4, rtol=1e-15)


# ------------------------------------------------------ composite adaptive


def test_filtered_derivative_is_exact_for_a_filtered_trajectory():
    """For x' = A x + B(u + Phi^T theta) and filter states equal to the filtered signals, the observation
    is Y_f = Phi_f^T theta: with x_f' = lam (x - x_f) = A x_f + B(u_f + Phi_f^T theta) by construction."""
    A, B = np.array([[0.0, 1.0], [-1.0, -0.5]]), np.array([0.0, 2.0])
    obs = FilteredDerivative(A, B, 2)
    theta = np.array([0.3, -0.7])
    xf, uf, phif, lam = np.array([0.2, -0.1]), 0.4, np.array([1.0, 0.5]), 3.0
    xfdot = A @ xf + B * (uf + phif @ theta)
    x = xf + xfdot / lam  # the unfiltered state that makes lam (x - x_f) the filtered derivative
    phi_f, Y_f = obs.regression(jnp.concatenate([xf, jnp.array([uf]), phif]), jnp.asarray(x), lam)
    close(phi_f, phif)
    np.testing.assert_allclose(float(Y_f), phif @ theta, rtol=1e-13)
    assert obs.n_states == 5
    with pytest.raises(StructureError, match="FilteredDerivative.A"):
        FilteredDerivative(np.eye(3), B, 2)


def _toy_composite():
    return CompositeAdaptive(
        2, lambda y: jnp.array([1.0, y[0]]), lambda t, z, y, r: jnp.array([-y[0] - y[1] + r[0]]),
        lambda t, z, y, r: jnp.array([y[0], -y[1]]), FilteredDerivative(np.array([[0.0, 1.0], [0.0, 0.0]]), [0.0, 1.0], 2),
        n_aux=1, aux_dynamics=lambda t, z, y, r: -z + r[0], aux0=lambda r: 2 * r[:1])


def test_composite_adaptive_law_by_hand():
    """x_c = [theta_hat (2); z (1); x_f (2), u_f, Phi_f (2)]; u = u_base - Phi^T theta_hat;
    theta_hat' = m - gamma Phi_f (Phi_f^T theta_hat - Y_f), w' = lam ([y; u; Phi] - w)."""
    s = _toy_composite()
    assert s.n_xc == 2 + 1 + 5 and s.n_gains == 2
    close(s.xc0(jnp.array([0.5])), [0, 0, 1.0, 0, 0, 0, 0, 0])
    y, r = jnp.array([0.5, -1.0]), jnp.array([0.25])
    xc = jnp.array([0.1, 0.2, 0.3, 0.4, -0.2, 0.1, 1.0, 0.5])
    K = jnp.array([2.0, 3.0])
    u = -0.5 + 1.0 + 0.25 - (0.1 + 0.5 * 0.2)
    close(s.control(T, xc, y, r, K), [u])
    phif = np.array([1.0, 0.5])
    Yf = (2.0 * (-1.0 - -0.2) - 0.0 - 1.0 * 0.1) / 1.0  # B^+ (lam (y - x_f) - A x_f - B u_f), second row
    dtheta = np.array([0.5, 1.0]) - 3.0 * phif * (phif @ [0.1, 0.2] - Yf)
    dw = 2.0 * (np.array([0.5, -1.0, u, 1.0, 0.5]) - np.array([0.4, -0.2, 0.1, 1.0, 0.5]))
    np.testing.assert_allclose(np.asarray(s.dynamics(T, xc, y, r, K)), np.concatenate([dtheta, [-0.3 + 0.25], dw]), rtol=1e-13)
    close(s.policy_inputs(T, xc, y, r), [T, 0.5, -1.0])


def test_composite_adaptive_refuses_bad_definitions():
    obs = FilteredDerivative(np.eye(2), [0.0, 1.0], 3)
    f = lambda *a: jnp.zeros(1)
    with pytest.raises(StructureError, match="CompositeAdaptive.observation"):
        CompositeAdaptive(2, f, f, f, obs)
    with pytest.raises(StructureError, match="CompositeAdaptive.aux_dynamics"):
        CompositeAdaptive(3, f, f, f, obs, n_aux=1)
    with pytest.raises(StructureError, match="CompositeAdaptive.n_theta"):
        CompositeAdaptive(0, f, f, f, obs)


# ------------------------------------------- gradients through the new structures


@pytest.fixture(scope="module")
def lpv_problem():
    """The LQR test plant (conftest LQR, one initial state, T = 1) under a first-order LPV controller
    scheduled on y, gains from a bounded MLP (A_c in (-3, -0.5), the rest in (-1, 1)), rtol 1e-8."""
    from conftest import LQR
    from ctpg.systems.linear import lqr_problem

    base = lqr_problem(**{k: LQR[k] for k in ("A", "B", "Q", "R", "S", "W0")}, x0s=LQR["x0s"][:1], T=1.0, rtol=1e-8, atol=1e-10)
    base = base.with_(solver=dataclasses.replace(base.solver, max_steps=300))
    lo = (-3.0,) + (-1.0,) * 5
    hi = (-0.5,) + (1.0,) * 5
    pol = ctpg.model.policies.Bounded(ctpg.model.policies.MLP([2, 3, 6], ["tanh", "linear"], seed=3), lo, hi)
    return base.with_(structure=LPV(1, 2, 0, 1, command=lambda t, r: r[:0]), policy=pol, names=None)


@pytest.fixture(scope="module")
def lpv_direct(lpv_problem):
    from ctpg.solve.ensemble import Ensemble

    p = np.asarray(lpv_problem.p0) + 0.2 * np.random.default_rng(0).standard_normal(lpv_problem.n_params)
    return p, Ensemble(lpv_problem, Direct(), devices=1)(p)


@pytest.mark.slow
def test_lpv_gradient_matches_direct_and_finite_differences(lpv_problem, lpv_direct):
    """Interpolating against direct (J 1e-7, gradient 1e-5) and a directional difference (1e-5)."""
    from conftest import check_against_direct_and_fd

    p, ref = lpv_direct
    check_against_direct_and_fd(lpv_problem, p, ref, j_rtol=1e-7, g_rtol=1e-5, g_atol=1e-8, fd_rtol=1e-5)


def test_lpv_static_gain_matches_static_feedback(lqr_tight):
    """LPV(n_xc=0, n_y=2, n_r=1, n_u=1) with the r column masked to 0 and Constant(vec W) is u = W y: the same
    closed-loop vector field, running cost and their Jacobians in p as the LQR problem's StaticFeedback with
    Linear(W) (same flat layout, W row-major) at random states, so every gradient method gives the same J and
    gradient."""
    import jax

    from conftest import LQR

    stat = lqr_tight.problem  # StaticFeedback, Linear(W0)
    lpv = stat.with_(structure=LPV(0, 2, 1, 1, mask=[[1, 1, 0]]), policy=ctpg.model.policies.Constant(LQR["W0"].ravel()),
                     names=None)
    np.testing.assert_array_equal(np.asarray(lpv.p0), np.asarray(stat.p0))
    r, theta = jnp.zeros(1), jnp.zeros(0)

    def field(pr, p, t, s):  # [F; L]
        F, L = pr.closed_loop(t, s, p, r, theta)
        return jnp.concatenate([F, jnp.reshape(L, (1,))])

    rng = np.random.default_rng(4)
    for _ in range(3):
        t, s = jnp.asarray(rng.uniform()), jnp.asarray(rng.standard_normal(2))
        np.testing.assert_allclose(np.asarray(field(lpv, lpv.p0, t, s)), np.asarray(field(stat, stat.p0, t, s)), rtol=1e-14, atol=1e-15)
        jl = jax.jacfwd(functools.partial(field, lpv))(lpv.p0, t, s)
        js = jax.jacfwd(functools.partial(field, stat))(stat.p0, t, s)
        np.testing.assert_allclose(np.asarray(jl), np.asarray(js), rtol=1e-14, atol=1e-15)
