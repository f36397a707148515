"""ctpg.tune and ctpg.load_run, and a user's own plant through the command-line tool.

The user problem is examples/template_problem.py (a mass-spring-damper with a scheduled
PI law and two plant parameters), trained from its factory path with a small config.
"""

import json
from pathlib import Path

import numpy as np
import pytest

import ctpg
from conftest import trained_run
from ctpg.cli import main as cli
from ctpg.runs import rundir
from ctpg.systems.pendulum import pendulum_problem

TEMPLATE = Path(__file__).resolve().parent.parent / "examples" / "template_problem.py"
SPEC = f"{TEMPLATE}:make_problem"
SMALL = """
[problem]
setpoints = [1.0]
x0 = [0.0, -0.5]
mass_scale = [0.8, 1.25]
hidden = 4
[adam]
iterations = 4
[bfgs]
iterations = 3
[output]
checkpoint_every = 2
"""


@pytest.fixture(scope="module")
def user_run(tmp_path_factory, small_config):
    return trained_run(tmp_path_factory, [SPEC, "--config", small_config])


@pytest.mark.slow
def test_user_problem_trains_from_its_factory_path(user_run):
    summ = json.loads((user_run / "summary.json").read_text())
    assert summ["iterations"] == 8 and summ["finished"] and summ["problem"] == SPEC and summ["case"] == ""
    hist = rundir.read_history(user_run / "history.csv")
    assert [r.phase for r in hist] == ["init"] + ["adam"] * 4 + ["bfgs"] * 3
    assert summ["best_J"] < hist[0].J
    desc = json.loads((user_run / "problem.json").read_text())
    assert desc["plant"] == "MassSpringDamper" and desc["n_scenarios"] == 4
    assert desc["plant_parameters"] == {"mass_scale": 1.0, "damping_scale": 1.0}
    assert desc["scenario_labels"]["mass_scale"] == [0.8, 1.25]
    assert desc["names"]["u"] == ["force"] and desc["method"]["name"] == "interpolating"
    for name in ("learning_curve", "output_history", "input_history", "state_history", "gain_history", "gain_surfaces"):
        assert (user_run / "figures" / f"{name}.png").stat().st_size > 10_000


@pytest.mark.slow
def test_user_problem_resumes_with_an_identical_history(tmp_path, user_run, small_config):
    out = tmp_path / "resumed"
    # no figures (user_run's are checked above): the resumed history and parameters are the point
    assert cli.main(["train", SPEC, "--config", small_config, "--out", str(out), "--no-progress", "--no-figures",
                     "--stop-after", "6"]) == 0
    assert len(rundir.read_history(out / "history.csv")) == 6  # stopped inside the BFGS phase
    assert cli.main(["train", SPEC, "--resume", "--out", str(out), "--no-progress", "--no-figures"]) == 0
    a, b = rundir.read_history(out / "history.csv"), rundir.read_history(user_run / "history.csv")
    assert [(r.phase, r.J, r.grad_norm, r.n_failed) for r in a] == [(r.phase, r.J, r.grad_norm, r.n_failed) for r in b]
    np.testing.assert_array_equal(np.load(out / "params_best.npy"), np.load(user_run / "params_best.npy"))


@pytest.mark.slow
def test_user_problem_evaluates_simulates_and_plots(capsys, user_run, small_config, tmp_path):
    assert cli.main(["evaluate", SPEC, "--config", small_config, "--params", str(user_run), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    summ = json.loads((user_run / "summary.json").read_text())
    assert ev["J"] == pytest.approx(summ["best_J"], rel=1e-12) and ev["n_scenarios"] == 4
    assert [(s["x0"], s["mass_scale"]) for s in ev["per_scenario"]] == [(0.0, 0.8), (0.0, 1.25), (-0.5, 0.8), (-0.5, 1.25)]
    csv_path = tmp_path / "sim.csv"
    assert cli.main(["simulate", SPEC, "--config", small_config, "--params", str(user_run), "--scenario", "x0=-0.5",
                     "--plant-params", "damping_scale=2", "--csv", str(csv_path), "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["n_scenarios"] == 2 and sim["plant_params"] == {"mass_scale": 0.8, "damping_scale": 2.0}
    assert set(sim["per_scenario"][0]["final_state"]) == {"position", "velocity"}
    head = csv_path.read_text().splitlines()[0].split(",")
    assert head[:4] == ["scenario", "x0", "setpoint", "mass_scale"] and {"position", "force", "K_P", "y.position"} <= set(head)
    assert len(set(head)) == len(head) and "r.setpoint" in head  # the reference beside the label of the same name
    plot = tmp_path / "several.png"  # several scenarios: several figures beside the name given, no folder named several.png
    assert cli.main(["simulate", SPEC, "--config", small_config, "--params", str(user_run), "--scenario", "x0=-0.5",
                     "--plot", str(plot)]) == 0
    assert not plot.exists() and (tmp_path / "several_output_history.png").is_file()
    (user_run / "figures" / "gain_history.png").unlink()
    assert cli.main(["plot", str(user_run)]) == 0
    assert (user_run / "figures" / "gain_history.png").exists()


@pytest.mark.slow
def test_evaluate_params_run_dir_uses_the_runs_config_or_refuses_the_mix(user_run, small_config, tmp_path, capsys):
    best = json.loads((user_run / "summary.json").read_text())["best_J"]
    assert cli.main(["evaluate", SPEC, "--params", str(user_run), "--json"]) == 0  # no --config: the run's own
    assert json.loads(capsys.readouterr().out)["J"] == pytest.approx(best, rel=1e-12)
    other = tmp_path / "other.toml"
    other.write_text(Path(small_config).read_text().replace("setpoints = [1.0]", "setpoints = [0.5]"))
    assert cli.main(["evaluate", SPEC, "--config", str(other), "--params", str(user_run)]) == 2
    err = capsys.readouterr().err
    assert "problem.setpoints: [1.0] in" in err and "[0.5] here" in err and "params_best.npy" in err
    assert cli.main(["evaluate", "pendulum", "--params", str(user_run)]) == 2
    assert f"that run trained {SPEC}, not pendulum" in capsys.readouterr().err


def test_load_run_needs_no_history(user_run, tmp_path):
    """A run directory of a config and parameters alone (as examples/run_dir_from_params.py writes) loads, with no history."""
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("config.toml", "params_best.npy", "params_final.npy"):
        (bare / name).write_bytes((user_run / name).read_bytes())
    run = ctpg.load_run(bare)
    assert run.history == [] and run.problem is not None
    np.testing.assert_array_equal(run.params_best, np.load(user_run / "params_best.npy"))


def test_a_failing_factory_leaves_no_run_directory(tmp_path, capsys):
    bad = tmp_path / "bad.py"
    bad.write_text("def make_problem():\n    raise ValueError('the plant file has a typo')\n")
    out = tmp_path / "runs" / "never"
    assert cli.main(["train", f"{bad}:make_problem", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "the plant file has a typo" in err and f"(at {bad}:2)" in err and not out.exists()  # the user's file and line
    bad = tmp_path / "bad2.py"
    bad.write_text("import ctpg\n\ndef make_problem():\n    return ctpg.Problem(plant=None)\n")  # a TypeError inside ctpg's call
    assert cli.main(["train", f"{bad}:make_problem", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "TypeError" in err and f"(at {bad}:4)" in err


def test_load_run_round_trip(user_run):
    run = ctpg.load_run(user_run)
    summ = json.loads((user_run / "summary.json").read_text())
    assert run.problem is not None and run.problem.n_params == run.params_best.size
    assert run.summary == summ and len(run.history) == summ["iterations"]
    np.testing.assert_array_equal(run.params_best, np.load(user_run / "params_best.npy"))
    J = ctpg.Ensemble(run.problem).cost(run.params_best).J
    assert float(J) == pytest.approx(summ["best_J"], rel=1e-12)
    K = run.policy(np.array([0.2, 0.1]))
    assert K.shape == (3,) and 0.1 < float(K[0]) < 20.0  # inside the gain bounds
    with pytest.raises(ctpg.RunError, match="not a finished or stopped run directory"):
        ctpg.load_run(user_run / "figures")


@pytest.fixture(scope="module")
def tiny():
    return pendulum_problem(theta0=(0.0,), theta_ref=(0.3, 1.0), T=0.5, rtol=1e-3, atol=1e-6)


@pytest.mark.slow
def test_tune_in_python_with_resume(tmp_path, tiny):
    phases = (ctpg.Adam(iterations=3), ctpg.BFGS(iterations=2))
    full = ctpg.tune(tiny, phases=phases)
    assert len(full.history) == 6 and full.state.done and not full.interrupted

    d = tmp_path / "run"
    part = ctpg.train(tiny, d, phases=phases, progress=False, figures=False, checkpoint_every=1,
                     callback=lambda rec, st: st.iteration >= 3, log=lambda s: None)
    assert len(part.history) == 3 and not part.state.done
    with pytest.raises(ctpg.RunError, match="already holds a run"):
        ctpg.train(tiny, d, phases=phases, progress=False, log=lambda s: None)
    rest = ctpg.train(tiny, d, phases=phases, resume=True, progress=False, figures=False, log=lambda s: None)
    assert [r.J for r in rest.history] == [r.J for r in full.history]
    run = ctpg.load_run(d, problem=tiny)
    np.testing.assert_array_equal(run.params_final, full.params_final)
    assert run.description["n_params"] == tiny.n_params and run.config is None
    assert ctpg.load_run(d).problem is None  # made from Python: no config to rebuild it from
    with pytest.raises(ctpg.RunError, match="problem is not known"):
        _ = ctpg.load_run(d).policy


@pytest.mark.slow
def test_tune_refuses_a_checkpoint_of_another_problem(tmp_path, tiny):
    d = tmp_path / "run"
    ctpg.train(tiny, d, phases=(ctpg.Adam(iterations=1),), progress=False, figures=False, log=lambda s: None)
    other = pendulum_problem(theta0=(0.0, 0.5), theta_ref=(0.3, 1.0), T=0.5, rtol=1e-3, atol=1e-6)
    with pytest.raises(ctpg.RunError, match="n_scenarios = 2 there, 4 here"):
        ctpg.train(other, d, phases=(ctpg.Adam(iterations=2),), resume=True, progress=False, log=lambda s: None)
    with pytest.raises(ctpg.RunError, match="no usable checkpoint|no checkpoint"):
        ctpg.train(tiny, tmp_path / "empty", resume=True, progress=False, log=lambda s: None)
    with pytest.raises(ctpg.errors.UsageError, match="checkpoint_every: must be in 1..50"):
        ctpg.train(tiny, tmp_path / "never", checkpoint_every=0, progress=False)
    assert not (tmp_path / "never").exists()  # refused before the folder is made


@pytest.mark.slow
def test_tune_with_a_target_records_evaluations_and_time_to_it(tmp_path, tiny):
    phases = (ctpg.Adam(iterations=3), ctpg.BFGS(iterations=2))
    full = ctpg.tune(tiny, phases=phases)
    target = full.history[2].J
    d = tmp_path / "target"
    res = ctpg.train(tiny, d, phases=phases, progress=False, figures=False, log=lambda s: None, target_J=target)
    summ = json.loads((d / "summary.json").read_text())
    hit = full.history[2]
    assert len(res.history) == 3 and summ["stop_reasons"] == ["adam: target J reached"] and summ["finished"]
    assert summ["target_J"] == target and summ["evaluations_to_target"] == hit.evaluations == summ["function_evaluations"]
    assert summ["time_to_target_s"] == res.history[-1].wall_s
    rows = (d / "history.csv").read_text().splitlines()
    assert rows[0].split(",")[-1] == "evaluations" and [int(r.split(",")[-1]) for r in rows[1:]] == [1, 2, 3]


@pytest.mark.slow
def test_resume_refuses_a_changed_plant_file_and_accepts_it_on_request(tmp_path, capsys):
    """The issue's fault: the plant file of a run edited (mass 1 -> 5) between stop and resume."""
    import sys

    plant = tmp_path / "plant.py"
    plant.write_text(TEMPLATE.read_text())
    cfg = tmp_path / "c.toml"
    cfg.write_text("[problem]\nsetpoints = [1.0]\nx0 = [0.0]\nhidden = 2\n[adam]\niterations = 4\n[bfgs]\niterations = 0\n")
    out, spec = tmp_path / "run", f"{plant}:make_problem"
    assert cli.main(["train", spec, "--config", str(cfg), "--out", str(out), "--no-progress", "--no-figures", "--stop-after", "3"]) == 0
    old_best = json.loads((out / "summary.json").read_text())["best_J"]
    plant.write_text(plant.read_text().replace("mass: float = 1.0", "mass: float = 5.0"))
    for name in [m for m in sys.modules if m.startswith("ctpg_user_problem_")]:
        del sys.modules[name]  # as a new process would, read the edited file
    capsys.readouterr()
    assert cli.main(["train", spec, "--resume", "--out", str(out), "--no-progress", "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "plant_fields.mass: 1.0 there, 5.0 here" in err and f"{plant}: the file changed since the run started" in err
    assert "--accept-changes" in err and len(rundir.read_history(out / "history.csv")) == 3  # nothing ran
    assert cli.main(["train", spec, "--resume", "--out", str(out), "--no-progress", "--no-figures", "--accept-changes"]) == 0
    summ = json.loads((out / "summary.json").read_text())
    (entry,) = summ["accepted_changes"]
    assert entry["iteration"] == 3 and len(entry["changes"]) == 3 and "cost at the checkpointed parameters" in entry["changes"][2]
    assert summ["best_J"] > old_best  # the best iterate is the changed problem's, not the old plant's
    assert cli.main(["train", spec, "--resume", "--out", str(out), "--no-progress", "--no-figures"]) == 0  # the change is the record now


@pytest.mark.slow
def test_resume_refuses_a_problem_whose_cost_changed_where_nothing_else_shows_it(tmp_path, tiny):
    import dataclasses

    def weighted(w):
        base = tiny.cost.running
        return tiny.with_(cost=dataclasses.replace(tiny.cost, running=lambda *a: w * base(*a)))

    d, phases, quiet = tmp_path / "run", (ctpg.Adam(iterations=3),), dict(progress=False, figures=False, log=lambda s: None)
    ctpg.train(weighted(1.0), d, phases=phases, checkpoint_every=1, callback=lambda rec, st: st.iteration >= 2, **quiet)
    with pytest.raises(ctpg.RunError, match=r"cost at the checkpointed parameters \(iteration 1\) is .* here, .* when recorded"):
        ctpg.train(weighted(2.0), d, phases=phases, resume=True, **quiet)
    assert len(rundir.read_history(d / "history.csv")) == 2
    res = ctpg.train(weighted(1.0), d, phases=phases, resume=True, **quiet)
    assert len(res.history) == 4 and res.state.done


def test_changes_compare_what_a_resume_must_keep():
    from ctpg.runs.recorder import changes

    old = {"n_params": 3, "phases": [{"name": "adam", "iterations": 5, "learning_rate": 0.01}], "n_devices": 1,
           "sources": {"/a.py": "1", "/b.py": "2"}, "solver": {"rtol": 1e-3}}
    new = {"n_params": 3, "phases": [{"name": "adam", "iterations": 9, "learning_rate": 0.01}], "n_devices": 2,
           "sources": {"/a.py": "1", "/b.py": "2"}, "solver": {"rtol": 1e-3}, "plant_fields": {"m": 1.0}}
    assert changes(old, new) == []  # iteration caps and device count may change; a key the old run lacks is not compared
    new["phases"][0]["learning_rate"] = 0.02
    new["sources"] = {"/a.py": "1", "/c.py": "3"}
    new["solver"] = {"rtol": 1e-6}
    assert changes(old, new) == ["phases[0].learning_rate: 0.01 there, 0.02 here",
                                 "/b.py: no longer part of the problem", "/c.py: a new source file", "solver.rtol: 0.001 there, 1e-06 here"]
