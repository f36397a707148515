"""Shared fixtures: float64, small problems, and compiled ensembles reused across tests."""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# One host device in the test process (ctpg's CLI would otherwise ask for one per core);
# the multi-device path is tested in a subprocess (test_ensemble.py). XLA's backend optimisation off:
# the suite is dominated by compiling, not running (tests/test_gradients.py's adjoint and finite-difference
# checks: 217 s of CPU with it, 170 s without, the same 18 tests passing); the CLI and the library
# compile with XLA's defaults.
XLA_TEST_FLAGS = "--xla_backend_optimization_level=0"
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count=1 {XLA_TEST_FLAGS}")


def xla_flags(devices: int) -> str:
    """``XLA_FLAGS`` for a subprocess of the suite with ``devices`` host devices (and the suite's compile options,
    so that it shares the session's compilation cache)."""
    return f"--xla_force_host_platform_device_count={devices} {XLA_TEST_FLAGS}"
# JAX's persistent compilation cache, fresh for each session, shared by the pytest-xdist workers
# and the subprocesses the CLI tests start (they inherit the environment): a function compiled
# once (the small pendulum's training step, say) is loaded, not compiled again, by the next test
# or process that builds the same one. The same compiled code either way: no result changes
# (tests/test_faults.py alone: 209 s without, 171 s with it).
# CTPG_CACHE_DIR points the CLI's own cache there too, never at the user's ~/.cache/ctpg.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _JAX_CACHE = tempfile.mkdtemp(prefix="ctpg-tests-jax-cache-")
    atexit.register(shutil.rmtree, _JAX_CACHE, ignore_errors=True)  # by the process that made it
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _JAX_CACHE
os.environ["CTPG_CACHE_DIR"] = os.environ["JAX_COMPILATION_CACHE_DIR"]
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
# As the CLI does (ctpg.solve.cache): equinox's run-time checks as NaN, not host callbacks, so that
# the simulations on a saved time grid (simulate, validate) can be cached too.
os.environ.setdefault("EQX_ON_ERROR", "nan")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ctpg.runs.config import method_class  # noqa: E402
from ctpg.solve.ensemble import Ensemble  # noqa: E402
from ctpg.solve.gradients import Interpolating  # noqa: E402
from ctpg.systems.linear import lqr_problem  # noqa: E402
from ctpg.systems.pendulum import pendulum_problem  # noqa: E402

# Linear-quadratic case (a): a lightly damped oscillator under a fixed stabilising gain.
LQR = dict(
    A=np.array([[0.0, 1.0], [-1.0, -0.5]]),
    B=np.array([[0.0], [1.0]]),
    Q=np.diag([1.0, 0.5]),
    R=np.array([[0.2]]),
    S=np.diag([0.5, 0.3]),
    W0=np.array([[-0.5, -0.3]]),
    x0s=np.array([[1.0, 0.0], [0.0, 1.0], [0.5, -0.5]]),
    T=2.0,
)


# The interpolating adjoint with its own error-controlled backward solve (the default
# integrates the costate on the forward steps).
ADAPTIVE_INTERPOLATING = "interpolating-adaptive"


class EnsembleCache:
    """Builds each (problem, method) ensemble once per session."""

    def __init__(self, problem):
        self.problem = problem
        self._cache = {}

    def __getitem__(self, name):
        if name not in self._cache:
            method = Interpolating(grid="adaptive") if name == ADAPTIVE_INTERPOLATING else method_class(name)()
            self._cache[name] = Ensemble(self.problem, method)
        return self._cache[name]


@pytest.fixture(scope="session")
def lqr_tight():
    """Case (a) at tight solver tolerances (rtol 1e-10, atol 1e-12)."""
    kw = {k: LQR[k] for k in ("A", "B", "Q", "R", "S", "W0", "x0s")}
    return EnsembleCache(lqr_problem(**kw, T=LQR["T"], rtol=1e-10, atol=1e-12))


@pytest.fixture(scope="session")
def lqr_default():
    """Case (a) at the paper's default tolerances (rtol 1e-3, atol 1e-6)."""
    kw = {k: LQR[k] for k in ("A", "B", "Q", "R", "S", "W0", "x0s")}
    return EnsembleCache(lqr_problem(**kw, T=LQR["T"], rtol=1e-3, atol=1e-6))


@pytest.fixture(scope="session")
def pendulum_tight():
    """Case (b): pendulum, NN-scheduled PID with bounded gains, 6 scenarios, rtol 1e-10."""
    return EnsembleCache(pendulum_problem(rtol=1e-10, atol=1e-12))


@pytest.fixture(scope="session")
def pendulum_default():
    """Case (b) at the paper's default tolerances."""
    return EnsembleCache(pendulum_problem(rtol=1e-3, atol=1e-6))


@pytest.fixture(scope="session")
def pendulum_p():
    """A generic (seeded, perturbed) parameter vector for the pendulum policy."""
    prob = pendulum_problem()
    rng = np.random.default_rng(1)
    return np.asarray(prob.p0) + 0.3 * rng.standard_normal(prob.n_params)


def trained_run(tmp_path_factory, argv):
    """Run ``ctpg train`` with ``argv`` (the problem and its options) into a fresh folder; its path."""
    from ctpg.cli import main as cli

    out = tmp_path_factory.mktemp("runs") / "run"
    assert cli.main(["train", *argv, "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def small_config(tmp_path_factory, request):
    """The module's ``SMALL`` TOML text written to a file; its path."""
    f = tmp_path_factory.mktemp("cfg") / "small.toml"
    f.write_text(request.module.SMALL)
    return str(f)


def directional_fd(cost, p, d, h):
    """Fourth-order central difference of ``cost`` at ``p`` along ``d``."""
    f = lambda a: float(cost(p + a * d).J)
    return (8 * (f(h) - f(-h)) - (f(2 * h) - f(-2 * h))) / (12 * h)


def check_against_direct_and_fd(problem, p, ref, *, j_rtol, g_rtol, g_atol, fd_rtol, seed=1, h=1e-4):
    """The interpolating ensemble at ``p`` against the ``direct`` result ``ref`` (J to ``j_rtol``, gradient to
    ``g_rtol``/``g_atol``) and its gradient along a seeded random direction against :func:`directional_fd`."""
    from ctpg.solve.gradients import Interpolating

    ens = Ensemble(problem, Interpolating(), devices=1)
    res = ens(p)
    assert res.n_failed == 0
    np.testing.assert_allclose(float(res.J), float(ref.J), rtol=j_rtol)
    np.testing.assert_allclose(np.asarray(res.grad), np.asarray(ref.grad), rtol=g_rtol, atol=g_atol)
    d = np.random.default_rng(seed).standard_normal(np.size(p))
    np.testing.assert_allclose(float(np.asarray(res.grad) @ d), directional_fd(ens, p, d, h), rtol=fd_rtol)
