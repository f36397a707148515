"""Property-based tests (hypothesis): random input either loads or raises the project's named error.

The loaders under test read what a user types or a file holds: TOML text, config tables,
the missile's own tables, scenario arrays and labels, plant-parameter values, parameter
files. Whatever they are given, they return a value or raise ConfigError, ScenarioError,
ProblemError or ValueError with a message, never another exception.
"""

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ctpg.model.problem import PlantParameters, ProblemError  # noqa: E402
from ctpg.model.scenarios import ScenarioError, Scenarios  # noqa: E402
from ctpg.runs import config as cfgmod  # noqa: E402
from ctpg.runs import rundir  # noqa: E402
from ctpg.runs.config import ConfigError  # noqa: E402
from ctpg.systems import missile  # noqa: E402

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

KEYS = st.sampled_from(["experiment", "problem", "solver", "gradient", "adam", "bfgs", "output", "policy", "scenarios",
                        "rtol", "atol", "name", "method", "grid", "euler_dt", "iterations", "learning_rate", "seed",
                        "dtype", "case", "t_final", "max_steps", "checkpoint_every", "initial_step_norm", "x"])
SCALARS = st.one_of(st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=8), st.sampled_from(["Tsit5", "float32", "euler", "adaptive", "missile", "base"]))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(KEYS, inner, max_size=4),
                      max_leaves=12)
TABLES = st.dictionaries(KEYS, st.one_of(VALUES, st.dictionaries(KEYS, VALUES, max_size=5)), max_size=6)


@SETTINGS
@given(TABLES)
def test_random_config_tables_load_or_raise_config_error(data):
    try:
        cfg = cfgmod.from_dict(data)
    except ConfigError as exc:
        assert str(exc)
        return
    assert isinstance(cfg, cfgmod.ExperimentConfig)
    assert cfgmod.from_dict(cfgmod.read_toml_text(cfgmod.to_toml(cfg))) == cfg  # what loads round-trips


@SETTINGS
@given(st.text(max_size=200))
def test_random_toml_text_loads_or_raises_config_error(text):
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "c.toml"
        f.write_text(text)
        try:
            cfgmod.load("missile", "base", f)
        except ConfigError as exc:
            assert str(exc)


@SETTINGS
@given(st.dictionaries(st.sampled_from(["widths", "activations", "scaling", "k_lb", "k_ub", "input_scale", "init", "x"]),
                       VALUES, max_size=4),
       st.dictionaries(st.sampled_from(["h0", "V0", "az_cmd", "plant_params", "y"]), VALUES, max_size=3))
def test_random_missile_tables_build_or_raise_config_error(policy, scenarios):
    try:
        pc = cfgmod.section_from_dict(missile.PolicySection, policy, "problem.policy")
        sc = cfgmod.section_from_dict(missile.ScenariosSection, scenarios, "problem.scenarios")
    except ConfigError as exc:
        assert str(exc).startswith(("problem.", "unknown config key problem.", "[problem."))
        return
    assert isinstance(pc, missile.PolicySection) and isinstance(sc, missile.ScenariosSection)


FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


@SETTINGS
@given(st.integers(0, 4), st.integers(1, 3), st.integers(0, 4), st.data())
def test_random_scenario_arrays_load_or_raise_scenario_error(n, n_x, n_r, data):
    x0 = data.draw(st.lists(st.lists(FLOATS, min_size=n_x, max_size=n_x), min_size=n, max_size=n))
    r = data.draw(st.lists(st.lists(FLOATS, min_size=n_r, max_size=n_r), min_size=data.draw(st.integers(0, 4)), max_size=4))
    labels = data.draw(st.dictionaries(st.sampled_from(["a", "b"]), st.lists(FLOATS, max_size=4), max_size=2))
    params = data.draw(st.dictionaries(st.sampled_from(["k", "m"]), st.lists(FLOATS, max_size=4), max_size=2))
    try:
        sc = Scenarios(np.array(x0, float).reshape(n, n_x), np.array(r, float).reshape(len(r), n_r), labels, params)
    except ScenarioError as exc:
        assert str(exc)
        return
    assert len(sc) == n and all(np.all(np.isfinite(v)) for v in sc.params.values())


@SETTINGS
@given(st.dictionaries(st.sampled_from(["a", "b", "c"]), FLOATS, max_size=3))
def test_random_scenario_selection_selects_or_raises_scenario_error(point):
    sc = Scenarios.grid({"a": [1.0, 2.0], "b": [10.0, 20.0]}, lambda pt: ([pt["a"], 0.0], [pt["b"]]))
    try:
        sub = sc.select(point)
    except ScenarioError as exc:
        assert str(exc)
        return
    assert len(sub) >= 1 and all(np.allclose(sub.labels[k], v) for k, v in point.items() if math.isfinite(v))


@SETTINGS
@given(st.dictionaries(st.sampled_from(["mass_scale", "damping_scale", "length"]), st.lists(FLOATS, min_size=1, max_size=3),
                       max_size=3))
def test_random_plant_parameters_resolve_or_raise_problem_error(values):
    pp = PlantParameters(("mass_scale", "damping_scale"), (1.0, 1.0), lower=(0.0, 0.0))
    n = max([len(v) for v in values.values()] + [1])
    try:
        theta = pp.resolve({k: np.resize(np.asarray(v, float), n) for k, v in values.items()}, n)
    except ProblemError as exc:
        assert str(exc)
        return
    assert theta.shape == (n, 2) and np.all(np.isfinite(theta)) and np.all(theta > 0)


@SETTINGS
@given(st.sampled_from([".json", ".npy", ".txt"]), st.one_of(st.binary(max_size=64), st.text(max_size=64).map(str.encode)))
def test_random_parameter_files_load_or_raise_value_error(suffix, content):
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / f"p{suffix}"
        f.write_bytes(content)
        try:
            p = rundir.load_params(f)
        except ValueError as exc:
            assert str(f) in str(exc)
            return
        assert p.ndim == 1 and np.all(np.isfinite(p))


# ------------------------------------------------------------- the CLI's path arguments
PATH_NAMES = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00/"), min_size=1, max_size=30)
PATH_KINDS = st.sampled_from(["missing", "file", "garbage", "folder", "under_a_file", "empty_folder_run", "long"])
PATH_USES = st.sampled_from([
    ("evaluate", "pendulum", "--params", None), ("evaluate", "pendulum", "--config", None, "--params", "missing.npy"),
    ("plot", None), ("analyse", None), ("export", None), ("train", "pendulum", "--resume", "--out", None),
    ("train", "pendulum", "--config", None, "--out", "{tmp}/never"), ("analyse", "{run}", "--grid", None),
    ("validate", "pendulum", "--samples", "2", "--config", None, "--params", "missing.npy"),
])


def _a_path(tmp: Path, kind: str, name: str) -> str:
    if name in (".", ".."):
        name = f"x{name}"
    if kind == "missing":
        return str(tmp / name)
    if kind == "long":
        return str(tmp / (name * 300)[:300])  # longer than a file name may be
    if kind == "folder":
        (tmp / name).mkdir(exist_ok=True)
        return str(tmp / name)
    if kind == "empty_folder_run":
        (tmp / name).mkdir(exist_ok=True)
        (tmp / name / "config.toml").write_text("[experiment]\nproblem = 'pendulum'\n")
        return str(tmp / name)
    f = tmp / name
    f.write_bytes(b"\x80\x81 not text" if kind == "garbage" else (name + " ?= never a valid file").encode())
    return str(f / "below") if kind == "under_a_file" else str(f)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(PATH_USES, PATH_KINDS, PATH_NAMES)
def test_random_path_arguments_give_one_line_errors(use, kind, name):
    """Every path argument, pointed at something missing, a file, a folder, a path under a file, a
    name too long or a folder that is not a run: exit 2 with one line naming the problem, never a traceback."""
    import contextlib
    import io

    from ctpg.cli import main as cli

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        path = _a_path(tmp, kind, name)
        argv = [path if a is None else a.format(tmp=tmp, run=tmp) for a in use]
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = cli.main(argv)
        text = err.getvalue().strip()
        assert rc == 2, (argv, rc, text)
        assert text.startswith(f"ctpg {argv[0]}: error: ") and "\n" not in text and "Traceback" not in text, (argv, text)
        assert "Errno" not in text, (argv, text)
