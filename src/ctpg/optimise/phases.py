"""The optimiser phases of the paper's Algorithm 2: Adam, then BFGS, on the ensemble cost.

:func:`ctpg.optimise.minimise.minimise` drives a list of phases (:class:`Adam`, :class:`BFGS`, either may
be left out; any :class:`AbstractPhase`) with an ``evaluate(p) -> Evaluation``
function (the jitted ensemble cost and gradient, see :func:`ensemble_evaluator`).
Every iteration is recorded (:class:`Record`) and shown to an optional callback;
the whole optimiser state is an explicit, picklable :class:`TrainState`, so a run
can be checkpointed at any iteration boundary and resumed with an identical history.

- Adam (Kingma & Ba 2015) uses ``optax.adam``. A step whose cost is non-finite, or
  that makes more scenarios fail than the current iterate, is backtracked (the step
  is halved, at most ``max_backtracks`` times); if failures remain the step is taken
  and the record shows the count, never silently.
- BFGS uses SciPy's strong-Wolfe line search (``scipy.optimize.line_search``,
  MINPACK-style zoom) with the standard inverse-Hessian update (Nocedal & Wright
  2006, eq. (6.17)) ``H+ = (I - rho s y^T) H (I - rho y s^T) + rho s s^T``,
  ``rho = 1 / y^T s``, starting from ``H_0 = (step_norm / ||g_0||_inf) I`` so the
  first step has the paper's "initial step norm" (spec: 1e-4). The update is
  written out here (not SciPy's ``minimize``) because ``minimize`` hides ``H``
  between iterations, which makes checkpoint/resume impossible. Trial points with
  more failed scenarios than the current iterate are rejected by the line search.
  Where the Wolfe search fails, a derivative-based search in the manner of Hager &
  Zhang's approximate Wolfe conditions is tried (accepting a cost rise up to
  ``noise_rtol |J|``): an adaptive solver's cost is not smooth along a line, it
  jumps as the step sequence changes, while the adjoint gradient stays accurate.
  Failing both, both are tried again along the restarted direction ``-H_0 g``. It
  stops on ``||g||_inf <= gtol``, on cost stagnation (relative decrease below
  ``ftol`` for ``patience`` consecutive iterations), when no decrease can be
  found, or at the cap.

A phase is an :class:`AbstractPhase` (an abstract ``equinox.Module``); :class:`Adam`
and :class:`BFGS` are its final implementations. :func:`ctpg.optimise.minimise.minimise` only calls
``phase.run(driver)``; there is no table of phase types.

References:

- D. P. Kingma and J. Ba, "Adam: A method for stochastic optimization", ICLR 2015.
- J. Nocedal and S. J. Wright, *Numerical Optimization*, 2nd ed., Springer, 2006:
  the BFGS update of the inverse Hessian, eq. (6.17); the strong Wolfe conditions
  (Section 3.1).
- W. W. Hager and H. Zhang, "A new conjugate gradient method with guaranteed descent
  and an efficient line search", SIAM J. Optim. 16(1), 170-192, 2005: the
  approximate Wolfe conditions.
"""

from __future__ import annotations

import abc
import warnings
from collections.abc import Callable
from typing import ClassVar, final

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.optimize as sopt

from ctpg.errors import OptimiserError
from ctpg.model.checks import require
from ctpg.optimise.driver import Driver
from ctpg.optimise.records import Evaluation, StopReason


class AbstractPhase(eqx.Module):
    """One optimiser phase: a frozen, picklable ``equinox.Module`` of plain settings.

    :func:`ctpg.optimise.minimise.minimise` runs a phase by calling :meth:`run` with its driver. A phase
    reads the current iterate from ``drv.state`` (``p``, ``ev``, and its own
    ``phase_state`` and ``phase_iteration``; ``phase_state`` is None on entry to a
    fresh phase), evaluates trial points with ``drv.evaluate`` and commits each
    iterate with ``drv.record(self.name, p, ev, phase_state)``. The committed
    ``phase_state`` must be picklable and enough to continue exactly, since a
    checkpoint stores it and a resumed run calls :meth:`run` again with it.

    Concrete phases are final (the equinox abstract/final pattern): the settings are
    their dataclass fields, and ``name`` (the record and stop-reason label) is a class
    variable, not a field.
    """

    name: eqx.AbstractClassVar[str]

    @abc.abstractmethod
    def run(self, drv: Driver) -> StopReason:
        """Iterate until done and return the stop reason, or ``StopReason.STOPPED_BY_CALLBACK``
        as soon as ``drv.record`` returns True (the run may then be resumed in this phase)."""


@final
class Adam(AbstractPhase):
    """Phase 1 (paper, Table 2): Adam (Kingma & Ba 2015) with learning rate 0.01, betas (0.9, 0.999).

    ``optax.adam`` with these settings; its state is the phase state. A step whose cost
    is non-finite, or that makes more scenarios fail than the current iterate, is halved,
    at most ``max_backtracks`` times; if that does not help the step is taken anyway and
    its record shows the failures.

    Scenario minibatches (robust training over a large ensemble): with ``batch > 0`` each
    iteration's cost and gradient are the mean over ``batch`` scenarios drawn without
    replacement, a fresh subset per iteration from ``numpy.random.default_rng((batch_seed,
    iteration))`` (so a resumed run draws the same sequence). This is *stochastic* gradient
    descent: the recorded ``J`` of those iterations is the minibatch mean, and a backtracking
    test compares failures on two different minibatches. Only whole-ensemble evaluations
    compete for the best iterate, so at the end of the phase the last iterate is evaluated on
    the whole ensemble once more (one extra record); time per iteration scales with ``batch``,
    not with the ensemble. ``batch = 0`` (default), or ``batch >=`` the ensemble size, uses
    every scenario.

    ``clip_norm > 0`` caps the gradient's 2-norm at ``clip_norm`` before Adam sees it
    (``optax.clip_by_global_norm``). Without it one outlying gradient, typically the first
    one, at an initial network whose loops are far from tuned (70 to 10^4 times the
    gradients that follow on the missile), fills the second-moment estimate for hundreds
    of iterations (``b2 = 0.999``) and shrinks every later step by the same factor.
    ``0`` (default, the paper's setting) clips nothing.
    """

    learning_rate: float = 0.01
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    iterations: int = 1000
    max_backtracks: int = 1
    batch: int = 0
    batch_seed: int = 0
    clip_norm: float = 0.0
    name: ClassVar[str] = "adam"

    def __check_init__(self) -> None:
        require(self.learning_rate > 0, ValueError, "adam", "learning_rate", "must be > 0", self.learning_rate)
        require(bool(np.isfinite(self.learning_rate)), ValueError, "adam", "learning_rate", "must be finite", self.learning_rate)
        require(self.eps > 0, ValueError, "adam", "eps", "must be > 0", self.eps)
        for key in ("b1", "b2"):
            require(0 <= getattr(self, key) < 1, ValueError, "adam", key, "must lie in [0, 1)", getattr(self, key))
        require(self.iterations >= 0, ValueError, "adam", "iterations", "must be >= 0", self.iterations)
        require(self.max_backtracks >= 0, ValueError, "adam", "max_backtracks", "must be >= 0", self.max_backtracks)
        require(self.batch >= 0, ValueError, "adam", "batch", "must be >= 0 (0: every scenario)", self.batch)
        require(self.clip_norm >= 0, ValueError, "adam", "clip_norm", "must be >= 0 (0: no clipping)", self.clip_norm)
        require(bool(np.isfinite(self.clip_norm)), ValueError, "adam", "clip_norm", "must be finite", self.clip_norm)

    def minibatch(self, iteration: int, n: int) -> np.ndarray | None:
        """The scenario indices of Adam iteration ``iteration`` (sorted), or None for all ``n``."""
        if self.batch == 0 or self.batch >= n:
            return None
        rng = np.random.default_rng((self.batch_seed, iteration))
        return np.sort(rng.choice(n, size=self.batch, replace=False))

    def run(self, drv: Driver) -> StopReason:
        st = drv.state
        opt = optax.adam(self.learning_rate, b1=self.b1, b2=self.b2, eps=self.eps)
        if self.clip_norm > 0:  # (without clipping the state keeps the paper schedule's layout)
            opt = optax.chain(optax.clip_by_global_norm(self.clip_norm), opt)
        if st.phase_state is None:
            st.phase_state = {"opt_state": jax.tree_util.tree_map(np.asarray, opt.init(jnp.asarray(st.p)))}
        n = drv.n_scenarios
        if self.batch and n is None:
            raise OptimiserError("adam.batch: minibatches need an evaluator that takes a subset "
                                 "(ctpg.optimise.minimise.ensemble_evaluator)")
        while st.phase_iteration < self.iterations:
            p, ev = st.p, st.ev
            updates, opt_state = opt.update(jnp.asarray(ev.grad), st.phase_state["opt_state"], jnp.asarray(p))
            step = np.asarray(updates, dtype=float)
            p_new = p + step
            subset = None if n is None else self.minibatch(st.phase_iteration + 1, n)
            ev_new = drv.evaluate(p_new, subset)
            for _ in range(self.max_backtracks):
                if np.isfinite(ev_new.J) and ev_new.n_failed <= ev.n_failed:
                    break
                step = 0.5 * step
                p_new = p + step
                ev_new = drv.evaluate(p_new, subset)
            new_state = {"opt_state": jax.tree_util.tree_map(np.asarray, opt_state)}
            if drv.record(self.name, p_new, ev_new, new_state):
                return StopReason.STOPPED_BY_CALLBACK
        if st.ev.batch:  # the last iterate on the whole ensemble (the next phase and the best iterate need it)
            if drv.record(self.name, st.p, drv.evaluate(st.p)):
                return StopReason.STOPPED_BY_CALLBACK
        return StopReason.ITERATION_CAP


@final
class BFGS(AbstractPhase):
    """Phase 2 (paper, Table 2): BFGS with initial step norm 1e-4, Wolfe line search.

    The inverse-Hessian approximation ``H`` is updated by hand (Nocedal & Wright 2006,
    eq. (6.17)), skipping the update where the curvature condition ``y^T s > 0`` fails,
    from ``H_0 = (initial_step_norm / ||g_0||_inf) I``. It is written out here rather
    than taken from SciPy's ``minimize`` because ``minimize`` hides ``H`` between
    iterations, which makes an exact checkpoint/resume impossible; here ``H``, the
    previous cost and the stagnation count are the phase state.

    Step lengths come from SciPy's strong-Wolfe search (``c1``, ``c2``), with trial
    points that make more scenarios fail rejected; where it fails, from
    :func:`_slope_search`, which trusts the gradient over the cost: an adaptive
    solver's cost is not smooth along a line (it jumps as the step sequence changes),
    while the adjoint gradient stays accurate. ``noise_rtol`` is the cost rise, relative
    to ``|J|``, that the slope search accepts. The phase stops on ``||g||_inf <= gtol``,
    after ``patience`` consecutive iterations with a relative decrease of at most
    ``ftol``, when neither search finds a step, or after ``iterations`` iterations.

    ``rescale = True`` replaces ``H_0`` before the first update by ``(y^T s / y^T y) I``
    (Nocedal & Wright 2006, eq. (6.20)), the scale of the curvature seen along the first
    step; the paper's setting (``False``) keeps the tiny ``H_0`` of the initial step norm,
    so every direction the updates have not yet met starts at that scale and its line
    search spends evaluations growing the step.
    """

    iterations: int = 1000
    initial_step_norm: float = 1e-4
    gtol: float = 1e-6
    ftol: float = 1e-10
    patience: int = 10
    c1: float = 1e-4
    c2: float = 0.9
    noise_rtol: float = 1e-4
    rescale: bool = False
    name: ClassVar[str] = "bfgs"

    def __check_init__(self) -> None:
        step = self.initial_step_norm
        require(step > 0, ValueError, "bfgs", "initial_step_norm", "must be > 0", step)
        require(bool(np.isfinite(step)), ValueError, "bfgs", "initial_step_norm", "must be finite", step)
        require(self.gtol > 0, ValueError, "bfgs", "gtol", "must be > 0", self.gtol)
        require(self.ftol >= 0, ValueError, "bfgs", "ftol", "must be >= 0", self.ftol)
        require(self.patience >= 1, ValueError, "bfgs", "patience", "must be >= 1", self.patience)
        require(self.iterations >= 0, ValueError, "bfgs", "iterations", "must be >= 0", self.iterations)
        require(0 < self.c1 < self.c2 < 1, ValueError, "bfgs", "c1", "need 0 < c1 < c2 < 1", (self.c1, self.c2))
        require(0 <= self.noise_rtol < 1, ValueError, "bfgs", "noise_rtol", "must lie in [0, 1)", self.noise_rtol)

    def run(self, drv: Driver) -> StopReason:
        st = drv.state
        if st.phase_state is None:
            st.phase_state = {"H": _scaled_identity(self, st.ev.grad), "f_old": st.ev.J + np.linalg.norm(st.ev.grad) / 2, "stall": 0}
        cache: dict[bytes, Evaluation] = {}

        def ev_at(x: np.ndarray) -> Evaluation:
            key = np.asarray(x, dtype=float).tobytes()
            if key not in cache:
                cache.clear()  # keep only the latest point (the line search moves on)
                cache[key] = drv.evaluate(x)
            return cache[key]

        while st.phase_iteration < self.iterations:
            x, ev, ps = st.p, st.ev, st.phase_state
            if np.max(np.abs(ev.grad)) <= self.gtol:
                return StopReason.GRADIENT_TOLERANCE
            H = ps["H"]
            cache[np.asarray(x, float).tobytes()] = ev
            alpha, d, H = _bfgs_step_length(self, ev_at, x, ev, H, ps["f_old"])
            if alpha is None:
                return StopReason.LINE_SEARCH_FAILED
            s = alpha * d
            x_new = x + s
            ev_new = ev_at(x_new)
            y = ev_new.grad - ev.grad
            ys = float(y @ s)
            rescaled = ps.get("rescaled", False)
            if ys > 0 and self.rescale and not rescaled:
                H, rescaled = (ys / float(y @ y)) * np.eye(x.size), True
            if ys > 0:  # curvature condition holds: BFGS update of the inverse Hessian
                rho = 1.0 / ys
                Hy = H @ y
                H = H - rho * (np.outer(s, Hy) + np.outer(Hy, s)) + (rho * rho * (y @ Hy) + rho) * np.outer(s, s)
            rel = (ev.J - ev_new.J) / max(1.0, abs(ev.J))
            stall = ps["stall"] + 1 if rel <= self.ftol else 0
            if drv.record(self.name, x_new, ev_new, {"H": H, "f_old": ev.J, "stall": stall, "rescaled": rescaled}):
                return StopReason.STOPPED_BY_CALLBACK
            if stall >= self.patience:
                return StopReason.COST_STAGNATION
        return StopReason.ITERATION_CAP


def _scaled_identity(phase: BFGS, g: np.ndarray) -> np.ndarray:
    """``H_0 = (step_norm / ||g||_inf) I``: the first trial step has inf-norm ``step_norm``."""
    return (phase.initial_step_norm / max(float(np.max(np.abs(g))), 1e-300)) * np.eye(g.size)


def _bfgs_step_length(
    phase: BFGS, ev_at: Callable[[np.ndarray], Evaluation], x: np.ndarray, ev: Evaluation, H: np.ndarray, f_old: float
) -> tuple[float | None, np.ndarray, np.ndarray]:
    """``(alpha, d, H)``: a step length along ``d = -H g`` by strong Wolfe, else by the
    slope search (:func:`_slope_search`); failing both, the same along ``-H_0 g``
    with ``H`` restarted to ``H_0``.
    """
    for Hk in (H, _scaled_identity(phase, ev.grad)):
        d = -Hk @ ev.grad
        if not ev.grad @ d < 0:
            continue  # not a descent direction
        alpha = _wolfe_search(phase, ev_at, x, d, ev, f_old)
        if alpha is None:
            alpha = _slope_search(phase, ev_at, x, d, ev)
        if alpha is not None:
            return alpha, d, Hk
    return None, -H @ ev.grad, H


def _slope_search(
    phase: BFGS, ev_at: Callable[[np.ndarray], Evaluation], x: np.ndarray, d: np.ndarray, ev: Evaluation
) -> float | None:
    """Derivative-based step length (after Hager & Zhang's approximate Wolfe conditions).

    Brackets a sign change of the slope ``phi'(a) = g(x + a d).d`` by doubling from
    ``a = 1``, then bisects until ``|phi'(a)| <= c2 |phi'(0)|``. The step is accepted
    when the cost has not risen by more than ``noise_rtol |J|`` (in place of the
    sufficient-decrease condition, as in Hager & Zhang's cost tolerance) and no
    scenario more fails. An adaptive solver's cost is not smooth along a line: it
    jumps as the step sequence changes, while the adjoint gradient stays accurate, so
    once the decreases along ``d`` are as small as those jumps the slope is the more
    reliable guide and a strong-Wolfe search on the cost can fail where this one
    still finds a step.
    """
    slope0 = float(ev.grad @ d)
    lo, hi = 0.0, None
    a = 1.0
    for _ in range(60):  # bracket
        t = ev_at(x + a * d)
        if t.n_failed > ev.n_failed or float(t.grad @ d) >= 0:
            hi = a
            break
        lo, a = a, 2 * a
    if hi is None:
        return None
    for _ in range(30):  # bisect on the slope
        a = 0.5 * (lo + hi)
        t = ev_at(x + a * d)
        sl = float(t.grad @ d)
        if t.n_failed <= ev.n_failed and abs(sl) <= phase.c2 * abs(slope0):
            break
        if t.n_failed > ev.n_failed or sl > 0:
            hi = a
        else:
            lo = a
    t = ev_at(x + a * d)
    if t.n_failed <= ev.n_failed and t.J <= ev.J + phase.noise_rtol * abs(ev.J):
        return a
    return None


def _wolfe_search(
    phase: BFGS, ev_at: Callable[[np.ndarray], Evaluation], x: np.ndarray, d: np.ndarray, ev: Evaluation, f_old: float
) -> float | None:
    """Strong-Wolfe step length along ``d`` (SciPy), rejecting points with more failed scenarios.

    ``maxiter`` is raised from SciPy's 10 because the search doubles the trial step
    from the tiny initial step norm; 60 doublings reach any useful length.
    """
    with warnings.catch_warnings():  # a failed search returns None
        warnings.simplefilter("ignore", RuntimeWarning)  # scipy's LineSearchWarning
        alpha, *_ = sopt.line_search(
            lambda z: ev_at(z).J,
            lambda z: ev_at(z).grad,
            x,
            d,
            gfk=ev.grad,
            old_fval=ev.J,
            old_old_fval=f_old,
            c1=phase.c1,
            c2=phase.c2,
            amax=1e100,
            extra_condition=lambda a, z, f, g: ev_at(z).n_failed <= ev.n_failed,
            maxiter=60,
        )
    return alpha




#: Any optimiser phase (a short name for :class:`AbstractPhase`).
Phase = AbstractPhase
