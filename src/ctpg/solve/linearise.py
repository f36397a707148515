"""Frozen-point linearisation of a structured controller, for any problem.

A gain-scheduled controller is certified point by point: at an operating point
``(t, s = [x; x_c], r)`` the plant and the controller are linearised with the gains
``K`` *frozen* at the policy's value there. This module computes the Jacobians of
the problem's own functions by ``jax.jacfwd`` (plant ``f``, ``h``; controller ``f_c``,
``g`` of the paper's eq. (8)) and hands them to python-control as state-space models, which
does every frequency-domain computation (interconnection, margins, responses).

At the point, with ``y_0 = h(t, x)``, ``K_0 = pi(inputs(t, x_c, y_0, r))``,
``u_0 = g(t, x_c, y_0, r, K_0)``::

    plant       dx = A dx + B du,         dy = C dx                  (A = df/dx, B = df/du, C = dh/dx)
    controller  dx_c = A_c dx_c + B_c dy,  du = C_c dx_c + D_c dy    (A_c = df_c/dx_c, B_c = df_c/dy, ...)

``gains=Gains.FROZEN`` (default) holds ``K = K_0``: the classical frozen-point analysis of a
gain schedule. ``gains=Gains.SCHEDULED`` also differentiates ``K`` through the scheduling
variables, so the closed loop is exactly the Jacobian of :meth:`ctpg.model.problem.Problem.closed_loop`
(and a structure whose policy *is* the control law, :class:`ctpg.model.structures.StaticFeedback`,
has a meaningful loop). The controller maps ``y`` to ``u`` with a plus sign (``u = C(s) y``);
loops are returned with the sign convention of the closed loop ``1/(1 + L)``: with
``u = -k y`` and plant ``P``, ``L = k P``.

Slow states can be held frozen (``hold``): they are removed from the linear model and
act as parameters of the point (e.g. altitude and speed of an airframe against its
short-period and actuator modes).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from ctpg.model.checks import invalid, require
from ctpg.model.points import AnalysisError
from ctpg.solve.compiled import compiled

if TYPE_CHECKING:  # python-control is imported where a function needs it (about 1 s)
    import control

Array = jax.Array



class Gains(enum.Enum):
    """How the gains enter a linearisation."""

    #: ``K`` held at the policy's value at the point (frozen-point analysis of a schedule)
    FROZEN = "frozen"
    #: ``K`` differentiated through its scheduling variables (the exact Jacobian of the closed loop)
    SCHEDULED = "scheduled"


class View(enum.Enum):
    """Which linear system :func:`to_control` returns (:class:`Linearisation`'s views)."""

    PLANT = "plant"
    CONTROLLER = "controller"
    CLOSED_LOOP = "closed_loop"
    #: broken at a plant input
    LOOP_AT_INPUT = "loop_at_input"
    #: broken at a plant output
    LOOP_AT_OUTPUT = "loop_at_output"


def jacobians(problem: Any, policy: Any, scheduled: bool, t: Array, s: Array, r: Array, theta: Array) -> dict[str, Array]:
    """The plant and controller Jacobians at one point (module docstring), by ``jax.jacfwd``."""
    st = problem.structure
    nx, nxc = problem.n_x, problem.n_xc
    x, xc = s[:nx], s[nx:]
    rt = problem.reference(t, r)
    y0 = problem.plant_output(t, x, theta)
    K0 = policy(st.policy_inputs(t, xc, y0, rt))

    def gains(xc: Array, y: Array) -> Array:
        return policy(st.policy_inputs(t, xc, y, rt)) if scheduled else K0

    def law(xc: Array, y: Array) -> Array:
        return jnp.reshape(st.control(t, xc, y, rt, gains(xc, y)), (-1,))

    def ctrl_dyn(xc: Array, y: Array) -> Array:
        return jnp.reshape(st.dynamics(t, xc, y, rt, gains(xc, y)), (nxc,)).astype(y.dtype)

    u0 = law(xc, y0)
    A, B = jax.jacfwd(problem.plant_dynamics, argnums=(1, 2))(t, x, u0, theta)
    C = jax.jacfwd(problem.plant_output, argnums=1)(t, x, theta)
    Ac, Bc = jax.jacfwd(ctrl_dyn, argnums=(0, 1))(xc, y0)
    Cc, Dc = jax.jacfwd(law, argnums=(0, 1))(xc, y0)
    return dict(A=A, B=B, C=C, Ac=Ac, Bc=Bc, Cc=Cc, Dc=Dc, K=K0, u=u0, y=y0)


def kept_rows(problem: Any, hold: Sequence[str | int]) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the plant and controller states kept (those not in ``hold``), by name or index of ``s``."""
    names = list(problem.names.x) + list(problem.names.xc)
    held = set()
    for h in hold:
        if isinstance(h, str):
            if h not in names:
                raise invalid(AnalysisError, "linearise", "hold", f"unknown state name; the states: {', '.join(names)}", h)
            held.add(names.index(h))
        else:
            require(0 <= int(h) < problem.n_s, AnalysisError, "linearise", "hold", f"state index must be in [0, {problem.n_s})", h)
            held.add(int(h))
    keep = [i for i in range(problem.n_s) if i not in held]
    kx = np.array([i for i in keep if i < problem.n_x], int)
    kc = np.array([i - problem.n_x for i in keep if i >= problem.n_x], int)
    return kx, kc


def _ss(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray) -> control.StateSpace:
    """A continuous-time ``control.StateSpace`` (zero states allowed: a static gain)."""
    import control

    A, B, C, D = (np.asarray(m, float) for m in (A, B, C, D))
    return control.ss(A, B.reshape(A.shape[0], D.shape[1]), C.reshape(D.shape[0], A.shape[0]), D)


@dataclasses.dataclass(frozen=True)
class Linearisation:
    """The linear plant, controller and closed loop at one operating point (module docstring).

    ``plant``: ``control.StateSpace`` from ``u`` to ``y``; ``controller``: from ``y`` to ``u``
    (``u = C(s) y``, plus sign); ``closed_loop``: from an input disturbance ``w`` (``u + w``)
    to ``y``, states ``[x; x_c]`` (less the held ones), so ``closed_loop.poles()`` are the
    frozen-point closed-loop poles. ``K``, ``u``, ``y``: gains, input and output at the point.
    ``x_names``/``xc_names``: the states kept, in order.
    """

    plant: control.StateSpace
    controller: control.StateSpace
    K: np.ndarray
    u: np.ndarray
    y: np.ndarray
    x_names: tuple[str, ...]
    xc_names: tuple[str, ...]

    @property
    def closed_loop(self) -> control.StateSpace:
        import control

        return control.feedback(self.plant, self.controller, sign=1)

    def _loop(self, G: control.StateSpace, channel: int, what: str) -> control.StateSpace:
        import control

        n = G.ninputs
        require(isinstance(channel, int | np.integer) and 0 <= channel < n, AnalysisError, "Linearisation", what,
                f"channel must be an integer in [0, {n})", channel)
        others = np.eye(n)
        others[channel, channel] = 0.0  # close every other loop, leave this one open
        T = control.feedback(G, control.ss([], [], [], others), sign=1) if n > 1 else G
        return -T[channel, channel]

    def loop_at_input(self, channel: int = 0) -> control.StateSpace:
        """The loop broken at plant input ``channel`` (the other inputs' loops closed): ``L = -C(s) P(s)``
        seen from that input, so that the closed loop is ``1/(1 + L)``."""
        import control

        return self._loop(control.series(self.plant, self.controller), channel, "loop_at_input")

    def loop_at_output(self, channel: int = 0) -> control.StateSpace:
        """The loop broken at plant output ``channel`` (the other outputs fed back): ``L = -P(s) C(s)`` there.
        Meaningful where the controller uses that output in a single loop (e.g. a rate loop)."""
        import control

        return self._loop(control.series(self.controller, self.plant), channel, "loop_at_output")


def _points(problem: Any, t: Any, s: Any, r: Any, theta: Any) -> tuple[Array, ...]:
    """``N`` points as arrays of the problem's dtype: ``t`` (N,), ``s`` (N, n_s), ``r`` (N, n_r), ``theta`` (N, n_theta)."""
    dtype = problem.p0.dtype
    s = np.atleast_2d(np.asarray(s, float))
    n = s.shape[0]
    r = np.asarray(r, float)
    r = r.reshape(n, -1) if r.size and r.ndim <= 2 and r.shape[0] == n else np.atleast_2d(r)
    theta = np.broadcast_to(np.asarray(problem.parameters.nominal, float), (n, problem.n_theta)) if theta is None else theta
    theta = np.asarray(theta, float).reshape(n, -1) if np.size(theta) == n * problem.n_theta else np.atleast_2d(theta)
    n_r = problem.scenarios.r.shape[1]
    require(s.ndim == 2 and s.shape[1] == problem.n_s, AnalysisError, "linearise", "s",
            f"must have n_x + n_xc = {problem.n_s} entries, the closed-loop state [x; x_c]", s.shape)
    require(r.shape == (n, n_r), AnalysisError, "linearise", "r", f"must have the scenarios' {n_r} reference entries per point", r.shape)
    require(theta.shape == (n, problem.n_theta), AnalysisError, "linearise", "theta",
            f"must have the plant's {problem.n_theta} parameters per point", theta.shape)
    t = np.broadcast_to(np.asarray(t, float), (n,))
    return tuple(jnp.asarray(a, dtype) for a in (t, s, r, theta))


def _check_gains(gains: Gains) -> bool:
    require(isinstance(gains, Gains), AnalysisError, "linearise", "gains",
            "must be a ctpg.solve.linearise.Gains (Gains.FROZEN or Gains.SCHEDULED)", gains)
    return gains is Gains.SCHEDULED


def _build(problem: Any, mats: Mapping[str, np.ndarray], kx: np.ndarray, kc: np.ndarray) -> Linearisation:
    A, B, C = mats["A"][np.ix_(kx, kx)], mats["B"][kx], mats["C"][:, kx]
    Ac, Bc, Cc, Dc = mats["Ac"][np.ix_(kc, kc)], mats["Bc"][kc], mats["Cc"][:, kc], mats["Dc"]
    plant = _ss(A, B, C, np.zeros((C.shape[0], B.shape[1])))
    ctrl = _ss(Ac, Bc, Cc, Dc)
    nm = problem.names
    return Linearisation(plant, ctrl, np.asarray(mats["K"]), np.asarray(mats["u"]), np.asarray(mats["y"]),
                         tuple(nm.x[i] for i in kx), tuple(nm.xc[i] for i in kc))


def linearise(problem: Any, p: Any, t: float, s: Any, r: Any, theta: Any = None, *, gains: Gains = Gains.FROZEN,
              hold: Sequence[str | int] = ()) -> Linearisation:
    """Linearise ``problem`` with flat parameters ``p`` at the point ``(t, s = [x; x_c], r)``.

    Arguments: ``theta`` the plant parameters (default: nominal); ``gains`` :class:`Gains` (``FROZEN``:
    K held at the policy's value at the point; ``SCHEDULED``: K varies with its scheduling variables);
    ``hold`` names (or indices into ``s``) of states held frozen, removed from the linear model.
    Returns a :class:`Linearisation`. Raises :class:`AnalysisError` naming a wrong-sized argument.
    """
    return linearise_many(problem, p, [t], [s], [r], None if theta is None else [theta], gains=gains, hold=hold)[0]


def linearise_many(problem: Any, p: Any, t: Any, s: Any, r: Any, theta: Any = None, *, gains: Gains = Gains.FROZEN,
                   hold: Sequence[str | int] = ()) -> list[Linearisation]:
    """:func:`linearise` at ``N`` points at once (leading axis of ``t``, ``s``, ``r``, ``theta``): the
    Jacobians are computed by one compiled ``jax.vmap``; the state-space objects per point."""
    scheduled = _check_gains(gains)
    t, s, r, theta = _points(problem, t, s, r, theta)
    problem = problem.taking(theta)  # an off-nominal theta on a problem whose scenarios share one
    kx, kc = kept_rows(problem, hold)
    fn = _compiled(problem, scheduled)
    mats = {k: np.asarray(v) for k, v in fn(jnp.asarray(p, problem.p0.dtype), t, s, r, theta).items()}
    bad = ~np.all(np.isfinite(np.concatenate([v.reshape(len(v), -1) for v in mats.values()], 1)), axis=1)
    if bad.any():
        raise AnalysisError(f"linearise: the Jacobians are not finite at point(s) {np.nonzero(bad)[0].tolist()[:5]} "
                            "(a state outside the model's domain?)")
    return [_build(problem, {k: v[i] for k, v in mats.items()}, kx, kc) for i in range(s.shape[0])]


def _compiled(problem: Any, scheduled: bool) -> Any:
    """The vmapped, jitted Jacobians of :func:`jacobians` for ``problem`` (``p`` is an argument)."""
    fn = lambda p, *a: jacobians(problem, problem.policy_at(p), scheduled, *a)
    return compiled(problem, ("jacobians", scheduled), lambda: jax.jit(jax.vmap(fn, in_axes=(None, 0, 0, 0, 0))))


#: What each :class:`View` is, from a :class:`Linearisation` and the loop's channel.
_VIEWS: dict[View, Any] = {
    View.PLANT: lambda lin, channel: lin.plant,
    View.CONTROLLER: lambda lin, channel: lin.controller,
    View.CLOSED_LOOP: lambda lin, channel: lin.closed_loop,
    View.LOOP_AT_INPUT: lambda lin, channel: lin.loop_at_input(channel),
    View.LOOP_AT_OUTPUT: lambda lin, channel: lin.loop_at_output(channel),
}


def to_control(problem: Any, p: Any, t: float, s: Any, r: Any, theta: Any = None, *, what: View = View.LOOP_AT_INPUT,
               channel: int = 0, gains: Gains = Gains.FROZEN, hold: Sequence[str | int] = ()) -> control.StateSpace:
    """The linearised ``what`` at a point as a ``control.StateSpace``, for your own Bode, Nyquist or step plots.

    ``what``: a :class:`View` (the plant, the controller, the closed loop, or the loop broken at plant
    input or output ``channel``); the other arguments as :func:`linearise`.
    Example (the missile at a trim point, see ``docs/analysis.md``)::

        L = to_control(problem, p, 0.0, s, r, what=View.LOOP_AT_INPUT, hold=("h", "V", "theta", "a_z_ref"))
        control.bode_plot(L); control.nyquist_plot(L)
        T = to_control(problem, p, 0.0, s, r, what=View.CLOSED_LOOP, hold=...)
        resp = control.step_response(T[0, 0])
    """
    require(isinstance(what, View), AnalysisError, "to_control", "what",
            f"must be a ctpg.solve.linearise.View ({', '.join('View.' + v.name for v in View)})", what)
    return _VIEWS[what](linearise(problem, p, t, s, r, theta, gains=gains, hold=hold), channel)
