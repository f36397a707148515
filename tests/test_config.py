"""Experiment configs: shipped cases, merging, and refusal of bad input naming the key; the time-domain
``[[requirements]]`` tables (#33)."""

import functools
import math
import re

import numpy as np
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


# ---------------------------------------------------------------- time-domain [[requirements]] tables (#33)
SECOND_ORDER = {"experiment": {"problem": "ctpg.systems.linear:second_order_problem"},
                "problem": {"k0": 2.0, "a": [0.5, 1.0, 2.0], "T": 10.0}, "adam": {"iterations": 0}, "bfgs": {"iterations": 0}}
#: One table of each time-domain kind, on the second-order problem's signals (x[0] the position, u[0] the input).
TIME_TABLES = [
    {"kind": "always", "signal": "x[0]", "upper": 1.2, "during": [0.5, 8.0], "hard": False, "weight": 3.0},
    {"kind": "eventually", "signal": "x[0]", "lower": 0.5, "upper": 0.7, "during": [0.2, 10.0], "name": "visit"},
    {"kind": "overshoot", "signal": "x[0]", "max_fraction": 0.1, "floor": 0.2, "min_command": 0.5, "command": "r[0]"},
    {"kind": "settling", "signal": "x[0]", "after": 5.0, "band": 0.05, "floor": 0.01},
    {"kind": "rise", "signal": "x[0]", "by": 1.0, "fraction": 0.8, "command": 0},
    {"kind": "steady_state_error", "signal": "x[0]", "tolerance": 0.02, "after": 9.0},
    {"kind": "magnitude", "signal": "u[0]", "max_abs": 1.5, "during": [0.0, 2.0], "name": "u_max"},
]


@functools.cache
def second_order(tables=None):
    """The second-order known-answer problem built from a config with ``tables`` (a tuple of item tuples)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    reqs = [dict(t) for t in tables] if tables is not None else TIME_TABLES
    cfg = cfgmod.from_dict({**SECOND_ORDER, "requirements": reqs})
    return cfg, cfgmod.build_problem(cfg)


def _at(fn, r, theta=(1.0,)):
    """A bound or ``where`` of a requirement at the scenario ``(r, theta)``, as a float."""
    import jax.numpy as jnp

    return float(fn(jnp.asarray(r, float), jnp.asarray(theta, float))) if callable(fn) else fn


def test_time_requirement_tables_of_every_kind_build_their_objects_and_round_trip(tmp_path):
    import ctpg

    cfg, pr = second_order()
    f = tmp_path / "c.toml"
    f.write_text(cfgmod.to_toml(cfg))
    assert cfgmod.from_dict(cfgmod.read_toml(f)) == cfg  # the tables as written (during a list, command an index or name)
    assert pr.requirement_names == ["always", "visit", "overshoot", "settling", "rise", "steady_state_error", "u_max"]
    always, visit, over, settle, rise, sse, umax = pr.requirements
    assert all(r.label == t["signal"] for r, t in zip(pr.requirements, TIME_TABLES))
    assert [type(r) for r in pr.requirements] == [ctpg.Always, ctpg.Eventually, ctpg.Always, ctpg.Always, ctpg.Eventually,
                                                  ctpg.Always, ctpg.Always]
    # always: the numbers as given
    assert (always.upper, always.lower, always.during, always.hard, always.weight) == (1.2, None, (0.5, 8.0), False, 3.0)
    assert (visit.lower, visit.upper, visit.during, visit.quantifier) == (0.5, 0.7, (0.2, 10.0), "eventually")
    # overshoot of the command r[0] by max(0.1 |c|, 0.2); scenarios with |c| < 0.5 not covered
    assert _at(over.upper, [1.0]) == pytest.approx(1.2) and _at(over.upper, [4.0]) == pytest.approx(4.4)
    assert _at(over.lower, [-4.0]) == pytest.approx(-4.4) and _at(over.upper, [-4.0]) == math.inf
    assert _at(over.where, [0.4]) == 0.0 and _at(over.where, [0.6]) == 1.0
    # settling into max(0.05 |c|, 0.01) of the command from t = 5 s
    assert (_at(settle.upper, [2.0]), _at(settle.lower, [2.0])) == (pytest.approx(2.1), pytest.approx(1.9))
    assert _at(settle.upper, [0.1]) == pytest.approx(0.11) and settle.window(pr.t_span) == (5.0, 10.0)
    assert settle.where is None  # no min_command: every scenario
    # rise to 80 % of the command by 1 s (eventually, the window from the start)
    assert rise.quantifier == "eventually" and rise.window(pr.t_span) == (0.0, 1.0)
    assert _at(rise.lower, [2.0]) == pytest.approx(1.6) and _at(rise.upper, [2.0]) == math.inf
    assert sse.window(pr.t_span) == (9.0, 10.0) and _at(sse.upper, [1.0]) == pytest.approx(1.02)
    assert (umax.upper, umax.lower, umax.window(pr.t_span)) == (1.5, -1.5, (0.0, 2.0))
    # the signals are the named components of (t, x, x_c, y, u, r)
    x, u = np.array([0.3, -0.2]), np.array([7.0])
    assert over.signal(0.0, x, np.zeros(0), x, u, np.array([1.0])) == 0.3 and umax.signal(0.0, x, np.zeros(0), x, u, None) == 7.0


def test_several_unnamed_tables_of_a_kind_are_numbered():
    tables = ({"kind": "magnitude", "signal": "u[0]", "max_abs": 1.0}, {"kind": "magnitude", "signal": "x[1]", "max_abs": 2.0},
              {"kind": "overshoot", "signal": "x[0]", "max_fraction": 0.1})
    _, pr = second_order(tuple(tuple(t.items()) for t in tables))
    assert pr.requirement_names == ["magnitude1", "magnitude2", "overshoot"]
    assert [r.signal.group for r in pr.requirements] == ["u", "x", "x"]


@pytest.mark.slow
def test_a_config_requirement_s_robustness_is_the_closed_form():
    """Overshoot and |u| through the config on u = k (r - x_1), 1/(s (s + a)), k = 2: rho = 0.1 - exp(-pi zeta /
    sqrt(1 - zeta^2)) (zeta = a / (2 sqrt k)) and 1.5 - k (the largest |u| is k, at t = 0)."""
    from ctpg.solve.robustness import ensemble_robustness
    from ctpg.systems.linear import second_order_overshoot

    tables = ({"kind": "overshoot", "signal": "x[0]", "max_fraction": 0.1}, {"kind": "magnitude", "signal": "u[0]", "max_abs": 1.5})
    _, pr = second_order(tuple(tuple(t.items()) for t in tables))
    rho = np.asarray(ensemble_robustness(pr, pr.p0, grad=None).rho)
    np.testing.assert_allclose(rho[:, 0], [0.1 - second_order_overshoot(2.0, a) for a in (0.5, 1.0, 2.0)], atol=1e-5)
    np.testing.assert_allclose(rho[:, 1], 1.5 - 2.0, atol=1e-8)


@pytest.mark.parametrize("table, message", [
    ({"kind": "overshoot", "signal": "x[0]"}, r"^requirements\[0\].max_fraction: an overshoot requirement needs max_fraction; "
                                             r"max_fraction missing$"),
    ({"kind": "steady_state_error", "signal": "x[0]", "tolerance": 0.1},
     r"^requirements\[0\].after: a steady_state_error requirement needs tolerance and after; after missing$"),
    ({"kind": "magnitude", "max_abs": 1.0}, r"^requirements\[0\].signal: a magnitude requirement needs signal"),
    ({"kind": "always", "signal": "x[0]"}, r"^requirements\[0\]: an always requirement needs upper or lower \(or both\); none given$"),
    ({"kind": "rise", "signal": "x[0]", "by": 1.0, "at": {}}, r"^requirements\[0\].at: a rise requirement is judged on the "
                                                              r"simulated scenarios, not at operating points"),
    ({"kind": "overshoot", "signal": "x[0]", "max_fraction": 0.1, "band": 0.1},
     r"^unknown config key\(s\) requirements\[0\].band; an overshoot requirement takes: kind, signal, hard, weight, name, "
     r"max_fraction, floor, offset, min_command, command, during$"),
    ({"kind": "settling", "signal": 3, "after": 1.0}, r"^requirements\[0\].signal: expected a string, got 3$"),
    ({"kind": "magnitude", "signal": "x[0]", "max_abs": "big"}, r"^requirements\[0\].max_abs: expected a number, got 'big'$"),
    ({"kind": "magnitude", "signal": "x[0]", "max_abs": 0.0}, r"^requirements\[0\].max_abs: must be a number > 0, got 0.0$"),
    ({"kind": "overshoot", "signal": "x[0]", "max_fraction": -0.1}, r"^requirements\[0\].max_fraction: must be a number >= 0, "
                                                                    r"got -0.1$"),
    ({"kind": "settling", "signal": "x[0]", "after": 1.0, "band": -0.05}, r"^requirements\[0\].band: must be a number >= 0"),
    ({"kind": "rise", "signal": "x[0]", "by": 1.0, "min_command": -1.0}, r"^requirements\[0\].min_command: must be a number >= 0"),
    ({"kind": "rise", "signal": "x[0]", "by": 1.0, "command": -1}, r"^requirements\[0\].command: must be the index \(an integer "
                                                                   r">= 0\) or the name of a reference parameter, got -1$"),
    ({"kind": "rise", "signal": "x[0]", "by": 1.0, "command": 1.5}, r"^requirements\[0\].command: must be the index"),
    ({"kind": "always", "signal": "x[0]", "upper": 1.0, "lower": 2.0}, r"^requirements\[0\].lower: must be <= upper, got 2.0$"),
    ({"kind": "always", "signal": "x[0]", "upper": 1.0, "during": [1.0]}, r"^requirements\[0\].during: must be \[t_a, t_b\], two "
                                                                          r"times, got \[1.0\]$"),
    ({"kind": "always", "signal": "x[0]", "upper": 1.0, "during": [2.0, 1.0]}, r"^requirements\[0\].during: needs t_a <= t_b"),
    ({"kind": "eventually", "signal": "x[0]", "upper": 1.0, "during": [0.0, "end"]}, r"^requirements\[0\].during\[1\]: expected a "
                                                                                     r"number"),
    ({"kind": "eventually", "signal": "x[0]", "upper": 1.0, "weight": 0.0, "hard": False},
     r"^requirements\[0\].weight: must be a number > 0, got 0.0$"),
    ({"kind": "magnitude", "signal": "x[0]", "max_abs": 1.0, "hard": "yes"}, r"^requirements\[0\].hard: expected true/false"),
    ({"kind": "magnitude", "signal": "x[0]", "max_abs": 1.0, "name": "u max"}, r"^requirements\[0\].name: must be an identifier"),
])
def test_bad_time_requirement_tables_are_refused_naming_the_key_when_the_config_is_read(table, message):
    with pytest.raises(ConfigError, match=message):
        cfgmod.from_dict({**SECOND_ORDER, "requirements": [table]})


def test_two_time_requirements_of_one_name_are_refused():
    tables = [{"kind": "magnitude", "signal": "u[0]", "max_abs": 1.0},
              {"kind": "overshoot", "signal": "x[0]", "max_fraction": 0.1, "name": "magnitude"}]
    with pytest.raises(ConfigError, match=r"^requirements: two are named 'magnitude'"):
        cfgmod.from_dict({**SECOND_ORDER, "requirements": tables})


@pytest.mark.parametrize("table, message", [
    ({"kind": "magnitude", "signal": "a_z", "max_abs": 1.0},
     r"^requirements\[0\].signal: unknown signal 'a_z'; known: x\[0\], x\[1\], y\[0\], y\[1\], u\[0\], r\[0\]$"),
    ({"kind": "magnitude", "signal": "K[0]", "max_abs": 1.0}, r"^requirements\[0\].signal: 'K\[0\]' is a gain"),
    ({"kind": "overshoot", "signal": "x[0]", "max_fraction": 0.1, "command": 1},
     r"^requirements\[0\].command: must be a reference parameter index below 1, got 1$"),
    ({"kind": "overshoot", "signal": "x[0]", "max_fraction": 0.1, "command": "a_z_cmd"},
     r"^requirements\[0\].command: unknown reference 'a_z_cmd'; the references: r\[0\]"),
    ({"kind": "settling", "signal": "x[0]", "after": 12.0}, r"^requirements\[0\].after: the window \(12, 10\) must lie in the "
                                                            r"horizon t_span = \(0, 10\)$"),
    ({"kind": "rise", "signal": "x[0]", "by": 11.0}, r"^requirements\[0\].by: the window \(0, 11\) must lie in the horizon"),
    ({"kind": "always", "signal": "x[0]", "upper": 1.0, "during": [1.0, 12.0]}, r"^requirements\[0\].during: the window \(1, 12\)"),
])
def test_a_bad_signal_command_or_window_is_refused_naming_the_key_when_the_problem_is_built(table, message):
    cfg = cfgmod.from_dict({**SECOND_ORDER, "requirements": [table]})  # read: these need the problem
    with pytest.raises(ConfigError, match=message):
        cfgmod.build_problem(cfg)


def test_a_requirement_file_is_read_checked_and_built_naming_the_file(tmp_path):
    _, pr = second_order(())
    f = tmp_path / "reqs.toml"
    name = re.escape(str(f))
    f.write_text('[[requirements]]\nkind = "overshoot"\nsignal = "x[0]"\nmax_fraction = 0.1\n'
                 '[[requirements]]\nkind = "magnitude"\nsignal = "u[0]"\nmax_abs = 1.5\nname = "u_max"\n')
    tables = cfgmod.load_requirement_file(f)
    assert [t["kind"] for t in tables] == ["overshoot", "magnitude"]
    reqs = cfgmod.requirements_from_tables(tables, pr)
    assert [r.name for r in reqs] == ["overshoot", "u_max"] and [r.label for r in reqs] == ["x[0]", "u[0]"]
    assert pr.with_(requirements=reqs).requirement_names == ["overshoot", "u_max"]
    for text, message in [
        ('[[requirements]]\nkind = "overshoot"\nsignal = "x[0]"\nmax_fraction = -1.0\n',
         rf"^{name}: requirements\[0\].max_fraction: must be a number >= 0, got -1.0$"),
        ('[experiment]\nseed = 1\n[[requirements]]\nkind = "magnitude"\nsignal = "x[0]"\nmax_abs = 1.0\n',
         rf"^{name}: a requirements file holds only \[\[requirements\]\] tables; unknown section\(s\) \[experiment\]$"),
        ("", rf"^{name}: no \[\[requirements\]\] tables$"),
        ("[[requirements]\n", rf"^{name}: not valid TOML"),
    ]:
        f.write_text(text)
        with pytest.raises(ConfigError, match=message):
            cfgmod.load_requirement_file(f)
    with pytest.raises(ConfigError, match=rf"^{name}: requirements\[0\].signal: unknown signal 'q'"):
        cfgmod.requirements_from_tables([{"kind": "magnitude", "signal": "q", "max_abs": 1.0}], pr, source=str(f))
    with pytest.raises(ConfigError, match=r"^requirements\[0\].at: the poles requirement is made at the system's operating "
                                          r"points, which need the config"):
        cfgmod.requirements_from_tables([{"kind": "poles", "max_real": 0.0, "at": {}}], pr)
    with pytest.raises(ConfigError, match=r"^requirements\[0\].kind: must be one of"):
        cfgmod.requirements_from_tables([{"kind": "overshot"}], pr)


SECOND_ORDER_SYSTEM = """
import ctpg
from ctpg.systems.linear import second_order_problem


def points(problem, p, grid=None):
    return ctpg.OperatingPoints(t=[0.0], s=[[1.0, 0.0]], r=[[1.0]], coords={"x1": [1.0]})


SYSTEM = ctpg.System(factory=second_order_problem, name="second order", operating_points=points)
"""


def test_frozen_point_and_time_domain_tables_mix_in_one_config(tmp_path):
    (tmp_path / "so.py").write_text(SECOND_ORDER_SYSTEM)
    tables = [{"kind": "poles", "max_real": -0.1, "at": {}}, {"kind": "overshoot", "signal": "x[0]", "max_fraction": 0.1},
              {"kind": "margins", "gm_db": 6.0, "pm_deg": 30.0, "at": {}}]
    cfg = cfgmod.from_dict({**SECOND_ORDER, "experiment": {"problem": f"{tmp_path / 'so.py'}:SYSTEM"}, "requirements": tables})
    pr = cfgmod.build_problem(cfg)
    assert pr.requirement_names == ["poles", "overshoot", "margins"]
    assert [r.kind for r in pr.requirements] == ["poles", "always", "margins"]
    assert len(pr.requirements[0].at) == 1 and pr.requirements[1].label == "x[0]" and pr.requirements[2].channel == 0


def test_a_missile_config_with_overshoot_and_magnitude_requirements_builds(tmp_path):
    """The missile's a_z (an output) and fin angle delta (a state) by name, in the problem's units (rad); the overshoot
    on the command a_z_cmd by name, scenarios with |a_z_cmd| < 5 m/s^2 not covered."""
    from ctpg.runs.recorder import covered_scenarios

    f = tmp_path / "m.toml"
    f.write_text('[problem.scenarios]\nh0 = [5000.0]\nV0 = [800.0]\naz_cmd = [-50.0, 2.0, 50.0]\n'
                 '[[requirements]]\nkind = "overshoot"\nsignal = "a_z"\nmax_fraction = 0.1\nfloor = 1.0\nmin_command = 5.0\n'
                 'command = "a_z_cmd"\n'
                 '[[requirements]]\nkind = "magnitude"\nsignal = "delta"\nmax_abs = 0.5236\nname = "fin"\nhard = false\n')
    cfg = cfgmod.load("missile", None, f)
    assert cfgmod.from_dict(cfgmod.read_toml_text(cfgmod.to_toml(cfg))) == cfg
    pr = cfgmod.build_problem(cfg)
    over, fin = pr.requirements
    assert pr.requirement_names == ["overshoot", "fin"] and (over.label, fin.label) == ("a_z", "delta")
    assert (over.signal.group, over.signal.index, fin.signal.group, fin.signal.index) == ("y", 0, "x", 5)
    assert (fin.upper, fin.lower, fin.hard) == (0.5236, -0.5236, False)
    assert _at(over.upper, [50.0], np.ones(5)) == pytest.approx(55.0) and _at(over.lower, [-50.0], np.ones(5)) == pytest.approx(-55.0)
    assert (covered_scenarios(pr, over), covered_scenarios(pr, fin)) == (2, 3)  # |a_z_cmd| = 2 < 5 not covered
