"""The package's layers: imports point down only (module level and inside functions), no import circle,
``import ctpg`` stays light, and ``ctpg.tune`` without a run directory writes and imports nothing above it.

model < solve < optimise < signoff < reporting < runs < cli; the systems use model, solve and signoff only.
"""

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "ctpg"
LAYERS = ["model", "solve", "optimise", "signoff", "reporting", "runs", "cli"]
SYSTEM_USES = {"model", "solve", "signoff"}


def _module(path: Path, src: Path = SRC) -> str:
    parts = list(path.relative_to(src.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, src: Path = SRC) -> list[tuple[int, str]]:
    """Every ctpg module ``path`` imports, anywhere in the file (``from ctpg.x import y`` gives ``ctpg.x.y``
    when that is a module, else ``ctpg.x``)."""
    me = _module(path, src)
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("ctpg")]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                pkg = me.split(".")[: len(me.split(".")) - node.level + (path.name == "__init__.py")]
                base = ".".join([*pkg, *([base] if base else [])])
            if base.startswith("ctpg"):
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    out.append((node.lineno, sub if _exists(sub, src) else base))
    return out


def _exists(mod: str, src: Path = SRC) -> bool:
    p = src.parent / Path(*mod.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


def _layer(mod: str) -> str | None:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else None


FILES = sorted(SRC.rglob("*.py"))


#: Modules beside the layer folders: below every layer, importing nothing of ctpg (the error family).
FLOOR = {"ctpg.errors"}


def test_every_module_is_in_a_layer_folder():
    outside = [_module(f) for f in FILES if _layer(_module(f)) not in (*LAYERS, "systems", None) and _module(f) not in FLOOR]
    assert outside == []


def test_the_floor_imports_nothing_of_ctpg():
    """``ctpg.errors`` sits below the model layer: every layer may import it, so it imports no ctpg module."""
    assert {m: _imports(SRC / (m.split(".", 1)[1] + ".py")) for m in FLOOR} == {m: [] for m in FLOOR}


def upward_imports(src: Path) -> list[str]:
    """The imports under ``src`` (a ``ctpg`` folder) that break the layering."""
    bad = []
    for f in sorted(src.rglob("*.py")):
        me = _module(f, src)
        la = _layer(me)
        if la is None:  # ctpg/__init__.py: the flat public API may gather from every layer
            continue
        for line, mod in _imports(f, src):
            lb = _layer(mod)
            if lb is None or lb == la or mod in FLOOR:
                continue
            if la == "systems":
                ok = lb in SYSTEM_USES
            elif lb == "systems":
                ok = la in ("runs", "cli")  # the registry of built-ins, and the command-line tool
            else:
                ok = LAYERS.index(lb) < LAYERS.index(la)
            if not ok:
                bad.append(f"{f.relative_to(src)}:{line}: {me} imports {mod}")
    return bad


def test_imports_point_down_the_layers():
    assert upward_imports(SRC) == []


def test_no_import_circle():
    """No cycle among ctpg's modules (a package counts as its __init__)."""
    graph = {_module(f): {m for _, m in _imports(f) if m != _module(f) and m != "ctpg"} for f in FILES}
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                cycles.append(" -> ".join([*stack[stack.index(n):], n]))
            elif n not in state:
                visit(n, [*stack, n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def test_the_layer_check_sees_upward_imports(tmp_path):
    """The check can fail: an in-function import of the optimiser in model/, and a system using runs/."""
    root = tmp_path / "ctpg"
    for rel, text in {"__init__.py": "", "model/__init__.py": "", "optimise/__init__.py": "", "optimise/phases.py": "",
                      "runs/__init__.py": "", "runs/config.py": "", "systems/__init__.py": "",
                      "model/bad.py": "def f():\n    from ctpg.optimise.phases import Adam\n    return Adam\n",
                      "systems/plant.py": "from ctpg.runs import config\nfrom ctpg.model import bad\n"}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    assert upward_imports(root) == ["model/bad.py:2: ctpg.model.bad imports ctpg.optimise.phases",
                                    "systems/plant.py:1: ctpg.systems.plant imports ctpg.runs.config"]


LIGHT = """
import sys, ctpg
ctpg.Problem, ctpg.Ensemble, ctpg.Interpolating, ctpg.tune, ctpg.Adam, ctpg.BFGS, ctpg.Scenarios  # the model, solve, optimise names
heavy = ("matplotlib", "tqdm", "ctpg.cli", "ctpg.reporting", "ctpg.runs", "ctpg.signoff", "control")
print([m for m in sys.modules if m.split(".")[0] in heavy or any(m.startswith(h + ".") or m == h for h in heavy)])
"""

TUNE = """
import sys, os, json
import jax
jax.config.update("jax_enable_x64", True)
import ctpg
from ctpg.systems.pendulum import pendulum_problem
prob = pendulum_problem(theta0=(0.0,), theta_ref=(0.3,), T=0.3)
before = sorted(os.listdir("."))
res = ctpg.tune(prob, phases=(ctpg.Adam(iterations=2),))
heavy = ("matplotlib", "tqdm", "ctpg.cli", "ctpg.reporting", "ctpg.runs")
print(json.dumps({"loaded": [m for m in sys.modules if any(m == h or m.startswith(h + ".") for h in heavy)],
                  "files": sorted(os.listdir(".")) != before, "n": len(res.history)}))
"""


def test_import_ctpg_is_light():
    """Using the model, solve and optimise names loads no plotting, progress bar, file, sign-off or command-line module."""
    out = subprocess.run([sys.executable, "-c", LIGHT], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


SIMULATE_ONLY = """
import sys
from ctpg.cli.main import main
assert main(["simulate", "pendulum", "--gains", "5,0.5,1", "--scenario", "theta0=0.5,theta_ref=0"]) == 0
heavy = ("control", "matplotlib", "scipy.stats", "jax2onnx", "onnxruntime")
print([m for m in sys.modules if any(m == h or m.startswith(h + ".") for h in heavy)], file=sys.stderr)
"""


@pytest.mark.slow
def test_a_command_imports_control_matplotlib_and_scipy_stats_only_where_needed():
    """``ctpg simulate`` without figures loads no python-control, matplotlib, scipy.stats or ONNX (over 1 s of CPU
    for each process that would)."""
    out = subprocess.run([sys.executable, "-c", SIMULATE_ONLY], capture_output=True, text=True, check=True)
    assert out.stderr.strip().splitlines()[-1] == "[]"


SIDE_EFFECTS = """
import json, os, signal, sys
env, sigint, sigterm, before = dict(os.environ), signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM), set(sys.modules)
import ctpg
version = ctpg.__version__
print(json.dumps({"env": {k: v for k, v in os.environ.items() if env.get(k) != v},
                  "sigint": signal.getsignal(signal.SIGINT) is sigint, "sigterm": signal.getsignal(signal.SIGTERM) is sigterm,
                  "loaded": sorted(m for m in set(sys.modules) - before if m.split(".")[0] in ("jax", "jaxlib", "numpy", "ctpg")
                                   and m not in ("ctpg",)),
                  "version": version}))
"""


def test_importing_ctpg_has_no_side_effects():
    """``import ctpg`` sets no environment variable, installs no signal handler and imports nothing of its own or
    of JAX; the version comes from the package metadata."""
    from importlib import metadata

    env = {k: v for k, v in os.environ.items() if k != "TF_CPP_MIN_LOG_LEVEL"}
    out = subprocess.run([sys.executable, "-c", SIDE_EFFECTS], capture_output=True, text=True, check=True, env=env)
    assert json.loads(out.stdout) == {"env": {}, "sigint": True, "sigterm": True, "loaded": [],
                                      "version": metadata.version("ctpg")}


def test_every_public_name_resolves_to_its_module():
    import ctpg

    missing = [n for n in ctpg.__all__ if getattr(ctpg, n, None) is None]
    assert missing == [] and set(dir(ctpg)) == set(ctpg.__all__)
    assert ctpg.Problem is __import__("ctpg.model.problem", fromlist=["Problem"]).Problem


HELP = """
import sys
from ctpg.cli.main import main
for argv in (["--help"], ["train", "--help"], ["simulate", "--help"], ["train"], ["simulate", "missile", "--gains", "x"]):
    try:
        main(argv)
    except SystemExit as exc:
        assert exc.code in (0, 2), exc.code
print(sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "equinox", "diffrax", "matplotlib", "control")))
"""


def test_help_and_argument_errors_import_no_jax():
    out = subprocess.run([sys.executable, "-c", HELP], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"
    assert "usage: ctpg train" in out.stdout and "ctpg simulate: error: argument --gains" in out.stderr


#: Standard-library modules one layer alone may use: the command line is parsed in cli/, figures are drawn in reporting/.
ONLY_IN = {"argparse": "cli", "matplotlib": "reporting"}


def _third_party(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.append((node.lineno, node.module.split(".")[0]))
    return out


def test_argparse_only_in_cli_and_matplotlib_only_in_reporting():
    bad = [f"{f.relative_to(SRC)}:{line}: {mod}" for f in FILES for line, mod in _third_party(f)
           if mod in ONLY_IN and _layer(_module(f)) != ONLY_IN[mod]]
    assert bad == []


def _private_imports(path: Path, root: Path = SRC) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ctpg"):
            out += [f"{path.relative_to(root)}:{node.lineno}: {a.name} from {node.module}" for a in node.names
                    if a.name.startswith("_") and not a.name.startswith("__")]
    return out


def test_no_private_name_is_imported_from_another_module():
    """A module's ``_private`` names stay inside it: what another module needs is public."""
    assert [line for f in FILES for line in _private_imports(f)] == []


def test_the_rules_see_a_private_import_and_matplotlib_outside_reporting(tmp_path):
    f = tmp_path / "bad.py"
    f.write_text("from ctpg.solve.ensemble import _hidden, public\nimport matplotlib.pyplot as plt\n")
    assert [line.split(": ", 1)[1] for line in _private_imports(f, tmp_path)] == ["_hidden from ctpg.solve.ensemble"]
    assert _third_party(f) == [(1, "ctpg"), (2, "matplotlib")]


@pytest.mark.slow
@pytest.mark.parametrize("script", [TUNE])
def test_tune_without_a_run_directory_writes_and_imports_nothing_above_it(tmp_path, script):
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=tmp_path)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res == {"loaded": [], "files": False, "n": 3}
    assert list(tmp_path.iterdir()) == []
