"""Wing rock's plant: the roll dynamics of a slender delta wing with an ideal aileron, its plant
parameters ``W`` and the sensor noise (the model is described in :mod:`ctpg.systems.wing_rock`)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from ctpg.model.problem import PlantParameters, Problem

Array = jax.Array

PARAM_NAMES = ("w_bias", "w_phi", "w_p", "w_absphi_p", "w_absp_p", "w_phi3")
#: Chowdhary & Johnson (2010), after Monahemi & Krstic (1996).
W_NOMINAL = (0.8, 0.2314, 0.6918, -0.6245, 0.0095, 0.0214)
L_DELTA = 3.0
N_THETA = 6
#: Sensor noise: (amplitude, frequency rad/s, phase rad) per sine, for phi and p (times ``noise``).
NOISE_PHI = ((0.005, 31.0, 0.3), (0.005, 47.0, 1.9))
NOISE_P = ((0.05, 37.0, 0.7), (0.05, 53.0, 2.6))


def regressor(x: Array) -> Array:
    """``Phi(x) = [1, phi, p, |phi| p, |p| p, phi^3]``."""
    phi, p = x[0], x[1]
    return jnp.stack([jnp.ones_like(phi), phi, p, jnp.abs(phi) * p, jnp.abs(p) * p, phi**3])


def _sines(t: Array, sines: tuple[tuple[float, float, float], ...]) -> Array:
    return sum(a * jnp.sin(w * t + ph) for a, w, ph in sines)


@dataclasses.dataclass(frozen=True)
class WingRock:
    """The roll dynamics of :mod:`ctpg.systems.wing_rock`; plant parameters ``W`` (:data:`PARAM_NAMES`)."""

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


def true_theta(problem: Problem) -> np.ndarray:
    """The matched parameters ``theta = W / L_delta`` of every scenario: ``(N, 6)``."""
    return np.asarray(problem.theta) / problem.plant.L_delta
