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

Modules
-------
:mod:`~ctpg.systems.wing_rock.plant` (the roll dynamics :class:`WingRock`, the regressor, the noise),
:mod:`~ctpg.systems.wing_rock.controller` (the adaptive law's :class:`Design` and :func:`make_policy`),
:mod:`~ctpg.systems.wing_rock.settings` (scenarios, command, signal names),
:mod:`~ctpg.systems.wing_rock.factory` (:func:`wing_rock_problem`, the factory of ``ctpg train wing_rock``),
:mod:`~ctpg.systems.wing_rock.trim` (the operating points of ``ctpg analyse``),
:mod:`~ctpg.systems.wing_rock.comparison` (the designs side by side), and ``configs/`` (the cases
``default``, ``constant`` and ``baseline`` as TOML files; the command-line tool finds them through
:mod:`ctpg.runs.registry`).
"""

from __future__ import annotations

from ctpg.model.system import System
from ctpg.systems.wing_rock.comparison import compare
from ctpg.systems.wing_rock.controller import GAIN_NAMES, K_LB, K_UB, POLICIES, Design, make_policy
from ctpg.systems.wing_rock.factory import wing_rock_problem
from ctpg.systems.wing_rock.plant import (
    L_DELTA,
    N_THETA,
    NOISE_P,
    NOISE_PHI,
    PARAM_NAMES,
    W_NOMINAL,
    WingRock,
    regressor,
    true_theta,
)
from ctpg.systems.wing_rock.settings import NAMES, scenario_grid, sine_reference
from ctpg.systems.wing_rock.trim import (
    DEFAULT_GRID,
    HOLD,
    TRIM_ATOL,
    TRIM_MAX_STEPS,
    TRIM_RTOL,
    WingRockTrimError,
    operating_points,
    trim,
)

#: Wing rock as the tools know it (``ctpg train wing_rock``; its cases: :func:`ctpg.runs.registry.builtin`).
SYSTEM = System(factory=wing_rock_problem, name="wing_rock", operating_points=operating_points)

__all__ = [
    "DEFAULT_GRID",
    "GAIN_NAMES",
    "HOLD",
    "K_LB",
    "K_UB",
    "L_DELTA",
    "NAMES",
    "NOISE_P",
    "NOISE_PHI",
    "N_THETA",
    "PARAM_NAMES",
    "POLICIES",
    "SYSTEM",
    "TRIM_ATOL",
    "TRIM_MAX_STEPS",
    "TRIM_RTOL",
    "W_NOMINAL",
    "Design",
    "WingRock",
    "WingRockTrimError",
    "compare",
    "make_policy",
    "operating_points",
    "regressor",
    "scenario_grid",
    "sine_reference",
    "trim",
    "true_theta",
    "wing_rock_problem",
]
