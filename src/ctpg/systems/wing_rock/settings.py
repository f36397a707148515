"""Wing rock's scenarios, command and signal names (see :mod:`ctpg.systems.wing_rock`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp

from ctpg.model.scenarios import Scenarios
from ctpg.model.signals import SignalNames, Tracking
from ctpg.systems.wing_rock.controller import GAIN_NAMES
from ctpg.systems.wing_rock.plant import N_THETA

Array = jax.Array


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


#: Names, units and figure choices of the signals.
NAMES = SignalNames(
    x=("phi", "p"), xc=tuple(f"theta_hat_{i}" for i in range(N_THETA)) + ("phi_ref", "p_ref", "phi_f", "p_f", "delta_f")
    + tuple(f"Phi_f_{i}" for i in range(N_THETA)),
    y=("phi_meas", "p_meas"), r=("phi_cmd",), u=("delta",), K=GAIN_NAMES, inputs=("t_over_T", "e_phi", "e_p"),
    units={"phi": "rad", "p": "rad/s", "phi_ref": "rad", "p_ref": "rad/s", "phi_cmd": "rad", "delta": "rad", "lam": "rad/s"},
    tracking=(Tracking("phi", "phi_cmd", "phi_ref"),), colour_by="amplitude",
)
