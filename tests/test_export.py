"""ctpg.signoff.export: the policy as data, the NumPy schedule against the network, gain tables and their interpolation error."""

import ast
import importlib.util
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctpg.model.policies import MLP, Bounded, Constant, Linear, Normalised
from ctpg.reporting.export import write_export
from ctpg.runs.config import read_grid
from ctpg.signoff import export, exported_schedule
from ctpg.signoff.export import ExportError
from ctpg.systems.pendulum import pendulum_problem


def _network(policy):
    f = jax.jit(jax.vmap(policy))
    return lambda x: np.asarray(f(jnp.asarray(np.atleast_2d(x), jnp.float64)))


POLICIES = {
    "bounded-mlp": Normalised(Bounded(MLP([3, 5, 4, 2], ["tanh", "elu", "linear"], seed=3), [0.1, -1.0], [2.0, 1.0]), [0.5, 2.0, 1e3]),
    "softplus-relu-sigmoid": MLP([3, 4, 4, 2], ["softplus", "relu", "sigmoid"], seed=4),
    "linear-bias": Linear(jnp.array([[1.0, -2.0, 0.5], [0.3, 0.0, 4.0]]), bias=True),
    "constant": Constant([0.7, 1.3]),
}


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_evaluator_equals_the_policy(name):
    pol = POLICIES[name]
    if name == "linear-bias":
        pol = eqx.tree_at(lambda m: m.b, pol, jnp.array([0.25, -0.5]))
    x = np.random.default_rng(0).uniform(-2, 2, (200, 3)) * np.array([0.5, 2.0, 1e3])
    got = export.evaluator(export.policy_spec(pol), ("a", "b", "c"))(x)
    np.testing.assert_allclose(got, _network(pol)(x), rtol=0, atol=1e-12)


def test_unknown_policy_is_refused_by_name():
    class Odd(eqx.Module):
        w: jax.Array

        def __call__(self, x):
            return self.w * x

    with pytest.raises(ExportError, match="cannot write out a policy of type Odd"):
        export.policy_spec(Normalised(Odd(jnp.ones(3)), [1.0, 1.0, 1.0]))


def test_table_of_a_linear_policy_is_exact_and_interpolates_exactly():
    W = np.array([[1.5, -0.25], [0.0, 2.0], [-1.0, 0.5]])
    gains = export.evaluator(export.policy_spec(Linear(jnp.asarray(W))), ("x", "y"))
    axes = [np.array([-1.0, 0.0, 0.5, 2.0]), np.array([0.0, 3.0, 4.0])]
    T = export.table(gains, axes)
    X, Y = np.meshgrid(*axes, indexing="ij")
    np.testing.assert_allclose(T, np.einsum("kj,abj->abk", W, np.stack([X, Y], -1)), rtol=0, atol=1e-14)
    err = export.interpolation_error(gains, axes, np.array([-1.0, 0.0]), np.array([2.0, 4.0]))
    assert max(err["max_abs"]) < 1e-13
    # a curved gain is not interpolated exactly, and the finer table is better
    curved = export.evaluator(export.policy_spec(MLP([2, 3, 1], ["tanh", "linear"], seed=1)), ("x", "y"))
    e1 = export.interpolation_error(curved, axes, np.array([-1.0, 0.0]), np.array([2.0, 4.0]))["max_abs"][0]
    e2 = export.interpolation_error(curved, export.refine(axes), np.array([-1.0, 0.0]), np.array([2.0, 4.0]))["max_abs"][0]
    assert e1 > 1e-4 and e2 < e1


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    prob = pendulum_problem(theta0=(-0.5, 0.5), theta_ref=(0.3,), T=1.0, rtol=1e-5, atol=1e-7)
    p = np.asarray(prob.p0) + 0.3 * np.random.default_rng(2).standard_normal(prob.n_params)
    out = tmp_path_factory.mktemp("export")
    files = write_export(export.schedule_export(prob, p, points=4), out, source="test", command="ctpg export RUN", onnx=False)
    return prob, p, out, files


def test_export_writes_the_files_and_schedule_py_is_the_policy(exported):
    prob, p, out, files = exported
    assert [f.name for f in files][:5] == ["schedule.json", "schedule.py", "table.csv", "table.json", "export.md"]
    src = (out / "schedule.py").read_text()
    imported = {a.name for node in ast.walk(ast.parse(src)) if isinstance(node, ast.Import | ast.ImportFrom)
                for a in (node.names if isinstance(node, ast.Import) else [ast.alias(node.module)])}
    assert imported - set(sys.stdlib_module_names) == {"numpy"}  # no JAX, no ctpg
    spec = importlib.util.spec_from_file_location("exported_schedule", out / "schedule.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    x = np.random.default_rng(5).uniform(-2, 2, (300, 3))
    np.testing.assert_allclose(mod.gains(x), _network(prob.policy_at(jnp.asarray(p)))(x), rtol=0, atol=1e-12)
    assert mod.gains(x[0]).shape == (3,) and mod.INPUTS == ("e", "theta", "omega")
    with pytest.raises(ValueError, match="inputs must have shape \\(N, 3\\)"):
        mod.gains(np.zeros((2, 2)))
    sj = json.loads((out / "schedule.json").read_text())
    assert sj["policy"]["layer"] == "bounded" and sj["inputs"][0] == {"name": "e", "unit": "rad"}
    assert any("sigmoid" in line for line in sj["formula"])


def test_schedule_py_is_the_package_module_and_runs_alone_with_numpy(exported):
    """The file written is ctpg.signoff.exported_schedule byte for byte (the module ruff and these tests see), and a
    fresh interpreter that cannot import ctpg, JAX, equinox, diffrax or SciPy gets the policy's gains from it."""
    prob, p, out, _ = exported
    assert (out / "schedule.py").read_bytes() == Path(exported_schedule.__file__).read_bytes() == export.evaluator_source()
    x = np.random.default_rng(6).uniform(-2, 2, (300, 3))
    np.save(out / "x.npy", x)
    script = textwrap.dedent(f"""
        import sys

        class Refuse:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in {{"ctpg", "jax", "jaxlib", "equinox", "diffrax", "scipy"}}:
                    raise ImportError(f"refused: {{name}}")

        sys.meta_path.insert(0, Refuse())
        sys.path.insert(0, {str(out)!r})
        import numpy as np

        before = set(sys.modules)
        import schedule
        assert schedule.INPUTS == ("e", "theta", "omega") and schedule.GAINS == ("K_P", "K_I", "K_D"), (schedule.INPUTS, schedule.GAINS)
        np.save({str(out / "k.npy")!r}, schedule.gains(np.load({str(out / "x.npy")!r})))
        print(sorted({{m.split(".")[0] for m in set(sys.modules) - before}} - set(sys.stdlib_module_names)))
    """)
    run = subprocess.run([sys.executable, "-I", "-c", script], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["['schedule']"]  # beside NumPy, no module outside the standard library was loaded
    np.testing.assert_allclose(np.load(out / "k.npy"), _network(prob.policy_at(jnp.asarray(p)))(x), rtol=0, atol=1e-12)


def test_exported_schedule_reads_only_its_own_schema(exported, tmp_path):
    _, _, out, _ = exported
    x = np.random.default_rng(7).uniform(-1, 1, (5, 3))
    np.testing.assert_array_equal(exported_schedule.load(out / "schedule.json")(x),
                                  export.evaluator(json.loads((out / "schedule.json").read_text())["policy"], "abc")(x))
    bad = tmp_path / "schedule.json"
    bad.write_text(json.dumps({"schema": "ctpg-schedule/0", "inputs": [], "policy": {}}))
    with pytest.raises(ValueError, match="not a ctpg-schedule/1 file \\(schema 'ctpg-schedule/0'\\)"):
        exported_schedule.load(bad)


def test_tables_and_report(exported):
    prob, p, out, _ = exported
    tj = json.loads((out / "table.json").read_text())
    axes = [np.array(a["values"]) for a in tj["axes"]]
    assert [a["name"] for a in tj["axes"]] == ["e", "theta", "omega"] and [len(a) for a in axes] == [4, 4, 4]
    mesh = np.stack([m.ravel() for m in np.meshgrid(*axes, indexing="ij")], 1)
    want = _network(prob.policy_at(jnp.asarray(p)))(mesh)
    np.testing.assert_allclose(np.array(tj["gains"]["K_P"]["values"]).ravel(), want[:, 0], rtol=0, atol=1e-12)
    rows = np.loadtxt(out / "table.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(rows[:, 3:], want, rtol=0, atol=1e-12)
    assert (out / "table.csv").read_text().splitlines()[0] == "e [rad],theta [rad],omega [rad/s],K_P [-],K_I [-],K_D [-]"
    md = (out / "export.md").read_text()
    assert "Made with `ctpg export RUN`" in md and "| twice as fine | K_D |" in md


@pytest.mark.parametrize("grid, needle", [
    ({"theta": []}, "grid.theta: must be a non-empty list"),
    ({"theta": [0.0, 0.0]}, "grid.theta: must be strictly increasing"),
    ({"theta": [0.0, float("nan")]}, "grid.theta: must be finite"),
    ({"alpha": [0.0, 1.0]}, "unknown axis \\['alpha'\\]"),
])
def test_bad_grid_is_named(grid, needle):
    with pytest.raises(ExportError, match=needle):
        export.check_axes(grid, ("e", "theta", "omega"))


def test_grid_file_and_cli_errors(tmp_path, capsys):
    from ctpg.cli import main as cli

    f = tmp_path / "grid.toml"
    f.write_text("theta = [0.0, 0.5, 1.0]\n")
    assert read_grid(f, ExportError) == {"theta": [0.0, 0.5, 1.0]}
    bad = tmp_path / "grid.json"
    bad.write_text("[1, 2]")
    with pytest.raises(ExportError, match="expected a mapping"):
        read_grid(bad, ExportError)
    assert cli.main(["export", str(tmp_path / "norun")]) == 2
    assert "params_best.npy is missing" in capsys.readouterr().err


def test_no_scheduling_variables_is_a_clear_error(tmp_path):
    from ctpg.model.structures import FunctionStructure

    prob = pendulum_problem(theta0=(0.0,), theta_ref=(0.3,))
    st = FunctionStructure(n_xc=0, n_gains=1, policy_inputs_fn=lambda t, xc, y, r: jnp.zeros((0,), y.dtype),
                           dynamics_fn=lambda t, xc, y, r, K: jnp.zeros((0,), y.dtype), control_fn=lambda t, xc, y, r, K: K)
    prob = prob.with_(structure=st, policy=Constant([0.1]), names=None)
    with pytest.raises(ExportError, match="has no scheduling variables"):
        export.schedule_export(prob, prob.p0)

