"""Wing rock: baseline vs best constant composite adaptation vs NN-scheduled filter (docs/examples/wing_rock.md).

    flock /work/bench.lock ctpg train wing_rock --case constant --out runs/wing_rock-constant
    flock /work/bench.lock ctpg train wing_rock --out runs/wing_rock-nn
    python examples/wing_rock_compare.py runs/wing_rock-constant runs/wing_rock-nn docs/examples/wing_rock

Writes table.md, the trained parameters (params_constant.npy, params_nn.npy) and figures
(tracking.png, estimation.png, gains.png) into the output folder.
"""

import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ctpg import load_run  # noqa: E402
from ctpg.runs import config  # noqa: E402
from ctpg.systems.wing_rock import N_THETA, compare  # noqa: E402


def main(const_dir: str, nn_dir: str, out: str) -> None:
    out_p = Path(out)
    out_p.mkdir(parents=True, exist_ok=True)
    runs = {"constant": load_run(const_dir), "nn": load_run(nn_dir)}
    kwargs = {k: v for k, v in config.load("wing_rock").problem.items() if k != "policy"}
    params = {"baseline": None, **{k: np.asarray(r.params_best) for k, r in runs.items()}}
    for k, r in runs.items():
        np.save(out_p / f"params_{k}.npy", np.asarray(r.params_best))
    res = compare(params, **kwargs)
    labels = {"baseline": "baseline (no adaptation)", "constant": "composite, best constant lam, gamma",
              "nn": "composite, NN-scheduled lam, gamma"}
    lines = ["| design | J (mean cost) | RMS phi - phi_ref (rad) | est. error t = T/2 | est. error t = T | failed |",
             "|---|---:|---:|---:|---:|---:|"]
    for k, v in res.items():
        half = v["est_err"][len(v["t"]) // 2]
        lines.append(f"| {labels[k]} | {v['J']:.5f} | {v['rms_e_phi']:.5f} | {half:.3f} | {v['est_err_final']:.3f} | {v['n_failed']} |")
    const_K = res["constant"]["traj"].K[0, 0]
    lines.append("")
    lines.append(f"Best constant gains: lam = {const_K[0]:.4g} rad/s, gamma = {const_K[1]:.4g}.")
    (out_p / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    j = int(np.argmax([np.sum(np.abs(v)) for v in res["baseline"]["traj"].r[:, :, 0]]))  # a large-amplitude scenario
    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True, layout="constrained")
    for k, v in res.items():
        tr = v["traj"]
        axs[0].plot(tr.t, tr.x[j, :, 0], label=labels[k])
        axs[1].plot(tr.t, tr.x[j, :, 0] - tr.xc[j, :, N_THETA], label=labels[k])
    axs[0].plot(tr.t, tr.xc[j, :, N_THETA], "k--", lw=0.8, label="reference model")
    axs[0].set_ylabel("phi (rad)")
    axs[1].set_ylabel("phi - phi_ref (rad)")
    axs[1].set_xlabel("t (s)")
    axs[0].legend(fontsize=8)
    fig.suptitle(f"scenario {j}")
    fig.savefig(out_p / "tracking.png", dpi=120)
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    for k, v in res.items():
        ax.plot(v["t"], v["est_err"], label=labels[k])
    ax.set_ylabel("mean ||theta_hat - theta|| / ||theta||")
    ax.set_xlabel("t (s)")
    ax.legend(fontsize=8)
    fig.savefig(out_p / "estimation.png", dpi=120)
    fig, axs = plt.subplots(2, 1, figsize=(8, 5), sharex=True, layout="constrained")
    for k in ("constant", "nn"):
        tr = res[k]["traj"]
        for i, name in enumerate(("lam (rad/s)", "gamma")):
            axs[i].plot(tr.t, np.nanmean(tr.K[:, :, i], axis=0), label=labels[k])
            axs[i].set_ylabel(name)
    axs[1].set_xlabel("t (s)")
    axs[0].legend(fontsize=8)
    fig.suptitle("tuned gains, mean over scenarios")
    fig.savefig(out_p / "gains.png", dpi=120)


if __name__ == "__main__":
    main(*sys.argv[1:4])
