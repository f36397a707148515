"""``ctpg bench``: time every gradient method on one ensemble, in one process.

What is measured, at one parameter vector ``p``:

* the **forward-only** ensemble cost (the problem's adaptive solver, no dense
  output, no gradient): the unit every other time is divided by;
* the ensemble **cost and gradient** by each gradient method.

For each: the compile time (``Ensemble.compile``, measured on its own), then
``warmup`` untimed calls, then ``repeats`` timed calls (``time.perf_counter``
around a call that ends in ``jax.block_until_ready``); the median and minimum
over the repeats; ``ratio_to_forward`` = the method's median / the forward
median; the step counts (accepted and rejected, forward and backward, **summed
over the scenarios**; the largest per-scenario count too, since under ``vmap``
the slowest scenario sets the pace); the failed scenarios by status; and the
relative gradient error ``||g - g_ref|| / ||g_ref||`` against a reference
gradient by :class:`ctpg.solve.gradients.Direct` on the same problem with solver
tolerances rtol 1e-10 / atol 1e-12 (and a larger ``max_steps``). ``g`` is the
whole ensemble gradient (mean over scenarios plus the regulariser's gradient).

:func:`run_benchmark` works on any :class:`ctpg.model.problem.Problem`; :func:`main`
is the command on a built-in problem's default case at its seed-0 initial point
(``experiment.seed`` of the config), by default the paper's missile ensemble (config
``base``: 108 scenarios, Tsit5, rtol 1e-3, atol 1e-6, 183 parameters, float64, Glorot-uniform
weights and zero biases).

Non-finite numbers (e.g. an infinite error against a zero reference) are
written to the JSON as ``null``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ctpg.errors import UsageError
from ctpg.model.problem import Problem
from ctpg.reporting.files import atomic_write_text
from ctpg.reporting.text import fmt
from ctpg.runs import rundir
from ctpg.signoff.strict_json import finite_or_none
from ctpg.solve.ensemble import Ensemble, EnsembleResult, check_parameters
from ctpg.solve.gradients import Direct, GradientMethod, Interpolating
from ctpg.solve.results import Status

REFERENCE_RTOL = 1e-10
REFERENCE_ATOL = 1e-12
# Tight tolerances need ~4000 steps per missile scenario; leave room.
REFERENCE_MAX_STEPS = 16384
BENCH_SEED = 0  # the config's experiment.seed: Glorot-uniform weights, zero biases

STEP_KEYS = ("fwd_accepted", "fwd_rejected", "bwd_accepted", "bwd_rejected")


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _sanitise(obj: Any) -> Any:
    """JSON-ready copy: numpy scalars to Python, non-finite floats to ``None``."""
    if isinstance(obj, Mapping):
        return {str(k): _sanitise(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitise(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return finite_or_none(obj)
    if isinstance(obj, np.ndarray):
        return _sanitise(obj.tolist())
    return obj


def rel_error(g: Any, g_ref: Any) -> float:
    """``||g - g_ref|| / ||g_ref||`` (2-norms); ``inf`` when ``g_ref`` is zero and ``g`` is not."""
    g, g_ref = np.asarray(g, float), np.asarray(g_ref, float)
    num, den = float(np.linalg.norm(g - g_ref)), float(np.linalg.norm(g_ref))
    if den == 0.0:
        return 0.0 if num == 0.0 else math.inf
    return num / den


def step_counts(res: EnsembleResult) -> dict[str, int]:
    """Accepted/rejected steps, forward and backward, summed over scenarios; and per-scenario maxima."""
    ps = res.per_scenario
    arr = {k: np.asarray(getattr(ps, k), dtype=np.int64) for k in STEP_KEYS}
    out = {k: int(v.sum()) for k, v in arr.items()}
    out["fwd_steps_max"] = int((arr["fwd_accepted"] + arr["fwd_rejected"]).max())
    out["bwd_steps_max"] = int((arr["bwd_accepted"] + arr["bwd_rejected"]).max())
    return out


def failures(res: EnsembleResult) -> dict[str, Any]:
    status = np.asarray(res.per_scenario.status)
    by = {Status(int(s)).message: int(np.sum(status == s)) for s in np.unique(status) if s != 0}
    return {"n_failed": int(np.sum(status != 0)), "failed_by_status": by}


def time_calls(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> tuple[list[float], Any]:
    """``warmup`` untimed calls, then ``repeats`` timed ones; (seconds per call, last result)."""
    out = None
    for _ in range(warmup):
        out = jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return times, out


def _timing(times: Sequence[float], compile_s: float) -> dict[str, Any]:
    return {"median_s": statistics.median(times), "min_s": min(times), "compile_s": compile_s, "times_s": list(times)}


def reference_problem(problem: Problem, rtol: float = REFERENCE_RTOL, atol: float = REFERENCE_ATOL,
                      max_steps: int = REFERENCE_MAX_STEPS) -> Problem:
    """``problem`` with tight solver tolerances (the other solver settings kept)."""
    solver = dataclasses.replace(problem.solver, rtol=rtol, atol=atol, max_steps=max(int(max_steps), problem.solver.max_steps))
    return problem.with_(solver=solver)


def run_benchmark(
    problem: Problem,
    p: Any,
    methods: Mapping[str, GradientMethod],
    repeats: int = 5,
    *,
    warmup: int = 1,
    reference_rtol: float = REFERENCE_RTOL,
    reference_atol: float = REFERENCE_ATOL,
    reference_max_steps: int = REFERENCE_MAX_STEPS,
    log: Callable[[str], None] = _stderr,
) -> dict[str, Any]:
    """Time the forward cost and each method's cost and gradient on ``problem`` at ``p``.

    Returns ``{"forward": ..., "reference": ..., "methods": {name: ...}}`` (see the
    module docstring for every entry). Floats may be non-finite here; :func:`to_json`
    turns those into ``None``.
    """
    if repeats < 1:
        raise UsageError(f"repeats must be >= 1, got {repeats}")
    if warmup < 0:
        raise UsageError(f"warmup must be >= 0, got {warmup}")
    p = check_parameters(problem, p)
    n = len(problem.scenarios)

    log(f"bench: reference gradient: direct at rtol {reference_rtol:g}, atol {reference_atol:g}, "
        f"max_steps {reference_max_steps} ({n} scenarios, {problem.n_params} parameters) ...")
    ref_ens = Ensemble(reference_problem(problem, reference_rtol, reference_atol, reference_max_steps), Direct())
    ref_compile = ref_ens.compile("value_and_grad")
    t = time.perf_counter()
    ref = jax.block_until_ready(ref_ens(p))
    ref_wall = time.perf_counter() - t
    g_ref = np.asarray(ref.grad, float)
    J_ref = float(ref.J)
    reference = {"method": "direct", "rtol": reference_rtol, "atol": reference_atol, "max_steps": ref_ens.problem.solver.max_steps,
                 "J": J_ref, "grad_norm": float(np.linalg.norm(g_ref)), "compile_s": ref_compile, "run_s": ref_wall,
                 **step_counts(ref), **failures(ref)}
    log(f"bench: reference done (compile {ref_compile:.1f} s, run {ref_wall:.2f} s, J = {J_ref:.9g}, "
        f"{reference['n_failed']} failed scenarios)")
    if reference["n_failed"]:
        _stderr(f"bench: warning: {reference['n_failed']} scenario(s) failed in the reference solve; the error column is unreliable")
    del ref_ens

    log("bench: forward-only cost ...")
    fwd_ens = Ensemble(problem, Interpolating())  # .cost: the plain adaptive forward solve, shared by the adaptive methods
    fwd_compile = fwd_ens.compile("cost")
    times, res = time_calls(lambda e=fwd_ens: e.cost(p), repeats, warmup)
    forward = {**_timing(times, fwd_compile), "J": float(res.J),
               "rel_cost_error": abs(float(res.J) - J_ref) / abs(J_ref) if J_ref else math.inf,
               **step_counts(res), **failures(res)}
    log(f"bench: forward: compile {fwd_compile:.1f} s, median {forward['median_s']:.4g} s")
    del fwd_ens

    out: dict[str, Any] = {}
    for name, method in methods.items():
        log(f"bench: {name} ...")
        ens = Ensemble(problem, method)
        c = ens.compile("value_and_grad")
        times, res = time_calls(lambda e=ens: e(p), repeats, warmup)
        entry = _timing(times, c)
        entry["ratio_to_forward"] = entry["median_s"] / forward["median_s"] if forward["median_s"] > 0 else math.inf
        entry["rel_grad_error"] = rel_error(res.grad, g_ref)
        entry["rel_cost_error"] = abs(float(res.J) - J_ref) / abs(J_ref) if J_ref else math.inf
        entry["J"] = float(res.J)
        entry["grad_norm"] = res.grad_norm
        entry.update(step_counts(res))
        entry.update(failures(res))
        entry["options"] = {f.name: getattr(method, f.name) for f in dataclasses.fields(method)}
        out[name] = entry
        log(f"bench: {name}: compile {c:.1f} s, median {entry['median_s']:.4g} s "
            f"({entry['ratio_to_forward']:.2f} x forward), rel. grad error {entry['rel_grad_error']:.3g}, "
            f"{entry['n_failed']} failed")
        del ens
    return {"forward": forward, "reference": reference, "methods": out}


# ----------------------------------------------------------------- reporting
def table(result: Mapping[str, Any]) -> str:
    """The result as a plain-text table (step counts summed over scenarios)."""
    cols = ["method", "compile s", "median s", "min s", "x fwd", "rel grad err",
            "fwd acc", "fwd rej", "bwd acc", "bwd rej", "failed"]
    rows = []
    f = result["forward"]
    n = result.get("settings", {}).get("n_scenarios")
    tot = f"/{n}" if n is not None else ""
    rows.append(["forward (cost only)", fmt(f["compile_s"], ".2f"), fmt(f["median_s"], ".4g"), fmt(f["min_s"], ".4g"),
                 "1", "-", str(f["fwd_accepted"]), str(f["fwd_rejected"]), "-", "-", f"{f['n_failed']}{tot}"])
    for name, m in result["methods"].items():
        rows.append([name, fmt(m["compile_s"], ".2f"), fmt(m["median_s"], ".4g"), fmt(m["min_s"], ".4g"),
                     fmt(m["ratio_to_forward"], ".2f"), fmt(m["rel_grad_error"], ".2e"),
                     str(m["fwd_accepted"]), str(m["fwd_rejected"]), str(m["bwd_accepted"]), str(m["bwd_rejected"]),
                     f"{m['n_failed']}{tot}"])
    w = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    line = lambda r: "  ".join(s.ljust(w[0]) if i == 0 else s.rjust(w[i]) for i, s in enumerate(r))
    out = [line(cols), "  ".join("-" * x for x in w)] + [line(r) for r in rows]
    notes = ["steps: accepted (acc) / rejected (rej), summed over the scenarios; 'bwd' is the backward (adjoint) solve,",
             "  0 for direct and euler (reverse-mode differentiation through the forward steps); x fwd = median / forward median;",
             "  rel grad err = ||g - g_ref|| / ||g_ref||, g_ref by direct at rtol "
             f"{result['reference']['rtol']:g} / atol {result['reference']['atol']:g}; failed = failed scenarios "
             "(zero gradient, failure cost)."]
    by = {k: v["failed_by_status"] for k, v in result["methods"].items() if v["failed_by_status"]}
    if by:
        notes.append("  failures by status: " + "; ".join(f"{k}: " + ", ".join(f"{s} {c}" for s, c in v.items()) for k, v in by.items()))
    return "\n".join(out + [""] + notes)


def to_json(result: Mapping[str, Any]) -> str:
    import json

    return json.dumps(_sanitise(result), indent=2, allow_nan=False) + "\n"


# ------------------------------------------------------------------- command
def setup(problem_name: str, n_scenarios: int | None = None, case: str | None = None
          ) -> tuple[Problem, np.ndarray, dict[str, GradientMethod], dict[str, Any]]:
    """A built-in problem (its default case unless ``case``; for the missile the paper's ``base``), its
    seed-0 initial point, the five methods (``interpolating`` twice: on the forward grid and
    ``grid="adaptive"``), settings."""
    from ctpg.runs import config as cfgmod

    cfg = cfgmod.load(problem_name, case)
    cfg = cfg.replace(experiment={"seed": BENCH_SEED})
    cfgmod.set_dtype(cfg.experiment.dtype)
    problem = cfgmod.build_problem(cfg)
    n_all = len(problem.scenarios)
    if n_scenarios is not None:
        if not 1 <= n_scenarios <= n_all:
            raise UsageError(f"--scenarios must be between 1 and {n_all}, got {n_scenarios}")
        problem = problem.with_(scenarios=problem.scenarios.subset(range(n_scenarios)))
    methods = {name: cfgmod.gradient_method(cfg, name) for name in cfgmod.METHOD_NAMES}
    # the paper's free backward solve beside the default, which steps on the forward grid
    methods = {"interpolating": methods.pop("interpolating"), "interpolating-adaptive": Interpolating(grid="adaptive"), **methods}
    s = problem.solver
    settings = {
        "problem": problem_name, "case": cfg.experiment.case, "n_scenarios": len(problem.scenarios), "n_scenarios_full": n_all,
        "n_params": problem.n_params, "dtype": str(problem.p0.dtype), "seed": BENCH_SEED,
        "init": cfg.problem.get("policy", {}).get("init", "the problem's"), "solver": type(s.solver).__name__,
        "rtol": s.rtol, "atol": s.atol,
        "max_steps": s.max_steps, "t_span": list(problem.t_span), "euler_dt": cfg.gradient.euler_dt,
    }
    return problem, np.asarray(problem.p0, dtype=float), methods, settings


def main(args: argparse.Namespace) -> int:

    if args.repeats < 1:
        raise UsageError(f"--repeats must be >= 1, got {args.repeats}")
    started = rundir.meta()
    problem, p, methods, settings = setup(args.problem, args.scenarios)
    if args.methods:
        unknown = [m for m in args.methods if m not in methods]
        if unknown:
            raise UsageError(f"--methods: unknown method(s) {unknown}; known: {', '.join(methods)}")
        methods = {m: methods[m] for m in methods if m in args.methods}
    settings.update(repeats=args.repeats, warmup=1, timer="time.perf_counter", step_counts="summed over scenarios",
                    reference={"method": "direct", "rtol": REFERENCE_RTOL, "atol": REFERENCE_ATOL, "max_steps": REFERENCE_MAX_STEPS})
    log = (lambda s: None) if args.no_progress else _stderr
    log(f"bench: {settings['problem']}, {settings['n_scenarios']} scenarios, {settings['n_params']} parameters, {settings['dtype']}, "
            f"{settings['solver']} rtol {settings['rtol']:g} atol {settings['atol']:g}, {args.repeats} repeats")
    t = time.perf_counter()
    result = run_benchmark(problem, p, methods, args.repeats, warmup=1, log=log)
    dev = jax.devices()[0]
    full = {"settings": settings, **result, "total_wall_s": time.perf_counter() - t,
            "machine": {**started, "jax_backend": jax.default_backend(), "jax_device": getattr(dev, "device_kind", str(dev))}}
    print(table(full))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, to_json(full))
        print(f"wrote {path}")
    return 0
