"""Experiment configs: shipped cases, merging, and refusal of bad input naming the key."""

import pytest

from ctpg.runs import config as cfgmod
from ctpg.runs.config import ConfigError


def test_shipped_cases_match_the_paper():
    base = cfgmod.load("missile", "base")
    pol, sc = base.problem["policy"], base.problem["scenarios"]
    assert pol["widths"] == [3, 10, 10, 3] and pol["scaling"]
    assert pol["k_lb"] == [1e-3] * 3 and pol["k_ub"] == [4.0, 0.2, 2.0]
    assert (len(sc["h0"]), len(sc["V0"]), len(sc["az_cmd"])) == (4, 3, 9)
    assert (base.solver.name, base.solver.rtol, base.solver.atol, base.solver.t_final) == ("Tsit5", 1e-3, 1e-6, 3.0)
    assert (base.adam.learning_rate, base.adam.iterations, base.bfgs.iterations, base.bfgs.initial_step_norm) == (0.01, 1000, 1000, 1e-4)
    assert base.gradient.method == "interpolating" and base.experiment.dtype == "float64"
    unscaled, discrete = cfgmod.load("missile", "unscaled"), cfgmod.load("missile", "discrete")
    assert not unscaled.problem["policy"]["scaling"] and unscaled.experiment.case == "unscaled"
    assert discrete.gradient.method == "euler" and discrete.gradient.euler_dt == 1e-3
    assert cfgmod.load("missile").experiment.case == "base"  # the default case


def test_user_file_is_merged_over_the_case(tmp_path):
    f = tmp_path / "small.toml"
    f.write_text("[problem.scenarios]\nh0 = [5000.0]\n[adam]\niterations = 7\n")
    cfg = cfgmod.load("missile", "unscaled", f)
    assert cfg.problem["scenarios"]["h0"] == [5000.0] and cfg.problem["scenarios"]["V0"] == [700.0, 800.0, 900.0]
    assert cfg.adam.iterations == 7 and not cfg.problem["policy"]["scaling"]


def test_round_trip_through_toml(tmp_path):
    cfg = cfgmod.load("missile", "discrete").replace(adam={"iterations": 3})
    f = tmp_path / "c.toml"
    f.write_text(cfgmod.to_toml(cfg))
    assert cfgmod.from_dict(cfgmod.read_toml(f)) == cfg


@pytest.mark.parametrize(
    "toml, message",
    [
        ("[solver]\nrtoll = 1e-3\n", "unknown config key solver.rtoll"),
        ("[solvers]\nrtol = 1e-3\n", "unknown config section \\[solvers\\]"),
        ("[solver]\nrtol = -1e-3\n", "solver.rtol: must be > 0, got -0.001"),
        ("[solver]\natol = \"small\"\n", "solver.atol: expected a number"),
        ("[adam]\niterations = 1.5\n", "adam.iterations: expected an integer"),
        ("[problem.scenarios]\naz_cmd = []\n", "problem.scenarios.az_cmd: the grid axis is empty"),
        ("[problem.policy]\nk_lb = [0.001, 0.3, 0.001]\n",
         r"problem.policy.k_lb: must be < upper at output index \[1\] \(upper there: \[0.2\]\), got \[0.3\]"),
        ("[problem.policy]\nscaling = 1\n", "problem.policy.scaling: expected true/false"),
        ("[problem.policy]\nwidth = [3, 3]\n", "unknown config key problem.policy.width"),
        ("[problem]\ncolour = 1\n", "unknown config key\\(s\\) problem.colour; the problem's factory from_config takes: policy"),
        ("[problem.cost]\nfailure_gradient = \"some\"\n", "problem.cost.failure_gradient: must be 'zero' or 'partial', got 'some'"),
        ("[scenarios]\nh0 = [1.0]\n", "unknown config section \\[scenarios\\].*\\[problem.scenarios\\]"),
        ("[gradient]\nmethod = \"adjoint\"\n", "gradient.method: unknown method 'adjoint'"),
        ("[gradient]\ngrid = \"fixed\"\n", "gradient.grid: must be 'forward' or 'adaptive', got 'fixed'"),
        ("[gradient]\nmethod = \"euler\"\neuler_dt = -1.0\n", "gradient.euler_dt: must be > 0, got -1.0"),
        ("[experiment]\ndtype = \"float16\"\n", "experiment.dtype"),
        ("[experiment]\ncase = \"fancy\"\n", "experiment.case = 'fancy', but the case given is 'base'"),
        ("[experiment]\nproblem = \"pendulum\"\n", "experiment.problem = 'pendulum', but the problem given is 'missile'"),
        ("[solver]\nname = \"RK99\"\n", "solver.name: unknown diffrax adaptive solver 'RK99'"),
        ("[solver]\nname = \"Euler\"\n", "solver.name: unknown diffrax adaptive solver 'Euler'"),
        ("[solver]\nmax_steps = 0\n", "solver.max_steps: must be >= 1, got 0"),
        ("[solver]\nt_final = -1.0\n", "solver.t_final: must be > the start time"),
        ("[bfgs]\ninitial_step_norm = 0.0\n", "bfgs.initial_step_norm: must be > 0"),
        ("not toml at all [[[", "not valid TOML"),
    ],
)
def test_bad_configs_are_refused_naming_the_key(tmp_path, toml, message):
    f = tmp_path / "bad.toml"
    f.write_text(toml)
    with pytest.raises(ConfigError, match=message):
        cfgmod.build(cfgmod.load("missile", "base", f))


def test_missing_file_directory_and_unknown_case(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        cfgmod.load("missile", "base", "/nonexistent/x.toml")
    with pytest.raises(ConfigError, match="is a directory"):
        cfgmod.load("missile", "base", tmp_path)
    with pytest.raises(ConfigError, match="unknown case 'fancy' of missile; known: base, unscaled, discrete"):
        cfgmod.load("missile", "fancy")
    f = tmp_path / "case.toml"
    f.write_text('[experiment]\ncase = "fancy"\n')
    with pytest.raises(ConfigError, match="unknown case 'fancy' of missile"):
        cfgmod.load("missile", None, f)
    f.write_text('[experiment]\ncase = "discrete"\n')
    assert cfgmod.load("missile", None, f).gradient.method == "euler"  # no --case: the file's case


@pytest.mark.parametrize(
    "spec, message",
    [
        ("rocket", "neither a built-in problem"),
        ("/nonexistent/plant.py:make", "file not found"),
        ("ctpg.systems.nothing:make", "cannot import 'ctpg.systems.nothing'"),
        ("ctpg.systems.pendulum:no_such", "has no function 'no_such'"),
    ],
)
def test_bad_problem_specs_are_refused(spec, message):
    with pytest.raises(ConfigError, match=message):
        cfgmod.build(cfgmod.load(spec))


def test_factory_problem_from_a_file(tmp_path):
    f = tmp_path / "plant.py"
    f.write_text(
        "from ctpg.systems.pendulum import pendulum_problem\n"
        "def make(theta_ref=(0.3,), seed=0):\n"
        "    return pendulum_problem(theta0=(0.0,), theta_ref=theta_ref, seed=seed)\n"
        "def not_a_problem():\n"
        "    return 42\n"
    )
    c = tmp_path / "c.toml"
    c.write_text("[problem]\ntheta_ref = [0.5, 1.0]\n[solver]\nrtol = 1e-4\nt_final = 1.0\n")
    cfg = cfgmod.load(f"{f}:make", None, c)
    prob = cfgmod.build(cfg).problem
    assert len(prob.scenarios) == 2 and prob.solver.rtol == 1e-4 and prob.t_span == (0.0, 1.0)
    assert prob.solver.atol == 1e-10  # not in [solver]: the factory's value is kept
    assert cfgmod.load(f"{f}:make").experiment.case == ""
    with pytest.raises(ConfigError, match="returned int, not a ctpg.Problem"):
        cfgmod.build(cfgmod.load(f"{f}:not_a_problem"))
    with pytest.raises(ConfigError, match="has no cases"):
        cfgmod.load(f"{f}:make", "base")


def test_seed_reaches_the_factory():
    a = cfgmod.build(cfgmod.load("pendulum")).problem.p0
    b = cfgmod.build(cfgmod.load("pendulum").replace(experiment={"seed": 1})).problem.p0
    assert a.shape == b.shape and float(abs(a - b).max()) > 1e-3


def test_a_factory_file_imports_modules_beside_it(tmp_path):
    (tmp_path / "helper_plant.py").write_text(
        "from ctpg.systems.pendulum import pendulum_problem\n"
        "def make(seed=0):\n    return pendulum_problem(theta0=(0.0,), theta_ref=(0.3,), seed=seed)\n")
    (tmp_path / "fac.py").write_text("from helper_plant import make\ndef make_problem(seed=0):\n    return make(seed)\n")
    prob = cfgmod.build(cfgmod.load(f"{tmp_path / 'fac.py'}:make_problem")).problem
    assert len(prob.scenarios) == 1
    (tmp_path / "bad.py").write_text("import no_such_module_here\ndef f():\n    pass\n")
    with pytest.raises(ConfigError, match="could not import: No module named 'no_such_module_here'"):
        cfgmod.build(cfgmod.load(f"{tmp_path / 'bad.py'}:f"))


def test_schedules_are_merged_over_the_case_and_recorded(tmp_path):
    paper, fast = cfgmod.load("missile", "base"), cfgmod.load("missile", "base", schedule="fast")
    assert paper.experiment.schedule == "paper" and paper.training.target_J is None
    assert paper.adam == cfgmod.load("missile", "base", schedule="paper").adam  # the case's own settings
    assert fast.experiment.schedule == "fast" and fast.training.target_J == 1.993292
    assert (fast.adam.clip_norm, paper.adam.clip_norm, fast.bfgs.rescale) == (100.0, 0.0, True)
    assert fast.experiment.case == "base" and fast.problem == paper.problem
    # the resolved config, written to a run directory and read back, is the same run
    path = tmp_path / "config.toml"
    path.write_text(cfgmod.to_toml(fast))
    assert cfgmod.load("missile", path=path) == fast
    # a file may choose the schedule; a command line naming another is refused
    path.write_text('[experiment]\nschedule = "fast"\n[training]\ntarget_J = 2.5\n')
    got = cfgmod.load("missile", path=path)
    assert got.experiment.schedule == "fast" and got.training.target_J == 2.5 and got.adam == fast.adam
    with pytest.raises(ConfigError, match=r"experiment\.schedule = 'fast', but the schedule given is 'paper'"):
        cfgmod.load("missile", path=path, schedule="paper")


@pytest.mark.parametrize(("call", "message"), [
    (lambda: cfgmod.load("missile", schedule="quick"), r"--schedule quick: unknown schedule of missile; known: paper, fast"),
    (lambda: cfgmod.load("pendulum", schedule="fast"), r"unknown schedule of pendulum; known: none \(it ships no schedules\)"),
    (lambda: cfgmod.from_dict({"experiment": {"case": "base", "schedule": "x"}}), r"experiment\.schedule: unknown schedule 'x' of missile"),
    (lambda: cfgmod.from_dict({"experiment": {"case": "base"}, "training": {"target_J": float("inf")}}),
     r"training\.target_J: must be a finite number, got inf"),
    (lambda: cfgmod.from_dict({"training": {"target": 1.0}}),
     r"unknown config key training\.target; known in \[training\]: init_params, target_J"),
])
def test_bad_schedule_and_target_named(call, message):
    with pytest.raises(ConfigError, match=message):
        call()


def test_a_binary_config_file_is_named(tmp_path):
    f = tmp_path / "config.toml"
    f.write_bytes(b"\xff\xfe\x00\x01 not text")
    with pytest.raises(ConfigError, match=r"config.toml: not a text file"):
        cfgmod.read_toml(f)


def test_a_plainly_typed_factory_argument_is_checked():
    """pendulum_problem(hidden: int): 2.5 is refused by name, not truncated to 2."""
    with pytest.raises(ConfigError, match=r"problem.hidden: expected an integer, got 2.5"):
        cfgmod.build_problem(cfgmod.from_dict({"experiment": {"problem": "pendulum", "case": "default"}, "problem": {"hidden": 2.5}}))
    assert cfgmod.build_problem(cfgmod.from_dict({"experiment": {"problem": "pendulum", "case": "default"},
                                                  "problem": {"hidden": 3}})).n_params > 0


def test_building_a_problem_never_changes_jax_s_dtype():
    """A config asking for float32 in a float64 process is refused with how to switch, not switched silently."""
    import jax

    cfg = cfgmod.load("pendulum").replace(experiment={"dtype": "float32"})
    with pytest.raises(ConfigError, match=r"asks for float32, but JAX computes in float64; call jax.config.update"):
        cfgmod.build_problem(cfg)
    assert jax.config.jax_enable_x64  # untouched
    assert str(cfgmod.build_problem(cfgmod.load("pendulum")).p0.dtype) == "float64"


@pytest.fixture
def pendulum_default_changed(tmp_path, monkeypatch):
    """The shipped pendulum case, changed since a run: a copy of its configs folder with a new default
    ``[solver] max_steps = 77`` (a key a run's config.toml leaves out while it is None, so a merge lets it in)."""
    import dataclasses

    from ctpg.runs import registry

    entry = registry.BUILTIN["pendulum"]
    before = cfgmod.load("pendulum")
    folder = tmp_path / "configs"
    folder.mkdir()
    text = entry.config_text("default.toml")
    assert "[solver]\n" in text and "max_steps" not in text
    (folder / "default.toml").write_text(text.replace("[solver]\n", "[solver]\nmax_steps = 77\n"))
    monkeypatch.setitem(registry.BUILTIN, "pendulum", dataclasses.replace(entry, configs=folder))
    assert before.solver.max_steps is None and cfgmod.load("pendulum").solver.max_steps == 77  # today's default
    return before


def test_a_resolved_config_is_read_as_it_is(tmp_path, pendulum_default_changed):
    """A config to_toml wrote (marked [experiment] resolved = true) loads as the run had it, not merged over
    today's case; a user's partial file still is; an unmarked config.toml of a run directory (before the mark)
    is resolved, an unmarked copy elsewhere is not."""
    cfg = pendulum_default_changed
    text = cfgmod.to_toml(cfg)
    assert "\nresolved = true\n" in text.split("[problem]")[0]
    saved = tmp_path / "saved.toml"
    saved.write_text(text)
    assert cfgmod.is_resolved(saved, cfgmod.read_toml(saved))
    assert cfgmod.load("pendulum", path=saved) == cfg and cfgmod.load("pendulum", "default", saved).solver.max_steps is None
    assert cfgmod.from_dict(cfgmod.read_toml(saved)) == cfg  # the mark is not part of the config
    partial = tmp_path / "partial.toml"
    partial.write_text("[adam]\niterations = 3\n")
    got = cfgmod.load("pendulum", path=partial)
    assert (got.adam.iterations, got.solver.max_steps) == (3, 77)
    old = text.replace("resolved = true\n", "")
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.toml").write_text(old)
    (run / "problem.json").write_text("{}")
    assert cfgmod.load("pendulum", path=run / "config.toml") == cfg
    (tmp_path / "copy.toml").write_text(old)
    assert cfgmod.load("pendulum", path=tmp_path / "copy.toml").solver.max_steps == 77
    (tmp_path / "no.toml").write_text(text.replace("resolved = true", "resolved = false"))
    assert cfgmod.load("pendulum", path=tmp_path / "no.toml").solver.max_steps == 77
    (tmp_path / "bad.toml").write_text(text.replace("resolved = true", "resolved = 1"))
    with pytest.raises(ConfigError, match=r"experiment\.resolved: expected true/false"):
        cfgmod.load("pendulum", path=tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match=r"experiment\.case = 'default', but the case given is 'other'"):
        cfgmod.load("pendulum", "other", saved)


def test_compare_of_a_resolved_config_keeps_the_run_s_values(tmp_path, pendulum_default_changed):
    """``--compare CONFIG.toml,PARAMS`` of a resolved config builds the run's problem, not today's case."""
    import numpy as np

    from ctpg.cli import jobs

    cfg = pendulum_default_changed
    saved = tmp_path / "config_old.toml"
    saved.write_text(cfgmod.to_toml(cfg))
    problem = cfgmod.build_problem(cfg)
    np.save(tmp_path / "p.npy", np.asarray(problem.p0, float))
    ctrl = jobs.compared_controller(f"old={saved},{tmp_path / 'p.npy'}")
    assert ctrl.label == "old" and ctrl.problem.solver.max_steps == problem.solver.max_steps != 77
    assert jobs.source_controller("validate", "pendulum", case=None, config=str(saved), gains=None,
                                  params=None)[1].solver.max_steps is None


@pytest.mark.parametrize("section, table, message", [
    ("mining", {"ranges": {"theta0": [0.0, float("inf")]}},
     r"^mining\.ranges\.theta0: must be \[low, high\], two finite numbers, got \[0\.0, inf\]$"),
    ("mining", {"ranges": {"theta0": [1.0, 0.0]}}, r"^mining\.ranges\.theta0: is empty: needs low < high, got \[1\.0, 0\.0\]$"),
    ("mining", {"ranges": {"theta0": "wide"}}, r"^mining\.ranges\.theta0: must be \[low, high\], two finite numbers, got 'wide'$"),
    ("mining", {"add": 0}, r"^mining\.add: must be an integer >= 1, got 0$"),
    ("validation", {"ranges": {"theta0": [0.0, float("nan")]}},
     r"^validation\.ranges\.theta0: must be \[low, high\], two finite numbers, got \[0\.0, nan\]$"),
    ("validation", {"ranges": {"theta0": [0.5, 0.5]}}, r"^validation\.ranges\.theta0: is empty: needs low < high"),
    ("validation", {"chunk": 0}, r"^validation\.chunk: must be >= 1, got 0$"),
])
def test_a_bad_range_is_named_by_its_whole_key_path(section, table, message):
    """#36 item 8: a bad entry of ``[mining.ranges]`` or ``[validation.ranges]`` is named with ``.ranges`` (the
    section's re-wording of the object's error kept only the section and the entry: ``mining.theta0``)."""
    from ctpg.signoff.montecarlo import ValidationSettings

    with pytest.raises(ConfigError, match=message):
        if section == "mining":
            cfgmod.from_dict({"experiment": {"problem": "pendulum", "case": "default"}, "mining": table})
        else:
            ValidationSettings().merged(table)
