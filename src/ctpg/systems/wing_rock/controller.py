"""Wing rock's controller: the composite model-reference adaptive law's fixed design (reference model,
baseline gains, Lyapunov matrix, direct gain) as a :class:`ctpg.model.structures.CompositeAdaptive`, and
the policies that give its tuned gains ``K = [lam, gamma]`` (see :mod:`ctpg.systems.wing_rock`)."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla

from ctpg.model.checks import ConfigError
from ctpg.model.policies import MLP, Bounded, Constant
from ctpg.model.structures import CompositeAdaptive, FilteredDerivative
from ctpg.systems.wing_rock.plant import L_DELTA, N_THETA, regressor

POLICIES = ("nn", "constant", "baseline")
K_LB = (0.1, 0.0)
K_UB = (50.0, 20.0)
GAIN_NAMES = ("lam", "gamma")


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

