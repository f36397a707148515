"""Policies ``K = pi(inputs; p)``: small networks and the gain-bounding layer (paper, eq. (14)).

A policy is an equinox module (the library's are :class:`AbstractPolicy`, final
concrete classes); its inexact array leaves are the parameters ``p`` (the problem
flattens them, see :func:`flat_layout`). Building blocks:

- :class:`MLP`: affine layers with chosen widths and activations, Glorot-uniform
  weights and zero biases (the authors' initialisation), seeded.
- :class:`Bounded`: the scaling layer ``K = K_lb + (K_ub - K_lb) * sigmoid(z)``
  (paper, Section 4.2), elementwise.
- :class:`Normalised`: divides the inputs by characteristic maxima before the
  network (paper, eq. (14)).
- :class:`Linear`: ``K = W x (+ b)``, e.g. a static state-feedback gain.
- :class:`Constant`: ``K = k`` whatever the inputs (fixed gains; the constant-gain baseline).

Reference: X. Glorot, Y. Bengio, "Understanding the difficulty of training deep
feedforward neural networks", AISTATS 2010 (the initialisation).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ctpg.errors import PolicyError
from ctpg.model.checks import invalid

Array = jax.Array

ACTIVATIONS: dict[str, Callable[[Array], Array]] = {
    "tanh": jnp.tanh,
    "relu": jax.nn.relu,
    "sigmoid": jax.nn.sigmoid,
    "softplus": jax.nn.softplus,
    "elu": jax.nn.elu,
    "identity": lambda z: z,
    "linear": lambda z: z,
}


def glorot_uniform(key: Array, n_in: int, n_out: int, dtype: jnp.dtype) -> Array:
    """Glorot (Xavier) uniform weights of shape ``(n_out, n_in)``: U(-a, a), a = sqrt(6/(n_in+n_out))."""
    a = np.sqrt(6.0 / (n_in + n_out))
    return jax.random.uniform(key, (n_out, n_in), dtype, -a, a)


class AbstractPolicy(eqx.Module):
    """``K = pi(inputs; p)``: a module mapping the structure's policy inputs to its gains."""

    @abc.abstractmethod
    def __call__(self, x: Array) -> Array:
        """The gains at the inputs ``x``."""

    @abc.abstractmethod
    def to_spec(self) -> dict[str, Any]:
        """The policy as nested plain data (``ctpg export``): ``{"layer": name, ...}`` with the layer's
        settings and values (floats as float64 lists), an inner layer under ``"inner"``."""


def spec_of(module: Any) -> dict[str, Any]:
    """``module.to_spec()``, or :class:`PolicyError` for a module that is not a policy of this module's."""
    if not isinstance(module, AbstractPolicy):
        raise PolicyError(f"cannot write out a policy of type {type(module).__name__}: export knows the layers of "
                          "ctpg.model.policies (Normalised, Bounded, MLP, Linear, Constant, nested in any order)")
    return module.to_spec()


def _floats(a: Any) -> list[Any]:
    return np.asarray(a, float).tolist()


class MLP(AbstractPolicy):
    """Feed-forward network ``z = W_n act(... act(W_1 x + b_1) ...) + b_n``.

    ``widths = [n_in, h_1, ..., n_out]``; ``activations`` has one name per layer
    (``len(widths) - 1``), the last usually ``"linear"``.
    Parameter layout (flat view, pytree order): all weights first, layer by layer
    (each ``W`` row-major, shape ``(n_out, n_in)``), then all biases, layer by layer.
    The Glorot draws are made in the policy's dtype, so a seed gives different
    (equally distributed) initial weights in float32 and float64 runs.
    """

    weights: list[Array]
    biases: list[Array]
    activations: tuple[str, ...] = eqx.field(static=True)

    def __init__(
        self,
        widths: Sequence[int],
        activations: Sequence[str],
        *,
        seed: int = 0,
        init: str = "glorot",
        dtype: jnp.dtype | None = None,
    ):
        widths = [int(w) for w in widths]
        if len(widths) < 2 or min(widths) < 1:
            raise PolicyError(f"MLP widths must be >= 2 positive sizes, got {widths}")
        if len(activations) != len(widths) - 1:
            raise PolicyError(
                f"MLP needs {len(widths) - 1} activations for widths {widths}, got {len(activations)}"
            )
        for a in activations:
            if a not in ACTIVATIONS:
                raise PolicyError(f"unknown activation {a!r}; known: {sorted(ACTIVATIONS)}")
        if init not in ("glorot", "zeros"):
            raise PolicyError(f"unknown init {init!r}; known: glorot, zeros")
        dtype = dtype or jnp.zeros(()).dtype
        keys = jax.random.split(jax.random.PRNGKey(seed), len(widths) - 1)
        self.weights = [
            glorot_uniform(k, i, o, dtype) if init == "glorot" else jnp.zeros((o, i), dtype)
            for k, i, o in zip(keys, widths[:-1], widths[1:])
        ]
        self.biases = [jnp.zeros((o,), dtype) for o in widths[1:]]
        self.activations = tuple(activations)

    def __call__(self, x: Array) -> Array:
        for W, b, a in zip(self.weights, self.biases, self.activations):
            x = ACTIVATIONS[a](W @ x + b)
        return x

    def to_spec(self) -> dict[str, Any]:
        return {"layer": "mlp", "sizes": [int(np.shape(self.weights[0])[1])] + [int(np.shape(w)[0]) for w in self.weights],
                "activations": list(self.activations), "weights": [_floats(w) for w in self.weights],
                "biases": [_floats(b) for b in self.biases]}


class Linear(AbstractPolicy):
    """``K = W x (+ b)``; ``W`` starts at ``W0`` (e.g. a stabilising gain)."""

    W: Array
    b: Array | None

    def __init__(self, W0: Array, bias: bool = False, dtype: jnp.dtype | None = None):
        W0 = jnp.asarray(W0, dtype)
        if W0.ndim != 2:
            raise PolicyError(f"Linear: W0 must be 2-D, got shape {W0.shape}")
        self.W = W0
        self.b = jnp.zeros((W0.shape[0],), W0.dtype) if bias else None

    def __call__(self, x: Array) -> Array:
        z = self.W @ x
        return z if self.b is None else z + self.b

    def to_spec(self) -> dict[str, Any]:
        return {"layer": "linear", "W": _floats(self.W), "b": None if self.b is None else _floats(self.b)}


def _check_bounds(lower: Sequence[float], upper: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    if lo.shape != hi.shape or lo.ndim != 1:
        raise PolicyError(f"gain bounds: lower {lo.shape} and upper {hi.shape} must be 1-D of equal length")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise PolicyError("gain bounds must be finite")
    bad = np.nonzero(~(lo < hi))[0]
    if bad.size:
        raise invalid(PolicyError, "Bounded", "lower", f"must be < upper at output index {bad.tolist()} "
                      f"(upper there: {hi[bad].tolist()})", lo[bad].tolist())
    return lo, hi


class Bounded(AbstractPolicy):
    """Gain-bounding scaling layer: ``K = K_lb + (K_ub - K_lb) * sigmoid(inner(x))``.

    The bounds are constants (not parameters); ``K`` lies strictly inside them.
    """

    inner: eqx.Module
    lower: tuple[float, ...] = eqx.field(static=True)
    upper: tuple[float, ...] = eqx.field(static=True)

    def __init__(self, inner: eqx.Module, lower: Sequence[float], upper: Sequence[float]):
        lo, hi = _check_bounds(lower, upper)
        self.inner = inner
        self.lower = tuple(lo.tolist())
        self.upper = tuple(hi.tolist())

    def __call__(self, x: Array) -> Array:
        z = self.inner(x)
        if z.shape != (len(self.lower),):
            raise PolicyError(f"Bounded: inner output shape {z.shape} does not match {len(self.lower)} bounds")
        lo = jnp.asarray(self.lower, z.dtype)
        hi = jnp.asarray(self.upper, z.dtype)
        return lo + (hi - lo) * jax.nn.sigmoid(z)

    def to_spec(self) -> dict[str, Any]:
        return {"layer": "bounded", "lower": list(self.lower), "upper": list(self.upper), "inner": spec_of(self.inner)}


class Normalised(AbstractPolicy):
    """``inner(x / scale)``: input normalisation by characteristic maxima."""

    inner: eqx.Module
    scale: tuple[float, ...] = eqx.field(static=True)

    def __init__(self, inner: eqx.Module, scale: Sequence[float]):
        scale = tuple(float(s) for s in scale)
        if any(not (np.isfinite(s) and s != 0) for s in scale):
            raise PolicyError(f"Normalised: scales must be finite and non-zero, got {scale}")
        self.inner = inner
        self.scale = scale

    def __call__(self, x: Array) -> Array:
        return self.inner(x / jnp.asarray(self.scale, x.dtype))

    def to_spec(self) -> dict[str, Any]:
        return {"layer": "normalised", "scale": list(self.scale), "inner": spec_of(self.inner)}


class Constant(AbstractPolicy):
    """``K = values`` whatever the inputs: fixed gains (e.g. the classical fixed-gain autopilot).

    ``values`` is the module's only parameter, so the same machinery (simulation, cost,
    gradients with respect to the gains, training a constant-gain baseline) applies.
    """

    values: Array

    def __init__(self, values: Sequence[float] | Array, dtype: jnp.dtype | None = None):
        v = jnp.asarray(values, dtype or jnp.zeros(()).dtype)
        if v.ndim != 1 or v.size == 0:
            raise PolicyError(f"Constant: values must be a non-empty 1-D sequence, got shape {v.shape}")
        self.values = v

    def __call__(self, x: Array) -> Array:
        return self.values.astype(x.dtype)

    def to_spec(self) -> dict[str, Any]:
        return {"layer": "constant", "values": _floats(self.values)}


def flat_layout(policy: eqx.Module) -> list[tuple[str, tuple[int, ...], int, int]]:
    """Documented flat-vector layout: ``(path, shape, start, stop)`` per parameter array."""
    params = eqx.filter(policy, eqx.is_inexact_array)
    leaves = jax.tree_util.tree_leaves_with_path(params)
    out, start = [], 0
    for path, leaf in leaves:
        n = int(np.prod(leaf.shape))
        out.append((jax.tree_util.keystr(path), tuple(leaf.shape), start, start + n))
        start += n
    return out


def to_flat(policy: eqx.Module) -> Array:
    """Flat parameter vector of ``policy`` (same layout as :func:`flat_layout`)."""
    return ravel_pytree(eqx.filter(policy, eqx.is_inexact_array))[0]


def from_flat(policy: eqx.Module, p: Array) -> eqx.Module:
    """``policy`` with its parameters replaced by the flat vector ``p``."""
    params, static = eqx.partition(policy, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    p = jnp.asarray(p)
    if p.shape != flat.shape:
        raise PolicyError(f"flat parameter vector has shape {p.shape}, policy needs {flat.shape}")
    return eqx.combine(unravel(p.astype(flat.dtype)), static)
