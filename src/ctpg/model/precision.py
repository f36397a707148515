"""Floating-point precision: float64 by default, float32 when the application selects it.

JAX computes in float32 unless its x64 mode is on, and the mode is a process-wide switch that
has to be set before arrays are made. ctpg promises float64 by default, so a
:class:`ctpg.Problem` never falls back to float32 silently: :func:`problem_dtype` refuses a
problem that would compute in float32 only because x64 is off, and says how to choose.
:func:`set_dtype` is the application's one choice (the command-line tool makes it from the
config's ``experiment.dtype``).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

_CHOICES = ("float64", "float32")
#: the precision the application selected with :func:`set_dtype` (None: not selected, float64 meant)
_selected: str | None = None


def set_dtype(dtype: Any) -> None:
    """Compute in ``dtype`` (``"float64"``/``jnp.float64`` or ``"float32"``/``jnp.float32``) from here on:
    switches JAX's x64 mode. Call it at the start of the program, before building policies."""
    global _selected
    name = _name(dtype, "dtype")
    jax.config.update("jax_enable_x64", name == "float64")
    _selected = name


def jax_dtype() -> str:
    """The floating-point type JAX computes in now."""
    return "float64" if jax.config.jax_enable_x64 else "float32"


def _name(dtype: Any, what: str) -> str:
    try:
        name = np.dtype(dtype).name
    except TypeError:
        name = None
    if name not in _CHOICES:
        from ctpg.model.checks import ConfigError

        raise ConfigError(f"{what}: must be float64 or float32, got {dtype!r}")
    return name


def problem_dtype(requested: Any, policy_dtype: Any, error: type[Exception]) -> str:
    """The dtype a problem computes in.

    ``requested`` (the problem's ``dtype``) wins when given; float64 then needs JAX's x64 mode.
    Without it the policy's dtype is used, but float32 only when the application selected it
    (:func:`set_dtype`): a float32 policy otherwise comes from x64 being off (or off when the
    policy was built), and is refused rather than run silently in float32.

    Raises:
        error: float64 asked for with x64 off, or a float32 policy neither asked for nor selected.
    """
    how = ('call jax.config.update("jax_enable_x64", True) (or ctpg.set_dtype("float64")) at the start of the program, '
           'before building the policy')
    if requested is not None:
        name = _name(requested, "Problem.dtype")
        if name == "float64" and not jax.config.jax_enable_x64:
            raise error(f"Problem.dtype: float64 asked for, but JAX computes in float32 (its x64 mode is off); {how}")
        return name
    name = np.dtype(policy_dtype).name
    if name == "float32" and _selected != "float32":
        if not jax.config.jax_enable_x64:
            raise error("Problem.dtype: the problem would compute in float32 only because JAX's x64 mode is off, and ctpg "
                        f"computes in float64 by default: {how}; for float32 on purpose, ctpg.set_dtype(\"float32\") or "
                        "Problem(..., dtype=jnp.float32)")
        raise error("Problem.dtype: the policy's arrays are float32 (made before JAX's x64 mode was switched on?), and ctpg "
                    "computes in float64 by default: pass dtype=jnp.float64 to compute in float64 (the policy is cast), "
                    "or dtype=jnp.float32 for float32 on purpose")
    return name
