"""Figures of the missile example (paper, Section 5): learning curves, histories, gain surfaces.

Every function draws one or more PNGs and returns their paths. Figures are built
with the object-oriented API (:class:`matplotlib.figure.Figure` rendered by the
Agg canvas), so nothing touches pyplot's global figure registry or the session's
backend: importing this module from a notebook or a GUI program changes nothing
there, and no figure is left open.

- :func:`learning_curves`: cost ``J`` against iteration (log scale), one line per
  case, with the Adam -> BFGS switch and the iterations with failed scenarios marked.
- :func:`missile_time_histories`: ``output_history.png``, ``input_history.png``,
  ``state_history.png`` and ``gain_history.png`` with every scenario overlaid,
  coloured by its command ``a_z_cmd`` (one shared colour bar).
- :func:`gain_surfaces` / :func:`gain_surface_data`: ``K_A, K_I, K_R`` over
  ``|alpha|`` and ``M`` at a fixed altitude, as 3-D surfaces.
- :func:`single_simulation_plot`: a compact 2x2 summary of one scenario.

Signal layouts are those of :mod:`ctpg.systems.missile` (mirrored below so the
figures do not import the system module): ``x = [h, V, alpha, q, theta, delta,
delta_dot]``, ``xc = [x_int, a_z_ref]``, ``y = [a_z, q, V, gamma, |alpha|, M, h]``,
``r = [a_z_cmd]``, ``u = [delta_c]``, ``K = [K_A, K_I, K_R]``; angles in rad in
the data, shown in deg. Points after a scenario stopped early are NaN in
:class:`ctpg.simulation.Trajectories`; lines simply end there and the last valid
point is marked with a cross.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import BoundaryNorm, ListedColormap, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from ctpg.simulation import Trajectories

PathLike = str | os.PathLike[str]

# Signal layouts of ctpg.systems.missile (kept in sync by hand; see the module docstring).
_X_H, _X_V, _X_ALPHA, _X_Q, _X_THETA, _X_DELTA = range(6)
_XC_AZ_REF = 1
_Y_AZ = 0
_R_AZ_CMD = 0
_U_DELTA_C = 0
_GAIN_LABELS = (r"$K_A$", r"$K_I$", r"$K_R$")

DPI = 130
_CMAP = "coolwarm"
_RAD2DEG = 180.0 / math.pi


# ------------------------------------------------------------------ plumbing
def _new_figure(figsize: tuple[float, float], layout: str | None = "constrained") -> Figure:
    """A figure outside pyplot's registry, rendered by Agg."""
    fig = Figure(figsize=figsize, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: PathLike, dpi: int = DPI, tight: bool = False) -> Path:
    """Write ``fig`` as PNG (parent folders created) and release it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    extra: dict[str, Any] = dict(bbox_inches="tight", pad_inches=0.2) if tight else {}
    try:
        fig.savefig(path, dpi=dpi, format="png", facecolor="white", **extra)
    finally:
        fig.clear()
    return path


def _field(rec: Any, name: str) -> Any:
    """``rec.name`` for a :class:`ctpg.training.Record`, ``rec[name]`` for a mapping (e.g. a CSV row)."""
    return rec[name] if isinstance(rec, Mapping) else getattr(rec, name)


def _first_finite(a: np.ndarray) -> np.ndarray:
    """Per row of ``a`` (N, T), the first finite value (NaN where there is none)."""
    a = np.asarray(a, float)
    ok = np.isfinite(a)
    idx = np.argmax(ok, axis=1)
    out = a[np.arange(a.shape[0]), idx]
    return np.where(ok.any(axis=1), out, np.nan)


def _last_valid_index(traj: Trajectories) -> np.ndarray:
    """Per scenario, the index of the last save point with a finite state (-1 if none)."""
    ok = np.all(np.isfinite(traj.x), axis=2)
    T = ok.shape[1]
    last = T - 1 - np.argmax(ok[:, ::-1], axis=1)
    return np.where(ok.any(axis=1), last, -1)


def _stopped(traj: Trajectories) -> np.ndarray:
    """Scenarios whose histories end before the last save time (NaN tail)."""
    last = _last_valid_index(traj)
    return last < traj.t.shape[0] - 1


def _commands(traj: Trajectories, az_cmd: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(cmd (N,), cmd_history (N, T))`` from ``az_cmd`` ((N,) or (N, T)) or from ``traj.r``."""
    N, T = traj.x.shape[:2]
    if az_cmd is None:
        hist = np.asarray(traj.r, float)[:, :, _R_AZ_CMD]
    else:
        a = np.asarray(az_cmd, float)
        if a.shape == (N,):
            hist = np.broadcast_to(a[:, None], (N, T)).copy()
        elif a.shape == (N, T):
            hist = a
        else:
            raise ValueError(f"az_cmd must have shape ({N},) or ({N}, {T}), got {a.shape}")
    cmd = _first_finite(hist)
    return np.nan_to_num(cmd, nan=0.0), hist


def _darkened(rgba: np.ndarray, max_luminance: float = 0.62) -> np.ndarray:
    """Scale down pale colours (the centre of a diverging map) so thin lines stay visible on white."""
    rgba = np.array(rgba, float)
    lum = rgba[..., :3] @ np.array([0.299, 0.587, 0.114])
    scale = np.minimum(1.0, max_luminance / np.maximum(lum, 1e-12))
    rgba[..., :3] *= scale[..., None]
    return rgba


def _command_colours(cmd: np.ndarray) -> tuple[np.ndarray, ScalarMappable | None, np.ndarray | None]:
    """Colours for the scenarios' commands, the mappable for one shared colour bar and its ticks.

    A few distinct commands (the paper's grid has nine) get a discrete colour bar
    with a tick per command; more get a continuous one; a single command gets one
    plain colour and no colour bar (``None``).
    """
    cmd = np.asarray(cmd, float)
    levels = np.unique(np.round(cmd, 9))
    if levels.size <= 1:
        return np.tile(matplotlib.colors.to_rgba("C0"), (cmd.size, 1)), None, None
    base = _darkened(matplotlib.colormaps[_CMAP](np.linspace(0.0, 1.0, 256)))
    ticks: np.ndarray | None
    if levels.size <= 15:
        mids = (levels[1:] + levels[:-1]) / 2
        bounds = np.concatenate([[2 * levels[0] - mids[0]], mids, [2 * levels[-1] - mids[-1]]])
        cmap = ListedColormap(base[np.round(np.linspace(0, 255, levels.size)).astype(int)])
        norm: Normalize = BoundaryNorm(bounds, cmap.N)
        ticks = levels
    else:
        cmap = ListedColormap(base)
        norm = Normalize(float(levels[0]), float(levels[-1]))
        ticks = None
    sm = ScalarMappable(norm=norm, cmap=cmap)
    sm.set_array(levels)
    return sm.to_rgba(cmd), sm, ticks


def _colourbar(
    fig: Figure, sm: ScalarMappable | None, ticks: np.ndarray | None, axes: Sequence[Axes] | np.ndarray
) -> None:
    """One colour bar of the commands for all ``axes`` (none for a single command)."""
    if sm is None:
        return
    cb = fig.colorbar(sm, ax=list(np.ravel(axes)), shrink=0.9, pad=0.02, aspect=30)
    if ticks is not None:
        cb.set_ticks(ticks)
        cb.set_ticklabels([f"{v:g}" for v in ticks])
    cb.set_label(r"command $a_{z,\mathrm{cmd}}$ [m/s$^2$]")


def _unique_rows(hist: np.ndarray) -> np.ndarray:
    """Indices of the distinct rows of ``hist`` (NaN treated as a value), in first-seen order."""
    key = np.nan_to_num(np.round(hist, 9), nan=1e300)
    _, idx = np.unique(key, axis=0, return_index=True)
    return np.sort(idx)


def _representatives(hist: np.ndarray, last: np.ndarray) -> list[int]:
    """For each distinct row of ``hist``, the scenario with that row that ran longest."""
    key = np.nan_to_num(np.round(hist, 9), nan=1e300)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = np.ravel(inverse)
    return [int(np.flatnonzero(inverse == g)[np.argmax(last[inverse == g])]) for g in np.unique(inverse)]


def _overlay(
    ax: Axes,
    t: np.ndarray,
    data: np.ndarray,
    colours: np.ndarray,
    last: np.ndarray,
    stopped: np.ndarray,
    lw: float = 0.9,
) -> None:
    """All scenarios' ``data`` (N, T) against ``t``, one colour each; crosses where one stopped."""
    for i in range(data.shape[0]):
        ax.plot(t, data[i], color=colours[i], lw=lw, alpha=0.85)
    for i in np.nonzero(stopped & (last >= 0))[0]:
        ax.plot(t[last[i]], data[i, last[i]], "x", color="black", ms=6, mew=1.5, zorder=5)


def _stopped_handle() -> Line2D:
    return Line2D([], [], ls="none", marker="x", color="black", ms=6, mew=1.5, label="stopped early")


# ------------------------------------------------------------ learning curve
def learning_curves(
    curves: Mapping[str, Sequence[Any]],
    path: PathLike,
    title: str = "Learning curve",
    *,
    dpi: int = DPI,
) -> Path:
    """Cost ``J`` against iteration on a log axis, one line per entry of ``curves``; returns ``path``.

    ``curves`` maps a label (e.g. ``"base"``, ``"unscaled"``, ``"discrete"``) to a
    training history: :class:`ctpg.training.Record` objects (or mappings with the
    same keys) having ``iteration``, ``phase`` (``init``/``adam``/``bfgs``), ``J`` and
    ``n_failed``. Non-finite or non-positive ``J`` are left out (log axis).

    With one curve the BFGS phase is shaded and the switch drawn as a vertical
    line; with several, each curve gets a diamond at its first BFGS iterate.
    Iterations with failed scenarios (``n_failed > 0``) are marked with red crosses.
    """
    if not curves:
        raise ValueError("learning_curves: no curves given")
    fig = _new_figure((7.5, 4.6))
    ax = fig.add_subplot(1, 1, 1)
    single = len(curves) == 1
    extra: list[Any] = []
    any_failed = any_switch = False
    subtitle = ""
    for k, (label, records) in enumerate(curves.items()):
        if len(records) == 0:
            raise ValueError(f"learning_curves: curve {label!r} is empty")
        it = np.array([float(_field(r, "iteration")) for r in records])
        J = np.array([float(_field(r, "J")) for r in records])
        phase = np.array([str(_field(r, "phase")) for r in records])
        failed = np.array([int(float(_field(r, "n_failed"))) for r in records]) > 0
        order = np.argsort(it, kind="stable")
        it, J, phase, failed = it[order], J[order], phase[order], failed[order]
        ok = np.isfinite(J) & (J > 0)
        Jp = np.where(ok, J, np.nan)
        colour = f"C{k % 10}"
        n_fail = int(failed.sum())
        lab = f"{label}  (final J = {J[ok][-1]:.4g})" if ok.any() else f"{label}  (no finite J)"
        ax.plot(it, Jp, color=colour, lw=1.4, label=lab)
        if failed.any():
            any_failed = True
            ax.plot(it[failed & ok], Jp[failed & ok], "x", color="red", ms=6, mew=1.5, zorder=5)
        bfgs = np.nonzero(phase == "bfgs")[0]
        if bfgs.size:
            any_switch = True
            i0 = bfgs[0]
            if single:
                x0 = it[i0 - 1] if i0 > 0 else it[i0]
                ax.axvspan(x0, it[-1], color="0.85", alpha=0.6, lw=0, zorder=0)
                ax.axvline(x0, color="0.3", ls="--", lw=1.0)
            elif ok[i0]:
                ax.plot(it[i0], Jp[i0], "D", color=colour, mec="black", ms=6, zorder=6)
        if single and n_fail:
            subtitle = f"\n{n_fail} of {len(records)} iterates with failed scenarios"
    ax.set_title(title + subtitle)
    if any_switch:
        if single:
            extra.append(Patch(facecolor="0.85", edgecolor="0.3", ls="--", label="BFGS phase (after Adam)"))
        else:
            extra.append(Line2D([], [], ls="none", marker="D", color="0.6", mec="black", label="Adam → BFGS"))
    if any_failed:
        extra.append(Line2D([], [], ls="none", marker="x", color="red", ms=6, mew=1.5, label="failed scenarios > 0"))
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost $J$ (log scale)")
    ax.grid(True, which="major", alpha=0.4)
    ax.grid(True, which="minor", alpha=0.15)
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=handles + extra, loc="upper right", fontsize=9, framealpha=0.9)
    return _save(fig, path, dpi)


# ------------------------------------------------------------ time histories
def missile_time_histories(
    traj: Trajectories,
    out_dir: PathLike,
    az_cmd: np.ndarray | None = None,
    prefix: str = "",
    *,
    show_ref: bool = True,
    dpi: int = DPI,
) -> list[Path]:
    """The paper's four history figures with all scenarios overlaid; returns their paths.

    Writes, in ``out_dir`` (created if needed), ``{prefix}output_history.png``
    (``a_z`` with the commands dashed and, if ``show_ref``, the reference-model
    output ``a_z_ref`` dotted), ``{prefix}input_history.png`` (``delta_c``),
    ``{prefix}state_history.png`` (``h, V, alpha, q, theta, delta``) and
    ``{prefix}gain_history.png`` (``K_A, K_I, K_R``), in that order.

    Scenarios are coloured by their command: ``az_cmd`` of shape (N,) or (N, T)
    in m/s^2, or, when ``None``, ``traj.r[..., 0]``. ``prefix`` is prepended to the
    file names only.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(traj.t, float)
    N = traj.x.shape[0]
    cmd, cmd_hist = _commands(traj, az_cmd)
    colours, sm, ticks = _command_colours(cmd)
    last = _last_valid_index(traj)
    stopped = _stopped(traj)
    n_stop = int(stopped.sum())
    count = f"{N} scenario{'s' if N != 1 else ''}" + (f", {n_stop} stopped early" if n_stop else "")
    if sm is None and N:
        count += f", $a_{{z,\\mathrm{{cmd}}}}$ = {cmd[0]:g} m/s$^2$"
    paths: list[Path] = []

    # a_z with commands (dashed) and reference model (dotted), one line per distinct command.
    fig = _new_figure((9.0, 5.2))
    ax = fig.add_subplot(1, 1, 1)
    _overlay(ax, t, traj.y[:, :, _Y_AZ], colours, last, stopped)
    handles: list[Any] = [Line2D([], [], color="0.3", lw=1.2, label=r"$a_z$")]
    for i in _unique_rows(cmd_hist):
        ax.plot(t, cmd_hist[i], ls="--", color=colours[i], lw=1.3, alpha=0.9)
    handles.append(Line2D([], [], color="0.3", ls="--", lw=1.3, label=r"$a_{z,\mathrm{cmd}}$"))
    if show_ref:
        ref = np.asarray(traj.xc, float)[:, :, _XC_AZ_REF]
        for i in _representatives(cmd_hist, last):
            ax.plot(t, ref[i], ls=":", color="black", lw=0.9, alpha=0.6)
        handles.append(Line2D([], [], color="black", ls=":", lw=0.9, label=r"$a_{z,\mathrm{ref}}$"))
    if n_stop:
        handles.append(_stopped_handle())
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(r"normal acceleration $a_z$ [m/s$^2$]")
    ax.set_title(f"Output history ({count})")
    ax.set_xlim(t[0], t[-1])
    ax.grid(True, alpha=0.4)
    ax.legend(handles=handles, loc="best", fontsize=9, framealpha=0.9)
    _colourbar(fig, sm, ticks, [ax])
    paths.append(_save(fig, out / f"{prefix}output_history.png", dpi))

    # delta_c
    fig = _new_figure((9.0, 5.2))
    ax = fig.add_subplot(1, 1, 1)
    _overlay(ax, t, np.asarray(traj.u, float)[:, :, _U_DELTA_C] * _RAD2DEG, colours, last, stopped)
    ax.set_xlabel("time t [s]")
    ax.set_ylabel(r"fin command $\delta_c$ [deg]")
    ax.set_title(f"Input history ({count})")
    ax.set_xlim(t[0], t[-1])
    ax.grid(True, alpha=0.4)
    if n_stop:
        ax.legend(handles=[_stopped_handle()], loc="best", fontsize=9)
    _colourbar(fig, sm, ticks, [ax])
    paths.append(_save(fig, out / f"{prefix}input_history.png", dpi))

    # states
    x = np.asarray(traj.x, float)
    panels = (
        (x[:, :, _X_H], "altitude $h$ [m]"),
        (x[:, :, _X_V], "speed $V$ [m/s]"),
        (x[:, :, _X_ALPHA] * _RAD2DEG, r"angle of attack $\alpha$ [deg]"),
        (x[:, :, _X_Q] * _RAD2DEG, "pitch rate $q$ [deg/s]"),
        (x[:, :, _X_THETA] * _RAD2DEG, r"pitch angle $\theta$ [deg]"),
        (x[:, :, _X_DELTA] * _RAD2DEG, r"fin deflection $\delta$ [deg]"),
    )
    fig = _new_figure((12.0, 7.5))
    axes = fig.subplots(3, 2, sharex=True, squeeze=False)
    for ax, (data, label) in zip(axes.ravel(), panels):
        _overlay(ax, t, data, colours, last, stopped, lw=0.8)
        ax.set_ylabel(label)
        ax.set_xlim(t[0], t[-1])
        ax.grid(True, alpha=0.4)
    for ax in axes[-1]:
        ax.set_xlabel("time t [s]")
    if n_stop:
        axes[0, 0].legend(handles=[_stopped_handle()], loc="best", fontsize=8)
    fig.suptitle(f"State history ({count})")
    _colourbar(fig, sm, ticks, axes)
    paths.append(_save(fig, out / f"{prefix}state_history.png", dpi))

    # gains
    K = np.asarray(traj.K, float)
    fig = _new_figure((9.0, 7.5))
    axes = fig.subplots(K.shape[2], 1, sharex=True, squeeze=False)[:, 0]
    for k, ax in enumerate(axes):
        _overlay(ax, t, K[:, :, k], colours, last, stopped, lw=0.8)
        ax.set_ylabel(f"{_GAIN_LABELS[k] if k < 3 else f'K[{k}]'} [-]")
        ax.set_xlim(t[0], t[-1])
        ax.grid(True, alpha=0.4)
    axes[-1].set_xlabel("time t [s]")
    if n_stop:
        axes[0].legend(handles=[_stopped_handle()], loc="best", fontsize=8)
    fig.suptitle(f"Gain history ({count})")
    _colourbar(fig, sm, ticks, axes)
    paths.append(_save(fig, out / f"{prefix}gain_history.png", dpi))
    return paths


# ------------------------------------------------------------- gain surfaces
class GainSurface(NamedTuple):
    """Gains on a grid: ``gains[k, i, j]`` is gain ``k`` at ``alpha_deg[i, j]``, ``mach[i, j]``."""

    alpha_deg: np.ndarray  # (n, n), varies along axis 0
    mach: np.ndarray  # (n, n), varies along axis 1
    gains: np.ndarray  # (n_gains, n, n)
    h: float


def gain_surface_data(
    policy: Callable[[jax.Array], jax.Array],
    h: float = 5000.0,
    alpha_max_deg: float = 45.0,
    mach_range: tuple[float, float] = (0.5, 3.0),
    n: int = 41,
) -> GainSurface:
    """Evaluate ``policy([|alpha| (rad), M, h (m)]) -> K`` on an ``n x n`` grid (``jax.vmap``).

    ``|alpha|`` runs over ``[0, alpha_max_deg]`` (converted to rad for the policy)
    along axis 0 and ``M`` over ``mach_range`` along axis 1, at altitude ``h``.
    ``policy`` is e.g. ``problem.policy_at(p)``; it must be traceable by JAX.
    """
    if n < 2:
        raise ValueError(f"gain_surface_data: n must be >= 2, got {n}")
    alpha_deg = np.linspace(0.0, float(alpha_max_deg), n)
    mach = np.linspace(float(mach_range[0]), float(mach_range[1]), n)
    A, M = np.meshgrid(alpha_deg, mach, indexing="ij")
    inputs = np.stack([np.deg2rad(A).ravel(), M.ravel(), np.full(A.size, float(h))], axis=1)
    dtype = jnp.zeros(()).dtype  # float64 when x64 is enabled
    K = np.asarray(jax.vmap(policy)(jnp.asarray(inputs, dtype)), float)
    if K.ndim != 2 or K.shape[0] != A.size:
        raise ValueError(f"gain_surface_data: policy returned shape {K.shape[1:]} per input, expected (n_gains,)")
    gains = K.T.reshape(K.shape[1], n, n)
    return GainSurface(alpha_deg=A, mach=M, gains=gains, h=float(h))


def gain_surfaces(
    policy: Callable[[jax.Array], jax.Array],
    path: PathLike,
    h: float = 5000.0,
    alpha_max_deg: float = 45.0,
    mach_range: tuple[float, float] = (0.5, 3.0),
    n: int = 41,
    *,
    title: str | None = None,
    dpi: int = DPI,
) -> Path:
    """3-D surfaces of ``K_A, K_I, K_R`` over ``|alpha|`` and ``M`` at altitude ``h``; returns ``path``.

    The grid and evaluation are those of :func:`gain_surface_data`.
    """
    data = gain_surface_data(policy, h=h, alpha_max_deg=alpha_max_deg, mach_range=mach_range, n=n)
    ng = data.gains.shape[0]
    fig = _new_figure((5.0 * ng, 5.0), layout=None)
    for k in range(ng):
        ax = fig.add_subplot(1, ng, k + 1, projection="3d")
        G = data.gains[k]
        g_lo, g_hi = float(np.nanmin(G)), float(np.nanmax(G))
        span = g_hi - g_lo if g_hi > g_lo else max(abs(g_hi), 1.0) * 1e-3
        floor = g_lo - 0.35 * span  # contour map projected on the floor: readable from any view
        ax.plot_surface(data.alpha_deg, data.mach, G, cmap="viridis", rstride=1, cstride=1,
                        linewidth=0.15, edgecolor="0.35", antialiased=True)
        ax.contourf(data.alpha_deg, data.mach, G, levels=12, zdir="z", offset=floor, cmap="viridis", alpha=0.55)
        ax.set_zlim(floor, g_hi + 0.05 * span)
        name = _GAIN_LABELS[k] if k < 3 else f"K[{k}]"
        ax.text2D(0.5, 0.97, f"{name}  (range {g_lo:.3g} to {g_hi:.3g})", transform=ax.transAxes,
                  ha="center", va="top", fontsize=12)
        ax.set_xlabel(r"$|\alpha|$ [deg]", labelpad=6)
        ax.set_ylabel("M [-]", labelpad=6)
        ax.set_zlabel(f"gain {name} [-]", labelpad=10)
        ax.tick_params(labelsize=8, pad=1)
        ax.view_init(elev=38, azim=-55)
        ax.set_box_aspect(None, zoom=0.88)
    fig.suptitle(title or f"Gain surfaces at h = {data.h:g} m", fontsize=13, y=0.99)
    fig.subplots_adjust(left=0.0, right=0.96, bottom=0.0, top=0.98, wspace=0.12)
    return _save(fig, path, dpi, tight=True)


# --------------------------------------------------------- single scenario
def _headroom(ax: Axes, frac: float = 0.22) -> None:
    """Extend the y-range upwards by ``frac`` so a legend on top does not hide the data."""
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + frac * (hi - lo))


def single_simulation_plot(
    traj: Trajectories,
    j: int,
    path: PathLike,
    title: str,
    *,
    az_cmd: float | None = None,
    dpi: int = DPI,
) -> Path:
    """A 2x2 summary of scenario ``j``: ``a_z`` (with command and ``a_z_ref``), ``delta_c`` and
    ``delta``, ``alpha``, and the gains (``K_I`` on its own right-hand axis); returns ``path``.

    The command is ``az_cmd`` if given, else ``traj.r[j, :, 0]``.
    """
    N = traj.x.shape[0]
    if not -N <= j < N:
        raise IndexError(f"single_simulation_plot: scenario {j} out of range for {N} scenarios")
    j = j % N
    t = np.asarray(traj.t, float)
    cmd = np.asarray(traj.r, float)[j, :, _R_AZ_CMD] if az_cmd is None else np.full(t.shape, float(az_cmd))
    last = _last_valid_index(traj)[j]
    stopped = bool(_stopped(traj)[j])
    fig = _new_figure((10.0, 7.0))
    axes = fig.subplots(2, 2, sharex=True)

    def stop_mark(ax: Axes, data: np.ndarray, colour: str = "black") -> None:
        if stopped and last >= 0:
            ax.plot(t[last], data[last], "x", color=colour, ms=7, mew=1.5, zorder=5)

    ax = axes[0, 0]
    az = np.asarray(traj.y, float)[j, :, _Y_AZ]
    ax.plot(t, az, color="C0", lw=1.5, label=r"$a_z$")
    ax.plot(t, cmd, color="C3", ls="--", lw=1.2, label=r"$a_{z,\mathrm{cmd}}$")
    ref = np.asarray(traj.xc, float)[j, :, _XC_AZ_REF]
    ax.plot(t, ref, color="black", ls=":", lw=1.2, label=r"$a_{z,\mathrm{ref}}$")
    stop_mark(ax, az)
    ax.set_ylabel(r"$a_z$ [m/s$^2$]")
    ax.set_title("normal acceleration")

    ax = axes[0, 1]
    dc = np.asarray(traj.u, float)[j, :, _U_DELTA_C] * _RAD2DEG
    ax.plot(t, dc, color="C0", lw=1.5, label=r"$\delta_c$")
    ax.plot(t, np.asarray(traj.x, float)[j, :, _X_DELTA] * _RAD2DEG, color="C1", lw=1.0, ls="-.", label=r"$\delta$")
    stop_mark(ax, dc)
    ax.set_ylabel("fin angle [deg]")
    ax.set_title(r"fin command $\delta_c$ and deflection $\delta$")

    ax = axes[1, 0]
    al = np.asarray(traj.x, float)[j, :, _X_ALPHA] * _RAD2DEG
    ax.plot(t, al, color="C2", lw=1.5, label=r"$\alpha$")
    stop_mark(ax, al)
    ax.set_ylabel(r"$\alpha$ [deg]")
    ax.set_title("angle of attack")

    ax = axes[1, 1]
    K = np.asarray(traj.K, float)[j]
    lines = []
    for k, c in ((0, "C0"), (2, "C2")):
        if k < K.shape[1]:
            lines += ax.plot(t, K[:, k], color=c, lw=1.5, label=_GAIN_LABELS[k])
    ax.set_ylabel(r"$K_A$, $K_R$ [-]")
    ax.set_title("gains")
    if K.shape[1] > 1:
        ax2 = ax.twinx()
        lines += ax2.plot(t, K[:, 1], color="C1", lw=1.5, ls="--", label=_GAIN_LABELS[1] + " (right axis)")
        ax2.set_ylabel(r"$K_I$ [-]", color="C1")
        ax2.tick_params(axis="y", colors="C1")
        _headroom(ax2)
    _headroom(ax)
    ax.legend(handles=lines, loc="upper center", ncol=len(lines), fontsize=9, framealpha=0.9)

    for ax in axes.ravel():
        ax.grid(True, alpha=0.4)
        ax.set_xlim(t[0], t[-1])
    for ax in axes[0].tolist() + [axes[1, 0]]:
        ax.legend(loc="best", fontsize=9, framealpha=0.9)
    for ax in axes[1]:
        ax.set_xlabel("time t [s]")
    status = f"stopped early at t = {t[last]:.3g} s" if stopped and last >= 0 else ""
    fig.suptitle(title + (f"  ({status})" if status else ""))
    return _save(fig, path, dpi)
