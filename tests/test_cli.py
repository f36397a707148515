"""The command-line tool end to end, on a small scenario grid (2 scenarios) to stay quick."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import trained_run
from ctpg.cli import main as cli
from ctpg.runs import rundir

SMALL = """
[problem.scenarios]
h0 = [5000.0]
V0 = [800.0]
az_cmd = [-50.0, 50.0]
[output]
checkpoint_every = 2
"""
ARTEFACTS = ["config.toml", "meta.json", "checkpoint.pkl", "params_final.npy", "params_best.npy", "params.json",
             "history.csv", "summary.json"]
FIGURES = ["learning_curve.png", "output_history.png", "input_history.png", "state_history.png",
           "gain_history.png", "gain_surfaces.png"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory, small_config):
    return trained_run(tmp_path_factory, ["missile", "--config", small_config, "--adam-iters", "4", "--bfgs-iters", "3"])


@pytest.mark.slow
def test_train_writes_every_artefact(trained):
    for name in ARTEFACTS:
        assert (trained / name).stat().st_size > 0, name
    for name in FIGURES:
        assert (trained / "figures" / name).stat().st_size > 10_000, name
    summ = json.loads((trained / "summary.json").read_text())
    for key in ("final_J", "best_J", "iterations", "total_wall_s", "per_iteration_s", "compile_s",
                "iterations_with_failures", "failed_scenarios_total"):
        assert key in summ, key
    hist = rundir.read_history(trained / "history.csv")
    assert len(hist) == summ["iterations"] >= 6 and hist[0].phase == "init"
    assert {r.phase for r in hist} == {"init", "adam", "bfgs"}
    assert summ["best_J"] <= hist[0].J
    meta = json.loads((trained / "meta.json").read_text())
    assert meta["packages"]["jax"] and "revision" in meta["git"]
    assert "[problem.scenarios]" in (trained / "config.toml").read_text()
    desc = json.loads((trained / "problem.json").read_text())
    assert (desc["n_params"], desc["n_scenarios"], desc["names"]["K"]) == (183, 2, ["K_A", "K_I", "K_R"])


@pytest.mark.slow
def test_interrupted_and_resumed_train_has_the_same_history(tmp_path, trained, small_config):
    out = tmp_path / "resumed"
    # no figures (the fixture's run has them; test_plot_regenerates_figures): the history and parameters are the point
    args = ["train", "missile", "--config", small_config, "--adam-iters", "4", "--bfgs-iters", "3", "--out", str(out), "--no-progress",
            "--no-figures"]
    assert cli.main(args + ["--stop-after", "3"]) == 0
    assert len(rundir.read_history(out / "history.csv")) == 3
    assert cli.main(["train", "missile", "--resume", "--out", str(out), "--no-progress", "--no-figures"]) == 0
    a = rundir.read_history(out / "history.csv")
    b = rundir.read_history(trained / "history.csv")
    assert [(r.phase, r.J, r.grad_norm, r.n_failed) for r in a] == [(r.phase, r.J, r.grad_norm, r.n_failed) for r in b]
    np.testing.assert_array_equal(np.load(out / "params_final.npy"), np.load(trained / "params_final.npy"))
    # a second train into the same directory is refused rather than overwriting it
    assert cli.main(args) == 2


@pytest.mark.slow
def test_evaluate_json(capsys, small_config):
    assert cli.main(["evaluate", "missile", "--config", small_config, "--seed", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("J", "grad_norm", "n_params", "n_failed", "method", "per_scenario"):
        assert key in out
    assert out["n_params"] == 183 and out["method"] == "interpolating" and out["n_failed"] == 0
    assert [(s["h0"], s["V0"], s["az_cmd"]) for s in out["per_scenario"]] == [(5000.0, 800.0, -50.0), (5000.0, 800.0, 50.0)]
    assert all(np.isfinite(s["cost"]) and not s["failed"] for s in out["per_scenario"])
    mean_cost = np.mean([s["cost"] for s in out["per_scenario"]])
    assert 0 < out["J"] - mean_cost < 0.01  # J = mean cost + R(p), R = 1e-4 ||p||^2 is small at Glorot init


@pytest.mark.slow
def test_evaluate_with_trained_params_and_other_method(capsys, trained, small_config):
    assert cli.main(["evaluate", "missile", "--config", small_config, "--params", str(trained), "--method", "direct", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    summ = json.loads((trained / "summary.json").read_text())
    assert out["method"] == "direct" and out["J"] == pytest.approx(summ["best_J"], rel=1e-9)


def test_simulate_fixed_gains_json_csv_plot(capsys, tmp_path, small_config):
    csv_path, png = tmp_path / "sim.csv", tmp_path / "sim.png"
    rc = cli.main(["simulate", "missile", "--config", small_config, "--gains", "1.0,0.05,1.0",
                   "--scenario", "h0=6000,V0=800,az_cmd=30", "--json", "--csv", str(csv_path), "--plot", str(png)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    (s,) = out["per_scenario"]
    assert (s["h0"], s["V0"], s["az_cmd"]) == (6000.0, 800.0, 30.0) and not s["failed"] and s["status"] == "ok"
    assert out["source"]["gains"] == {"K_A": 1.0, "K_I": 0.05, "K_R": 1.0}
    assert out["plant_params"] == {k: 1.0 for k in ("ca_scale", "cn_scale", "cm_scale", "wa_scale", "za_scale")}
    assert set(s["final_state"]) == {"h", "V", "alpha", "q", "theta", "delta", "delta_dot"}
    assert s["final_state"]["alpha"] < 0  # positive a_z needs negative alpha
    rows = list(csv.DictReader(open(csv_path)))
    assert len(rows) == 301 and {"t", "h", "a_z", "a_z_ref", "delta_c", "K_A", "K_I", "K_R", "status"} <= set(rows[0])
    assert rows[0]["status"] == "ok" and float(rows[5]["y.h"]) == float(rows[5]["h"])
    assert float(rows[-1]["K_A"]) == 1.0 and float(rows[-1]["a_z"]) == pytest.approx(30.0, abs=5.0)
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_simulate_all_scenarios_with_params(capsys, trained, small_config):
    assert cli.main(["simulate", "missile", "--config", small_config, "--params", str(trained / "params_best.npy"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_scenarios"] == 2 and all(np.isfinite(s["cost"]) for s in out["per_scenario"])


@pytest.mark.slow
def test_plot_regenerates_figures(trained, capsys):
    for name in FIGURES:
        (trained / "figures" / name).unlink()
    assert cli.main(["plot", str(trained)]) == 0
    assert all((trained / "figures" / n).exists() for n in FIGURES)


@pytest.mark.slow
def test_reproduce_writes_the_table(tmp_path, trained, small_config, capsys):
    """The base case is the module's finished run (the same config), which reproduce takes as done in an
    earlier call rather than training it again; the other two cases are trained here."""
    import shutil

    shutil.copytree(trained, tmp_path / "base")
    before = (tmp_path / "base" / "history.csv").read_text()
    rc = cli.main(["reproduce", "--out", str(tmp_path), "--config", small_config, "--adam-iters", "1", "--bfgs-iters", "1",
                   "--no-progress"])
    assert rc == 0
    table = (tmp_path / "table.md").read_text()
    for text in ("1.993292", "0.866841", "1.744865", "4.756", "10.137", "final cost J*", "time per iteration"):
        assert text in table
    assert (tmp_path / "base" / "history.csv").read_text() == before  # not trained again
    row = next(line for line in table.splitlines() if line.startswith("| number of iterations |"))
    assert row.count("8 (4 Adam + 3 BFGS + init)") == 1 and "3 (1 Adam + 1 BFGS + init)" in row, row  # discrete: the caps given
    for case in ("unscaled", "discrete"):
        assert json.loads((tmp_path / case / "summary.json").read_text())["finished"], case
    assert (tmp_path / "learning_curves.png").stat().st_size > 10_000
    assert (tmp_path / "base_gain_surfaces.png").exists()
    # the paper's three cases only, not the baselines and other structures shipped beside them
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["base", "discrete", "unscaled"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["evaluate", "missile", "--config", "/nonexistent.toml"], "config file not found"),
        (["simulate", "missile", "--gains", "1,2,3", "--scenario", "h0=5500"], "no scenario has {'h0': 5500.0}: h0 in"),
        (["simulate", "missile", "--gains", "1,2,3", "--scenario", "mass=1"], "unknown scenario label(s) ['mass']"),
        (["simulate", "missile", "--gains", "1,2"], "--gains: the problem has 3 gains (K_A, K_I, K_R), got 2 numbers"),
        (["simulate", "missile", "--gains", "1,2,3", "--plant-params", "cl_scale=1"], "unknown --plant-params name(s) ['cl_scale']"),
        (["simulate", "missile", "--gains", "1,2,3", "--plant-params", "ca_scale=-1"], "--plant-params ca_scale: must be > 0, got -1"),
        (["simulate", "missile", "--gains", "1,2,3", "--plant-params", "ca_scale=nan"], "--plant-params ca_scale: must be finite"),
        (["train", "rocket"], "neither a built-in problem"),
        (["evaluate", "missile", "--case", "fancy"], "unknown case 'fancy' of missile"),
        (["evaluate", "missile", "--params", "/nonexistent.npy"], "parameter file not found"),
        (["train", "missile", "--resume"], "--resume needs --out"),
        (["validate", "pendulum", "--gains", "1,2", "--samples", "2"], "error: --gains: the problem has 3 gains (K_P, K_I, K_D), got 2"),
        (["falsify", "pendulum", "--gains", "1,2", "--budget", "2"], "error: --gains: the problem has 3 gains (K_P, K_I, K_D), got 2"),
    ],
)
def test_bad_input_gives_one_line_and_status_2(capsys, argv, message):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_bad_gains_rejected_by_the_parser(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["simulate", "missile", "--gains", "1,x"])
    assert exc.value.code == 2 and "--gains must be numbers separated by commas" in capsys.readouterr().err


@pytest.mark.slow
def test_simulate_with_plant_parameters_and_negative_gains(capsys, small_config):
    """--plant-params changes the plant (unnamed factors stay 1); --gains -1,... is a value, not an option."""
    base = ["simulate", "missile", "--config", small_config, "--json"]
    assert cli.main(base + ["--gains", "1.2,0.05,0.6"]) == 0
    nominal = json.loads(capsys.readouterr().out)
    assert cli.main(base + ["--gains", "1.2,0.05,0.6", "--plant-params", "ca_scale=1.2,cn_scale=0.9"]) == 0
    scaled = json.loads(capsys.readouterr().out)
    assert scaled["plant_params"] == {"ca_scale": 1.2, "cn_scale": 0.9, "cm_scale": 1.0, "wa_scale": 1.0, "za_scale": 1.0}
    assert [s["az_cmd"] for s in scaled["per_scenario"]] == [-50.0, 50.0]
    for a, b in zip(nominal["per_scenario"], scaled["per_scenario"]):
        assert abs(a["cost"] - b["cost"]) > 1e-3 * a["cost"]  # a weaker normal force tracks differently
    assert cli.main(base + ["--gains", "-1,0,0"]) == 0
    neg = json.loads(capsys.readouterr().out)
    assert neg["source"]["gains"] == {"K_A": -1.0, "K_I": 0.0, "K_R": 0.0}


@pytest.mark.slow
def test_console_script_is_installed():
    res = subprocess.run([sys.executable, "-m", "ctpg.cli.main", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "train" in res.stdout and "reproduce" in res.stdout


def test_help_lists_every_built_in_problem_case_and_schedule(capsys):
    """The --case/--schedule help comes from config.BUILTIN, so a new case cannot be left out."""
    from ctpg.runs.config import BUILTIN

    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name, b in BUILTIN.items():
        assert f"{name}: {', '.join(b.cases)}" in text
        if b.schedules:
            assert f"{name}: {', '.join(b.schedules)}" in text


@pytest.mark.slow
def test_train_with_a_schedule_and_a_target(tmp_path, capsys, small_config):
    """``--schedule fast`` takes the shipped schedule (recorded in config.toml); a target already
    met at the initial point ends the run there, with the evaluations to it in summary.json."""
    cfg = tmp_path / "target.toml"
    cfg.write_text(open(small_config).read() + "[training]\ntarget_J = 1e9\n")
    out = tmp_path / "fast"
    assert cli.main(["train", "missile", "--schedule", "fast", "--config", str(cfg), "--out", str(out), "--no-progress",
                     "--no-figures"]) == 0
    summ = json.loads((out / "summary.json").read_text())
    assert (summ["schedule"], summ["target_J"], summ["evaluations_to_target"]) == ("fast", 1e9, 1)
    assert summ["stop_reasons"] == ["init: target J reached"] and summ["finished"] and summ["iterations"] == 1
    assert "target J = 1000000000.000000: reached after 1 evaluations" in capsys.readouterr().out
    recorded = (out / "config.toml").read_text()
    assert 'schedule = "fast"' in recorded and "rescale = true" in recorded
    assert cli.main(["train", "missile", "--resume", "--schedule", "paper", "--out", str(out), "--no-progress"]) == 2
    assert "--schedule paper (the run has 'fast')" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    (["simulate", "pendulum", "--gains", "nan,1,0.5"], "argument --gains: --gains must be finite numbers, got 'nan,1,0.5'"),
    (["simulate", "pendulum", "--gains", "1,inf,0.5"], "--gains must be finite numbers"),
    (["train", "pendulum", "--seed", "-1"], "argument --seed: must be a non-negative integer, got '-1'"),
    (["validate", "pendulum", "--samples", "3", "--seed", "x"], "argument --seed: must be a non-negative integer, got 'x'"),
])
def test_bad_numbers_on_the_command_line_are_named(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.parametrize(("cmd", "text"), [("plot", "a run directory of ctpg train"), ("analyse", "a run directory with"),
                                           ("export", "a run directory with"), ("bench", "timed calls per method")])
def test_the_arguments_of_every_command_have_help(capsys, cmd, text):
    with pytest.raises(SystemExit):
        cli.main([cmd, "--help"])
    assert text in capsys.readouterr().out


def test_every_refused_input_is_a_ctpg_error_and_a_bug_keeps_its_traceback(monkeypatch, tmp_path, capsys):
    """The tool prints a :class:`ctpg.errors.CtpgError` as one line with exit status 2; any other exception
    (here a ``ValueError`` from inside a job, as a bug would raise) is not mistaken for the user's and propagates."""
    from ctpg import errors
    from ctpg.cli import jobs

    assert all(issubclass(getattr(errors, n), errors.CtpgError) for n in errors.__all__)
    monkeypatch.setattr(jobs, "plot_run", lambda out: (_ for _ in ()).throw(errors.FigureError("no curves given")))
    assert cli.main(["plot", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == "ctpg plot: error: no curves given"
    monkeypatch.setattr(jobs, "plot_run", lambda out: (_ for _ in ()).throw(ValueError("an internal inconsistency")))
    with pytest.raises(ValueError, match="an internal inconsistency"):
        cli.main(["plot", str(tmp_path)])


def test_the_parsers_method_names_are_the_configs():
    from ctpg.cli import options
    from ctpg.runs import config

    assert options.METHOD_NAMES == config.METHOD_NAMES


def test_refused_input_leaves_the_filesystem_as_it_was(tmp_path, capsys, monkeypatch):
    """A bad search space or mining range is refused before any folder or file is made (falsify and validate
    into their default ./falsification and ./validation, train into --out)."""
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text("[validation.ranges]\nlenght = [0.0, 1.0]\n")
    for argv in (["falsify", "pendulum", "--gains", "5,0.5,1", "--budget", "4", "--config", str(bad), "--no-progress"],
                 ["validate", "pendulum", "--gains", "5,0.5,1", "--samples", "4", "--config", str(bad), "--no-progress"]):
        assert cli.main(argv) == 2
        assert "validation.ranges: unknown name 'lenght'" in capsys.readouterr().err
    mining = tmp_path / "mining.toml"
    mining.write_text("[mining]\nranges = { lenght = [0.0, 1.0] }\n")
    assert cli.main(["train", "pendulum", "--config", str(mining), "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    assert "mining.ranges: unknown name 'lenght'" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml", "mining.toml"]


def test_analyse_takes_no_progress():
    args = cli.parser().parse_args(["analyse", "runs/x", "--no-progress"])
    assert args.no_progress and args.command == "analyse"


def test_a_run_that_misses_a_hard_requirement_says_so_and_exits_3(tmp_path, capsys, monkeypatch):
    """The last lines name the requirement, its violating points and its largest constraint value; exit status 3
    tells a script this run from one that met its requirements (0) or was interrupted (130)."""
    from ctpg.cli import jobs

    summary = {"final_J": 0.057463, "best_J": 0.057463, "iterations": 12, "total_wall_s": 1.0, "compile_s": 1.0,
               "per_iteration_s": 0.1, "iterations_with_failures": 0, "function_evaluations": 20, "interrupted": False,
               "stopped_at_iteration": 11,
               "requirements": {"margins": {"hard": True, "points": 45, "worst": 391.2, "violations": 9, "met": False},
                                "soft_poles": {"hard": False, "points": 45, "worst": 0.5, "violations": 3, "met": False}}}
    monkeypatch.setattr(jobs, "train", lambda *a, **k: summary)
    assert cli.main(["train", "pendulum", "--out", str(tmp_path / "r"), "--no-progress"]) == cli.EXIT_REQUIREMENT_UNMET == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == ("hard requirement margins NOT met: 9 of 45 points violate it (largest constraint value 391.2; "
                       "<= 0 meets it); exit status 3")
    assert not any("soft_poles" in line for line in err)  # a soft requirement is a penalty, not a promise
    summary["requirements"]["margins"].update(violations=0, met=True, worst=-0.5)
    assert cli.main(["train", "pendulum", "--out", str(tmp_path / "r"), "--no-progress"]) == 0


SIGNOFF = {"falsify": ["--budget", "4", "--no-baseline"], "validate": ["--samples", "3"]}
RESULT = {"falsify": "falsification.json", "validate": "summary.json"}


@pytest.mark.slow
@pytest.mark.parametrize("command", ["falsify", "validate"])
def test_a_second_sign_off_run_never_replaces_or_mixes_with_the_first(tmp_path, capsys, monkeypatch, command):
    """Without --out a second run goes to a fresh numbered folder (before: it overwrote the first silently); an --out
    that holds a result is refused unless --overwrite, which replaces it whole (the first run's parameter file, which
    the second does not write, is gone), and only a folder of the command's own outputs; each run prints where it wrote."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.toml").write_text("[solver]\nt_final = 0.5\n")
    base = [command, "pendulum", "--config", "c.toml", *SIGNOFF[command], "--no-progress", "--no-figures"]
    default = "falsification" if command == "falsify" else "validation"

    def seed_of(folder):
        data = json.loads((folder / RESULT[command]).read_text())
        return data["searches"][0]["seed"] if command == "falsify" else data["seed"]

    def run(*extra):
        rc = cli.main([*base, *extra])
        out, err = capsys.readouterr()
        return rc, out, err

    rc, out, _ = run("--seed", "1")  # the initial policy: its parameters are written beside the report
    assert rc == 0 and out.splitlines()[-1] == f"outputs: {default}"
    first = {p.name: p.read_bytes() for p in (tmp_path / default).iterdir()}
    assert "params_initial.npy" in first and RESULT[command] in first
    rc, out, _ = run("--seed", "2", "--gains", "5,0.5,1")
    assert rc == 0 and out.splitlines()[-1] == f"outputs: {default}-2"
    assert {p.name: p.read_bytes() for p in (tmp_path / default).iterdir()} == first  # kept as it was
    assert seed_of(tmp_path / default) == 1 and seed_of(tmp_path / f"{default}-2") == 2
    rc, _, err = run("--seed", "3", "--gains", "5,0.5,1", "--out", default)
    assert rc == 2 and err.count("\n") == 1 and f"--out {default}: holds an earlier result" in err and "--overwrite" in err
    assert {p.name: p.read_bytes() for p in (tmp_path / default).iterdir()} == first
    (tmp_path / default / "notes.txt").write_text("mine")
    rc, _, err = run("--seed", "3", "--gains", "5,0.5,1", "--out", default, "--overwrite")
    assert rc == 2 and "does not write (notes.txt), so it is not replaced" in err
    (tmp_path / default / "notes.txt").unlink()
    rc, out, _ = run("--seed", "3", "--gains", "5,0.5,1", "--out", default, "--overwrite")
    assert rc == 0 and out.splitlines()[-1] == f"outputs: {default}"
    now = {p.name for p in (tmp_path / default).iterdir()}
    assert "params_initial.npy" not in now and RESULT[command] in now  # replaced whole, not mixed
    assert seed_of(tmp_path / default) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["c.toml", default, f"{default}-2"])  # no staging left


def _line(text, lead):
    """The command a report records after ``lead`` (in backquotes or a fenced block), as argv for cli.main."""
    import shlex

    rest = text.split(lead, 1)[1].strip()
    rest = rest[3:].split("```", 1)[0] if rest.startswith("```") else rest[1:].split("`", 1)[0]
    argv = shlex.split(rest)
    assert argv[0] == "ctpg", rest
    return argv[1:]


@pytest.mark.slow
@pytest.mark.parametrize("command", ["falsify", "validate"])
def test_the_regenerate_line_of_validate_and_falsify_gives_the_same_numbers(tmp_path, capsys, monkeypatch, command):
    """The line in report.md names the config, gains, seed and sample count or budget, and not the --out the run
    wrote into (a rerun there would be refused): run as it is, it writes a fresh folder with the same numbers."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.toml").write_text("[solver]\nt_final = 0.5\n[validation.ranges]\ntheta0 = [-0.4, 0.4]\ntheta_ref = [0.5, 1.0]\n")
    sizes = ["--budget", "5", "--no-baseline"] if command == "falsify" else ["--samples", "4"]
    assert cli.main([command, "pendulum", "--config", "c.toml", "--gains", "4,0.5,1", *sizes, "--seed", "7", "--out", "first",
                     "--no-progress", "--no-figures", "--json"]) == 0
    capsys.readouterr()
    argv = _line((tmp_path / "first" / "report.md").read_text(), "Regenerate with:" if command == "falsify" else "Regenerate:")
    for option in ("--config", "--gains", "--seed", sizes[0]):
        assert option in argv, argv
    assert "--out" not in argv and "--json" not in argv
    assert cli.main(argv) == 0
    out = capsys.readouterr().out.splitlines()[-1]
    again = tmp_path / out.removeprefix("outputs: ")
    name = "falsification.json" if command == "falsify" else "summary.json"
    a, b = (json.loads((d / name).read_text()) for d in (tmp_path / "first", again))
    if command == "falsify":
        assert [r["trace"] for r in a["searches"]] == [r["trace"] for r in b["searches"]]
        assert [[w["values"] for w in r["worst"]] for r in a["searches"]] == [[w["values"] for w in r["worst"]] for r in b["searches"]]
    else:
        assert (a["n"], a["seed"], a["failure_rate"], a["metrics"]) == (b["n"], b["seed"], b["failure_rate"], b["metrics"])
        assert [w["cost"] for w in a["worst"]] == [w["cost"] for w in b["worst"]]


@pytest.mark.slow
def test_analyse_and_export_record_the_grid_and_folder_they_were_made_with(tmp_path, capsys):
    """`ctpg analyse RUN --grid G --out O` wrote "Made with `ctpg analyse RUN`", which analyses the problem's whole
    grid into RUN/analysis; the line now names --grid and --out, and run again gives the same margins. The same
    for `ctpg export`'s --out (the wing-rock loop: its trim is quick)."""
    import jax

    from ctpg.runs import config as cfgmod
    from ctpg.runs.rundir import save_params

    jax.config.update("jax_enable_x64", True)
    run = tmp_path / "run"
    run.mkdir()
    cfg = cfgmod.load("wing_rock")
    (run / "config.toml").write_text(cfgmod.to_toml(cfg))
    prob = cfgmod.build_problem(cfg)
    p = np.asarray(prob.p0) + 0.1 * np.random.default_rng(0).standard_normal(prob.n_params)
    save_params(run, p, p, [])
    (run / "history.csv").write_text("")
    grid = tmp_path / "g.json"
    grid.write_text(json.dumps({"phi_ref_deg": [5.0, 20.0], "scale": [1.0], "t_over_T": [0.5]}))
    out = tmp_path / "a"
    assert cli.main(["analyse", str(run), "--grid", str(grid), "--out", str(out), "--no-progress", "--json"]) == 0
    capsys.readouterr()
    argv = _line((out / "report.md").read_text(), "Made with ")
    assert argv[argv.index("--grid") + 1] == str(grid) and argv[argv.index("--out") + 1] == str(out)
    first = json.loads((out / "analysis.json").read_text())
    (out / "analysis.json").unlink()
    assert cli.main([*argv, "--no-progress", "--json"]) == 0
    capsys.readouterr()
    again = json.loads((out / "analysis.json").read_text())
    assert [(q["phi_ref_deg"], q["scale"]) for q in first["points"]] == [(5.0, 1.0), (20.0, 1.0)]  # the grid, not the default
    for data in (first, again):
        for case in data["cases"].values():
            case.pop("timing_s")
    assert first["points"] == again["points"] and first["cases"] == again["cases"]
    egrid = tmp_path / "e.json"
    egrid.write_text(json.dumps({"t_over_T": [0.0, 0.5, 1.0]}))
    eout = tmp_path / "e"
    assert cli.main(["export", str(run), "--grid", str(egrid), "--out", str(eout)]) == 0
    capsys.readouterr()
    argv = _line((eout / "export.md").read_text(), "Made with ")
    assert argv[argv.index("--grid") + 1] == str(egrid) and argv[argv.index("--out") + 1] == str(eout)
    table = (eout / "table.json").read_text()
    (eout / "table.json").unlink()
    assert cli.main(argv) == 0
    capsys.readouterr()
    assert (eout / "table.json").read_text() == table and '"t_over_T"' in table


def test_the_output_folder_of_a_sign_off_command_is_chosen_by_looking_only(tmp_path, monkeypatch):
    """jobs.output_folder (no JAX): numbered defaults, refusals by name, a staging folder beside the one replaced;
    nothing is made until make()."""
    from ctpg.cli import jobs
    from ctpg.errors import UsageError

    monkeypatch.chdir(tmp_path)
    run = tmp_path / "run"
    (run / "falsification").mkdir(parents=True)
    (run / "falsification-2").mkdir()  # empty: usable
    assert jobs.output_folder("falsify", None, run / "falsification").path == run / "falsification"
    (run / "falsification" / "report.md").write_text("")
    assert jobs.output_folder("falsify", None, run / "falsification").path == run / "falsification-2"
    (run / "falsification-2" / "worst.csv").write_text("")
    f = jobs.output_folder("falsify", None, run / "falsification")
    assert f.path == run / "falsification-3" and f.staging is None and not f.path.exists()
    f = jobs.output_folder("falsify", None, run / "falsification", overwrite=True)  # the default itself, replaced
    assert (f.path, f.staging.parent, f.staging.name.startswith(".falsification.new-")) == (run / "falsification", run, True)
    with pytest.raises(UsageError, match=r"--out run/falsification: holds an earlier result \(report.md\)"):
        jobs.output_folder("falsify", "run/./falsification", run / "x")
    with pytest.raises(UsageError, match=r"ctpg validate does not write \(falsification, falsification-2\), so it is not"):
        jobs.output_folder("validate", str(run), run / "x", overwrite=True)
    (tmp_path / "report.md").write_text("")
    (tmp_path / "run").rename(tmp_path / "params_x.npy")  # the working folder holding only the command's names
    with pytest.raises(UsageError, match="that is the working folder"):
        jobs.output_folder("falsify", ".", tmp_path / "x", overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["params_x.npy", "report.md"]


@pytest.mark.parametrize("command", ["validate", "falsify"])
def test_the_requirements_file_of_validate_and_falsify_is_checked_before_any_work(tmp_path, capsys, command):
    """--requirements FILE: its --help says it replaces the config's time-domain requirements (issue #33); a bad file,
    table or signal name is one line naming the file and key, exit 2, and no output folder."""
    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--requirements FILE" in text and "REPLACE the time-domain requirements of the run's (or problem's) config" in text
    out = tmp_path / "o"
    size = ["--samples", "2"] if command == "validate" else ["--budget", "2"]
    base = [command, "pendulum", "--gains", "5,0.5,1", *size, "--out", str(out), "--no-progress"]
    bad = tmp_path / "bad.toml"
    for body, message in [('[[requirements]]\nkind = "overshoot"\nsignal = "thetta"\nmax_fraction = 0.1\n',
                           "requirements[0].signal: unknown signal 'thetta'"),
                          ('[[requirements]]\nkind = "overshoot"\nsignal = "theta"\n',
                           "requirements[0].max_fraction: an overshoot requirement needs max_fraction"),
                          ("[validation]\nchunk = 2\n", "a requirements file holds only [[requirements]] tables")]:
        bad.write_text(body)
        assert cli.main([*base, "--requirements", str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and str(bad) in err and message in err, err
    assert cli.main([*base, "--requirements", str(tmp_path / "none.toml")]) == 2
    assert "none.toml" in capsys.readouterr().err
    assert not out.exists()
