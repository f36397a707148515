"""Wing rock: composite model-reference adaptive roll control tuned by CTPG (paper, Section 3, eq. (10)).

Plant (roll of a slender delta wing at high angle of attack, ideal aileron)
--------------------------------------------------------------------------
State ``x = [phi, p]`` (roll angle rad, roll rate rad/s), input ``u = [delta]``::

    phi' = p
    p'   = Phi(x)^T W + L_delta delta,      Phi(x) = [1, phi, p, |phi| p, |p| p, phi^3]

with the plant parameters ``W = (w_bias, w_phi, w_p, w_absphi_p, w_absp_p, w_phi3)``, nominal
``(0.8, 0.2314, 0.6918, -0.6245, 0.0095, 0.0214)`` and ``L_delta = 3``: the wing-rock model
of Monahemi & Krstic (1996) in the form and with the coefficients used by Chowdhary & Johnson
(2010) (``w_bias`` is their constant trim offset). Without control the negative linear
damping (``w_p > 0``) makes the roll oscillation grow into the wing-rock limit cycle bounded
by the ``|phi| p`` term. In the matched form ``p' = L_delta (delta + Phi^T theta)`` the
controller's unknown is ``theta = W / L_delta``.

Measurement ``y = x + n(t)``: a deterministic multi-sine sensor noise (amplitudes
``noise * (0.005 rad, 0.05 rad/s)``, frequencies 31-53 rad/s), which makes the filter bandwidth
a real trade: a wide filter passes the noise, amplified by the derivative, into ``Y``.

Controller (:class:`ctpg.model.structures.CompositeAdaptive`)
-----------------------------------------------------
Reference model ``x_ref' = A_ref x_ref + B_ref r(t)``, ``A_ref = [[0, 1], [-w_n^2, -2 zeta w_n]]``,
``B_ref = [0, w_n^2]`` (controller states ``z = x_ref``, from 0); baseline
``u_base = K_x^T y + k_r r`` with ``A + B K_x^T = A_ref`` (``A = [[0, 1], [0, 0]]``,
``B = [0, L_delta]``), ``k_r = w_n^2 / L_delta``; direct MRAC term
``m_direct = Gamma Phi(y) e^T P B`` with ``e = y - x_ref`` and ``A_ref^T P + P A_ref = -I``
(Lavretsky & Wise 2013, Ch. 9); the observation :class:`ctpg.model.structures.FilteredDerivative`
(filter ``lam / (s + lam)``); composite update ``- gamma Phi_f (Phi_f^T theta_hat - Y_f)``;
``u = u_base - Phi(y)^T theta_hat``. The tuned gains ``K = [lam, gamma]``.

Policies: ``"nn"`` (``K = K_lb + (K_ub - K_lb) sigmoid(MLP(t / T, e_phi, e_p))``, the scheduled
filter), ``"constant"`` (the same bounds on one constant pair: the best constant bandwidth and
gain), ``"baseline"`` (``Gamma = gamma = 0``: ``u = u_base``, no adaptation).

Command ``r(t) = a sin(omega_r t)`` with the scenario's amplitude ``a`` (``r = [a]``).

Cost ``L = (phi - phi_ref)^2 + 0.1 (p - p_ref)^2 + w_u delta^2`` on the true state over
``[0, T]``, ``R(p) = reg ||p||^2``.

References
----------
- M. M. Monahemi and M. Krstic, "Control of wing rock motion using adaptive feedback
  linearization", J. Guidance, Control, and Dynamics 19(4), 1996.
- G. Chowdhary and E. Johnson, "Concurrent learning for convergence in adaptive control
  without persistency of excitation", IEEE CDC 2010 (the coefficients above).
- E. Lavretsky and K. A. Wise, Robust and Adaptive Control with Aerospace Applications,
  Springer 2013; E. Lavretsky, "Combined/composite model reference adaptive control",
  IEEE TAC 54(11), 2009.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from importlib import resources
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

from ctpg.model.checks import ConfigError
from ctpg.model.points import AnalysisError
from ctpg.model.policies import MLP, Bounded, Constant
from ctpg.model.problem import Cost, L2Regulariser, PlantParameters, Problem, SolverSettings, StateBounds
from ctpg.model.scenarios import Scenarios
from ctpg.model.signals import SignalNames, Tracking
from ctpg.model.structures import CompositeAdaptive, FilteredDerivative
from ctpg.model.system import System
from ctpg.solve.compiled import compiled

Array = jax.Array

PARAM_NAMES = ("w_bias", "w_phi", "w_p", "w_absphi_p", "w_absp_p", "w_phi3")
#: Chowdhary & Johnson (2010), after Monahemi & Krstic (1996).
W_NOMINAL = (0.8, 0.2314, 0.6918, -0.6245, 0.0095, 0.0214)
L_DELTA = 3.0
N_THETA = 6
#: Sensor noise: (amplitude, frequency rad/s, phase rad) per sine, for phi and p (times ``noise``).
NOISE_PHI = ((0.005, 31.0, 0.3), (0.005, 47.0, 1.9))
NOISE_P = ((0.05, 37.0, 0.7), (0.05, 53.0, 2.6))
POLICIES = ("nn", "constant", "baseline")
K_LB = (0.1, 0.0)
K_UB = (50.0, 20.0)
GAIN_NAMES = ("lam", "gamma")


def regressor(x: Array) -> Array:
    """``Phi(x) = [1, phi, p, |phi| p, |p| p, phi^3]``."""
    phi, p = x[0], x[1]
    return jnp.stack([jnp.ones_like(phi), phi, p, jnp.abs(phi) * p, jnp.abs(p) * p, phi**3])


def _sines(t: Array, sines: tuple[tuple[float, float, float], ...]) -> Array:
    return sum(a * jnp.sin(w * t + ph) for a, w, ph in sines)


@dataclasses.dataclass(frozen=True)
class WingRock:
    """The roll dynamics of the module docstring; plant parameters ``W`` (:data:`PARAM_NAMES`)."""

    L_delta: float = L_DELTA
    noise: float = 1.0
    n_x: ClassVar[int] = 2
    n_u: ClassVar[int] = 1
    parameters: ClassVar[PlantParameters] = PlantParameters(PARAM_NAMES, W_NOMINAL)

    def dynamics(self, t: Array, x: Array, u: Array, W: Array) -> Array:
        return jnp.stack([x[1], regressor(x) @ W + self.L_delta * u[0]]).astype(x.dtype)

    def output(self, t: Array, x: Array, W: Array) -> Array:
        if self.noise == 0:
            return x
        n = jnp.stack([_sines(t, NOISE_PHI), _sines(t, NOISE_P)])
        return (x + self.noise * n).astype(x.dtype)



@dataclasses.dataclass(frozen=True)
class Design:
    """The adaptive law's fixed design: reference model, baseline gains, Lyapunov matrix, direct gain."""

    omega_n: float = 2.0
    zeta: float = 0.7
    Gamma: float = 2.0
    L_delta: float = L_DELTA

    @property
    def A_ref(self) -> np.ndarray:
        return np.array([[0.0, 1.0], [-self.omega_n**2, -2 * self.zeta * self.omega_n]])

    @property
    def B_ref(self) -> np.ndarray:
        return np.array([0.0, self.omega_n**2])

    @property
    def A(self) -> np.ndarray:
        return np.array([[0.0, 1.0], [0.0, 0.0]])

    @property
    def B(self) -> np.ndarray:
        return np.array([0.0, self.L_delta])

    @property
    def K_x(self) -> np.ndarray:
        """``A + B K_x^T = A_ref``."""
        return self.A_ref[1] / self.L_delta

    @property
    def k_r(self) -> float:
        return self.omega_n**2 / self.L_delta

    @property
    def P(self) -> np.ndarray:
        """``A_ref^T P + P A_ref = -I``."""
        return sla.solve_continuous_lyapunov(self.A_ref.T, -np.eye(2))

    def structure(self, T: float) -> CompositeAdaptive:
        A_ref, B_ref, K_x, k_r = self.A_ref, self.B_ref, self.K_x, self.k_r
        PB = self.P @ self.B
        Gamma = self.Gamma

        def aux(t, z, y, r):
            return jnp.asarray(A_ref, y.dtype) @ z + jnp.asarray(B_ref, y.dtype) * r[0]

        def baseline(t, z, y, r):
            return (jnp.asarray(K_x, y.dtype) @ y + k_r * r[0])[None]

        def direct(t, z, y, r):
            return Gamma * regressor(y) * ((y - z) @ jnp.asarray(PB, y.dtype))

        def schedule(t, xc, y, r):
            z = xc[N_THETA : N_THETA + 2]
            return jnp.concatenate([jnp.reshape(jnp.asarray(t, y.dtype) / T, (1,)), y - z])

        return CompositeAdaptive(N_THETA, regressor, baseline, direct, FilteredDerivative(self.A, self.B, N_THETA),
                                 n_aux=2, aux_dynamics=aux, schedule=schedule)


def sine_reference(omega_r: float):
    """``r(t) = [a sin(omega_r t)]`` from the scenario's ``r = [a]``."""

    def reference(t: Array, r: Array) -> Array:
        return r * jnp.sin(omega_r * t)

    return reference


def scenario_grid(phi0: Sequence[float], amplitude: Sequence[float],
                  plant_params: Mapping[str, Sequence[float]] | None = None) -> Scenarios:
    """Grid over ``phi0`` (outer), command amplitude and plant-parameter axes (inner); ``p0 = 0``."""
    extra = {k: tuple(v) for k, v in (plant_params or {}).items()}
    return Scenarios.grid({"phi0": tuple(phi0), "amplitude": tuple(amplitude), **extra},
                          lambda pt: ([pt["phi0"], 0.0], [pt["amplitude"]]), params=tuple(extra))


def make_policy(kind: str, seed: int = 0, hidden: int = 8, k_lb=K_LB, k_ub=K_UB, lam0: float = 2.0, gamma0: float = 1.0):
    """``"nn"``: bounded MLP 3 -> hidden (tanh) -> 2; ``"constant"``: bounded constant;
    ``"baseline"``: ``Constant([lam0, 0])`` (with ``Gamma = 0`` no adaptation at all).
    Both bounded policies start at ``(lam0, gamma0)`` (the output bias or the constant)."""
    if kind not in POLICIES:
        raise ConfigError(f"problem.policy: unknown policy {kind!r}; known: {', '.join(POLICIES)}")
    if kind == "baseline":
        return Constant([lam0, 0.0])
    lo, hi = np.asarray(k_lb, float), np.asarray(k_ub, float)
    k0 = np.array([lam0, gamma0])
    z0 = np.log((k0 - lo) / (hi - k0))  # sigmoid^{-1}
    if kind == "constant":
        return Bounded(Constant(z0), lo, hi)
    net = MLP([3, hidden, 2], ["tanh", "linear"], seed=seed)
    net = eqx.tree_at(lambda m: m.biases[-1], net, jnp.asarray(z0, net.biases[-1].dtype))
    return Bounded(net, lo, hi)


NAMES = SignalNames(
    x=("phi", "p"), xc=tuple(f"theta_hat_{i}" for i in range(N_THETA)) + ("phi_ref", "p_ref", "phi_f", "p_f", "delta_f")
    + tuple(f"Phi_f_{i}" for i in range(N_THETA)),
    y=("phi_meas", "p_meas"), r=("phi_cmd",), u=("delta",), K=GAIN_NAMES, inputs=("t_over_T", "e_phi", "e_p"),
    units={"phi": "rad", "p": "rad/s", "phi_ref": "rad", "p_ref": "rad/s", "phi_cmd": "rad", "delta": "rad", "lam": "rad/s"},
    tracking=(Tracking("phi", "phi_cmd", "phi_ref"),), colour_by="amplitude",
)


def wing_rock_problem(
    policy: str = "nn",
    seed: int = 0,
    phi0: Sequence[float] = (0.0, 0.4),
    amplitude: Sequence[float] = (0.2, 0.5),
    plant_params: Mapping[str, Sequence[float]] | None = None,
    T: float = 10.0,
    omega_r: float = 1.0,
    omega_n: float = 2.0,
    zeta: float = 0.7,
    Gamma: float = 2.0,
    noise: float = 1.0,
    w_u: float = 0.01,
    reg: float = 1e-4,
    hidden: int = 8,
    k_lb: Sequence[float] = K_LB,
    k_ub: Sequence[float] = K_UB,
    lam0: float = 2.0,
    gamma0: float = 1.0,
    rtol: float = 1e-4,
    atol: float = 1e-7,
    max_steps: int = 8192,
    failure_cost: float = 100.0,
) -> Problem:
    """The wing-rock problem of the module docstring (factory of ``ctpg train wing_rock``).

    ``plant_params`` adds grid axes over the plant parameters (:data:`PARAM_NAMES`, e.g.
    ``{"w_p": [0.6918, 1.2]}``). ``policy = "baseline"`` sets ``Gamma = 0`` (no adaptation).
    """
    design = Design(omega_n=omega_n, zeta=zeta, Gamma=0.0 if policy == "baseline" else Gamma)

    def running(t, x, xc, y, u, r):
        z = xc[N_THETA : N_THETA + 2]
        e = x - z
        return e[0] ** 2 + 0.1 * e[1] ** 2 + w_u * u[0] ** 2

    return Problem(
        plant=WingRock(noise=noise),
        structure=design.structure(T),
        policy=make_policy(policy, seed, hidden, k_lb, k_ub, lam0, gamma0),
        cost=Cost(running, None, L2Regulariser(reg) if reg else None),
        scenarios=scenario_grid(phi0, amplitude, plant_params),
        t_span=(0.0, T),
        solver=SolverSettings(rtol=rtol, atol=atol, max_steps=max_steps, save_dt=0.02),
        reference=sine_reference(omega_r),
        valid=StateBounds((-3.0, -20.0), (3.0, 20.0)),
        failure_cost=failure_cost,
        names=NAMES,
    )


def true_theta(problem: Problem) -> np.ndarray:
    """The matched parameters ``theta = W / L_delta`` of every scenario: ``(N, 6)``."""
    return np.asarray(problem.theta) / problem.plant.L_delta


# ---------------------------------------------------------------- analysis
#: Default operating-point grid, 5 x 3 x 3 = 45 points: roll angles (deg), scale of all of ``W``, frozen time ``t / T``.
DEFAULT_GRID = {"phi_ref_deg": (-30.0, -15.0, 0.0, 15.0, 30.0), "scale": (0.5, 1.0, 1.5), "t_over_T": (0.25, 0.5, 0.75)}
HOLD = tuple(f"theta_hat_{i}" for i in range(N_THETA))
TRIM_RTOL, TRIM_ATOL, TRIM_MAX_STEPS = 1e-10, 1e-10, 32


class WingRockTrimError(AnalysisError):
    """A bad operating-point grid (an empty or non-increasing axis, an unknown axis name, a scale <= 0)."""


def trim(problem: Problem, p: Array, phi_ref: Array, scale: Array, t: Array, W0: Array | None = None) -> tuple[Array, ...]:
    """Frozen-estimate equilibria at roll angles ``phi_ref`` (rad), plant parameters ``W = scale W_0`` and frozen
    times ``t`` (arrays of one shape); see :func:`operating_points`. ``W_0``: default :data:`W_NOMINAL`.

    Returns ``(s, r, W, residual, converged)`` per point: closed-loop states ``[x; x_c]``, scenario references
    ``r`` (the amplitude with ``r(t) = phi_ref``), plant parameters, the max abs residual of the solved equations,
    Newton's success flag.
    """
    from ctpg.signoff.operating_points import newton  # python-control only when an analysis runs

    dtype = problem.p0.dtype
    p = jnp.asarray(p, dtype)
    W0 = jnp.asarray(problem.parameters.nominal if W0 is None else W0, dtype)
    L = problem.plant.L_delta
    n_x, n_c = problem.n_x, problem.structure.n_xc

    def one(p: Array, phi_ref: Array, scale: Array, t: Array) -> tuple[Array, ...]:
        W = scale * W0

        def state(z: Array) -> tuple[Array, Array]:  # z = [x; z_ref; w; r]: every state but theta_hat, and the amplitude
            return jnp.concatenate([z[:n_x], W / L, z[n_x : n_x + n_c - N_THETA]]), z[-1:]

        def residual(z: Array, args: object) -> Array:
            s, r = state(z)
            ds, _ = problem.closed_loop(t, s, p, r, W)
            return jnp.concatenate([ds[:n_x], ds[n_x + N_THETA :], (s[0] - phi_ref)[None]])

        z0 = jnp.zeros(n_x + n_c - N_THETA + 1, dtype).at[0].set(phi_ref).at[-1].set(phi_ref)
        z, res, ok, _ = newton(residual, z0, TRIM_RTOL, TRIM_ATOL, TRIM_MAX_STEPS)
        s, r = state(z)
        return s, r, W, res, ok

    args = [jnp.asarray(a, dtype).reshape(-1) for a in (phi_ref, scale, t)]
    fn = compiled(problem, ("trim", np.asarray(W0).tobytes()), lambda: jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0))))
    return fn(p, *args)


def operating_points(problem: Problem, p: Array, grid: Mapping[str, Sequence[float]] | None = None):
    """Operating points of the adaptive roll loop over ``phi_ref_deg`` (outer) x ``scale`` x ``t_over_T`` (inner).

    At frozen time ``t`` (the policy schedules on ``t / T``; the sensor noise is the one at ``t``) and plant
    parameters ``W = scale W_0`` (:data:`W_NOMINAL`; where all the problem's scenarios share one ``W``, the problem
    folds it in as a constant: then that ``W`` and scale 1 only), the estimate is frozen at its ideal steady value
    ``theta_hat = W / L_delta`` (the matched truth: with it ``u`` cancels ``Phi^T W`` and the composite and direct
    updates vanish without noise), and the other states ``(x, x_ref, w)`` and the command amplitude ``a`` (so that
    ``r(t) = phi_ref``) solve ``x' = 0``, ``x_ref' = 0``, ``w' = 0`` and ``phi = phi_ref`` by Newton's method
    (``optimistix.Newton``): ``x = x_ref = (phi_ref, 0)``, filters at their inputs. The estimate's own rate is not
    part of the trim (with noise it is not zero): the linearisation holds ``theta_hat`` (a *frozen-estimate*
    linearisation: the adaptation is slow against the roll loop it corrects), and breaks the loop at the
    aileron ``delta``. A grid axis may be replaced by ``grid``; raises :class:`WingRockTrimError` for a bad one.
    """
    from ctpg.signoff.operating_points import OperatingPoints, check_axes

    given = check_axes(grid, tuple(DEFAULT_GRID), WingRockTrimError, "operating-point grid")
    axes = {k: given.get(k, np.asarray(v, float)) for k, v in DEFAULT_GRID.items()}
    theta = np.asarray(problem.theta, float)
    uniform = bool(np.all(theta == theta[0]))
    if uniform:  # every scenario has one W: the problem folds it in as a constant, so only that W can be analysed
        if "scale" in given and not np.all(given["scale"] == 1.0):
            raise WingRockTrimError(f"operating-point grid.scale: the problem's scenarios share one W (it is folded in as a "
                                    f"constant), so only scale 1 can be analysed, got {given['scale'].tolist()}")
        axes["scale"] = np.array([1.0])
    if not np.all(axes["scale"] > 0):
        raise WingRockTrimError(f"operating-point grid.scale: must be > 0, got {axes['scale'].tolist()}")
    P, S, Tau = (g.ravel() for g in np.meshgrid(axes["phi_ref_deg"], axes["scale"], axes["t_over_T"], indexing="ij"))
    t0, t1 = (float(v) for v in problem.t_span)
    t = t0 + Tau * (t1 - t0)
    s, r, W, res, ok = trim(problem, p, np.radians(P), S, t, theta[0] if uniform else None)
    return OperatingPoints(
        t=t, s=np.asarray(s, float), r=np.asarray(r, float), theta=np.asarray(W, float),
        coords={"phi_ref_deg": P, "scale": S, "t_over_T": Tau}, axes=axes, residual=np.asarray(res, float),
        converged=np.asarray(ok, bool), hold=HOLD, channel=0, map_axes=("phi_ref_deg", "scale", "t_over_T"),
        units={"phi_ref_deg": "deg", "scale": "-", "t_over_T": "-"},
        note=("Frozen-estimate equilibria over (phi_ref, scale of W, t/T): theta_hat = W / L_delta (the matched truth), "
              "x = x_ref = (phi_ref, 0), filters at rest, command amplitude with r(t) = phi_ref; Newton's method (optimistix) "
              "at frozen t (sensor noise at t included). Linearised with theta_hat held; loop broken at the aileron delta."),
    )


# ---------------------------------------------------------------- comparison
def compare(params: Mapping[str, np.ndarray | None], **problem_kwargs) -> dict[str, dict[str, object]]:
    """Simulate each design on the same scenarios: ``params`` maps a policy kind (:data:`POLICIES`)
    to its flat parameters (``None``: the kind's initial point, e.g. the baseline).

    Returns, per design: ``J`` (mean cost, without the regulariser), ``rms_e_phi`` (rad, over all
    scenarios and times), ``est_err`` (``||theta_hat(t) - theta|| / ||theta||``, mean over
    scenarios, ``(T,)``), ``est_err_final``, ``t`` and the :class:`ctpg.signoff.simulation.Trajectories`.
    """
    from ctpg.signoff.simulation import simulate

    out: dict[str, dict[str, object]] = {}
    for kind, p in params.items():
        prob = wing_rock_problem(policy=kind, **problem_kwargs)
        traj = simulate(prob, prob.p0 if p is None else p)
        theta = true_theta(prob)[:, None, :]
        err = np.linalg.norm(traj.xc[:, :, :N_THETA] - theta, axis=2) / np.linalg.norm(theta, axis=2)
        e_phi = traj.x[:, :, 0] - traj.xc[:, :, N_THETA]
        out[kind] = dict(J=float(np.mean(traj.cost)), rms_e_phi=float(np.sqrt(np.mean(e_phi**2))), est_err=err.mean(axis=0),
                         est_err_final=float(err[:, -1].mean()), t=traj.t, traj=traj, n_failed=int(np.sum(traj.status != 0)))
    return out


#: Wing rock as the command-line tool knows it (``ctpg train wing_rock``).
SYSTEM = System(factory=wing_rock_problem, name="wing_rock", cases=("default", "constant", "baseline"),
                configs=resources.files("ctpg.systems").joinpath("configs", "wing_rock"), operating_points=operating_points)
