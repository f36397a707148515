"""Ensemble cost and gradient over the scenarios (paper, Algorithm 2, lines 4-6; eq. (8)).

.. math::

    J(p) = \\frac{1}{N}\\sum_{j=1}^{N} J_j(p) + R(p), \\qquad
    \\nabla J = \\frac{1}{N}\\sum_j \\nabla J_j + \\nabla R.

All scenarios run under one ``jax.vmap``: each keeps its own step size, and the
batch advances in lockstep until the slowest scenario is done (which is why the
forward solve stops diverging scenarios early with an event). Failed scenarios
contribute ``problem.failure_cost`` with zero gradient (see
:func:`ctpg.solve.forward.finalise`) and are counted in :attr:`EnsembleResult.n_failed`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ctpg.errors import ParameterError
from ctpg.model.problem import Problem
from ctpg.solve.forward import ScenarioResult
from ctpg.solve.gradients import AbstractGradientMethod, Interpolating

Array = jax.Array


class EnsembleResult(eqx.Module):
    """``J``, ``grad`` (ensemble mean plus regulariser) and the per-scenario results."""

    J: Array
    grad: Array
    per_scenario: ScenarioResult

    @property
    def n_failed(self) -> int:
        return int(np.sum(np.asarray(self.per_scenario.status) != 0))

    @property
    def grad_norm(self) -> float:
        return float(np.linalg.norm(np.asarray(self.grad)))


def check_parameters(problem: Problem, p: Any) -> Array:
    """``p`` as an array of the problem's dtype, or a :class:`ParameterError`."""
    arr = np.asarray(p)
    if arr.shape != (problem.n_params,):
        raise ParameterError(f"parameter vector has shape {arr.shape}, the policy needs ({problem.n_params},)")
    bad = np.nonzero(~np.isfinite(arr))[0]
    if bad.size:
        raise ParameterError(f"parameter vector has non-finite entries at index {bad[:10].tolist()}")
    return jnp.asarray(arr, problem.p0.dtype)


def _reduce(problem: Problem, p: Array, res: ScenarioResult) -> EnsembleResult:
    R, dR = jax.value_and_grad(problem.cost.R)(p)
    return EnsembleResult(J=jnp.mean(res.cost) + R, grad=jnp.mean(res.grad, axis=0) + dR, per_scenario=res)


def over_devices(per_scenario: Callable[..., ScenarioResult], n: int, devices: list[Any]) -> Callable[..., ScenarioResult]:
    """Split the scenario axis over ``devices`` (``shard_map``), each running its own vmapped
    solves (its own lockstep); the scenarios are padded to a multiple of the device count.

    The devices may belong to several processes (:mod:`ctpg.solve.distributed`): every process
    passes all the (small) scenario data, each device solves its own rows, and the results
    are gathered onto every device, so every process holds all of them. In one process the
    results stay where they are (the mean then sums per device first; why that order is kept:
    ``docs/run-notes.md``).
    """
    if len(devices) < 2:
        return per_scenario
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.array(devices), ("scenarios",))
    multi_process = len({d.process_index for d in devices}) > 1
    sharded = jax.shard_map(per_scenario, mesh=mesh, in_specs=(P(), P("scenarios"), P("scenarios"), P("scenarios")),
                            out_specs=P("scenarios"), check_vma=False)  # diffrax's loops need check_vma off
    pad = (-n) % len(devices)

    def run(p: Array, *data: Array) -> ScenarioResult:
        if pad:
            data = tuple(jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) for a in data)
        out = jax.tree_util.tree_map(lambda a: a[:n], sharded(p, *data))
        if multi_process:  # every process must hold every result
            out = jax.lax.with_sharding_constraint(out, NamedSharding(mesh, P()))
        return out

    return run


def split_devices(devices: int | None = None) -> list[Any]:
    """The devices to split a batch of scenarios over (with :func:`over_devices`): all devices of
    all processes in a multi-process run (:mod:`ctpg.solve.distributed`), else this process's; ``devices=k``:
    the first k of this process's only (in a multi-process run each process then solves every
    scenario itself, a redundant but correct layout, as for methods that cannot be sharded)."""
    if devices is None and jax.process_count() > 1:
        return jax.devices()
    return jax.local_devices()[: (devices or jax.local_device_count())]


class Ensemble:
    """Jitted ensemble cost / cost-and-gradient for one problem and gradient method.

    ``Ensemble(problem, method)(p)`` returns an :class:`EnsembleResult`;
    :meth:`cost` runs the forward solves only. ``compile_s`` records the first
    call's compile time per entry point. With several local devices (on a CPU:
    ``XLA_FLAGS=--xla_force_host_platform_device_count=N``, which ``ctpg`` sets to
    the core count) the scenarios are split over them; ``devices=k`` uses the first k
    of this process's devices only (``devices=1`` turns the split off). In a
    multi-process run (:func:`ctpg.solve.distributed.initialize`) the default split is over
    every device of every process, and every process must make the same calls.
    """

    def __init__(self, problem: Problem, method: AbstractGradientMethod | None = None, devices: int | None = None):
        self.problem = problem
        self.method = Interpolating() if method is None else method
        if not isinstance(self.method, AbstractGradientMethod):
            raise TypeError(f"Ensemble: method must be a ctpg gradient method object, got {self.method!r}")
        self.data = problem.scenario_arrays()  # (x0, r, theta) per scenario
        self.compile_s: dict[str, float] = {}
        n = len(problem.scenarios)
        devs = split_devices(devices) if self.method.shardable else jax.local_devices()[:1]
        self.n_devices = len(devs)
        self._devs = devs
        self._fns: dict[str, Callable[..., EnsembleResult]] = {w: self._jitted(w, n) for w in ("value_and_grad", "cost")}
        self._compiled: dict[str, Any] = {}
        self._subset_fns: dict[tuple[str, int], Callable[..., EnsembleResult]] = {}

    def _jitted(self, which: str, n: int) -> Callable[..., EnsembleResult]:
        """The jitted ensemble entry point ``which`` for ``n`` scenarios."""
        problem, fn = self.problem, getattr(self.method, which)
        per = lambda p, *data: jax.vmap(lambda x0, r, th: fn(problem, p, x0, r, th))(*data)
        sharded = over_devices(per, n, self._devs)
        return jax.jit(lambda p, *data: _reduce(problem, p, sharded(p, *data)))

    def compile(self, *which: str) -> float:
        """Compile the entry points ``which`` (default: cost and gradient) now; seconds taken."""
        total = 0.0
        for w in which or ("value_and_grad",):
            if w not in self._compiled:
                t = time.perf_counter()
                self._compiled[w] = self._fns[w].lower(self.problem.p0, *self.data).compile()
                self.compile_s[w] = time.perf_counter() - t
            total += self.compile_s[w]
        return total

    def _call(self, which: str, p: Any) -> EnsembleResult:
        p = check_parameters(self.problem, p)
        self.compile(which)
        out = self._compiled[which](p, *self.data)
        return jax.block_until_ready(out)

    def __call__(self, p: Any) -> EnsembleResult:
        return self._call("value_and_grad", p)

    def subset(self, p: Any, index: Any, which: str = "value_and_grad") -> EnsembleResult:
        """Cost and gradient (or ``which="cost"``) on the scenarios at ``index`` only: the mean is over
        them (a minibatch, :class:`ctpg.optimise.phases.Adam`'s ``batch``); compiled once per subset size."""
        p = check_parameters(self.problem, p)
        idx = np.asarray(index, dtype=int)
        key = (which, int(idx.size))
        if key not in self._subset_fns:
            self._subset_fns[key] = self._jitted(which, int(idx.size))
        return jax.block_until_ready(self._subset_fns[key](p, *(a[idx] for a in self.data)))

    def cost(self, p: Any) -> EnsembleResult:
        return self._call("cost", p)
