"""Wing rock's designs side by side: the baseline, the best constant adaptation and the scheduled filter
simulated on the same scenarios (``examples/wing_rock_compare.py``, ``docs/examples/wing_rock.md``)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ctpg.systems.wing_rock.factory import wing_rock_problem
from ctpg.systems.wing_rock.plant import N_THETA, true_theta


def compare(params: Mapping[str, np.ndarray | None], **problem_kwargs) -> dict[str, dict[str, object]]:
    """Simulate each design on the same scenarios: ``params`` maps a policy kind
    (:data:`ctpg.systems.wing_rock.controller.POLICIES`)
    to its flat parameters (``None``: the kind's initial point, e.g. the baseline).

    Returns, per design: ``J`` (mean cost, without the regulariser), ``rms_e_phi`` (rad, over all
    scenarios and times), ``est_err`` (``||theta_hat(t) - theta|| / ||theta||``, mean over
    scenarios, ``(T,)``), ``est_err_final``, ``t`` and the :class:`ctpg.signoff.simulation.Trajectories`.
    """
    from ctpg.signoff.simulation import simulate

    out: dict[str, dict[str, object]] = {}
    for kind, p in params.items():
        prob = wing_rock_problem(policy=kind, **problem_kwargs)
        traj = simulate(prob, prob.p0 if p is None else p)
        theta = true_theta(prob)[:, None, :]
        err = np.linalg.norm(traj.xc[:, :, :N_THETA] - theta, axis=2) / np.linalg.norm(theta, axis=2)
        e_phi = traj.x[:, :, 0] - traj.xc[:, :, N_THETA]
        out[kind] = dict(J=float(np.mean(traj.cost)), rms_e_phi=float(np.sqrt(np.mean(e_phi**2))), est_err=err.mean(axis=0),
                         est_err_final=float(err[:, -1].mean()), t=traj.t, traj=traj, n_failed=int(np.sum(traj.status != 0)))
    return out
