"""``ctpg``: the command-line tool around :mod:`ctpg.experiment`.

Commands: ``train``, ``evaluate``, ``simulate`` (for the problem ``missile``),
``reproduce``, ``plot``, ``bench``. Run ``ctpg COMMAND --help`` for the options.
Errors in the input (unknown config key, bad file, bad value) print one line
naming the problem and exit with status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def _host_devices() -> None:
    """One XLA host device per core, so the ensemble is split over the cores (1.6x on 2 cores).

    Read when JAX starts its backend, so this runs before any computation. An
    ``XLA_FLAGS`` that already names a device count is left alone.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        n = max(1, os.cpu_count() or 1)
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def _config(args: argparse.Namespace) -> Any:
    from ctpg import config as cfgmod

    cfg = cfgmod.load(args.case, args.config)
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


def cmd_train(args: argparse.Namespace) -> int:
    from ctpg import experiment

    if args.resume:
        if args.out is None:
            raise ValueError("--resume needs --out RUN_DIR (the run to continue)")
        cfg = None
    else:
        cfg = _config(args)
    out = Path(args.out) if args.out else Path("runs") / f"missile-{cfg.experiment.case}-{time.strftime('%Y%m%d-%H%M%S')}"
    summ = experiment.train(cfg, out, resume=args.resume, stop_after=args.stop_after, progress=not args.no_progress)
    print(f"run directory: {out}")
    print(f"final J = {summ['final_J']:.6f}, best J = {summ['best_J']:.6f}, {summ['iterations']} iterations, "
          f"{summ['total_wall_s']:.1f} s (+{summ['compile_s']:.1f} s compile), {summ['per_iteration_s']:.3f} s/it, "
          f"{summ['iterations_with_failures']} iterations with failed scenarios")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from ctpg import experiment

    res = experiment.evaluate(_config(args), params=args.params, init=args.init, seed=args.seed)
    if args.json:
        res = {k: v for k, v in res.items() if k != "grad" or args.grad}
        _print_json(res)
    else:
        print(f"J = {res['J']:.9g}  |grad| = {res['grad_norm']:.6g}  method = {res['method']}  "
              f"params = {res['n_params']}  failed = {res['n_failed']}/{res['n_scenarios']}  "
              f"({res['wall_s']:.3f} s, compile {res['compile_s']:.1f} s)")
    return 0


def _gains(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--gains must be three numbers KA,KI,KR, got {text!r}") from None
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"--gains must be three numbers KA,KI,KR, got {text!r}")
    return vals  # type: ignore[return-value]


def cmd_simulate(args: argparse.Namespace) -> int:
    from ctpg import experiment

    res = experiment.simulate_job(_config(args), gains=args.gains, params=args.params, h0=args.h0, V0=args.V0,
                                  az_cmd=args.az_cmd, csv_path=args.csv, plot_path=args.plot)
    if args.json:
        _print_json(res)
    else:
        for s in res["per_scenario"]:
            fs = s["final_state"]
            print(f"h0={s['h0']:g} V0={s['V0']:g} az_cmd={s['az_cmd']:g}: cost={s['cost']} failed={s['failed']} "
                  f"final alpha={fs['alpha']} V={fs['V']}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from ctpg import experiment

    overrides: dict[str, dict[str, Any]] = {}
    if args.adam_iters is not None:
        overrides["adam"] = {"iterations": args.adam_iters}
    if args.bfgs_iters is not None:
        overrides["bfgs"] = {"iterations": args.bfgs_iters}
    table = experiment.reproduce(Path(args.out), cases=tuple(args.cases), overrides=overrides or None,
                                 progress=not args.no_progress, resume=args.resume, config_file=args.config)
    print(table.read_text())
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from ctpg import experiment

    for p in experiment.plot_run(Path(args.run_dir)):
        print(p)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from ctpg import bench

    return bench.main(args)


def _common(p: argparse.ArgumentParser, method: bool = True) -> None:
    from ctpg.config import CASES
    from ctpg.gradients import METHODS

    p.add_argument("problem", choices=["missile"], help="the example problem")
    p.add_argument("--case", choices=CASES, default="base", help="paper case (default: base)")
    p.add_argument("--config", metavar="FILE", help="TOML file merged over the case's config")
    p.add_argument("--seed", type=int, help="policy initialisation seed (default: config, 0)")
    p.add_argument("--dtype", choices=["float64", "float32"], help="floating-point precision (default: float64)")
    if method:
        p.add_argument("--method", choices=list(METHODS), help="gradient method (default: config; interpolating)")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ctpg", description="Structured controller tuning with continuous-time policy gradients (Cho & Shin 2022).")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train the policy (Adam, then BFGS) and write a run directory")
    _common(p)
    p.add_argument("--out", metavar="DIR", help="run directory (default: runs/missile-CASE-TIMESTAMP)")
    p.add_argument("--adam-iters", type=int, metavar="N", help="Adam iterations (default 1000)")
    p.add_argument("--bfgs-iters", type=int, metavar="N", help="BFGS iterations at most (default 1000)")
    p.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    p.add_argument("--stop-after", type=int, metavar="N", help="stop cleanly after N iterations (continue later with --resume)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="cost and gradient at one parameter vector")
    _common(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--params", metavar="FILE", help=".npy/.json parameters or a run directory (its best parameters)")
    g.add_argument("--init", choices=["glorot", "zeros"], help="initial parameters instead (default: glorot)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--grad", action="store_true", help="with --json: include the gradient vector")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("simulate", help="closed-loop simulation with fixed gains or a trained policy")
    _common(p, method=False)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--gains", type=_gains, metavar="KA,KI,KR", help="constant gains (the classical autopilot)")
    g.add_argument("--params", metavar="FILE", help=".npy/.json parameters or a run directory")
    p.add_argument("--h0", type=float, metavar="M", help="initial altitude, m (default 5000 when a scenario is named)")
    p.add_argument("--V0", type=float, metavar="M/S", help="initial speed, m/s (default 700 when a scenario is named)")
    p.add_argument("--az-cmd", type=float, metavar="A", help="acceleration command, m/s^2 (default 50 when a scenario is named)")
    p.add_argument("--csv", metavar="FILE", help="write the time histories as CSV")
    p.add_argument("--plot", metavar="FILE", help="write a PNG (a folder of figures for the whole grid)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("reproduce", help="run the paper's three cases and write table.md")
    p.add_argument("--out", default="runs/reproduce", metavar="DIR", help="output folder (default runs/reproduce)")
    p.add_argument("--cases", nargs="+", default=["base", "unscaled", "discrete"], choices=["base", "unscaled", "discrete"])
    p.add_argument("--config", metavar="FILE", help="TOML file merged over every case's config (e.g. a smaller grid)")
    p.add_argument("--adam-iters", type=int, metavar="N", help="override Adam iterations (default: paper, 1000)")
    p.add_argument("--bfgs-iters", type=int, metavar="N", help="override BFGS iterations (default: paper, 1000)")
    p.add_argument("--resume", action="store_true", help="continue interrupted cases")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("plot", help="regenerate a run directory's figures")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("bench", help="time every gradient method on the paper's ensemble")
    p.add_argument("--problem", choices=["missile"], default="missile")
    p.add_argument("--repeats", type=int, default=5, metavar="N")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--scenarios", type=int, metavar="N", help="use only the first N scenarios (quick check)")
    p.set_defaults(func=cmd_bench)
    return ap


def main(argv: list[str] | None = None) -> int:
    from ctpg.config import ConfigError
    from ctpg.ensemble import ParameterError
    from ctpg.policies import PolicyError
    from ctpg.problem import ProblemError

    args = parser().parse_args(argv)
    _host_devices()
    try:
        return int(args.func(args) or 0)
    except (ConfigError, ParameterError, PolicyError, ProblemError, FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"ctpg {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ctpg {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
