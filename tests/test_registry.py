"""ctpg.runs.registry: the built-ins' names, cases and schedules from their config folders without JAX,
the System loaded on first use, and the systems' packages exporting their own names only."""

import fnmatch
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from ctpg.errors import ConfigError, SystemDefinitionError
from ctpg.model.system import System
from ctpg.runs import registry

SRC = Path(__file__).resolve().parents[1] / "src" / "ctpg"


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_importing_the_registry_imports_no_jax():
    """``ctpg --help`` lists the built-ins, their cases and schedules through the registry: no JAX for that."""
    code = "import sys, ctpg.runs.registry as r; r.NAMES; r.builtin('missile').cases; print('jax' in sys.modules)"
    assert _run(code) == "False"


def test_the_registry_itself_imports_no_system_and_no_numerical_package():
    """Whatever ``ctpg/__init__.py`` loads: the registry's own imports (``ctpg``'s ``__init__`` skipped) are
    the error family and the standard library, and reading a case's text imports no system either."""
    code = (
        "import importlib.util, sys, types\n"
        "spec = importlib.util.find_spec('ctpg')\n"
        "pkg = types.ModuleType('ctpg'); pkg.__path__ = list(spec.submodule_search_locations); pkg.__spec__ = spec\n"
        "sys.modules['ctpg'] = pkg\n"
        "import ctpg.runs.registry as r\n"
        "[(b.cases, b.schedules, b.config_text(b.default_case + '.toml')) for b in map(r.builtin, r.NAMES)]\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('ctpg', 'jax', 'numpy', 'equinox', 'diffrax')))\n"
    )
    assert _run(code) == str(["ctpg", "ctpg.errors", "ctpg.runs", "ctpg.runs.registry", "ctpg.systems"])


def test_names_and_default():
    assert registry.NAMES == ("missile", "pendulum", "wing_rock") and registry.DEFAULT == registry.NAMES[0] == "missile"
    assert tuple(registry.BUILTIN) == registry.NAMES and registry.builtin("missile") is registry.BUILTIN["missile"]
    with pytest.raises(ConfigError, match="'nope' is not a built-in problem; known: missile, pendulum, wing_rock"):
        registry.builtin("nope")


@pytest.mark.parametrize("name", registry.NAMES)
def test_cases_and_schedules_are_the_toml_files_of_the_folder(name):
    """The cases are the folder's TOML files (the default first, then the reproduced ones, then the rest by name),
    each valid TOML; the schedules likewise, under ``schedules/``; the record names the module with ``SYSTEM``."""
    b = registry.builtin(name)
    folder = SRC / "systems" / name / "configs"
    assert sorted(b.cases) == sorted(p.stem for p in folder.glob("*.toml"))
    assert sorted(b.schedules) == sorted(p.stem for p in (folder / "schedules").glob("*.toml"))
    assert b.cases[0] == b.default_case and b.cases[1 : len(b.reproduced)] == tuple(c for c in b.reproduced if c != b.default_case)
    assert b.module == f"ctpg.systems.{name}" and set(b.paper_table) <= set(b.reproduced or b.cases)
    for case in b.cases:
        tomllib.loads(b.config_text(f"{case}.toml"))
    for schedule in b.schedules:
        tomllib.loads(b.config_text("schedules", f"{schedule}.toml"))


def test_the_missile_record():
    b = registry.builtin("missile")
    assert b.cases[:4] == ("base", "unscaled", "discrete", "constant") and {"robust", "lpv", "lpv_sparse", "signoff"} < set(b.cases)
    assert b.schedules == ("paper", "fast") and b.reproduced == ("base", "unscaled", "discrete")
    assert set(b.paper_table) == set(b.reproduced) and b.paper_table["base"]["J"] == 1.993292


@pytest.mark.parametrize("name", registry.NAMES)
def test_the_system_is_loaded_on_first_use(name):
    system = registry.system(name)
    assert isinstance(system, System) and system.name == name and registry.builtin(name).system() is system
    assert system is __import__(f"ctpg.systems.{name}", fromlist=["SYSTEM"]).SYSTEM


def test_a_record_must_name_its_own_cases(tmp_path):
    with pytest.raises(SystemDefinitionError, match=r"reproduced \['fancy'\] not among its cases \['a', 'b'\]"):
        registry.Builtin("x", "m", tmp_path, ("a", "b"), "a", reproduced=("fancy",))
    with pytest.raises(SystemDefinitionError, match="default_case"):
        registry.Builtin("x", "m", tmp_path, ("a",), "c")


def test_the_toml_files_are_package_data():
    """Every TOML file under ``ctpg/systems`` matches a pattern of ``[tool.setuptools.package-data]``, so it is installed."""
    patterns = tomllib.loads((SRC.parents[1] / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["ctpg"]
    files = [p.relative_to(SRC).as_posix() for p in (SRC / "systems").rglob("*.toml")]
    assert files and [f for f in files if not any(fnmatch.fnmatch(f, pat) and f.count("/") == pat.count("/") for pat in patterns)] == []


@pytest.mark.parametrize("name", registry.NAMES)
def test_a_system_package_exports_its_own_names(name):
    """Explicit imports and ``__all__``: no jax, jnp or eqx in the namespace; every name of ``__all__`` is there."""
    import importlib

    module = importlib.import_module(f"ctpg.systems.{name}")
    assert [n for n in ("jax", "jnp", "eqx", "np") if hasattr(module, n)] == []
    assert "SYSTEM" in module.__all__ and [n for n in module.__all__ if not hasattr(module, n)] == []
    star: dict = {}
    exec(f"from ctpg.systems.{name} import *", star)
    assert sorted(set(star) - {"__builtins__"}) == sorted(module.__all__)
