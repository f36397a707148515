"""Monte-Carlo validation (ctpg.signoff.validation): sampling, chunked simulation, metrics, aggregates, CLI."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import xla_flags
from ctpg.cli.replay import Replay
from ctpg.reporting.validation import write_validation
from ctpg.signoff import montecarlo as val
from ctpg.signoff.space import scenarios_at
from ctpg.signoff.statistics import step_metrics, wilson_interval
from ctpg.solve.forward import LEFT_VALID_REGION, OK
from ctpg.systems.linear import lqr_problem
from ctpg.systems.pendulum import pendulum_problem

RANGES = {"theta0": [-0.6, 0.6], "theta_ref": [0.2, 1.1], "omega": [-0.2, 0.2], "mass_scale": [0.8, 1.2]}


@pytest.fixture(scope="module")
def pendulum():
    return pendulum_problem(rtol=1e-4, atol=1e-7, T=1.5)


@pytest.fixture(scope="module")
def settings():
    return val.ValidationSettings(ranges=RANGES, peaks=["torque", "omega"], chunk=4)


@pytest.fixture(scope="module")
def nominal_settings():
    """No plant parameter sampled: the simulations share one compiled chunk with the training grid's
    (the CLI test samples plant parameters)."""
    return val.ValidationSettings(ranges={k: v for k, v in RANGES.items() if k != "mass_scale"}, peaks=["torque", "omega"], chunk=4)


def test_sampling_is_determined_by_the_seed(pendulum, settings):
    a, b, c = (val.sample(pendulum, settings, 7, seed) for seed in (3, 3, 4))
    for k in RANGES:
        np.testing.assert_array_equal(a.labels[k], b.labels[k])
        assert not np.array_equal(a.labels[k], c.labels[k])
        lo, hi = RANGES[k]
        assert np.all((a.labels[k] >= lo) & (a.labels[k] <= hi))
    np.testing.assert_array_equal(a.x0[:, 0], a.labels["theta0"])  # a label goes through the set's build
    np.testing.assert_array_equal(a.x0[:, 1], a.labels["omega"])  # a state name sets that entry of x0
    np.testing.assert_array_equal(a.r[:, 0], a.labels["theta_ref"])
    np.testing.assert_array_equal(a.params["mass_scale"], a.labels["mass_scale"])


def test_same_seed_same_numbers_in_chunks(pendulum, nominal_settings):
    settings = nominal_settings
    scen = val.sample(pendulum, settings, 7, 5)  # 7 = 4 + 3: the last chunk is padded
    r1 = val.simulate(pendulum, pendulum.p0, scen, settings)
    r2 = val.simulate(pendulum, pendulum.p0, val.sample(pendulum, settings, 7, 5), settings)
    np.testing.assert_array_equal(r1.cost, r2.cost)
    for m in r1.metrics:
        np.testing.assert_array_equal(r1.metrics[m], r2.metrics[m])
    assert set(r1.metrics) == {*val.STEP_METRICS, "peak_torque", "peak_omega"}
    assert np.all(r1.status == OK) and np.all(np.isfinite(r1.metrics["peak_torque"]))
    moved = val.simulate(pendulum, pendulum.p0, scen.subset([6, 0, 1, 2]), settings)  # other companions
    assert moved.cost[0] == pytest.approx(r1.cost[6], rel=1e-10)


def test_training_grid_at_nominal_parameters_reproduces_the_training_costs(pendulum, nominal_settings):
    settings = nominal_settings
    from ctpg.solve.ensemble import Ensemble

    train = Ensemble(pendulum).cost(pendulum.p0).per_scenario
    grid = scenarios_at(pendulum, {k: v for k, v in pendulum.scenarios.labels.items()})
    np.testing.assert_array_equal(grid.x0, pendulum.scenarios.x0)
    res = val.simulate(pendulum, pendulum.p0, grid, settings)
    np.testing.assert_allclose(res.cost, np.asarray(train.cost), rtol=1e-12, atol=0)
    np.testing.assert_array_equal(res.status, np.asarray(train.status))


def test_metrics_of_a_first_order_response():
    tau, step = 0.3, 2.0
    t = np.linspace(0.0, 3.0, 301)
    y = step * (1 - np.exp(-t / tau))
    m = step_metrics(t, y[None], np.full((1, t.size), step), band=0.05, window=0.5)
    assert m["rise_time"][0] == pytest.approx(tau * math.log(9), abs=1e-4)
    assert m["settling_time"][0] == pytest.approx(tau * math.log(20), abs=1e-4)
    assert m["overshoot_pct"][0] == 0.0
    win = t >= 2.5 - 1e-12
    assert m["steady_state_error"][0] == pytest.approx(np.mean(step * np.exp(-t[win] / tau)), rel=1e-12)
    # a decaying oscillation overshoots by exp(-zeta pi / sqrt(1 - zeta^2)); a small step gets no relative metrics
    z, wn = 0.3, 8.0
    wd = wn * math.sqrt(1 - z * z)
    y2 = 1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t))
    m2 = step_metrics(t, np.stack([y2, 0.01 * y2]), np.ones((2, t.size)) * [[1.0], [0.01]], min_step=0.1)
    assert m2["overshoot_pct"][0] == pytest.approx(100 * math.exp(-z * math.pi / math.sqrt(1 - z * z)), rel=1e-3)
    assert np.isnan(m2["overshoot_pct"][1]) and np.isnan(m2["settling_time"][1])
    never = step_metrics(t, (0.5 * y)[None], np.full((1, t.size), step))  # settles at 25 % of the step
    assert math.isinf(never["settling_time"][0]) and np.isnan(never["rise_time"][0])


def test_a_diverging_sample_is_counted_not_a_crash(tmp_path):
    prob = lqr_problem(np.array([[2.0]]), np.array([[1.0]]), np.eye(1), np.eye(1), np.eye(1), np.zeros((1, 1)),
                       np.array([[1e-3]]), T=10.0, rtol=1e-5, atol=1e-8)  # x = x0 e^{2t}: leaves |x| < 1e6 for x0 > 2.1e-3
    st = val.ValidationSettings(ranges={"x[0]": [0.0, 0.01]}, chunk=8)
    ctrl = val.Controller("open loop", prob, np.zeros(1), Replay("linear", params="p.npy"))
    v = val.validate([ctrl], st, 12, 0)
    write_validation(v, tmp_path, n_histories=0)  # worst histories: docs run only
    (s,) = v.summaries
    res = val.simulate(prob, np.zeros(1), val.sample(prob, st, 12, 0), st)  # compiled once (cached)
    x0 = val.sample(prob, st, 12, 0).labels["x[0]"]
    np.testing.assert_array_equal(res.status == LEFT_VALID_REGION, x0 * math.exp(20.0) > 1e6)
    assert np.all(np.isfinite(res.cost)) and np.all(res.cost[res.failed] == prob.failure_cost)
    k = int(np.sum(res.failed))
    assert 0 < k < 12 and s.failure_rate == k / 12
    lo, hi = s.failure_ci
    assert lo < k / 12 < hi
    assert "left valid region" in {w["status"] for w in s.worst} and s.worst[0]["replay"].startswith("ctpg simulate linear")
    assert (tmp_path / "samples.csv").read_text().count("left_valid_region") == k
    assert (tmp_path / "figures" / "metric_cdfs.png").exists()


def test_wilson_interval_matches_the_formula():
    k, n, z = 7, 50, 1.959963984540054
    ph = k / n
    half = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    mid = (ph + z * z / (2 * n)) / (1 + z * z / n)
    assert wilson_interval(k, n) == pytest.approx((mid - half, mid + half), rel=1e-9)


def test_bad_inputs_are_named(pendulum, settings):
    with pytest.raises(val.ValidationError, match=r"validation.ranges.theta0: is empty"):
        val.ValidationSettings(ranges={"theta0": [0.5, 0.5]})
    with pytest.raises(val.ValidationError, match=r"samples: must be a positive integer, got -3"):
        val.sample(pendulum, settings, -3, 0)
    with pytest.raises(val.ValidationError, match=r"unknown name 'lenght_scale'.*mass_scale"):
        val.sample(pendulum, settings.merged({"ranges": {**RANGES, "lenght_scale": [0.9, 1.1]}}), 4, 0)
    assert list(settings.merged({"ranges": {"theta0": [0, 1]}}).ranges) == ["theta0"]  # a ranges table replaces the model
    with pytest.raises(ValueError, match=r"mass_scale: must be > 0"):
        val.sample(pendulum, settings.merged({"ranges": {"mass_scale": [-0.5, 1.0]}}), 4, 0)
    from ctpg.runs.config import ConfigError

    with pytest.raises(ConfigError, match=r"unknown config key validation.rangs"):
        settings.merged({"rangs": {}})
    with pytest.raises(val.ValidationError, match=r"validation.peaks: unknown signal 'nope'"):
        val.simulate(pendulum, pendulum.p0, val.sample(pendulum, settings, 2, 0), settings.merged({"peaks": ["nope"]}))


@pytest.mark.slow
def test_cli_validate_json_and_outputs(tmp_path, capsys):
    from ctpg.cli import main as cli

    cfg = tmp_path / "v.toml"
    cfg.write_text('[solver]\nt_final = 1.0\n[validation]\nchunk = 3\npeaks = ["torque"]\n'
                   '[validation.ranges]\ntheta0 = [-0.6, 0.6]\ntheta_ref = [0.2, 1.1]\nmass_scale = [0.8, 1.2]\n')
    out = tmp_path / "val"
    argv = ["validate", "pendulum", "--samples", "5", "--seed", "2", "--config", str(cfg), "--gains", "5,0.5,1",
            "--out", str(out), "--json", "--no-progress", "--no-figures"]
    assert cli.main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert {"n", "seed", "failure_rate", "failure_ci", "metrics", "worst"} <= set(res) and res["n"] == 5 and res["seed"] == 2
    assert set(res["metrics"]["rise_time"]) >= {"p50", "p90", "p99", "max"}
    assert res["worst"][0]["replay"].startswith("ctpg simulate pendulum --config") and "--gains 5.0,0.5,1.0" in res["worst"][0]["replay"]
    assert {p.name for p in out.iterdir()} >= {"summary.json", "samples.csv", "report.md"}
    worst = res["worst"][0]  # its replay line reproduces it (the file's [validation] table is ignored by simulate)
    assert cli.main([*worst["replay"].split()[1:], "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)["per_scenario"]
    assert len(sim) == 1 and sim[0]["cost"] == pytest.approx(worst["cost"], rel=1e-8)
    bad = tmp_path / "bad"
    assert cli.main(["validate", "pendulum", "--samples", "-1", "--out", str(bad)]) == 2
    assert "samples: must be a positive integer" in capsys.readouterr().err and not bad.exists()


EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.mark.parametrize("problem", [
    pytest.param(["pendulum"], id="pendulum", marks=pytest.mark.slow),
    pytest.param(["wing_rock"], id="wing_rock", marks=pytest.mark.slow),
    pytest.param(["missile"], id="missile", marks=pytest.mark.slow),
    pytest.param([f"{EXAMPLES / 'template_problem.py'}:make_problem", "--config", str(EXAMPLES / "template.toml")], id="template"),
])
def test_every_replay_line_reproduces_its_cost(problem, tmp_path, capsys):
    """Each problem's own uncertainty model (a plant parameter that is also a grid label included:
    the template's mass_scale, the pendulum's)."""
    from ctpg.cli import main as cli

    out = tmp_path / "val"
    assert cli.main(["validate", *problem, "--samples", "3", "--seed", "5", "--out", str(out), "--json", "--no-progress",
                     "--no-figures"]) == 0
    worst = json.loads(capsys.readouterr().out)["worst"]
    assert len(worst) == 3
    for w in worst:
        argv = w["replay"].split()
        assert argv[0] == "ctpg" and cli.main([*argv[1:], "--json"]) == 0, capsys.readouterr().err
        (sim,) = json.loads(capsys.readouterr().out)["per_scenario"]
        assert sim["cost"] == pytest.approx(w["cost"], rel=1e-8) and sim["status"] == w["status"]


def test_a_stream_longer_than_what_is_kept_counts_every_sample_exactly(tmp_path):
    """validation.keep < N: failures, their interval and the worst list over all N; percentiles and the
    figures from a uniform reservoir of `keep`; samples.csv streamed, the same file as written at once."""
    from ctpg.reporting.validation import SamplesCsv

    prob = lqr_problem(np.array([[2.0]]), np.array([[1.0]]), np.eye(1), np.eye(1), np.eye(1), np.zeros((1, 1)),
                       np.array([[1e-3]]), T=10.0, rtol=1e-5, atol=1e-8)
    ctrl = val.Controller("open loop", prob, np.zeros(1), Replay("linear", params="p.npy"))
    everything = val.ValidationSettings(ranges={"x[0]": [0.0, 0.01]}, chunk=8, worst=4)
    full = val.validate([ctrl], everything, 40, 0)
    write_validation(full, tmp_path / "full", n_histories=0, figures_on=False)
    with SamplesCsv(tmp_path / "streamed.csv") as rows:
        part = val.validate([ctrl], dataclasses.replace(everything, keep=6), 40, 0, on_rows=rows)
        rows.commit()
    (a,), (b,) = full.summaries, part.summaries
    assert b.n == a.n == 40 and b.kept == 6 and a.kept is None and len(part.scenarios) == 6
    assert b.failure_rate == a.failure_rate and b.failure_ci == a.failure_ci and b.failures_by_status == a.failures_by_status
    assert b.worst == a.worst and [w["index"] for w in a.worst] == list(np.lexsort((np.arange(40), -full.results[0].cost))[:4])
    kept = set(part.scenarios.labels["x[0]"].tolist())
    assert kept <= set(full.scenarios.labels["x[0]"].tolist()) and len(kept) == 6  # a subset of the rows, no repeats
    by_x = dict(zip(full.scenarios.labels["x[0]"].tolist(), full.results[0].cost.tolist()))
    assert [by_x[x] for x in part.scenarios.labels["x[0]"]] == part.results[0].cost.tolist()  # rows kept whole
    assert (tmp_path / "streamed.csv").read_text() == (tmp_path / "full" / "samples.csv").read_text()
    assert not list(tmp_path.glob(".*.tmp"))
    write_validation(part, tmp_path / "part", n_histories=0, figures_on=False, samples=False)
    assert "over a uniform sample of 6 of them" in (tmp_path / "part" / "report.md").read_text()
    with pytest.raises(ValueError, match="6 of 40 scenarios were kept"):
        write_validation(part, tmp_path / "part", figures_on=False)


def test_validate_refuses_a_samples_file_the_disk_cannot_hold(tmp_path, capsys, monkeypatch):
    import shutil

    from ctpg.cli import main as cli

    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 10**6, 10**6))
    out = tmp_path / "v"
    assert cli.main(["validate", "pendulum", "--samples", "1000000000", "--gains", "5,0.5,1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "samples.csv for 1000000000 samples would take about" in err and "GB free" in err and "--no-samples-csv" in err
    assert not (out / "samples.csv").exists() and not list(out.glob(".*"))


@pytest.mark.slow
def test_validate_of_a_billion_samples_runs_in_bounded_memory_and_stops_on_ctrl_c(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = tmp_path / "c.toml"
    cfg.write_text("[solver]\nt_final = 0.5\n[validation]\nchunk = 64\nkeep = 1000\n")
    out = tmp_path / "v"
    proc = subprocess.Popen([sys.executable, "-m", "ctpg.cli.main", "validate", "pendulum", "--config", str(cfg), "--gains",
                             "5,0.5,1", "--samples", "1000000000", "--no-samples-csv", "--no-figures", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "XLA_FLAGS": xla_flags(1)})
    rss = []
    for _ in range(40):
        time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()
        with open(f"/proc/{proc.pid}/status") as f:
            rss.append(next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024)  # MiB
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "validate: interrupted after" in err and "0/1000000000" in err  # the bar was there from the start
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] and summary["requested"] == 10**9 and 64 <= summary["n"] < 10**9
    assert summary.get("kept", summary["n"]) <= 1000
    assert max(rss) < 1500 and rss[-1] - rss[len(rss) // 2] < 150, rss  # MiB: it grew to 3.2 GB in 15 s before
