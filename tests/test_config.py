"""Experiment configs: shipped cases, merging, and refusal of bad input naming the key."""

import pytest

from ctpg import config as cfgmod
from ctpg.config import ConfigError


def test_shipped_cases_match_the_paper():
    base = cfgmod.load("base")
    assert base.policy.widths == [3, 10, 10, 3] and base.policy.scaling
    assert base.policy.k_lb == [1e-3] * 3 and base.policy.k_ub == [4.0, 0.2, 2.0]
    assert (len(base.scenarios.h0), len(base.scenarios.V0), len(base.scenarios.az_cmd)) == (4, 3, 9)
    assert (base.solver.name, base.solver.rtol, base.solver.atol, base.solver.t_final) == ("Tsit5", 1e-3, 1e-6, 3.0)
    assert (base.adam.learning_rate, base.adam.iterations, base.bfgs.iterations, base.bfgs.initial_step_norm) == (0.01, 1000, 1000, 1e-4)
    assert base.gradient.method == "interpolating" and base.experiment.dtype == "float64"
    unscaled, discrete = cfgmod.load("unscaled"), cfgmod.load("discrete")
    assert not unscaled.policy.scaling and unscaled.experiment.case == "unscaled"
    assert discrete.gradient.method == "euler" and discrete.gradient.euler_dt == 1e-3


def test_user_file_is_merged_over_the_case(tmp_path):
    f = tmp_path / "small.toml"
    f.write_text("[scenarios]\nh0 = [5000.0]\n[adam]\niterations = 7\n")
    cfg = cfgmod.load("unscaled", f)
    assert cfg.scenarios.h0 == [5000.0] and cfg.scenarios.V0 == [700.0, 800.0, 900.0]
    assert cfg.adam.iterations == 7 and not cfg.policy.scaling


def test_round_trip_through_toml(tmp_path):
    cfg = cfgmod.load("discrete").replace(adam={"iterations": 3})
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
        ("[scenarios]\naz_cmd = []\n", "scenarios.az_cmd: the grid axis is empty"),
        ("[policy]\nk_lb = [0.001, 0.3, 0.001]\n", "policy.k_lb\\[1\\] >= policy.k_ub\\[1\\]"),
        ("[policy]\nscaling = 1\n", "policy.scaling: expected true/false"),
        ("[gradient]\nmethod = \"adjoint\"\n", "gradient.method: unknown method 'adjoint'"),
        ("[gradient]\ngrid = \"fixed\"\n", "gradient.grid: must be one of"),
        ("[experiment]\ndtype = \"float16\"\n", "experiment.dtype"),
        ("[solver]\nname = \"RK99\"\n", "solver.name: unknown diffrax solver 'RK99'"),
        ("[bfgs]\ninitial_step_norm = 0.0\n", "bfgs.initial_step_norm: must be > 0"),
        ("not toml at all [[[", "not valid TOML"),
    ],
)
def test_bad_configs_are_refused_naming_the_key(tmp_path, toml, message):
    f = tmp_path / "bad.toml"
    f.write_text(toml)
    with pytest.raises(ConfigError, match=message):
        cfgmod.load("base", f)


def test_missing_file_and_unknown_case():
    with pytest.raises(ConfigError, match="config file not found"):
        cfgmod.load("base", "/nonexistent/x.toml")
    with pytest.raises(ConfigError, match="unknown case 'fancy'"):
        cfgmod.load("fancy")
