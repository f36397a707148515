"""The paper's experiment as jobs: train, evaluate, simulate, reproduce, plot.

Each job is one function taking a validated :class:`ctpg.config.ExperimentConfig`;
the command-line tool (:mod:`ctpg.cli`) only parses arguments and calls them.
:func:`build` turns a config into the problem, gradient method and optimiser
phases (the strategy objects of the library).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ctpg import config as cfgmod
from ctpg import rundir
from ctpg.config import ExperimentConfig
from ctpg.ensemble import Ensemble
from ctpg.gradients import GradientMethod, get_method
from ctpg.policies import MLP, Bounded, Normalised, flat_layout
from ctpg.problem import L2Regulariser, Problem
from ctpg.training import BFGS, Adam, Record, TrainResult, TrainState, ensemble_evaluator, optimise

# Paper, Table 4 (Julia, float32, quad-core 2.8 GHz laptop).
PAPER_TABLE = {
    "base": {"J": 1.993292, "iterations": "1238", "time_s": 5888.4, "per_iter_s": 4.756, "failure": "none"},
    "unscaled": {"J": 0.866841, "iterations": "2002 (cap)", "time_s": 18419.3, "per_iter_s": 9.200, "failure": "frequent divergence"},
    "discrete": {"J": 1.744865, "iterations": "2002 (cap)", "time_s": 20293.3, "per_iter_s": 10.137, "failure": "frequent failure"},
}


def set_dtype(dtype: str) -> None:
    """Select float64 (default) or float32 for everything built afterwards."""
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


@dataclasses.dataclass
class Built:
    problem: Problem
    method: GradientMethod
    phases: list[Adam | BFGS]


def build_policy(cfg: ExperimentConfig, init: str | None = None, seed: int | None = None) -> Any:
    import jax.numpy as jnp

    pc = cfg.policy
    dtype = jnp.float64 if cfg.experiment.dtype == "float64" else jnp.float32
    net = MLP(pc.widths, pc.activations, seed=cfg.experiment.seed if seed is None else seed, init=init or pc.init, dtype=dtype)
    inner = Bounded(net, pc.k_lb, pc.k_ub) if pc.scaling else net
    return Normalised(inner, pc.input_scale)


def build(cfg: ExperimentConfig, *, method: str | None = None, init: str | None = None, seed: int | None = None) -> Built:
    """Problem, gradient method and optimiser phases for a config."""
    from ctpg.systems import missile

    set_dtype(cfg.experiment.dtype)
    sc, so = cfg.scenarios, cfg.solver
    problem = missile.make_problem(
        "unscaled" if not cfg.policy.scaling else "base",
        policy=build_policy(cfg, init, seed),
        scenarios=missile.scenario_grid(sc.h0, sc.V0, sc.az_cmd),
        rtol=so.rtol,
        atol=so.atol,
        max_steps=so.max_steps,
        **({"failure_cost": cfg.cost.failure_cost} if cfg.cost.failure_cost > 0 else {}),
    )
    problem = problem.with_(
        t_span=(0.0, so.t_final),
        solver=dataclasses.replace(problem.solver, solver=so.name, save_dt=so.save_dt),
        cost=dataclasses.replace(problem.cost, regulariser=L2Regulariser(cfg.cost.regulariser) if cfg.cost.regulariser else None),
        failure_gradient=cfg.cost.failure_gradient,
    )
    phases: list[Adam | BFGS] = [ph for ph in (cfg.adam, cfg.bfgs) if ph.iterations > 0]
    return Built(problem, method_for(cfg, method), phases)


def method_for(cfg: ExperimentConfig, name: str | None = None) -> GradientMethod:
    """The gradient method ``name`` (default: the config's) with its options from ``[gradient]``."""
    name = name or cfg.gradient.method
    options = {"euler": {"dt": cfg.gradient.euler_dt}, "interpolating": {"grid": cfg.gradient.grid}}.get(name, {})
    return get_method(name, **options)


# ----------------------------------------------------------------------- train
class _Progress:
    """A tqdm bar with the iteration's phase, J, gradient norm, s/it and failures."""

    def __init__(self, total: int, initial: int, enabled: bool):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, disable=not enabled, unit="it", dynamic_ncols=True, file=sys.stderr)

    def update(self, rec: Record) -> None:
        self.bar.set_postfix_str(
            f"{rec.phase} J={rec.J:.6g} |g|={rec.grad_norm:.3g} {rec.iter_s:.2f}s/it failed={rec.n_failed}", refresh=False
        )
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def summary(result: TrainResult, compile_s: float, cfg: ExperimentConfig, method: str, n_params: int, n_scen: int) -> dict[str, Any]:
    h = result.history
    steps = [r.iter_s for r in h if r.phase != "init"]
    return {
        "case": cfg.experiment.case,
        "method": method,
        "dtype": cfg.experiment.dtype,
        "n_params": n_params,
        "n_scenarios": n_scen,
        "final_J": result.J_final,
        "best_J": result.J_best,
        "iterations": len(h),
        "adam_iterations": sum(r.phase == "adam" for r in h),
        "bfgs_iterations": sum(r.phase == "bfgs" for r in h),
        "total_wall_s": h[-1].wall_s if h else 0.0,
        "per_iteration_s": float(np.mean(steps)) if steps else 0.0,
        "compile_s": compile_s,
        "iterations_with_failures": sum(r.n_failed > 0 for r in h),
        "failed_scenarios_total": sum(r.n_failed for r in h),
        "function_evaluations": sum(r.evals for r in h),
        "stop_reasons": result.stop_reasons,
        "interrupted": result.interrupted,
        "finished": result.state.done,
    }


def train(
    cfg: ExperimentConfig,
    out: Path,
    *,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    figures: bool = True,
    log: Callable[[str], None] = lambda s: print(s, file=sys.stderr),
) -> dict[str, Any]:
    """Train the policy (Algorithm 2) and fill the run directory ``out``.

    ``resume`` continues from ``out/checkpoint.pkl`` with ``out/config.toml``
    (``cfg`` is then ignored). ``stop_after`` stops cleanly after that many
    iterations in total (a later ``resume`` continues). Ctrl-C also stops cleanly.
    Returns the summary (also written to ``summary.json``).
    """
    out = Path(out)
    if resume:
        cfg = cfgmod.from_dict(cfgmod.read_toml(out / "config.toml"))
        state: TrainState | None = rundir.load_checkpoint(out)
        log(f"resuming {out} at iteration {state.iteration}")
    else:
        if (out / "checkpoint.pkl").exists():
            raise FileExistsError(f"{out} already holds a run; use --resume to continue it or choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        rundir.atomic_write_text(out / "config.toml", cfgmod.to_toml(cfg))
        state = None
    built = build(cfg)
    prob = built.problem
    meta_extra = {"resumed": resume, "dtype": cfg.experiment.dtype, "seed": cfg.experiment.seed}
    rundir.write_json(out / ("meta.json" if not resume else f"meta-resume-{int(time.time())}.json"), rundir.meta(meta_extra))

    ensemble = Ensemble(prob, built.method)
    log(f"compiling {built.method.name} cost and gradient for {len(prob.scenarios)} scenarios, {prob.n_params} parameters ...")
    compile_s = ensemble.compile()
    log(f"compiled in {compile_s:.1f} s")
    total = 1 + sum(ph.iterations for ph in built.phases)
    bar = _Progress(total, 0 if state is None else state.iteration, progress)
    every = cfg.output.checkpoint_every

    def callback(rec: Record, st: TrainState) -> bool:
        bar.update(rec)
        if st.iteration % every == 0:
            rundir.save_checkpoint(out, st)
        return stop_after is not None and st.iteration >= stop_after

    try:
        result = optimise(ensemble_evaluator(ensemble), np.asarray(prob.p0), built.phases, callback=callback, state=state)
    finally:
        bar.close()
    rundir.save_checkpoint(out, result.state)
    if result.interrupted:
        log("interrupted: the run directory holds everything up to the last iteration; continue with --resume")
    return finish(out, cfg, built, result, compile_s, figures=figures)


def finish(out: Path, cfg: ExperimentConfig, built: Built, result: TrainResult, compile_s: float, *, figures: bool = True) -> dict[str, Any]:
    prob = built.problem
    rundir.save_params(out, result.p_final, result.p_best, [list(x) for x in flat_layout(prob.policy)])
    rundir.atomic_write_text(out / "history.csv", rundir.history_csv(result.history))
    summ = summary(result, compile_s, cfg, built.method.name, prob.n_params, len(prob.scenarios))
    rundir.write_json(out / "summary.json", summ)
    if figures:
        plot_run(out)
    return summ


def plot_run(out: Path) -> list[Path]:
    """(Re)generate a run directory's figures from its config, history and best parameters."""
    from ctpg import figures as fig
    from ctpg.simulation import simulate

    out = Path(out)
    cfg = cfgmod.from_dict(cfgmod.read_toml(out / "config.toml"))
    built = build(cfg)
    prob = built.problem
    p = rundir.load_params(out, prob.n_params)
    fdir = out / "figures"
    fdir.mkdir(exist_ok=True)
    paths = [fig.learning_curves({cfg.experiment.case: rundir.read_history(out / "history.csv")}, fdir / "learning_curve.png",
                                 title=f"Learning curve ({cfg.experiment.case})")]
    traj = simulate(prob, p)
    paths += fig.missile_time_histories(traj, fdir, az_cmd=prob.scenarios.labels["az_cmd"])
    paths.append(fig.gain_surfaces(prob.policy_at(_as_dtype(prob, p)), fdir / "gain_surfaces.png"))
    return paths


def _as_dtype(prob: Problem, p: np.ndarray) -> Any:
    import jax.numpy as jnp

    return jnp.asarray(p, prob.p0.dtype)


# -------------------------------------------------------------------- evaluate
def initial_params(built: Built, params: str | None) -> np.ndarray:
    if params is not None:
        return rundir.load_params(params, built.problem.n_params)
    return np.asarray(built.problem.p0, dtype=float)


def evaluate(cfg: ExperimentConfig, *, params: str | None = None, init: str | None = None, seed: int | None = None,
             method: str | None = None) -> dict[str, Any]:
    """Cost and gradient at one parameter vector, with per-scenario results."""
    built = build(cfg, method=method, init=init, seed=seed)
    prob = built.problem
    p = initial_params(built, params)
    ens = Ensemble(prob, built.method)
    compile_s = ens.compile()
    t = time.perf_counter()
    res = ens(p)
    wall = time.perf_counter() - t
    ps = res.per_scenario
    lab = prob.scenarios.labels
    status = np.asarray(ps.status)
    from ctpg.forward import STATUS_NAMES

    return {
        "J": float(res.J),
        "grad_norm": res.grad_norm,
        "n_params": prob.n_params,
        "n_scenarios": len(prob.scenarios),
        "n_failed": res.n_failed,
        "method": built.method.name,
        "dtype": cfg.experiment.dtype,
        "compile_s": compile_s,
        "wall_s": wall,
        "grad": np.asarray(res.grad, dtype=float).tolist(),
        "per_scenario": [
            {
                "h0": float(lab["h0"][j]),
                "V0": float(lab["V0"][j]),
                "az_cmd": float(lab["az_cmd"][j]),
                "cost": float(ps.cost[j]),
                "failed": bool(status[j] != 0),
                "status": STATUS_NAMES[int(status[j])],
                "fwd_steps": int(ps.fwd_accepted[j] + ps.fwd_rejected[j]),
                "bwd_steps": int(ps.bwd_accepted[j] + ps.bwd_rejected[j]),
                **({"x0_error": rundir.finite_or_none(float(ps.x0_error[j]))} if built.method.name == "backsolve" else {}),
            }
            for j in range(len(prob.scenarios))
        ],
    }


# -------------------------------------------------------------------- simulate
SIM_DEFAULTS = {"h0": 5000.0, "V0": 700.0, "az_cmd": 50.0}


def simulate_job(cfg: ExperimentConfig, *, gains: tuple[float, float, float] | None = None, params: str | None = None,
                 h0: float | None = None, V0: float | None = None, az_cmd: float | None = None,
                 csv_path: str | None = None, plot_path: str | None = None) -> dict[str, Any]:
    """Closed-loop simulation(s) with fixed gains or a trained policy."""
    from ctpg.simulation import simulate
    from ctpg.systems import missile

    built = build(cfg)
    prob = built.problem
    if any(v is not None for v in (h0, V0, az_cmd)):
        point = {k: (v if v is not None else SIM_DEFAULTS[k]) for k, v in (("h0", h0), ("V0", V0), ("az_cmd", az_cmd))}
        if point["V0"] <= 0:
            raise ValueError(f"--V0 must be positive, got {point['V0']}")
        prob = prob.with_(scenarios=missile.scenario_grid([point["h0"]], [point["V0"]], [point["az_cmd"]]))
    if gains is not None:
        pol = missile.fixed_gain_policy(*gains, dtype=prob.p0.dtype)
        traj = simulate(prob, None, policy=pol)
    else:
        if params is None:
            raise ValueError("simulate needs --gains or --params")
        traj = simulate(prob, rundir.load_params(params, prob.n_params))
    lab = prob.scenarios.labels
    names = missile.X_NAMES
    out = {
        "source": {"gains": list(gains)} if gains is not None else {"params": str(params)},
        "n_scenarios": len(prob.scenarios),
        "per_scenario": [
            {
                "h0": float(lab["h0"][j]), "V0": float(lab["V0"][j]), "az_cmd": float(lab["az_cmd"][j]),
                "cost": rundir.finite_or_none(float(traj.cost[j])),
                "failed": bool(traj.status[j] != 0),
                "t_end": float(traj.t_end[j]),
                "final_state": {n: rundir.finite_or_none(float(v)) for n, v in zip(names, traj.final_state[j])},
            }
            for j in range(len(prob.scenarios))
        ],
    }
    if csv_path:
        write_trajectory_csv(Path(csv_path), traj, lab)
    if plot_path:
        from ctpg import figures as fig

        if len(prob.scenarios) == 1:
            fig.single_simulation_plot(traj, 0, Path(plot_path), title=_sim_title(lab, 0, gains))
        else:
            Path(plot_path).mkdir(parents=True, exist_ok=True)
            fig.missile_time_histories(traj, Path(plot_path), az_cmd=lab["az_cmd"])
    return out


def _sim_title(lab: dict[str, np.ndarray], j: int, gains: Any) -> str:
    src = f"fixed gains K_A={gains[0]:g}, K_I={gains[1]:g}, K_R={gains[2]:g}" if gains is not None else "trained policy"
    return f"h0 = {lab['h0'][j]:g} m, V0 = {lab['V0'][j]:g} m/s, a_z,cmd = {lab['az_cmd'][j]:g} m/s^2 ({src})"


def write_trajectory_csv(path: Path, traj: Any, lab: dict[str, np.ndarray]) -> None:
    """t, all states, a_z, a_z_ref, delta_c and the gains at the save times (one block per scenario)."""
    from ctpg.systems import missile

    cols = ["scenario", "h0", "V0", "az_cmd", "t", *missile.X_NAMES, "a_z", "a_z_ref", "delta_c", *missile.GAIN_NAMES]
    rows = []
    for j in range(traj.x.shape[0]):
        for i, t in enumerate(traj.t):
            rows.append([j, lab["h0"][j], lab["V0"][j], lab["az_cmd"][j], t, *traj.x[j, i],
                         traj.y[j, i, missile.Y_AZ], traj.xc[j, i, missile.XC_AZ_REF], traj.u[j, i, 0], *traj.K[j, i]])
    lines = [",".join(cols)] + [",".join(repr(float(v)) if not isinstance(v, int) else str(v) for v in r) for r in rows]
    rundir.atomic_write_text(path, "\n".join(lines) + "\n")


# ------------------------------------------------------------------- reproduce
def reproduce(out: Path, *, cases: tuple[str, ...] = cfgmod.CASES, overrides: dict[str, dict[str, Any]] | None = None,
              progress: bool = True, resume: bool = False, config_file: str | None = None) -> Path:
    """Run the paper's three cases (Table 3) and write ``table.md`` beside their run directories."""
    from ctpg import figures as fig

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summaries, histories = {}, {}
    for case in cases:
        cfg = cfgmod.load(case, config_file)
        if overrides:
            cfg = cfg.replace(**overrides)
        run = out / case
        if (run / "summary.json").exists() and json.loads((run / "summary.json").read_text()).get("finished"):
            summaries[case] = json.loads((run / "summary.json").read_text())  # done in an earlier call
        else:
            summaries[case] = train(cfg, run, resume=resume and (run / "checkpoint.pkl").exists(), progress=progress)
        histories[case] = rundir.read_history(run / "history.csv")
    fig.learning_curves(histories, out / "learning_curves.png", title="Learning curves (paper, Fig. 2)")
    if "base" in cases:
        for png in (out / "base" / "figures").glob("*.png"):
            shutil.copy(png, out / f"base_{png.name}")
    rundir.atomic_write_text(out / "table.md", results_table(summaries))
    return out / "table.md"


def results_table(summaries: dict[str, dict[str, Any]]) -> str:
    """The paper's Table 4 and ours side by side (markdown)."""
    cases = list(summaries)
    head = "| | " + " | ".join(f"{c} (paper) | {c} (ctpg)" for c in cases) + " |"
    sep = "| --- |" + " --- | --- |" * len(cases)

    def row(label: str, paper: Callable[[dict[str, Any]], str], ours: Callable[[dict[str, Any]], str]) -> str:
        cells = []
        for c in cases:
            cells += [paper(PAPER_TABLE[c]), ours(summaries[c])]
        return f"| {label} | " + " | ".join(cells) + " |"

    def failures(s: dict[str, Any]) -> str:
        if s["iterations_with_failures"] == 0:
            return "none"
        return f"{s['iterations_with_failures']} iterations with failed scenarios ({s['failed_scenarios_total']} in total)"

    lines = [
        "# Policy learning results: the paper's Table 4 beside ctpg's",
        "",
        head,
        sep,
        row("final cost J*", lambda p: f"{p['J']:.6f}", lambda s: f"{s['final_J']:.6f} (best {s['best_J']:.6f})"),
        row("number of iterations", lambda p: p["iterations"],
            lambda s: f"{s['iterations']} ({s['adam_iterations']} Adam + {s['bfgs_iterations']} BFGS + init)"),
        row("computation time [s]", lambda p: f"{p['time_s']:.1f}", lambda s: f"{s['total_wall_s']:.1f} (+{s['compile_s']:.1f} compile)"),
        row("time per iteration [s]", lambda p: f"{p['per_iter_s']:.3f}", lambda s: f"{s['per_iteration_s']:.3f}"),
        row("training failure", lambda p: p["failure"], failures),
        "",
        "Paper: Julia, float32, quad-core 2.8 GHz laptop, CPU multi-threading. "
        "ctpg: JAX/diffrax, " + ", ".join(sorted({s['dtype'] for s in summaries.values()})) + ", this machine "
        f"({rundir.meta()['cpu_count']} cores). Stop reasons: "
        + "; ".join(f"{c}: {', '.join(s['stop_reasons']) or 'n/a'}" for c, s in summaries.items()),
        "",
    ]
    return "\n".join(lines)
