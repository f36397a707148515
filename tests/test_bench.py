"""``ctpg bench``: the benchmark's machinery (not its timings), on tiny problems."""

import json
import math
import os
import statistics

import numpy as np
import pytest

from conftest import LQR
from ctpg.cli import bench
from ctpg.cli import main as cli
from ctpg.runs.config import METHOD_NAMES
from ctpg.solve.ensemble import Ensemble
from ctpg.solve.gradients import Interpolating
from ctpg.systems.linear import lqr_problem

STEPS = ("fwd_accepted", "fwd_rejected", "bwd_accepted", "bwd_rejected")


def _positive(v):
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


def _check_timing(entry, repeats):
    """The summary of the timed calls is the summary of the recorded times (no wall-clock value is asserted)."""
    times = entry["times_s"]
    assert len(times) == repeats and all(_positive(t) for t in times)
    assert entry["median_s"] == statistics.median(times) and entry["min_s"] == min(times)
    assert _positive(entry["compile_s"])


@pytest.mark.slow
def test_cli_bench_two_missile_scenarios(tmp_path, capsys):
    out = tmp_path / "b.json"
    # two methods keep the test short (every method's gradient is checked in test_gradients.py;
    # the default set, all of METHOD_NAMES and interpolating-adaptive, in test_default_method_set)
    assert cli.main(["bench", "--scenarios", "2", "--repeats", "2", "--methods", "interpolating,euler", "--json", str(out),
                     "--no-progress"]) == 0
    printed, err = capsys.readouterr()
    assert err == ""  # --no-progress: no progress lines (a warning would still be printed)
    assert "rel grad err" in printed and "interpolating" in printed
    d = json.loads(out.read_text())
    assert d["settings"]["n_scenarios"] == 2 and d["settings"]["n_params"] == 183
    assert d["settings"]["dtype"] == "float64" and d["settings"]["repeats"] == 2
    assert d["settings"]["rtol"] == 1e-3 and d["settings"]["t_span"] == [0.0, 3.0] and d["settings"]["euler_dt"] == 1e-3
    assert d["machine"]["cpu_count"] == os.cpu_count() and "revision" in d["machine"]["git"]
    f, ref = d["forward"], d["reference"]
    _check_timing(f, 2)
    assert ref["n_failed"] == 0 and ref["failed_by_status"] == {} and ref["rtol"] == 1e-10
    assert list(d["methods"]) == ["interpolating", "euler"]
    for name, m in d["methods"].items():
        _check_timing(m, 2)
        assert m["ratio_to_forward"] == m["median_s"] / f["median_s"], name
        assert m["rel_cost_error"] == abs(m["J"] - ref["J"]) / abs(ref["J"]), name
        assert m["n_failed"] == 0 and m["failed_by_status"] == {}, name
        assert _positive(m["rel_grad_error"]), name
    assert f["n_failed"] == 0 and f["rel_cost_error"] == abs(f["J"] - ref["J"]) / abs(ref["J"])
    assert f["rel_cost_error"] < 1e-4  # rtol 1e-3 on a 3 s horizon (observed 8.7e-6)
    assert d["methods"]["interpolating"]["rel_grad_error"] < 1e-1
    # The forward-only cost and interpolating's forward pass are the same adaptive solve, step for step.
    interp, euler = d["methods"]["interpolating"], d["methods"]["euler"]
    for k in ("fwd_accepted", "fwd_rejected", "fwd_steps_max"):
        assert interp[k] == f[k], k
    assert np.isclose(interp["J"], f["J"], rtol=1e-12, atol=0)
    assert f["bwd_accepted"] == f["bwd_rejected"] == f["bwd_steps_max"] == 0  # no backward solve
    # The backward pass on the forward grid lands on every forward grid point, so it takes at least one
    # accepted step per accepted forward step, and most forward steps whole (observed 386 for 359, 8 rejected).
    assert interp["fwd_accepted"] <= interp["bwd_accepted"] <= 1.25 * interp["fwd_accepted"]
    assert interp["bwd_rejected"] <= 0.1 * interp["bwd_accepted"]
    # Euler: 3 s at 1e-3 s per scenario, nothing rejected, no backward solve (reverse mode through the steps)
    assert (euler["fwd_accepted"], euler["fwd_rejected"], euler["fwd_steps_max"]) == (2 * 3000, 0, 3000)
    assert euler["bwd_accepted"] == euler["bwd_rejected"] == euler["bwd_steps_max"] == 0
    # The reference (direct, rtol 1e-10 against 1e-3) needs about (1e-3 / 1e-10) ** (1 / 5) = 25 times the
    # steps of a fifth-order method (Tsit5; observed 7910 accepted against 359, 22 times), within its budget.
    assert 10 * f["fwd_accepted"] <= ref["fwd_accepted"] <= 50 * f["fwd_accepted"]
    assert ref["fwd_steps_max"] < ref["max_steps"] == 16384
    assert ref["bwd_accepted"] == ref["bwd_rejected"] == 0


def test_cli_bench_rejects_bad_scenario_count(capsys):
    assert cli.main(["bench", "--scenarios", "0"]) == 2
    assert "--scenarios" in capsys.readouterr().err
    assert cli.main(["bench", "--scenarios", "1", "--methods", "interpolating,adjoint"]) == 2
    assert "--methods: unknown method(s) ['adjoint']; known: interpolating, interpolating-adaptive" in capsys.readouterr().err


@pytest.mark.slow
def test_run_benchmark_on_lqr():
    """run_benchmark on a generic problem (reference: direct at rtol 1e-10)."""
    kw = {k: LQR[k] for k in ("A", "B", "Q", "R", "S", "W0", "x0s")}
    prob = lqr_problem(**kw, T=LQR["T"], rtol=1e-6, atol=1e-8)
    res = bench.run_benchmark(prob, prob.p0, {"interpolating": Interpolating()}, repeats=1, log=lambda s: None)
    assert res["reference"]["n_failed"] == 0
    for m in res["methods"].values():
        assert m["rel_grad_error"] < 1e-4 and m["n_failed"] == 0 and len(m["times_s"]) == 1
    # the step counts are the ensemble's own, summed over the 3 scenarios, and the per-scenario maxima
    ps = Ensemble(prob, Interpolating())(prob.p0).per_scenario
    m = res["methods"]["interpolating"]
    assert {k: m[k] for k in (*STEPS, "fwd_steps_max", "bwd_steps_max")} == {
        **{k: int(np.sum(getattr(ps, k))) for k in STEPS},
        "fwd_steps_max": int(np.max(ps.fwd_accepted + ps.fwd_rejected)), "bwd_steps_max": int(np.max(ps.bwd_accepted + ps.bwd_rejected))}
    assert m["fwd_accepted"] > 0
    # the forward-only cost is the same forward solve, with no backward one
    fwd = res["forward"]
    assert [fwd[k] for k in STEPS] == [m["fwd_accepted"], m["fwd_rejected"], 0, 0]
    text = bench.table({"settings": {"n_scenarios": 3}, **res})
    assert "forward (cost only)" in text and "interpolating" in text


def test_rel_error_and_json_nulls():
    assert bench.rel_error([1.0, 1.0], [1.0, 1.0]) == 0.0
    assert np.isclose(bench.rel_error([2.0, 0.0], [1.0, 0.0]), 1.0)
    assert bench.rel_error([1.0], [0.0]) == math.inf
    d = json.loads(bench.to_json({"a": math.inf, "b": [np.float64("nan"), np.int32(3)], "c": np.bool_(True)}))
    assert d == {"a": None, "b": [None, 3], "c": True}


def test_default_method_set():
    _, _, methods, settings = bench.setup("missile", 1)
    assert list(methods) == ["interpolating", "interpolating-adaptive", *[m for m in METHOD_NAMES if m != "interpolating"]]
    assert settings["n_scenarios"] == 1 and settings["n_params"] == 183
