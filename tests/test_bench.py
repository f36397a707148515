"""``ctpg bench``: the benchmark's machinery (not its timings), on tiny problems."""

import json
import math

import numpy as np
import pytest

from conftest import LQR
from ctpg.cli import bench
from ctpg.cli import main as cli
from ctpg.runs.config import METHOD_NAMES
from ctpg.solve.gradients import Interpolating
from ctpg.systems.linear import lqr_problem

TIMES = ("median_s", "min_s", "compile_s")
STEPS = ("fwd_accepted", "fwd_rejected", "bwd_accepted", "bwd_rejected")


def _positive(v):
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


@pytest.mark.slow
def test_cli_bench_two_missile_scenarios(tmp_path, capsys):
    out = tmp_path / "b.json"
    # two methods keep the test short (every method's gradient is checked in test_gradients.py;
    # the default set, all of METHOD_NAMES and interpolating-adaptive, in test_default_method_set)
    assert cli.main(["bench", "--scenarios", "2", "--repeats", "2", "--methods", "interpolating,euler", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "rel grad err" in printed and "interpolating" in printed
    d = json.loads(out.read_text())
    assert d["settings"]["n_scenarios"] == 2 and d["settings"]["n_params"] == 183
    assert d["settings"]["dtype"] == "float64" and d["settings"]["repeats"] == 2
    assert d["machine"]["cpu_count"] >= 1 and "revision" in d["machine"]["git"]
    for k in TIMES:
        assert _positive(d["forward"][k]), k
    assert len(d["forward"]["times_s"]) == 2
    assert d["reference"]["n_failed"] == 0 and d["reference"]["rtol"] == 1e-10
    assert list(d["methods"]) == ["interpolating", "euler"]
    for name, m in d["methods"].items():
        for k in (*TIMES, "ratio_to_forward"):
            assert _positive(m[k]), (name, k)
        assert m["ratio_to_forward"] == m["median_s"] / d["forward"]["median_s"]
        assert "rel_grad_error" in m
        for k in STEPS:
            assert isinstance(m[k], int) and m[k] >= 0, (name, k)
        assert m["fwd_accepted"] > 0
        assert 0 <= m["n_failed"] <= 2
    for name in ("interpolating", "euler"):
        assert _positive(d["methods"][name]["rel_grad_error"]), name
        assert d["methods"][name]["n_failed"] == 0, name
    assert d["methods"]["interpolating"]["rel_grad_error"] < 1e-1
    assert d["methods"]["interpolating"]["bwd_accepted"] > 0
    assert d["methods"]["euler"]["fwd_accepted"] == 2 * 3000  # 3 s at 1e-3 s, per scenario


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
