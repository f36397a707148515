"""Figures: every function writes a readable PNG; the gain-surface numbers are the policy's."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from ctpg import figures
from ctpg.policies import MLP, Bounded
from ctpg.simulation import Trajectories
from ctpg.training import Record

LB, UB = (0.001, 0.001, 0.001), (4.0, 0.2, 2.0)


def synthetic_trajectories(n_t: int = 31, cmds=(-100.0, -25.0, 50.0, 100.0), stop_after: float = 1.0) -> Trajectories:
    """Missile-like histories; the last scenario is NaN after ``stop_after`` s."""
    t = np.linspace(0.0, 3.0, n_t)
    cmds = np.asarray(cmds, float)
    N = cmds.size
    tau = 0.2
    ref = cmds[:, None] * (1 - np.exp(-t / tau))
    az = cmds[:, None] * (1 - np.exp(-t / 0.3) * np.cos(4 * t))
    x = np.zeros((N, n_t, 7))
    x[:, :, 0] = 5000.0 + 10 * t
    x[:, :, 1] = 900.0 - 5 * t
    x[:, :, 2] = np.deg2rad(0.1 * az)
    x[:, :, 3] = np.deg2rad(0.05 * az * np.exp(-t))
    x[:, :, 4] = np.deg2rad(0.08 * az)
    x[:, :, 5] = np.deg2rad(-0.05 * az)
    xc = np.stack([0.01 * az, ref], axis=2)
    y = np.zeros((N, n_t, 7))
    y[:, :, 0] = az
    y[:, :, 4] = np.abs(x[:, :, 2])
    y[:, :, 5] = x[:, :, 1] / 300.0
    y[:, :, 6] = x[:, :, 0]
    r = np.broadcast_to(cmds[:, None, None], (N, n_t, 1)).copy()
    K = np.stack([1 + 0.5 * np.sin(t) + 0 * az, 0.05 + 0.01 * t + 0 * az, 0.5 + 0.1 * np.cos(t) + 0 * az], axis=2)
    u = np.deg2rad(-0.06 * az)[:, :, None]
    L = (az - ref) ** 2 / (1 + np.abs(cmds[:, None]))
    status = np.zeros(N, np.int32)
    t_end = np.full(N, t[-1])
    late = t > stop_after
    for a in (x, xc, y, r, K, u):
        a[-1, late] = np.nan
    L[-1, late] = np.nan
    status[-1], t_end[-1] = 1, stop_after
    return Trajectories(
        t=t, x=x, xc=xc, y=y, r=r, K=K, u=u, L=L, cost=np.nansum(L, axis=1) * (t[1] - t[0]),
        status=status, t_end=t_end, final_state=x[:, -1],
    )


def records(n_adam: int = 12, n_bfgs: int = 8, failed_at=(3, 15)) -> list[Record]:
    out = []
    for i in range(n_adam + n_bfgs + 1):
        phase = "init" if i == 0 else ("adam" if i <= n_adam else "bfgs")
        out.append(Record(
            iteration=i, phase=phase, J=100.0 * math.exp(-0.3 * i) + 1.0, grad_norm=1.0 / (i + 1),
            n_failed=2 if i in failed_at else 0, wall_s=0.1 * i, iter_s=0.1, evals=1, fwd_steps=10, bwd_steps=10,
        ))
    return out


@pytest.fixture(scope="module")
def traj() -> Trajectories:
    return synthetic_trajectories()


@pytest.fixture(scope="module")
def policy() -> Bounded:
    return Bounded(MLP([3, 4, 3], ["tanh", "linear"], seed=3), LB, UB)


def read_png(path) -> np.ndarray:
    assert path.exists() and path.stat().st_size > 1000, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    h, w = img.shape[:2]
    assert 300 <= h <= 3000 and 400 <= w <= 3500, (path, img.shape)
    assert img[..., :3].std() > 0.01  # not a blank canvas
    return img


def test_no_figures_left_open(traj, policy, tmp_path):
    before = plt.get_fignums()
    figures.single_simulation_plot(traj, 0, tmp_path / "one.png", "scenario 0")
    figures.learning_curves({"base": records()}, tmp_path / "lc.png")
    assert plt.get_fignums() == before


def test_learning_curve_single_with_failures(tmp_path):
    path = figures.learning_curves({"base": records()}, tmp_path / "sub" / "lc.png", title="Base case")
    assert path == tmp_path / "sub" / "lc.png"
    read_png(path)


def test_learning_curves_several_cases(tmp_path):
    curves = {
        "base": records(),
        "unscaled": records(n_adam=15, n_bfgs=0, failed_at=()),
        "discrete": [dict(iteration=r.iteration, phase=r.phase, J=r.J * 2, n_failed=r.n_failed) for r in records(8, 4)],
    }
    read_png(figures.learning_curves(curves, tmp_path / "lc3.png"))
    bad = records(3, 2)
    bad[2] = dataclasses.replace(bad[2], J=float("inf"))  # non-finite J is skipped on the log axis
    read_png(figures.learning_curves({"a": bad}, tmp_path / "lc_inf.png"))
    with pytest.raises(ValueError):
        figures.learning_curves({}, tmp_path / "none.png")


def test_missile_time_histories(traj, tmp_path):
    paths = figures.missile_time_histories(traj, tmp_path / "hist", prefix="base_")
    names = [p.name for p in paths]
    assert names == [f"base_{k}_history.png" for k in ("output", "input", "state", "gain")]
    for p in paths:
        read_png(p)
    # explicit commands, (N,) and wrong shape
    cmds = traj.r[:, 0, 0].copy()
    cmds[-1] = 100.0
    assert len(figures.missile_time_histories(traj, tmp_path / "h2", az_cmd=cmds, show_ref=False)) == 4
    with pytest.raises(ValueError):
        figures.missile_time_histories(traj, tmp_path / "h3", az_cmd=np.zeros(3))


def test_single_simulation_plot(traj, tmp_path):
    read_png(figures.single_simulation_plot(traj, 1, tmp_path / "s1.png", "scenario 1"))
    read_png(figures.single_simulation_plot(traj, -1, tmp_path / "s_stop.png", "stopped scenario"))
    with pytest.raises(IndexError):
        figures.single_simulation_plot(traj, 4, tmp_path / "bad.png", "x")


def test_gain_surface_data_matches_policy(policy):
    n = 9
    data = figures.gain_surface_data(policy, h=5000.0, n=n)
    assert data.gains.shape == (3, n, n)
    assert data.alpha_deg.shape == data.mach.shape == (n, n)
    np.testing.assert_allclose(data.alpha_deg[:, 0], np.linspace(0, 45, n))
    np.testing.assert_allclose(data.mach[0], np.linspace(0.5, 3.0, n))
    lo, hi = np.asarray(LB)[:, None, None], np.asarray(UB)[:, None, None]
    assert np.all(data.gains > lo) and np.all(data.gains < hi)
    for i, j in ((0, 0), (3, 7), (n - 1, n - 1)):
        x = jnp.array([math.radians(data.alpha_deg[i, j]), data.mach[i, j], 5000.0])
        np.testing.assert_allclose(data.gains[:, i, j], np.asarray(policy(x)), rtol=1e-12, atol=1e-14)
    # the gains do depend on the inputs (not a constant surface)
    assert np.ptp(data.gains[0]) > 0


def test_gain_surface_data_plain_callable():
    f = lambda x: jnp.stack([x[0], x[1], x[2] / 1000.0])  # noqa: E731
    data = figures.gain_surface_data(f, h=2000.0, alpha_max_deg=30.0, mach_range=(1.0, 2.0), n=5)
    np.testing.assert_allclose(data.gains[0], np.deg2rad(data.alpha_deg), rtol=1e-12)
    np.testing.assert_allclose(data.gains[1], data.mach, rtol=1e-12)
    np.testing.assert_allclose(data.gains[2], 2.0, rtol=1e-12)
    assert jax.numpy.zeros(()).dtype == jnp.float64


def test_gain_surfaces_png(policy, tmp_path):
    read_png(figures.gain_surfaces(policy, tmp_path / "gs.png", n=11))
