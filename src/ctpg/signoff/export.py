"""The trained schedule leaves the tool (``ctpg export``): what is written, computed here; the files are
:mod:`ctpg.reporting.export`.

For a policy built from :mod:`ctpg.model.policies` (:class:`~ctpg.model.policies.MLP`, :class:`~ctpg.model.policies.Linear`,
:class:`~ctpg.model.policies.Bounded`, :class:`~ctpg.model.policies.Normalised`, :class:`~ctpg.model.policies.Constant`,
nested in any order), :func:`export_run` writes

- ``schedule.json``: the policy as nested layers (sizes, activations, weights, input scaling,
  output bounds) and the formula it implements, written out;
- ``schedule.py``: the module :mod:`ctpg.signoff.exported_schedule`, copied byte for byte: NumPy only
  (no JAX, no ctpg), it reads ``schedule.json`` beside it and gives ``gains(inputs)`` on the raw
  scheduling variables, shape ``(N, n_inputs) -> (N, n_gains)`` (or one point ``(n_inputs,)``),
  equal to the policy to rounding (1e-12 in float64, tested);
- ``table.csv`` / ``table.json``: the gains on a grid of the scheduling variables (default: over
  the training envelope, the box the training simulations visited; ``--grid`` gives the axes), with
  the axes' units;
- ``export.md``: what was written, and the largest error of multilinear interpolation of the table
  against the network over the envelope (mid-cell points and random points), for this table and for
  one twice as fine, so a user knows how fine a table must be.

``schedule.onnx`` is written when the optional ``onnx`` extra is installed (``pip install ctpg[onnx]``:
jax2onnx to convert, onnxruntime to check the file against the network); otherwise ``export.md`` says
why it was skipped.

Weights are written with Python's shortest round-trip ``repr`` of each float64, so the files hold
the trained values exactly.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from importlib import resources
from typing import Any

import numpy as np

from ctpg.errors import ExportError
from ctpg.model.policies import PolicyError, spec_of
from ctpg.signoff.exported_schedule import evaluator
from ctpg.signoff.margins import visited_inputs
from ctpg.signoff.operating_points import check_axes as _check_axes

#: Points per axis of the default table.
DEFAULT_POINTS = 9
#: Random points (besides the mid-cell points) at which the interpolation error is measured.
N_RANDOM = 2000


# ------------------------------------------------------------------ the policy as data
def policy_spec(policy: Any) -> dict[str, Any]:
    """The policy module as nested plain data (:meth:`ctpg.model.policies.AbstractPolicy.to_spec`; see
    :func:`formula` for what each layer computes). Raises :class:`ExportError` for a module that is not
    one of :mod:`ctpg.model.policies`' own."""
    try:
        return spec_of(policy)
    except PolicyError as exc:
        raise ExportError(str(exc)) from None


def formula(spec: Mapping[str, Any], x: str = "x", out: str = "K") -> list[str]:
    """The equations ``spec`` implements, one per line, from the raw inputs ``x`` to the gains ``out``."""
    layer = spec["layer"]
    if layer == "normalised":
        return formula(spec["inner"], f"({x} / scale)", out) + [f"  scale = {spec['scale']}"]
    if layer == "bounded":
        return formula(spec["inner"], x, "z") + [f"{out} = lower + (upper - lower) * sigmoid(z),  sigmoid(z) = 1 / (1 + exp(-z))",
                                                 f"  lower = {spec['lower']}", f"  upper = {spec['upper']}"]
    if layer == "mlp":
        n = len(spec["activations"])
        lines = [f"a_0 = {x}"]
        lines += [f"a_{i + 1} = {a}(W_{i + 1} a_{i} + b_{i + 1})   (W_{i + 1}: {spec['sizes'][i + 1]} x {spec['sizes'][i]})"
                  for i, a in enumerate(spec["activations"])]
        return lines + [f"{out} = a_{n}"]
    if layer == "linear":
        return [f"{out} = W {x}" + ("" if spec["b"] is None else " + b")]
    return [f"{out} = values = {spec['values']}  (constant)"]


def evaluator_source() -> bytes:
    """The bytes of :mod:`ctpg.signoff.exported_schedule`, which ``ctpg export`` writes as ``schedule.py``
    unchanged: the file written is the module linted and tested here, and its :func:`evaluator` is what
    :func:`schedule_export` checks against the network."""
    return resources.files("ctpg.signoff").joinpath("exported_schedule.py").read_bytes()


# ------------------------------------------------------------------------ tables
def raw_unit(names: Any, name: str) -> str:
    """The unit of a signal's raw value: its display unit, except an angle shown in deg (scale 180/pi) is in rad."""
    unit = names.units.get(name, "-")
    scale = names.scale(name)
    if scale == 1.0:
        return unit
    if unit == "deg" and math.isclose(scale, 180.0 / math.pi):
        return "rad"
    return f"{unit} / {scale:g}"


def check_axes(grid: Mapping[str, Any], inputs: Sequence[str]) -> dict[str, np.ndarray]:
    """The table axes from a ``--grid`` mapping (:func:`ctpg.signoff.operating_points.check_axes`): names among the
    scheduling variables, values non-empty, finite, strictly increasing. Raises :class:`ExportError` naming the axis."""
    return _check_axes(grid, inputs, ExportError, "grid")


def envelope_box(problem: Any, p: Any) -> tuple[np.ndarray, np.ndarray]:
    """The box of scheduling variables the training simulations visited: (lower, upper) per input."""
    inputs = visited_inputs(problem, p)
    if not len(inputs):
        raise ExportError("no training simulation stayed finite, so there is no envelope to tabulate; give the axes with --grid")
    return inputs.min(0), inputs.max(0)


def default_axes(lo: np.ndarray, hi: np.ndarray, n: int = DEFAULT_POINTS) -> list[np.ndarray]:
    """``n`` points per input over the box (a degenerate axis: its one value)."""
    return [np.linspace(a, b, n) if b > a else np.array([a]) for a, b in zip(lo, hi)]


def table(gains: Any, axes: Sequence[np.ndarray]) -> np.ndarray:
    """The gains on the full grid of ``axes``: shape ``(*len(axes), n_gains)``."""
    mesh = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([m.ravel() for m in mesh], 1)
    K = gains(pts)
    return K.reshape(*[len(a) for a in axes], K.shape[1])


def interpolation_error(gains: Any, axes: Sequence[np.ndarray], lo: np.ndarray, hi: np.ndarray, seed: int = 0) -> dict[str, Any]:
    """Largest error of multilinear interpolation of the table on ``axes`` against ``gains``, at the cell
    midpoints and at :data:`N_RANDOM` random points of the box ``[lo, hi]`` (clipped to the table)."""
    from scipy.interpolate import RegularGridInterpolator

    T = table(gains, axes)
    live = [i for i, a in enumerate(axes) if len(a) > 1]  # a one-point axis is held, not interpolated
    sub = [axes[i] for i in live]
    T2 = T.reshape(*[len(a) for a in sub], T.shape[-1]) if live else T.reshape(1, -1)
    mids = [0.5 * (a[1:] + a[:-1]) if len(a) > 1 else a for a in axes]
    mesh = np.stack([m.ravel() for m in np.meshgrid(*mids, indexing="ij")], 1)
    rng = np.random.default_rng(seed)
    lo_t = np.array([a[0] for a in axes])
    hi_t = np.array([a[-1] for a in axes])
    rand = rng.uniform(np.maximum(lo, lo_t), np.minimum(hi, hi_t), size=(N_RANDOM, len(axes)))
    pts = np.vstack([mesh, rand])
    if live:
        interp = RegularGridInterpolator(sub, T2, method="linear")
        approx = interp(pts[:, live])
    else:
        approx = np.broadcast_to(T2[0], (len(pts), T.shape[-1]))
    err = np.abs(approx - gains(pts))
    i = np.unravel_index(np.argmax(err), err.shape)
    rngK = np.ptp(T.reshape(-1, T.shape[-1]), axis=0)
    return {"max_abs": err.max(0).tolist(), "max_rel_to_range": (err.max(0) / np.where(rngK > 0, rngK, 1.0)).tolist(),
            "worst_point": pts[i[0]].tolist(), "worst_gain": int(i[1]), "n_points": len(pts)}


def refine(axes: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Each axis with its midpoints inserted (twice as fine)."""
    out = []
    for a in axes:
        if len(a) < 2:
            out.append(a)
            continue
        b = np.empty(2 * len(a) - 1)
        b[0::2], b[1::2] = a, 0.5 * (a[1:] + a[:-1])
        out.append(b)
    return out



@dataclasses.dataclass(frozen=True)
class ScheduleExport:
    """A policy ready to be written out (:func:`schedule_export`): its layers as data (``spec``), the
    scheduling variables and gains with their raw units, the table (``T`` on ``axes``), the visited box
    ``[lo, hi]``, the interpolation errors of the table, of one twice as fine and of each axis refined
    alone, and how far the NumPy evaluator is from the network (``mismatch``) at ``probe``."""

    spec: dict[str, Any]
    inputs: tuple[str, ...]
    gain_names: tuple[str, ...]
    units: dict[str, str]
    axes: list[np.ndarray]
    lo: np.ndarray
    hi: np.ndarray
    T: np.ndarray
    err: dict[str, Any]
    err_fine: dict[str, Any]
    err_axis: list[dict[str, Any]]
    mismatch: float
    policy: Any
    network: Callable[[np.ndarray], np.ndarray]
    probe: np.ndarray


def schedule_export(problem: Any, p: Any, *, grid: Mapping[str, Any] | None = None, points: int = DEFAULT_POINTS) -> ScheduleExport:
    """``problem``'s policy at flat parameters ``p`` as a :class:`ScheduleExport`; ``grid``: table axes by
    input name (default: ``points`` per axis over the training envelope). Raises :class:`ExportError`."""
    import jax
    import jax.numpy as jnp

    names = problem.names
    inputs, gain_names = tuple(names.inputs), tuple(names.K)
    if not inputs:
        raise ExportError(f"the structure ({type(problem.structure).__name__}) has no scheduling variables "
                          "(its policy takes no inputs), so there is no schedule to tabulate")
    policy = problem.policy_at(jnp.asarray(p, problem.p0.dtype))
    spec = policy_spec(policy)
    gains = evaluator(spec, inputs)
    net = jax.jit(jax.vmap(policy))
    network = lambda x: np.asarray(net(jnp.asarray(np.atleast_2d(x), problem.p0.dtype)))
    lo, hi = envelope_box(problem, p)
    axes = default_axes(lo, hi, points)
    if grid is not None:
        given = check_axes(grid, inputs)
        axes = [given.get(n, a) for n, a in zip(inputs, axes)]
    probe = np.vstack([np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], 1),
                       np.random.default_rng(1).uniform(lo, hi, (256, len(inputs)))])
    mismatch = float(np.max(np.abs(gains(probe) - network(probe))))
    if not mismatch <= 1e-10:
        raise ExportError(f"the exported formula differs from the policy by {mismatch:.3g} (an unsupported layer option?)")
    units = {n: raw_unit(names, n) for n in (*inputs, *gain_names)}
    return ScheduleExport(
        spec=spec, inputs=inputs, gain_names=gain_names, units=units, axes=axes, lo=lo, hi=hi, T=table(gains, axes),
        err=interpolation_error(gains, axes, lo, hi), err_fine=interpolation_error(gains, refine(axes), lo, hi),
        err_axis=[interpolation_error(gains, [refine([a])[0] if j == i else a for j, a in enumerate(axes)], lo, hi)
                  for i in range(len(axes))],
        mismatch=mismatch, policy=policy, network=network, probe=probe)
