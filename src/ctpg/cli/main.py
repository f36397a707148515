"""``ctpg``: the command-line tool around :mod:`ctpg.cli.jobs`.

Commands: ``train``, ``evaluate``, ``simulate`` for any problem (a built-in name or a
factory, see :mod:`ctpg.runs.config`), ``reproduce`` (a built-in problem's cases), ``plot``,
``bench``, ``analyse`` (frozen-point margins, :mod:`ctpg.signoff.margins`), ``export`` (the schedule
as files, :mod:`ctpg.signoff.export`). Run ``ctpg COMMAND --help`` for the options.
Errors in the input (unknown config key, bad file, bad value) print one line
naming the problem and exit with status 2.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import re
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from ctpg.cli import interrupts, options
from ctpg.errors import CtpgError, UsageError


def _host_devices() -> None:
    """One XLA host device per core, so the ensemble is split over the cores (1.6x on 2 cores).

    Read when JAX starts its backend, so this runs before any computation. An
    ``XLA_FLAGS`` that already names a device count is left alone.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else range(os.cpu_count() or 1)
        n = max(1, len(cores))  # the cores this process may use (cgroups, taskset), not the machine's
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def _compilation_cache() -> None:
    """JAX's persistent compilation cache on for this command (:mod:`ctpg.solve.cache`: where, and why
    ``EQX_ON_ERROR=nan``), through JAX's and equinox's environment variables, which they read when
    imported (so this runs before either is). The user's own ``JAX_COMPILATION_CACHE_DIR`` and
    ``EQX_ON_ERROR`` are kept unless ``CTPG_CACHE_DIR`` is set; a folder that cannot be made
    leaves the cache off with a one-line notice."""
    from ctpg.solve import cache

    os.environ.setdefault("EQX_ON_ERROR", "nan")
    if cache.ENV not in os.environ and "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return
    where = cache.default_cache_dir()
    os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    if where is None:
        return
    try:
        where.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"ctpg: compilation cache off: {_one_line(os_error_text(exc))}", file=sys.stderr)
        return
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(where)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(cache.MIN_COMPILE_TIME_S))


def _config(args: argparse.Namespace) -> Any:
    from ctpg.cli import jobs
    from ctpg.runs import config as cfgmod

    cfg = cfgmod.load(args.problem, args.case, args.config, getattr(args, "schedule", None))
    params = getattr(args, "params", None)
    if params is not None and (Path(params) / "config.toml").is_file():  # a run's parameters go with the run's config
        cfg = jobs.run_config(Path(params), args.problem, cfg, explicit=args.case is not None or args.config is not None)
    changes: dict[str, dict[str, Any]] = {}
    if getattr(args, "seed", None) is not None:
        changes.setdefault("experiment", {})["seed"] = args.seed
    if getattr(args, "dtype", None) is not None:
        changes.setdefault("experiment", {})["dtype"] = args.dtype
    if getattr(args, "method", None) is not None:
        changes.setdefault("gradient", {})["method"] = args.method
    if getattr(args, "adam_iters", None) is not None:
        changes.setdefault("adam", {})["iterations"] = args.adam_iters
    if getattr(args, "bfgs_iters", None) is not None:
        changes.setdefault("bfgs", {})["iterations"] = args.bfgs_iters
    return cfg.replace(**changes) if changes else cfg


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, allow_nan=False))


def _run_name(problem: str) -> str:
    """A folder name for a problem spec: ``missile``, ``plant-make_problem`` for ``path/plant.py:make_problem``."""
    where, _, fn = problem.rpartition(":")
    base = Path(where).stem if where.endswith(".py") else where.rsplit(".", 1)[-1]
    return f"{base}-{fn}" if where else problem


#: Exit status of a training run stopped by Ctrl-C (SIGINT) or SIGTERM: 128 + SIGINT, the shell's.
EXIT_INTERRUPTED = 130
#: Exit status of a process of a multi-process run whose peers stopped or could not be reached.
EXIT_LOST_PROCESS = 1
#: Exit status of a training run that finished without meeting a hard requirement (the run directory is complete).
EXIT_REQUIREMENT_UNMET = 3


def _refuse_resume_flags(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """With ``--resume``: the iteration caps to change; flags that would change the run otherwise are refused."""
    from ctpg.runs import config as cfgmod

    recorded = cfgmod.from_dict(cfgmod.read_toml(Path(args.out) / "config.toml")) if (Path(args.out) / "config.toml").exists() else None
    contradict = []
    if recorded is not None:
        spec = cfgmod.case_dict(args.problem)["experiment"]["problem"] if args.problem not in cfgmod.BUILTIN else args.problem
        if spec != recorded.experiment.problem:
            contradict.append(f"PROBLEM {args.problem} (the run is of {recorded.experiment.problem})")
        given = {"--case": (args.case, recorded.experiment.case), "--seed": (args.seed, recorded.experiment.seed),
                 "--dtype": (args.dtype, recorded.experiment.dtype), "--method": (args.method, recorded.gradient.method),
                 "--schedule": (args.schedule, recorded.experiment.schedule)}
        contradict += [f"{flag} {new} (the run has {old!r})" for flag, (new, old) in given.items() if new is not None and new != old]
    if args.config is not None:
        contradict.append(f"--config {args.config} (a resumed run keeps its own config.toml)")
    if contradict:
        raise UsageError("--resume continues the run as recorded in its config.toml; refused: " + "; ".join(contradict)
                         + ". Only --adam-iters and --bfgs-iters may change (e.g. --resume --bfgs-iters 1500 extends a finished run)")
    changes: dict[str, dict[str, Any]] = {}
    if args.adam_iters is not None:
        changes["adam"] = {"iterations": args.adam_iters}
    if args.bfgs_iters is not None:
        changes["bfgs"] = {"iterations": args.bfgs_iters}
    return changes


def cmd_train(args: argparse.Namespace) -> int:
    from ctpg.cli import jobs as experiment

    changes: dict[str, dict[str, Any]] = {}
    if args.stop_after is not None and args.stop_after < 1:
        raise UsageError(f"--stop-after must be >= 1 (iterations in total, the initial point included), got {args.stop_after}")
    if args.resume:
        if args.out is None:
            raise UsageError("--resume needs --out RUN_DIR (the run to continue)")
        changes = _refuse_resume_flags(args)
        cfg = None
        out = Path(args.out)
    else:
        cfg = _config(args)
        case = f"-{cfg.experiment.case}" if cfg.experiment.case else ""
        if args.schedule is not None:
            case += f"-{cfg.experiment.schedule}"
        out = Path(args.out) if args.out else Path("runs") / f"{_run_name(args.problem)}{case}-{time.strftime('%Y%m%d-%H%M%S')}"
    if args.accept_changes and not args.resume:
        raise UsageError("--accept-changes goes with --resume (it lets a run continue on a changed problem)")
    try:
        summ = experiment.train(cfg, out, resume=args.resume, resume_changes=changes, stop_after=args.stop_after,
                                progress=not args.no_progress, figures=not args.no_figures, accept_changes=args.accept_changes)
    except KeyboardInterrupt:  # outside the loop's own handling (e.g. while the finished run writes its files)
        if not (out / "checkpoint.pkl").exists():
            raise
        print(f"ctpg train: interrupted; resume with: ctpg train {args.problem} --resume --out {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    if "final_J" not in summ:  # another process than 0 of a multi-process run: process 0 reports
        return EXIT_INTERRUPTED if summ["interrupted"] else 0
    print(f"run directory: {out}")
    num = lambda v, spec: "none" if v is None else format(v, spec)  # None: interrupted before the first evaluation
    print(f"final J = {num(summ['final_J'], '.6f')}, best J = {num(summ['best_J'], '.6f')}, {summ['iterations']} iterations, "
          f"{num(summ['total_wall_s'], '.1f')} s (+{num(summ['compile_s'], '.1f')} s compile), "
          f"{num(summ['per_iteration_s'], '.3f')} s/it, "
          f"{summ['iterations_with_failures']} iterations with failed scenarios, {summ['function_evaluations']} evaluations")
    if "target_J" in summ:
        hit = summ["evaluations_to_target"]
        print(f"target J = {summ['target_J']:.6f}: " + (f"reached after {hit} evaluations, {summ['time_to_target_s']:.1f} s"
                                                        if hit is not None else "not reached"))
    if summ["interrupted"] or interrupts.pending():  # pending: the interrupt was swallowed (the run may have finished)
        print(f"stopped at iteration {summ['stopped_at_iteration']}; resume with: "
              f"ctpg train {args.problem} --resume --out {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    unmet = unmet_requirements(summ)
    for line in unmet:
        print(line, file=sys.stderr)
    return EXIT_REQUIREMENT_UNMET if unmet else 0


def unmet_requirements(summary: dict[str, Any]) -> list[str]:
    """One line per hard requirement a finished run did not meet at its final iterate (``summary.json``'s
    ``requirements``): its name, how many of its points violate it, and its worst constraint value."""
    lines = []
    for name, r in (summary.get("requirements") or {}).items():
        if r.get("hard") and not r.get("met"):
            worst = "none" if r.get("worst") is None else format(r["worst"], ".6g")
            lines.append(f"hard requirement {name} NOT met: {r['violations']} of {r['points']} points violate it "
                         f"(largest constraint value {worst}; <= 0 meets it); exit status {EXIT_REQUIREMENT_UNMET}")
    return lines


def cmd_evaluate(args: argparse.Namespace) -> int:
    from ctpg.cli import jobs as experiment

    res = experiment.evaluate(_config(args), params=args.params, init=args.init, repeats=args.repeats)
    if args.json:
        res = {k: v for k, v in res.items() if k != "grad" or args.grad}
        _print_json(res)
    else:
        print(f"J = {res['J']:.9g}  |grad| = {res['grad_norm']:.6g}  method = {res['method']}  "
              f"params = {res['n_params']}  failed = {res['n_failed']}/{res['n_scenarios']}  "
              f"({res['wall_s']:.3f} s, compile {res['compile_s']:.1f} s)")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from ctpg.cli import jobs as experiment

    res = experiment.simulate_job(_config(args), gains=args.gains, params=args.params, scenario=args.scenario,
                                  plant_params=args.plant_params, csv_path=args.csv, plot_path=args.plot,
                                  requirements=args.requirements)
    if args.json:
        _print_json(res)
    else:
        for s in res["per_scenario"]:
            point = " ".join(f"{k}={v:g}" for k, v in s.items()
                             if k not in ("cost", "failed", "status", "status_code", "verdict", "t_end", "final_state", "requirements"))
            final = " ".join(f"{k}={v:.6g}" if v is not None else f"{k}=null" for k, v in s["final_state"].items())
            print(f"{point}: cost={s['cost']} status={s['verdict']} t_end={s['t_end']} final {final}")
            for name, q in s.get("requirements", {}).items():
                rho = "" if q["robustness"] is None else f" robustness={q['robustness']:.6g}"
                at = "" if q["t_star"] is None else f" t*={q['t_star']:.4g}"
                print(f"  {name}: {q['verdict']}{rho}{at}")
    return 0


#: Options that change where or how a command reports, not its numbers: left out of the line a
#: sign-off command records to reproduce it (``--out``: a rerun into the same folder would be refused or
#: replace the record; the line writes a fresh folder, with the same numbers).
_REPORTING_ONLY = ("out", "overwrite", "json", "no_progress", "coordinator", "num_processes", "process_id")


def _word(value: Any) -> str:
    if isinstance(value, tuple | list):  # --gains: numbers, comma-separated
        return ",".join(repr(float(v)) for v in value)
    if isinstance(value, dict):  # NAME=VALUE,...
        return ",".join(f"{k}={v!r}" for k, v in value.items())
    return str(value)


def reproduce_line(args: argparse.Namespace, drop: tuple[str, ...] = _REPORTING_ONLY) -> str:
    """The command line of ``args`` with every option that was given or has a value (defaults included,
    so that the line keeps its meaning when a default changes), in the parser's long spelling, without the
    options ``drop`` names (their ``dest``): what a report records as "made with" / "regenerate with"."""
    sub = args._subparser
    positional = [a for a in sub._actions if not a.option_strings]
    words = ["ctpg", args.command]
    for a in positional:
        v = getattr(args, a.dest, None)
        words += [_word(x) for x in (v if isinstance(v, list) else [v]) if x is not None]
    for a in sub._actions:
        if not a.option_strings or isinstance(a, argparse._HelpAction) or a.dest in drop:
            continue
        v = getattr(args, a.dest, None)
        if v is None or v is False or v == [] or v == ():
            continue
        flag = max(a.option_strings, key=len)
        if a.nargs == 0:
            words.append(flag)
        elif isinstance(v, list):  # nargs="+": --compare A B
            words += [flag, *map(_word, v)]
        else:
            text = _word(v)
            words += [f"{flag}={text}"] if text.startswith("-") else [flag, text]
    return shlex.join(words)


def cmd_falsify(args: argparse.Namespace) -> int:
    from ctpg.cli import jobs

    res = jobs.falsify_job(args.source, budget=args.budget, seed=args.seed, case=args.case, config=args.config,
                           gains=args.gains, params=args.params, out=args.out, progress=not args.no_progress,
                           figures_on=not args.no_figures, command=reproduce_line(args), baseline=not args.no_baseline,
                           overwrite=args.overwrite, requirement=args.requirement, requirements=args.requirements,
                           search=args.search, budget_unit=args.budget_unit)
    if args.json:
        _print_json(res)
        return 0
    for r in res["searches"]:
        first = f", first at evaluation {r['first_failure']}" if r["first_failure"] is not None else ""
        if r.get("objective") == "robustness":
            firstv = f", first at evaluation {r['first_violation']}" if r["first_violation"] is not None else ""
            least = "none" if r["least_robustness"] is None else format(r["least_robustness"], ".6g")
            which = r["requirements"][0] if len(r["requirements"]) == 1 else f"one of {', '.join(r['requirements'])}"
            print(f"{r['search']}: {r['evaluations']} evaluations, {r['failures']} failed{first}, {r['violations']} violate "
                  f"{which}{firstv}, least robustness {least}")
        else:
            worst = "none" if r["best_cost"] is None else format(r["best_cost"], ".6g")
            print(f"{r['search']}: {r['evaluations']} evaluations, {r['failures']} failed{first}, worst cost {worst}")
        ratio = f", a cost with gradient = {r['solve_ratio']:.3g}" if r["gradient_evaluations"] else ""
        print(f"  spent {r['forward_solves']:.6g} forward-solve equivalents ({r['gradient_evaluations']} with gradient{ratio}; "
              f"budget {r['budget']} {r['budget_unit']}), {r['wall_s']:.3g} s wall, {r['cpu_s']:.3g} s CPU")
        if r["worst"] and r["worst"][0]["replay"]:
            print(f"  worst: {r['worst'][0]['replay']}")
    print(f"outputs: {res['out']}")
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from ctpg.cli import jobs

    done = jobs.validate_job(args.source, samples=args.samples, seed=args.seed, case=args.case, config=args.config,
                             gains=args.gains, params=args.params, compare=args.compare or (), with_initial=args.with_initial,
                             out=args.out, progress=not args.no_progress, figures_on=not args.no_figures,
                             command=reproduce_line(args), label=args.label, samples_csv=not args.no_samples_csv,
                             overwrite=args.overwrite, requirements=args.requirements)
    res = done["summaries"]
    keys = ("n", "seed", "failure_rate", "failure_ci", "metrics", "worst", "requirements", "violations")
    brief = [{k: s[k] for k in keys if k in s} for s in res]
    if args.json:
        _print_json({**brief[0], **({"compare": [{"label": s["label"], **b} for s, b in zip(res[1:], brief[1:])]} if len(res) > 1 else {}),
                     "out": done["out"]})
    else:
        for s in res:
            lo, hi = s["failure_ci"]
            cost = s["metrics"]["cost"]
            print(f"{s['label']}: {s['n']} scenarios, failure rate {100 * s['failure_rate']:.2f} % "
                  f"(95 % CI {100 * lo:.2f}-{100 * hi:.2f} %), cost p50 {cost['p50']:.4g} p99 {cost['p99']:.4g}")
            if s.get("requirements"):
                from ctpg.signoff.montecarlo import requirement_line

                print(f"  {s['violations']} of {s['n']} scenarios simulated but violate a time-domain requirement (not ok)")
                for name, r in s["requirements"].items():
                    print(f"  {requirement_line(name, r)}")
                    if r["worst"] and r["worst"][0]["replay"]:
                        print(f"    least robust: {r['worst'][0]['replay']}")
            if s["worst"]:
                print(f"  worst: {s['worst'][0]['replay']}")
        print(f"outputs: {done['out']}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from ctpg.cli import jobs as experiment

    overrides: dict[str, dict[str, Any]] = {}
    if args.adam_iters is not None:
        overrides["adam"] = {"iterations": args.adam_iters}
    if args.bfgs_iters is not None:
        overrides["bfgs"] = {"iterations": args.bfgs_iters}
    table = experiment.reproduce(Path(args.out or f"runs/reproduce-{args.problem}"), problem=args.problem,
                                 cases=tuple(args.cases) if args.cases else None, overrides=overrides or None,
                                 progress=not args.no_progress, resume=args.resume, config_file=args.config)
    print(table.read_text())
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from ctpg.cli import jobs as experiment

    for p in experiment.plot_run(Path(args.run_dir)):
        print(p)
    return 0


def cmd_analyse(args: argparse.Namespace) -> int:
    from ctpg.cli import jobs
    from ctpg.solve.linearise import Gains

    res = jobs.analyse_run(args.run_dir, out=args.out, compare=args.compare or (), grid=args.grid, gains=Gains(args.gains),
                           progress=not (args.json or args.no_progress), command=reproduce_line(args, ("json", "no_progress")))
    if args.json:
        _print_json({"points": [{k: v for k, v in p.items() if k != "poles"} for p in res["points"]], "worst": res["worst"],
                     "cases": {name: {"worst": c["worst"], "worst_in_envelope": c["worst_in_envelope"]}
                               for name, c in res["cases"].items()},
                     "files": res["files"]})
    else:
        print(Path(res["files"][1]).read_text())
        print("\n".join(res["files"]))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from ctpg.cli import jobs

    for path in jobs.export_run(args.run_dir, out=args.out, grid=args.grid, command=reproduce_line(args, ())):
        print(path)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from ctpg.cli import bench

    return bench.main(args)


def _builtin_help(what: str) -> str:
    """``"missile: base, unscaled, ...; wing_rock: ..."``: the built-in problems' cases or
    schedules (``what``), from :data:`ctpg.runs.registry.BUILTIN` (no JAX: the TOML files), the first of each the default."""
    from ctpg.runs.registry import BUILTIN

    return "; ".join(f"{name}: {', '.join(getattr(b, what))}" for name, b in BUILTIN.items() if getattr(b, what))


def _common(p: argparse.ArgumentParser, method: bool = True) -> None:
    from ctpg.runs.registry import BUILTIN

    p.add_argument("problem", metavar="PROBLEM",
                   help=f"the problem: a built-in name ({', '.join(BUILTIN)}), package.module:NAME, or "
                   "path/to/file.py:NAME, NAME a ctpg.System or a factory (a function taking the config's [problem] "
                   "table as keyword arguments and returning a ctpg.Problem)")
    p.add_argument("--case", help=f"a built-in problem's preset ({_builtin_help('cases')}; default: the first)")
    p.add_argument("--config", metavar="FILE", help="TOML file merged over the problem's (case's) config")
    p.add_argument("--seed", type=options.seed, help="policy initialisation seed (default: config, 0)")
    p.add_argument("--dtype", choices=["float64", "float32"], help="floating-point precision (default: float64)")
    if method:
        p.add_argument("--method", choices=list(options.METHOD_NAMES), help="gradient method (default: config; interpolating)")


def parser() -> argparse.ArgumentParser:
    from ctpg.runs.registry import BUILTIN, DEFAULT

    ap = argparse.ArgumentParser(
        prog="ctpg", description="Structured controller tuning with continuous-time policy gradients (Cho & Shin 2022)."
    )
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train the policy (Adam, then BFGS) and write a run directory")
    _common(p)
    p.add_argument("--out", metavar="DIR", help="run directory (default: runs/PROBLEM-CASE-TIMESTAMP)")
    p.add_argument("--adam-iters", type=int, metavar="N", help="Adam iterations (default: config)")
    p.add_argument("--bfgs-iters", type=int, metavar="N", help="BFGS iterations at most (default: config)")
    p.add_argument("--schedule", help=f"a built-in problem's shipped optimiser schedule ({_builtin_help('schedules')}; "
                   "default: the first, the paper's Table 2; fast: the paper's J in fewer evaluations, see docs/benchmarks.md)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out with its own config; only --adam-iters/--bfgs-iters may change (extend a finished run)")
    p.add_argument("--accept-changes", action="store_true",
                   help="with --resume: continue even though the problem changed since the run started (its plant file, "
                   "fields or the cost at the checkpoint); the change is recorded in problem.json and summary.json")
    p.add_argument("--stop-after", type=int, metavar="N", help="stop cleanly after N iterations (continue later with --resume)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true", help="skip the figures at the end (draw them later with ctpg plot RUN_DIR)")
    options.add_distributed(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="cost and gradient at one parameter vector")
    _common(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--params", metavar="FILE", help=".npy/.json parameters or a run directory (its best parameters)")
    g.add_argument("--init", choices=["policy", "glorot", "zeros"],
                   help="initial parameters instead: the policy's own (default) or all zeros")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--grad", action="store_true", help="with --json: include the gradient vector")
    p.add_argument("--repeats", type=int, default=1, metavar="N", help="time N evaluations, report the median (default 1)")
    options.add_distributed(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("simulate", help="closed-loop simulation with constant gains or a trained policy")
    _common(p, method=False)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--gains", type=options.numbers, metavar="K1,K2,...", help="constant gains, one per gain of the structure "
                   "in the structure's order (a wrong count is refused with the gains' names); a value starting with '-' is fine "
                   "(--gains -1,0,0)")
    g.add_argument("--params", metavar="FILE", help=".npy/.json parameters or a run directory")
    p.add_argument("--scenario", type=options.assignments("--scenario"), metavar="NAME=VALUE,...",
                   help="only the scenarios with these labels (an unknown label is refused with the problem's labels); "
                   "all labels: a point off the grid too")
    p.add_argument("--plant-params", type=options.assignments("--plant-params"), metavar="NAME=VALUE,...",
                   help="plant parameters in every scenario (an unknown name is refused with the plant's names; others nominal)")
    p.add_argument("--csv", metavar="FILE", help="write the time histories as CSV")
    p.add_argument("--plot", metavar="FILE", help="write a PNG (a folder of figures for several scenarios)")
    options.requirements_option(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("validate", help="Monte-Carlo validation off the training grid and under model uncertainty")
    p.add_argument("--samples", type=int, required=True, metavar="N", help="number of sampled scenarios")
    p.add_argument("--seed", type=options.seed, default=0, help="sampling seed (same seed, same scenarios; default 0)")
    options.source_options(p, "TOML: a [validation] table (ranges, peaks, ...) and, for a PROBLEM, the problem's config as "
                    "other commands take it")
    p.add_argument("--compare", nargs="+", metavar="[LABEL=]RUN_DIR", help="more controllers on the same samples: run "
                   "directories, or CONFIG.toml,PARAMS pairs "
                   "(e.g. constant=docs/results/config_constant.toml,docs/results/params_best_constant.npy)")
    p.add_argument("--label", help="the name of the controller in the report (default: the run or parameter file's name)")
    p.add_argument("--with-initial", action="store_true", help="also validate the initial (untrained) policy")
    p.add_argument("--out", metavar="DIR", help="output folder (default RUN_DIR/validation or ./validation, numbered "
                   "validation-2, ... when it holds a result); a folder that holds files is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace the earlier result in --out (or the default folder) "
                   "whole, once the new one is written")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--no-samples-csv", action="store_true",
                   help="leave out samples.csv (one row per scenario); for samples beyond what the disk holds")
    options.requirements_option(p)
    options.add_distributed(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("falsify", help="search the uncertainty model for failing and worst scenarios with the adjoint's "
                       "gradient (or nevergrad's NGOpt, CMA-ES), beside Monte-Carlo sampling at the same budget")
    p.add_argument("--budget", type=int, required=True, metavar="N", help="what each search may spend, in --budget-unit "
                   "(never exceeded)")
    p.add_argument("--budget-unit", choices=("evaluations", "forward_solves"), default="evaluations",
                   help="evaluations: a cost with or without its gradient spends one (default); forward_solves: a cost alone "
                   "spends one, a cost with its gradient what it measures on the problem")
    p.add_argument("--search", default="adjoint", metavar="NAMES", help="the searchers, comma-separated: adjoint (default), "
                   "ngopt (nevergrad), cma (CMA-ES), uniform, adjoint+ngopt (NGOpt's global phase, then adjoint ascents); "
                   "ngopt, cma and adjoint+ngopt need pip install 'ctpg[search]'")
    p.add_argument("--seed", type=options.seed, default=0, help="seed of the initial samples (default 0)")
    options.source_options(p, "TOML: a [validation] table (its ranges are the search space) and, for a PROBLEM, the problem's "
                    "config as other commands take it")
    p.add_argument("--out", metavar="DIR", help="output folder (default RUN_DIR/falsification or ./falsification, numbered "
                   "falsification-2, ... when it holds a result); a folder that holds files is refused unless --overwrite")
    p.add_argument("--overwrite", action="store_true", help="replace the earlier result in --out (or the default folder) "
                   "whole, once the new one is written")
    p.add_argument("--no-baseline", action="store_true", help="skip the Monte-Carlo search (uniform) at the same budget")
    p.add_argument("--requirement", metavar="NAME", help="search for the least robustness of this time-domain requirement "
                   "(default, when the problem has time-domain requirements: the least over all of them, each in its signal's "
                   "units; without any: the largest cost, failures first); an unknown name is refused with the problem's "
                   "time-domain requirements")
    options.requirements_option(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true", help="skip the figure")
    p.set_defaults(func=cmd_falsify)

    p = sub.add_parser("reproduce", help="train every case of a built-in problem (the paper's three) and write table.md")
    p.add_argument("problem", nargs="?", default=DEFAULT, metavar="PROBLEM", help=f"a built-in problem (default: {DEFAULT})")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/reproduce-PROBLEM)")
    p.add_argument("--cases", nargs="+", help="the cases to run (default: its reproduced cases; the missile's: the paper's three)")
    p.add_argument("--config", metavar="FILE", help="TOML file merged over every case's config (e.g. a smaller grid)")
    p.add_argument("--adam-iters", type=int, metavar="N", help="override Adam iterations (default: paper, 1000)")
    p.add_argument("--bfgs-iters", type=int, metavar="N", help="override BFGS iterations (default: paper, 1000)")
    p.add_argument("--resume", action="store_true", help="continue interrupted cases")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("plot", help="regenerate a run directory's figures")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory of ctpg train (its config.toml, history and parameters)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("analyse", help="frozen-point margins and closed-loop poles of a trained schedule at the problem's operating points")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory with config.toml and params_best.npy")
    p.add_argument("--json", action="store_true", help="print the points and the worst cases as one JSON object")
    p.add_argument("--out", metavar="DIR", help="output folder (default RUN_DIR/analysis)")
    p.add_argument("--grid", metavar="FILE", help="JSON or TOML file replacing axes of the problem's operating-point grid "
                   "(an unknown axis is refused with the problem's axes)")
    p.add_argument("--compare", nargs="+", metavar="[LABEL=]RUN_DIR",
                   help="other runs of the problem to analyse beside it (the constant case), named LABEL or by their config's case")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--gains", choices=("frozen", "scheduled"), default="frozen",
                   help="frozen (default): the gains held at each point's value, the classical frozen-point analysis; "
                        "scheduled: also linearise the schedule's dependence on the scheduling variables")
    p.set_defaults(func=cmd_analyse)

    p = sub.add_parser("export", help="write the trained schedule out: schedule.json, a NumPy schedule.py, gain tables, export.md")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory with config.toml and params_best.npy")
    p.add_argument("--out", metavar="DIR", help="output folder (default RUN_DIR/export)")
    p.add_argument("--grid", metavar="FILE", help="JSON or TOML file with the table's axes: {input name: [increasing values]}")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("bench", help="time every gradient method on the paper's ensemble")
    p.add_argument("--problem", choices=list(BUILTIN), default=DEFAULT, help=f"a built-in problem (default: {DEFAULT})")
    p.add_argument("--repeats", type=int, default=5, metavar="N", help="timed calls per method after one warm-up (default 5)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--scenarios", type=int, metavar="N", help="use only the first N scenarios (quick check)")
    p.add_argument("--methods", type=lambda v: [m for m in v.split(",") if m], metavar="NAME,...",
                   help="time only these methods (default: all, and interpolating-adaptive)")
    p.add_argument("--no-progress", action="store_true", help="no progress messages on stderr")
    p.set_defaults(func=cmd_bench)
    for sp in sub.choices.values():
        sp.set_defaults(_subparser=sp)  # reproduce_line reads the command's own options
    return ap


def _joined_values(argv: list[str]) -> list[str]:
    """``--gains -1,0,0`` as ``--gains=-1,0,0`` (argparse would read ``-1,0,0`` as an option)."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a in ("--gains", "--scenario", "--plant-params"):
            nxt = next(it, None)
            if nxt is None:
                out.append(a)
            elif nxt.startswith("-") and len(nxt) > 1 and (nxt[1].isdigit() or nxt[1] == "."):
                out.append(f"{a}={nxt}")
            else:
                out += [a, nxt]
        else:
            out.append(a)
    return out


#: What an operating-system error means to the person who named the path.
_OS_WORDS = {
    errno.EEXIST: "exists and is a file, not a folder",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "is a folder, not a file",
    errno.ENOENT: "no such file or folder",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EROFS: "the file system is read-only",
    errno.ENOSPC: "no space left on the device (the partial file was removed)",
    errno.EDQUOT: "disk quota exceeded (the partial file was removed)",
    errno.ENAMETOOLONG: "the name is too long",
}


def os_error_text(exc: OSError) -> str:
    """One line for a file fault: the path (the file meant, not its temporary stand-in) and the cause in words."""
    if exc.errno is None or exc.filename is None:
        return str(exc)
    path = Path(os.fsdecode(exc.filename))
    m = re.fullmatch(r"\.(.+)\.(?:tmp\d+|\d+\.tmp)", path.name)  # an atomic write's temporary file
    if m:
        path = path.with_name(m.group(1))
    words = _OS_WORDS.get(exc.errno, (exc.strerror or str(exc)).lower())
    return f"{path}: {words}"


def _one_line(text: str) -> str:
    """An error message on one line: control characters (a newline in a file name, say) escaped."""
    return "".join(ch if ch.isprintable() else ch.encode("unicode_escape").decode() for ch in text)


def main(argv: list[str] | None = None) -> int:
    """Run one command; its exit status (0 done, 2 refused input, 130 interrupted, 1 a lost process).

    A :class:`ctpg.errors.CtpgError` (bad input, a refused request) or a file fault prints one
    line naming the key, value or file and returns 2. Any other exception is a bug in ctpg and
    keeps its traceback.
    """
    interrupts.install()  # first, before JAX is imported: an interrupt at any moment stops the command
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # XLA's C++ logging is noisy on CPU (e.g. "algebraic simplifier")
    args = parser().parse_args(_joined_values(sys.argv[1:] if argv is None else argv))
    args.argv = list(sys.argv[1:] if argv is None else argv)
    _host_devices()
    _compilation_cache()
    who = args.command
    try:
        launch = options.launch(args) if hasattr(args, "coordinator") else None
        if launch is not None or (hasattr(args, "coordinator") and _cluster_task()):
            from ctpg.solve import distributed

            if distributed.initialize(launch):  # before any JAX computation
                distributed.route_output()
                who = f"{args.command} (process {distributed.process_index()} of {distributed.process_count()})"
        rc = int(args.func(args) or 0)
        if interrupts.pending() and rc == 0:  # the interrupt came as the command finished, and was swallowed
            print(f"ctpg {who}: interrupted (after its work was done and saved)", file=sys.stderr)
            return EXIT_INTERRUPTED
        return rc
    except CtpgError as exc:
        print(f"ctpg {who}: error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file fault: the path and the cause, no traceback
        print(f"ctpg {who}: error: {_one_line(os_error_text(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ctpg {who}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        lost = _lost_process(exc)
        if lost is None:
            raise
        print(f"ctpg {who}: error: {lost}", file=sys.stderr)
        return EXIT_LOST_PROCESS
    finally:
        interrupts.clear()  # dealt with: a later command in this process (a test's, say) starts afresh


def _cluster_task() -> bool:
    """Whether this process is one of several tasks of ``srun`` / ``mpirun`` (then the runtime starts by itself)."""
    from ctpg.solve.distributed import detected

    return detected() is not None


def _lost_process(exc: Exception) -> str | None:
    """The message for an exception that says a peer of a multi-process run was lost; None for any other."""
    if "ctpg.solve.distributed" not in sys.modules:  # no multi-process runtime was started
        return None
    return sys.modules["ctpg.solve.distributed"].failure(exc)


if __name__ == "__main__":
    sys.exit(main())
