"""The controller side of the missile example: the three-loop autopilot with its reference model
(paper, eqs. (13), (15)), the running cost and the gain-scheduling network (eq. (14)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from ctpg.model.antiwindup import AbstractAntiWindup
from ctpg.model.checks import ConfigError, require
from ctpg.model.policies import MLP, Bounded, Constant, Normalised
from ctpg.model.structures import AbstractStructure, AbstractTrimmable, StructureError
from ctpg.systems.missile.plant import (
    GAIN_NAMES,
    GAIN_NAMES_FEEDFORWARD,
    K_A,
    K_F,
    K_I,
    K_R,
    R_AZ_CMD,
    X_DELTA_DOT,
    XC_AZ_REF,
    XC_INT,
    Y_ABS_ALPHA,
    Y_AZ,
    Y_GAMMA,
    Y_H,
    Y_MACH,
    Y_Q,
    Y_V,
    MissileConstants,
)

Array = jax.Array


#: The outputs a schedule may use, by name (:data:`ctpg.systems.missile.plant.Y_NAMES`): the flight
#: condition and ``|alpha|`` (the paper's), and their index in ``y``.
SCHEDULING_VARIABLES = {"abs_alpha": Y_ABS_ALPHA, "M": Y_MACH, "h": Y_H, "V": Y_V}
#: The paper's scheduling variables (Section 4.2): ``|alpha|``, Mach and height.
PAPER_INPUTS = ("abs_alpha", "M", "h")
#: Each scheduling variable's characteristic maximum, normalising the policy's input (1000 m/s for ``V``).
INPUT_SCALES = {"abs_alpha": math.pi / 6, "M": 4.0, "h": 11000.0, "V": 1000.0}
#: Characteristic maxima ``(alpha_max, M_max, h_max)`` normalising the paper's policy inputs.
INPUT_SCALE = tuple(INPUT_SCALES[v] for v in PAPER_INPUTS)
#: Gain bounds of the scaling layer for ``(K_A, K_I, K_R)``.
K_LB = (1e-3, 1e-3, 1e-3)
K_UB = (4.0, 0.2, 2.0)
#: Network widths: three affine layers 3 -> 10 (tanh) -> 10 (tanh) -> 3 (linear).
WIDTHS = (3, 10, 10, 3)
#: Bound on the feedforward gain ``|K_F|``, rad per m/s^2: about 2.6 times the nominal airframe's
#: trim-fin ratio ``delta / a_z`` at Mach 2, alpha 10 deg, 6.5 km (3.8e-3; 2.1e-3 at alpha 2 deg,
#: near zero at Mach 3, where the airframe is neutrally stable).
K_F_MAX = 1e-2
#: The network of the autopilot with the feedforward (:func:`make_policy` keywords): a fourth output,
#: ``K_F`` bounded in ``[-K_F_MAX, K_F_MAX]`` (zero in the middle of the bounds).
FEEDFORWARD_POLICY = {"widths": (3, 10, 10, 4), "k_lb": (*K_LB, -K_F_MAX), "k_ub": (*K_UB, K_F_MAX)}
#: Time constant of the first-order reference model, s.
TAU_REF = 0.2

# ------------------------------------------------------------------- structure
class ThreeLoopAutopilot(AbstractStructure, AbstractTrimmable):
    """The three-loop autopilot plus the reference model; implements :class:`ctpg.model.problem.Structure`.

    ``x_c = [x_int, a_z_ref]`` starting at 0, ``r = [a_z_cmd]``,
    ``K = [K_A, K_I, K_R]`` from the policy, which sees ``[|alpha|, M, h]`` (the paper's; ``inputs`` chooses
    others among :data:`SCHEDULING_VARIABLES`, e.g. ``("M", "h")``, the flight condition alone: no kink at
    ``alpha = 0``) (raw: the normalisation is the policy's :class:`ctpg.model.policies.Normalised` layer)::

        dx_int/dt   = K_A (a_z_cmd - a_z) + q + (a_z_cmd + g cos(gamma)) / V
        da_z_ref/dt = (a_z_cmd - a_z_ref) / tau_ref
        delta_c     = K_I x_int + K_R q  [+ K_F a_z_ref]

    ``feedforward=True`` adds the fourth gain ``K_F`` (rad per m/s^2), a path from the reference
    model to the fin: the fin the airframe needs for the reference acceleration is commanded at once
    instead of waiting for the integrator. It lies outside the loop broken at the fin (``a_z_ref`` is
    held in the linearisation), so the frozen-point margins and poles of a schedule are those of its
    ``(K_A, K_I, K_R)``. Scheduled on ``|alpha|`` like them, it does enter the loop through the
    schedule, which the frozen reading ignores and ``Gains.SCHEDULED`` linearises
    (``ctpg analyse --gains scheduled``). The paper's structure is ``feedforward=False``.

    ``anti_windup`` (:mod:`ctpg.model.antiwindup`; default none, the paper's) changes ``dx_int/dt``
    while the fin command ``delta_c`` is beyond the anti-windup's limit (the actuator's deflection
    limit), with ``d delta_c / d x_int = K_I``; inside the limit, and so at trim and in every frozen-point
    linearisation inside it, nothing changes.

    Trim (:class:`ctpg.model.structures.AbstractTrimmable`): consistent with the trim fin, the command
    is the trim normal acceleration (``a_z_cmd = a_z_ref = a_z``) and the one unknown is ``x_int``
    (with ``K_I x_int + K_R q [+ K_F a_z] = delta`` the fin is at rest, and then ``dx_int/dt = 0`` too); the
    reference model's ``a_z_ref`` is held in the linearisation (its pole ``-1/tau_ref`` is outside the loop).
    """

    g: float = eqx.field(default=MissileConstants.g, static=True)
    tau_ref: float = eqx.field(default=TAU_REF, static=True)
    feedforward: bool = eqx.field(default=False, static=True)
    anti_windup: AbstractAntiWindup | None = eqx.field(default=None, static=True)
    #: the scheduling variables the policy sees, by name among :data:`SCHEDULING_VARIABLES` (the paper's:
    #: ``|alpha|``, Mach, height)
    inputs: tuple[str, ...] = eqx.field(default=PAPER_INPUTS, static=True)
    n_xc: ClassVar[int] = 2
    n_gains: int = eqx.field(init=False, static=True)

    def __post_init__(self) -> None:
        self.n_gains = len(self.gain_names())

    def __check_init__(self) -> None:
        ok = bool(self.inputs) and all(v in SCHEDULING_VARIABLES for v in self.inputs) and len(set(self.inputs)) == len(self.inputs)
        require(ok, StructureError, "ThreeLoopAutopilot", "inputs", f"must be distinct names among {', '.join(SCHEDULING_VARIABLES)}",
                list(self.inputs))

    def gain_names(self) -> tuple[str, ...]:
        """``(K_A, K_I, K_R)``, and ``K_F`` with the feedforward."""
        return GAIN_NAMES_FEEDFORWARD if self.feedforward else GAIN_NAMES

    def xc0(self, r: Array) -> Array:
        return jnp.zeros((2,), r.dtype)

    def policy_inputs(self, t: Array, xc: Array, y: Array, r: Array) -> Array:
        return jnp.stack([y[SCHEDULING_VARIABLES[v]] for v in self.inputs])

    def dynamics(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array:
        a_z_cmd = r[R_AZ_CMD]
        a_z, q, V, gamma = y[Y_AZ], y[Y_Q], y[Y_V], y[Y_GAMMA]
        dx_int = K[K_A] * (a_z_cmd - a_z) + q + (a_z_cmd + self.g * jnp.cos(gamma)) / V
        if self.anti_windup is not None:
            dx_int = self.anti_windup.rate(dx_int, self.control(t, xc, y, r, K)[0], K[K_I])
        da_z_ref = (a_z_cmd - xc[XC_AZ_REF]) / self.tau_ref
        return jnp.stack([dx_int, da_z_ref]).astype(y.dtype)

    def control(self, t: Array, xc: Array, y: Array, r: Array, K: Array) -> Array:
        delta_c = K[K_I] * xc[XC_INT] + K[K_R] * y[Y_Q]
        if self.feedforward:
            delta_c = delta_c + K[K_F] * xc[XC_AZ_REF]
        return jnp.reshape(delta_c, (1,)).astype(y.dtype)

    def trim_guess(self, r: Array) -> Array:
        return jnp.zeros((1,), r.dtype)

    def trim_state(self, z: Array, y: Array) -> tuple[Array, Array]:
        a_z = y[Y_AZ]
        return jnp.stack([z[0], a_z]), a_z[None]

    def trim_residual(self, dxc: Array) -> Array:
        return dxc[:0]

    def trim_held(self) -> tuple[int, ...]:
        return (XC_AZ_REF,)

    def trim_note(self) -> str:
        ff = " + K_F a_z_ref" if self.feedforward else ""
        return f"controller consistent with the trim fin (a_z_cmd = a_z, K_I x_int + K_R q{ff} = delta)"


def reference_model_az(t: Array | float, a_z_cmd: float, tau_ref: float = TAU_REF) -> Array:
    """Closed form of the reference model from ``a_z_ref(0) = 0``: ``a_z_cmd (1 - exp(-t/tau))``."""
    return a_z_cmd * (1.0 - jnp.exp(-jnp.asarray(t) / tau_ref))


# ------------------------------------------------------------------------ cost
def running_cost(t: Array, x: Array, xc: Array, y: Array, u: Array, r: Array) -> Array:
    """``L = 100 ((a_z - a_z_ref)/(1+|a_z_cmd|))^2 + 0.01 (delta_c/(5 pi/36))^2 + 0.1 (delta_dot/1.5)^2``.

    The tracking error is normalised by the command so that every command
    contributes comparably to the ensemble mean (the 1 admits ``a_z_cmd = 0``).
    """
    return tracking_cost(y[Y_AZ], xc[XC_AZ_REF], r[R_AZ_CMD], u[0], x[X_DELTA_DOT])


def tracking_cost(a_z: Array, a_z_ref: Array, a_z_cmd: Array, delta_c: Array, delta_dot: Array) -> Array:
    """The terms of :func:`running_cost` from the signals themselves (also used by :mod:`ctpg.systems.missile.lpv`)."""
    e = (a_z - a_z_ref) / (1.0 + jnp.abs(a_z_cmd))
    return 100.0 * e**2 + 0.01 * (delta_c / (5 * math.pi / 36)) ** 2 + 0.1 * (delta_dot / 1.5) ** 2


# ---------------------------------------------------------------------- policy
CASES = ("base", "unscaled", "discrete")


def check_case(case: str) -> None:
    """Raise :class:`ConfigError` unless ``case`` is one of the paper's :data:`CASES`."""
    if case not in CASES:
        raise ConfigError(f"unknown missile case {case!r}; known: {', '.join(CASES)}")


def make_policy(
    case: str = "base",
    seed: int = 0,
    init: str = "glorot",
    dtype: jnp.dtype | None = None,
    widths: Sequence[int] = WIDTHS,
    k_lb: Sequence[float] = K_LB,
    k_ub: Sequence[float] = K_UB,
    input_scale: Sequence[float] = INPUT_SCALE,
    activations: Sequence[str] | None = None,
) -> eqx.Module:
    """The gain-scheduling network ``K = pi([|alpha|, M, h]; p)``.

    ``base`` / ``discrete``: ``Normalised(Bounded(MLP(widths), k_lb, k_ub), input_scale)``,
    i.e. ``K = K_lb + (K_ub - K_lb) sigmoid(MLP(x / input_scale))``.
    ``unscaled``: ``Normalised(MLP(widths), input_scale)``, the linear output is ``K``.
    With the default widths both have 183 parameters (flat layout: all weights, layer
    by layer, row-major, then all biases; see :func:`ctpg.model.policies.flat_layout`).
    ``activations`` defaults to tanh on the hidden layers and a linear output layer.
    """
    check_case(case)
    if activations is None:
        activations = ("tanh",) * (len(widths) - 2) + ("linear",)  # ("tanh", "tanh", "linear")
    net = MLP(widths, activations, seed=seed, init=init, dtype=dtype)
    inner = net if case == "unscaled" else Bounded(net, k_lb, k_ub)
    return Normalised(inner, input_scale)


def fixed_gain_policy(KA: float, KI: float, KR: float, dtype: jnp.dtype | None = None) -> Constant:
    """The classical fixed-gain autopilot: :class:`ctpg.model.policies.Constant` with ``K = (K_A, K_I, K_R)``."""
    return Constant([KA, KI, KR], dtype)
