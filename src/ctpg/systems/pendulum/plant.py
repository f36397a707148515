"""The pendulum's plant: ``theta'' = -(g/l) sin(theta) - b theta' + u / (m l^2)`` (see :mod:`ctpg.systems.pendulum`)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp

from ctpg.model.problem import PlantParameters

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class Pendulum:
    g: float = 9.81
    length: float = 1.0
    mass: float = 1.0
    damping: float = 0.1
    n_x: ClassVar[int] = 2
    n_u: ClassVar[int] = 1
    parameters: ClassVar[PlantParameters] = PlantParameters(("mass_scale", "damping_scale"), (1.0, 1.0), lower=(0.0, 0.0))

    def dynamics(self, t: Array, x: Array, u: Array, params: Array) -> Array:
        theta, omega = x
        mass, damping = self.mass * params[0], self.damping * params[1]
        domega = -(self.g / self.length) * jnp.sin(theta) - damping * omega + u[0] / (mass * self.length**2)
        return jnp.stack([omega, domega])

    def output(self, t: Array, x: Array, params: Array) -> Array:
        return x
