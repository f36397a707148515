"""Monte-Carlo validation (ctpg.signoff.validation): sampling, chunked simulation, metrics, aggregates, CLI."""

import dataclasses
import json
import math
import shlex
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_a_diverging_sample_is_counted_not_a_crash(tmp_path):
    prob = lqr_problem(np.array([[2.0]]), np.array([[1.0]]), np.eye(1), np.eye(1), np.eye(1), np.zeros((1, 1)),
                       np.array([[1e-3]]), T=10.0, rtol=1e-5, atol=1e-8)  # x = x0 e^{2t}: leaves |x| < 1e6 for x0 > 2.1e-3
    st = val.ValidationSettings(ranges={"x[0]": [0.0, 0.01]}, chunk=8)
    ctrl = val.Controller("open loop", prob, np.zeros(1), Replay("linear", params="p.npy"))
    v = val.validate_controllers([ctrl], st, 12, 0)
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
@pytest.mark.slow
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
    full = val.validate_controllers([ctrl], everything, 40, 0)
    write_validation(full, tmp_path / "full", n_histories=0, figures_on=False)
    with SamplesCsv(tmp_path / "streamed.csv") as rows:
        part = val.validate_controllers([ctrl], dataclasses.replace(everything, keep=6), 40, 0, on_rows=rows)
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


# ------------------------------------------------------------------ time-domain requirements (issue #33)
#: The known-answer loop of the time-domain requirements: u = k (r - x1) on 1/(s (s + a)), a unit step; k fixed.
K, MAX_FRACTION, MAX_U = 4.0, 0.2, 6.0
A_RANGE = (0.5, 2.5)


def overshoot_requirements():
    """An overshoot bound (holds iff zeta(a) >= zeta*, i.e. a >= a*) and a bound on |u| that every a meets by
    MAX_U - K (the peak |u| is k, at t = 0)."""
    import ctpg

    x1 = lambda t, x, xc, y, u, r: x[0]
    u0 = lambda t, x, xc, y, u, r: u[0]
    return (ctpg.overshoot(x1, max_fraction=MAX_FRACTION, label="x1"), ctpg.magnitude(u0, max_abs=MAX_U, name="effort", label="u"))


def a_star() -> float:
    """The damping where the overshoot exp(-pi zeta / sqrt(1 - zeta^2)) equals MAX_FRACTION, as a plant parameter."""
    ln = math.log(MAX_FRACTION)
    return 2 * math.sqrt(K) * (-ln / math.sqrt(math.pi**2 + ln**2))


@pytest.fixture(scope="module")
def overshoot_validation():
    import ctpg
    from ctpg.systems.linear import second_order_problem

    prob = second_order_problem(K, T=20.0, requirements=overshoot_requirements())
    return ctpg.validate(prob, prob.p0, ranges={"a": A_RANGE}, samples=1000, seed=0,
                         replay=lambda point, problem: f"ctpg simulate second-order --plant-params a={point['a']!r}")


@pytest.mark.slow
def test_a_monte_carlo_pass_rate_holds_the_analytic_fraction_and_counts_every_sample_exactly(overshoot_validation):
    """The overshoot requirement holds iff a >= a*: the fraction (a_hi - a*) / (a_hi - a_lo) lies inside the pass
    rate's Wilson interval (a 95 % interval: its coverage over seeds is the next test's); each sample's robustness
    is the closed form's max_fraction - overshoot(k, a) at the peak time pi / w_d, so the count is exact;
    |u| <= MAX_U holds everywhere by MAX_U - k, at t = 0."""
    from ctpg.systems.linear import second_order_overshoot

    v = overshoot_validation
    a = v.scenarios.labels["a"]
    rho = np.array([MAX_FRACTION - second_order_overshoot(K, x) for x in a])
    assert np.min(np.abs(rho)) > 1e-4  # no sample on the boundary: the count below is meaningful
    (res,) = v.results
    assert res.requirements == ("overshoot", "effort")
    np.testing.assert_allclose(res.robustness[:, 0], rho, rtol=0, atol=1e-6)
    zeta = a / (2 * math.sqrt(K))
    np.testing.assert_allclose(res.t_star[:, 0], math.pi / (math.sqrt(K) * np.sqrt(1 - zeta**2)), rtol=1e-5)
    np.testing.assert_allclose(res.robustness[:, 1], MAX_U - K, atol=1e-9)
    np.testing.assert_allclose(res.t_star[:, 1], 0.0, atol=1e-9)
    r = v.requirements["overshoot"]
    assert (r["n"], r["passed"], r["violated"], r["not_measured"]) == (1000, int(np.sum(rho >= 0)), int(np.sum(rho < 0)), 0)
    fraction = (A_RANGE[1] - a_star()) / (A_RANGE[1] - A_RANGE[0])
    lo, hi = r["wilson_95"]
    assert lo < fraction < hi and r["pass_rate"] == r["passed"] / 1000
    assert (lo, hi) == wilson_interval(r["passed"], 1000)
    assert r["robustness"]["min"] == pytest.approx(np.min(rho), abs=1e-6) and r["robustness"]["n"] == 1000
    assert r["robustness"]["p50"] == pytest.approx(np.percentile(rho, 50, method="lower"), abs=1e-6)
    worst = r["worst"][0]  # the least robust sample: the smallest a
    assert worst["a"] == np.min(a) and worst["robustness"] == pytest.approx(np.min(rho), abs=1e-6)
    assert worst["verdict"] == "violated overshoot" and worst["replay"].endswith(f"a={float(np.min(a))!r}")
    assert v.requirements["effort"]["passed"] == 1000
    s = v.summaries[0]
    assert s.violations == int(np.sum(rho < 0)) and s.failure_rate == 0.0  # violated but simulated: not a failure, not ok
    assert {w["verdict"] for w in s.worst} <= {"ok", "violated overshoot"}
    assert all(w["violated"] == (["overshoot"] if w["verdict"] != "ok" else []) for w in s.worst)


@pytest.mark.slow
def test_the_summary_json_holds_each_requirement_s_numbers(overshoot_validation, tmp_path):
    from ctpg.signoff.montecarlo import requirement_line

    v = overshoot_validation
    write_validation(v, tmp_path, command="ctpg validate second-order", figures_on=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == json.loads(json.dumps(v.to_json("ctpg validate second-order")))
    for name, r in v.requirements.items():
        got = summary["requirements"][name]
        assert {"n", "passed", "pass_rate", "wilson_95", "robustness", "worst", "kind", "signal"} <= set(got)
        assert (got["n"], got["passed"]) == (r["n"], r["passed"]) and got["wilson_95"] == list(r["wilson_95"])
        assert set(got["robustness"]) == {"min", "p1", "p5", "p10", "p50", "max", "n"}
    assert summary["violations"] == v.summaries[0].violations
    report = (tmp_path / "report.md").read_text()
    r = v.requirements["overshoot"]
    line = requirement_line("overshoot", r)
    assert line.startswith(f"overshoot: {r['passed']} of 1000 passed ({100 * r['pass_rate']:.1f} %, Wilson 95 % ") and line in report
    assert "## Time-domain requirements" in report and "### Least robust for overshoot" in report
    rows = (tmp_path / "samples.csv").read_text().splitlines()
    assert rows[0].endswith(",verdict,robustness_overshoot,robustness_effort")
    assert sum(",violated_overshoot," in row for row in rows[1:]) == r["violated"]


@pytest.mark.slow
def test_the_robustness_figures_are_written_and_listed(overshoot_validation, tmp_path):
    write_validation(overshoot_validation, tmp_path, n_histories=0)
    figs = tmp_path / "figures"
    for name in ("robustness_cdfs.png", "requirement_overshoot_controller.png", "requirement_effort_controller.png"):
        assert (figs / name).stat().st_size > 10_000, name
        assert f"(figures/{name})" in (tmp_path / "report.md").read_text()


def test_the_wilson_interval_of_the_pass_rate_covers_the_analytic_fraction_in_95_percent_of_the_seeds():
    """The same model and requirement by the closed form (a sample passes iff a >= a*), over 200 seeds of 400
    samples: the 95 % Wilson interval holds the analytic fraction in 92-98 % of them (two standard deviations
    of 200 draws at 95 %). (Seed 0 of 400 samples is one of the misses: 39.3 % passed, interval from 34.6 %.)"""
    from ctpg.systems.linear import second_order_problem

    space = val.ValidationSettings(ranges={"a": list(A_RANGE)}).space(second_order_problem(K))
    fraction = (A_RANGE[1] - a_star()) / (A_RANGE[1] - A_RANGE[0])
    hits = 0
    for seed in range(200):
        passed = int(np.sum(space.sample(400, seed).labels["a"] >= a_star()))
        lo, hi = wilson_interval(passed, 400)
        hits += lo < fraction < hi
    assert 0.92 <= hits / 200 <= 0.98, hits


def test_requirement_counts_streamed_in_chunks_equal_the_counts_at_once():
    """The requirements' counts and worst lists of a stream (chunks of a sample) are those of the whole sample: a
    failed simulation (robustness not measured) is the least robust and violated, a scenario the requirement does
    not cover is left out of its n, and the verdict names what was violated."""
    from ctpg.model.scenarios import Scenarios
    from ctpg.systems.linear import second_order_problem

    prob = second_order_problem(K, requirements=overshoot_requirements())
    rng = np.random.default_rng(3)
    n = 23
    rho = rng.normal(0.0, 1.0, (n, 2))
    rho[4] = np.nan  # failed
    covered = np.ones((n, 2), bool)
    covered[7, 0] = covered[9, 1] = False
    status = np.where(np.arange(n) == 4, LEFT_VALID_REGION, OK)
    res = val.Results("c", rng.random(n), status, np.ones(n), {}, ("overshoot", "effort"), rho, covered, np.zeros((n, 2)))
    scen = Scenarios(np.zeros((n, 2)), np.ones((n, 1)), {"a": np.linspace(1, 2, n)}, {"a": np.linspace(1, 2, n)})
    space = val.ValidationSettings(ranges={"a": [1, 2]}).space(prob)
    ctrl = val.Controller("c", prob, np.asarray(prob.p0), None)
    whole = val.summarise(ctrl, space, scen, res, 0, 4)
    tally = val._Requirements(4, res.requirements)
    for start in range(0, n, 5):
        part = slice(start, min(n, start + 5))
        tally.add(ctrl, space, scen.subset(np.arange(n)[part]), dataclasses.replace(
            res, cost=res.cost[part], status=res.status[part], t_end=res.t_end[part], robustness=rho[part], covered=covered[part],
            t_star=res.t_star[part]), start)
    streamed = val.summarise(ctrl, space, scen, res, 0, 4, requirements=tally)
    assert streamed.requirements == whole.requirements
    r = whole.requirements["overshoot"]
    assert r["n"] == n - 1 and r["not_measured"] == 1 and r["passed"] == int(np.sum((rho[:, 0] >= 0) & covered[:, 0]))
    assert [w["index"] for w in r["worst"]] == [4, *[int(i) for i in np.argsort(np.where(covered[:, 0], rho[:, 0], np.inf))
                                                      if i != 4][:3]]
    assert r["worst"][0]["robustness"] is None and r["worst"][0]["verdict"] == "left valid region"
    assert res.verdict(int(np.argmin(np.where(covered[:, 0] & (rho[:, 1] >= 0), rho[:, 0], np.inf)))) == "violated overshoot"
    both = int(np.nonzero((rho[:, 0] < 0) & (rho[:, 1] < 0) & covered.all(axis=1))[0][0])
    assert res.verdict(both) == "violated overshoot, effort"
    assert whole.violations == int(np.sum(~res.ok & ~res.failed))
    assert whole.requirements["effort"]["n"] == n - 1


@pytest.mark.slow
def test_cli_validate_judges_a_design_against_a_requirements_file(tmp_path, capsys):
    """`ctpg validate ... --requirements FILE`: the file's time-domain requirements replace the config's (here it has
    none), the JSON holds n, passed, wilson_95 and the percentiles of each, the text names what was violated, and
    the figures are written; the least robust scenario's replay line gives its robustness, cost and verdict."""
    from ctpg.cli import main as cli

    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[problem]\nk0 = {K}\nT = 20.0\n[validation]\nchunk = 50\n[validation.ranges]\na = {list(A_RANGE)}\n")
    reqs = tmp_path / "reqs.toml"
    reqs.write_text(f'[[requirements]]\nkind = "overshoot"\nsignal = "x[0]"\nmax_fraction = {MAX_FRACTION}\n')
    out = tmp_path / "v"
    argv = ["validate", "ctpg.systems.linear:second_order_problem", "--config", str(cfg), "--requirements", str(reqs),
            "--samples", "60", "--out", str(out), "--no-progress"]
    assert cli.main([*argv, "--json", "--no-figures"]) == 0
    res = json.loads(capsys.readouterr().out)
    r = res["requirements"]["overshoot"]
    assert r["n"] == 60 and 0 < r["passed"] < 60 and r["wilson_95"] == list(wilson_interval(r["passed"], 60))
    assert set(r["robustness"]) == {"min", "p1", "p5", "p10", "p50", "max", "n"} and res["violations"] == 60 - r["passed"]
    assert r["worst"][0]["replay"].startswith("ctpg simulate ctpg.systems.linear:second_order_problem --config")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["requirements"]["overshoot"]["passed"] == r["passed"]
    assert f"--requirements {reqs}" in summary["command"]
    assert cli.main([*argv, "--overwrite"]) == 0
    text = capsys.readouterr().out
    assert f"overshoot: {r['passed']} of 60 passed ({100 * r['passed'] / 60:.1f} %, Wilson 95 % " in text
    assert f"{60 - r['passed']} of 60 scenarios simulated but violate a time-domain requirement (not ok)" in text
    assert (out / "figures" / "robustness_cdfs.png").exists() and (out / "figures" / "requirement_overshoot_initial.png").exists()
    # the least robust scenario's replay line names the file, and simulate reports the same robustness and verdict
    worst = r["worst"][0]
    line = shlex.split(worst["replay"])
    assert line[:2] == ["ctpg", "simulate"] and f"--requirements {reqs}" in worst["replay"]
    assert cli.main([*line[1:], "--json"]) == 0
    (scenario,) = json.loads(capsys.readouterr().out)["per_scenario"]
    assert scenario["requirements"]["overshoot"]["robustness"] == pytest.approx(worst["robustness"], rel=1e-9, abs=1e-12)
    assert scenario["verdict"] == worst["status"] == "violated overshoot" and worst["robustness"] < 0
    assert scenario["cost"] == pytest.approx(worst["cost"], rel=1e-8) and scenario["status"] == worst["solve_status"] == "ok"
    assert worst["robustness"] == min(w["robustness"] for w in r["worst"])
